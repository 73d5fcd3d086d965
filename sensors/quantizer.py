"""The PLS range quantizer (Diosi & Kleeman 2003, sec. 3.2, eqs. 33-35).

The true range plus white Gaussian noise ``N(0, sigma_n^2)`` enters an ideal *truncating*
quantizer of step ``q_r``. The truncation's mean offset of ``-q_r/2`` is assumed compensated by
the manufacturer, so the compensated output is ``q_r floor((r' + n) / q_r) + q_r / 2``.
"""

from __future__ import annotations

import numpy as np


def quantize_ranges(
    true_ranges: np.ndarray,
    rng: np.random.Generator,
    sigma_n: float = 0.017,
    q_r: float = 0.05,
    compensate: bool = True,
) -> np.ndarray:
    """Noisy, quantized ranges as the PLS reports them; ``nan`` stays ``nan``.

    Parameters
    ----------
    true_ranges : array
        Ranges in metres (``nan`` for no return).
    rng : numpy.random.Generator
        Source of the noise entering the quantizer.
    sigma_n : float
        Standard deviation of that noise, metres (1.7 cm reproduces the paper's Fig. 2).
    q_r : float
        Quantization step, metres (5 cm for the PLS); 0 disables quantization.
    compensate : bool
        Add ``q_r / 2`` to undo the truncating quantizer's mean offset.
    """
    true_ranges = np.asarray(true_ranges, dtype=float)
    noisy = true_ranges + rng.normal(0.0, sigma_n, true_ranges.shape)
    if q_r <= 0.0:
        return noisy
    out = q_r * np.floor(noisy / q_r)
    return out + 0.5 * q_r if compensate else out

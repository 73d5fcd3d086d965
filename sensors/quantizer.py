"""The PLS range quantizer (Diosi & Kleeman 2003, sec. 3.2, eqs. 33-35), and reading a
recorded scanner's quantum off its ranges (:func:`range_quantum`).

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


def quantizer_error_moments(
    true_ranges: np.ndarray, sigma_n: float = 0.017, q_r: float = 0.05, n_terms: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of the truncating quantizer's error ``r_q - r'`` (eqs. 33-35).

    ``P(r_i | r') = F((i + 1) q_r - r') - F(i q_r - r')`` (eq. 33) with F the N(0, sigma_n^2)
    CDF; the mean is ``sum (i q_r - r') P`` (eq. 34) and the variance
    ``sum (i q_r - r')^2 P - mean^2`` (eq. 35). This is the quantizer *without* the q_r/2
    compensation, as the paper's Fig. 2 plots it. The sums run over the ``n_terms`` quanta on
    either side of ``r'`` (8 quanta are 23 sigma at the PLS's 1.7 cm / 5 cm).
    """
    from math import erf, sqrt

    from features import FeatureError

    if not (sigma_n > 0.0 and q_r > 0.0):
        raise FeatureError("quantizer_error_moments needs sigma_n > 0 and q_r > 0")
    r = np.atleast_1d(np.asarray(true_ranges, dtype=float))
    base = np.floor(r / q_r)
    i = base[:, None] + np.arange(-n_terms, n_terms + 1)[None, :]  # quanta around r'
    cdf = np.vectorize(lambda z: 0.5 * (1.0 + erf(z / (sigma_n * sqrt(2.0)))), otypes=[float])
    p = cdf((i + 1) * q_r - r[:, None]) - cdf(i * q_r - r[:, None])  # eq. 33
    err = i * q_r - r[:, None]
    mean = np.sum(err * p, axis=1)  # eq. 34
    var = np.sum(err**2 * p, axis=1) - mean**2  # eq. 35
    return mean, np.sqrt(np.maximum(var, 0.0))


#: The range steps SICK scanners report in (m), coarsest first: the PLS's 5 cm, an LMS's 1 cm
#: (centimetre mode) and 1 mm (millimetre mode).
RANGE_QUANTA = (0.05, 0.01, 0.001)
#: A quantum is read off a log when at least this fraction of its steps are multiples of it.
QUANTUM_FRACTION = 0.5


def range_quantum(scans, max_step: float = 0.5) -> float | None:
    """The quantum (m) a recorded scanner's ranges come in: the coarsest of
    :data:`RANGE_QUANTA` of which at least :data:`QUANTUM_FRACTION` of the steps between
    neighbouring beams' ranges are whole multiples; ``None`` when none is (unquantized ranges)
    or there are no steps.

    ``scans`` is an iterable of range arrays (m, ``nan`` for no return). Only non-zero steps of
    at most ``max_step`` are read (neighbours on one surface). Steps rather than the ranges
    themselves are read because a range-dependent calibration can shift the grid's offset and
    keep its step. Ranges on a finer grid make few of their steps multiples of a coarser
    quantum: for 1 cm data against 5 cm, the 1/5 of a random step, fewer where small steps
    dominate (7-10 % on the shipped LMS logs, 88 % on ACES's); unquantized ranges come within
    the 2 % tolerance of a whole multiple 4 % of the time.
    """
    parts = []
    for ranges in scans:
        parts.append(np.asarray(ranges, dtype=float).ravel())
        parts.append(np.array([np.nan]))  # no step across two scans
    if not parts:
        return None
    steps = np.abs(np.diff(np.concatenate(parts)))
    steps = steps[np.isfinite(steps) & (steps > 1e-9) & (steps <= max_step)]
    if steps.size == 0:
        return None
    for quantum in RANGE_QUANTA:
        k = steps / quantum  # within 2 % of a whole multiple: float32 ranges (ROS) to 50 m pass
        if np.mean(np.abs(k - np.round(k)) < 0.02) >= QUANTUM_FRACTION:
            return quantum
    return None

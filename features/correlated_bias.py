"""A line's systematic error as a process correlated over the geometry of its observations.

The systematic error of a fitted line (sec. 2.2) is a deterministic function of the scanner's
parameters and of the *geometry* of the observation — which ranges and incidence angles the
segment's beams have. Two scans of one wall taken from nearly the same place share it; as the
robot's view of the wall changes, so does the error. The ``correlated`` noise policies model
the error of the lines of landmark j as

    e_j = L u_j,   u_j a unit first-order Gauss-Markov process over the observations of j,
    u_j(b) = rho(a, b) u_j(a) + sqrt(1 - rho(a, b)^2) xi,   xi ~ N(0, I),

so that each observation's systematic error has the stationary covariance ``L L^T`` of its
own bound, and consecutive observations are correlated by ``rho``:

- ``L = [v_constant, v_range, v_incidence (, v_tilt)]`` (2, S) (:func:`bias_roots`): the
  signed line error ``(d alpha, d d)`` of each source at its bound (sec. 2.2, eqs. 15-16 and
  20-24), one column per source; ``u_j`` holds one unit coefficient per source, so the
  stationary covariance ``L L^T = sum_s v_s v_s^T`` is the ``inflated-sources`` reading of the
  bound. Signed columns matter: the angle error of a range source changes sign as the robot
  passes the middle of a wall, and ``v_range`` changes sign with it, so the same ``u_j``
  describes both sides. Quantization (eqs. 29-31) is left out: its phase changes with every
  scan, so it stays white in the line's covariance (``Q Q^T``, eq. 30).
- ``rho(a, b) = exp(-max |g(a) - g(b)| / band_width)`` (:func:`bias_correlation`). A PLS
  compensates the rise time of its detector per signal band; what is left grows within a band
  and resets where the return's signal level crosses into the next (eq. 20, sec. 3.1). The
  signal of a Lambertian wall falls as ``cos beta / r^2``, so a beam's band is set by its
  *equivalent range* ``r / sqrt(cos beta)``, and the error of a range source decorrelates over
  a change of one band width in it. ``g`` (:func:`observation_geometry`) holds the equivalent
  ranges that set a segment's line error — the closed forms (eqs. 18-28) depend only on the
  perpendicular distance and the two end bearings: ``(d, r_1 / sqrt(cos beta_1), r_n /
  sqrt(cos beta_n))``, the end points on the fitted line (``cos beta_i = d / r_i``).

Nothing here is fitted to a result: the band width is the scanner model's
(:attr:`features.SystematicParams.band_width`, 1 m for the PLS).
"""

from __future__ import annotations

import numpy as np

from features.errors import FeatureError


def bias_roots(sources: np.ndarray) -> np.ndarray:
    """(m, 2, S) ``L``: each line's signed per-source errors (m, S, 2) — constant, range,
    incidence (and tilt), quantization excluded — as the columns of the root of its correlated
    systematic error."""
    return np.swapaxes(np.asarray(sources, dtype=float), 1, 2).copy()


def observation_geometry(d, endpoints) -> np.ndarray:
    """(m, 3) ``g = (d, r_1 / sqrt(cos beta_1), r_n / sqrt(cos beta_n))``: the perpendicular
    distance (m) and the equivalent ranges of the two end points (on the fitted line, so
    ``cos beta_i = d / r_i`` and ``r / sqrt(cos beta) = r^1.5 / sqrt(d)``) of lines with
    distances ``d`` (m,) and sensor-frame end points (m, 2, 2)."""
    d = np.asarray(d, dtype=float).reshape(-1)
    ends = np.asarray(endpoints, dtype=float).reshape(-1, 2, 2)
    if ends.shape[0] != d.size:
        raise FeatureError("observation_geometry needs one pair of end points per line")
    r = np.hypot(ends[:, :, 0], ends[:, :, 1])  # (m, 2)
    r = np.maximum(r, d[:, None])  # the end points lie on the line: r >= d up to round-off
    with np.errstate(divide="ignore", invalid="ignore"):
        equivalent = r**1.5 / np.sqrt(d)[:, None]
    if not (np.all(d > 0.0) and np.all(np.isfinite(equivalent))):
        raise FeatureError("observation_geometry needs lines with d > 0 and finite end points")
    return np.column_stack((d, equivalent))


def bias_correlation(g_a, g_b, band_width: float):
    """``rho = exp(-max_i |g_a,i - g_b,i| / band_width)`` between observations of geometries
    ``g_a`` and ``g_b`` (..., 3); 1 for ``band_width = inf`` (one band: the error of a range
    source never resets)."""
    if not band_width > 0.0:
        raise FeatureError(f"band_width must be positive (inf: one band), got {band_width}")
    change = np.max(np.abs(np.asarray(g_a, dtype=float) - np.asarray(g_b, dtype=float)), axis=-1)
    return np.exp(-change / band_width)

"""Line fitting in the scanner's polar coordinates (Diosi & Kleeman 2003, sec. 2.1).

The model is eq. 2, ``r = d / cos(alpha - phi)``: ranges are the noisy quantity and bearings are
exact. The fit starts from the total-least-squares (PCA) line of the Cartesian points and runs
the Gauss-Newton iteration of eqs. 7-10 until the step is below a tolerance; the covariance is
eq. 11, ``sigma_r^2 (H^T H)^-1``, with H (eq. 8) evaluated at the solution — the full 2x2 matrix,
not conditional variances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from features.errors import FeatureError
from features.fit_status import FIT_DEGENERATE, FIT_INVISIBLE, FIT_NOT_CONVERGED, FIT_OK

# re-exported, so ``from features.polar_fit import MIN_COS_INCIDENCE`` keeps working
from features.fit_status import MIN_COS_INCIDENCE as MIN_COS_INCIDENCE

#: Gauss-Newton stops when |d alpha| < TOL rad and |d d| < TOL * (1 + d) m.
FIT_TOL = 1e-10
#: Upper bound on Gauss-Newton iterations; from the PCA start 3-5 are typical.
FIT_MAX_ITER = 50

#: Ranges outside [MIN_RANGE, MAX_RANGE] metres are rejected as input errors.
MIN_RANGE, MAX_RANGE = 1e-6, 1e6


def kernels():
    """The compiled kernels, imported on first use so ``import features`` stays fast."""
    from features import _kernels

    return _kernels


@dataclass(frozen=True, slots=True)
class LineFit:
    """Result of :func:`fit_line`.

    Attributes
    ----------
    alpha : float
        Normal angle in (-pi, pi], radians, in the frame of the bearings (eq. 1).
    d : float
        Perpendicular distance from the origin, metres, ``d >= 0``.
    cov : (2, 2) ndarray
        Covariance of (alpha, d), eq. 11, units rad^2, rad m, m^2.
    sigma_r : float
        The range standard deviation used in eq. 11 (given, or estimated from the residuals).
    iterations : int
        Gauss-Newton iterations run.
    """

    alpha: float
    d: float
    cov: np.ndarray
    sigma_r: float
    iterations: int


def check_polar_arrays(phi, r) -> tuple[np.ndarray, np.ndarray]:
    """Validate one segment's bearings and ranges; return them as contiguous float arrays."""
    try:
        phi = np.ascontiguousarray(phi, dtype=float)
        r = np.ascontiguousarray(r, dtype=float)
    except (TypeError, ValueError) as exc:
        raise FeatureError(f"phi and r must be numeric arrays: {exc}") from None
    if phi.ndim != 1 or r.ndim != 1:
        raise FeatureError(f"phi and r must be 1-D arrays, got shapes {phi.shape} and {r.shape}")
    if phi.shape != r.shape:
        raise FeatureError(f"phi and r differ in length: {phi.size} vs {r.size}")
    if phi.size < 2:
        raise FeatureError(f"a line fit needs at least 2 points, got {phi.size}")
    if not (np.all(np.isfinite(phi)) and np.all(np.isfinite(r))):
        raise FeatureError("phi and r must be finite (mask 'no return' beams before fitting)")
    if np.any(r <= 0.0):
        raise FeatureError("ranges must be positive")
    if np.any(r < MIN_RANGE) or np.any(r > MAX_RANGE):
        raise FeatureError(f"ranges must lie within [{MIN_RANGE:g}, {MAX_RANGE:g}] m")
    return phi, r


def as_real(value, name: str) -> float:
    """``value`` as a float, or a FeatureError naming the parameter."""
    if isinstance(value, bool | np.bool_):
        raise FeatureError(f"{name} must be a real number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise FeatureError(f"{name} must be a real number, got {value!r}") from None


_FAILURES = {
    FIT_NOT_CONVERGED: "the Gauss-Newton iteration did not converge",
    FIT_DEGENERATE: "degenerate geometry: no line through these points can be fitted in polar "
    "form (they lie on one ray through the sensor, or surround it)",
    FIT_INVISIBLE: "no line in front of the sensor fits these points (a beam would meet it at "
    "grazing incidence or miss it)",
}


def fit_line(phi, r, sigma_r: float | None = 0.024) -> LineFit:
    """Fit the line ``r = d / cos(alpha - phi)`` (eq. 2) to one segment in polar coordinates.

    Parameters
    ----------
    phi : (n,) array_like
        Beam bearings, radians, sensor frame.
    r : (n,) array_like
        Measured ranges, metres, all finite and positive.
    sigma_r : float or None
        Standard deviation of the range noise in metres for eq. 11 (default 2.4 cm, the paper's
        value). ``None`` estimates it from the residuals, ``sqrt(sum e_i^2 / (n - 2))``, which
        needs at least 3 points.

    Returns
    -------
    LineFit
        ``alpha`` in (-pi, pi], ``d >= 0`` and ``cov = sigma_r^2 (H^T H)^-1`` (eq. 11).

    Raises
    ------
    FeatureError (a ValueError)
        Fewer than 2 points, non-finite values, mismatched lengths, a degenerate geometry (all
        points on a ray through the sensor) or a fit that fails to converge.
    """
    phi, r = check_polar_arrays(phi, r)
    if sigma_r is None:
        if phi.size < 3:
            raise FeatureError("estimating sigma_r from residuals needs at least 3 points")
        sigma = -1.0
    else:
        sigma = as_real(sigma_r, "sigma_r")
        if not (np.isfinite(sigma) and sigma >= 0.0):
            raise FeatureError(f"sigma_r must be a finite non-negative number, got {sigma_r!r}")
    starts = np.zeros(1, dtype=np.int64)
    ends = np.full(1, phi.size, dtype=np.int64)
    alpha, d, cov, sig, status, iters = kernels().fit_segments(
        phi, r, starts, ends, sigma, FIT_TOL, FIT_MAX_ITER
    )
    if status[0] != 0:
        raise FeatureError(f"line fit failed: {_FAILURES[int(status[0])]}")
    return LineFit(float(alpha[0]), float(d[0]), cov[0], float(sig[0]), int(iters[0]))


def fit_lines(phi, r, starts, ends, sigma_r: float = 0.024):
    """Fit many segments at once (the same fit as :func:`fit_line`, compiled and batched).

    Parameters
    ----------
    phi, r : (N,) array_like
        Bearings (rad) and ranges (m) of all segments, concatenated.
    starts, ends : (m,) int array_like
        Segment j is ``phi[starts[j]:ends[j]]``; at least 2 points each.
    sigma_r : float
        Range noise for eq. 11 (m).

    Returns
    -------
    alpha, d : (m,) arrays
    cov : (m, 2, 2) array
    ok : (m,) bool array
        False where the fit failed (degenerate, grazing or not converged); the other outputs are
        meaningless there.
    """
    phi, r = check_polar_arrays(phi, r)
    starts = np.ascontiguousarray(starts, dtype=np.int64)
    ends = np.ascontiguousarray(ends, dtype=np.int64)
    if starts.shape != ends.shape or starts.ndim != 1:
        raise FeatureError("starts and ends must be 1-D arrays of the same length")
    if np.any(ends - starts < 2) or np.any(starts < 0) or np.any(ends > phi.size):
        raise FeatureError("every segment needs at least 2 points inside the arrays")
    sigma = as_real(sigma_r, "sigma_r")
    if not (np.isfinite(sigma) and sigma >= 0.0):
        raise FeatureError(f"sigma_r must be a finite non-negative number, got {sigma_r!r}")
    alpha, d, cov, _, status, _ = kernels().fit_segments(
        phi, r, starts, ends, sigma, FIT_TOL, FIT_MAX_ITER
    )
    return alpha, d, cov, status == FIT_OK


def line_ranges(phi, alpha: float, d: float) -> np.ndarray:
    """Ranges of the line (alpha, d) at bearings ``phi`` (eq. 2); ``nan`` where not visible."""
    c = np.cos(alpha - np.asarray(phi, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(c > 0.0, d / c, np.nan)

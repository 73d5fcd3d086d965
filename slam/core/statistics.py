"""Chi-square statistics every room reads: the normalised estimation error squared, the
chi-square quantiles of gates and the two-sided bands of consistency tests."""

from __future__ import annotations

from functools import lru_cache

import numpy as np


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """(N,) normalised estimation error squared of (N, k) errors with (N, k, k) covariances."""
    return np.einsum("ni,ni->n", errors, np.linalg.solve(covariances, errors[..., None])[..., 0])


@lru_cache(maxsize=256)
def chi2_quantile(p: float, dof: int) -> float:
    """The chi-square(dof) quantile of probability p (cached: gates are asked for per scan)."""
    from scipy.stats import chi2

    return float(chi2.ppf(p, dof))


def chi2_band(dof: int, runs: int = 1, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided ``probability`` interval of the mean of ``runs`` chi-square(dof) values
    (``runs * mean ~ chi2(runs * dof)``)."""
    from scipy.stats import chi2

    tail = 0.5 * (1.0 - probability)
    low, high = chi2.ppf([tail, 1.0 - tail], runs * dof) / runs
    return float(low), float(high)

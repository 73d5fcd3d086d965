"""Segmentation of a scan into candidate straight segments.

Three stages, each a pure function on the scan's valid points (in scan order):

1. :func:`find_runs` — an adaptive breakpoint detector (Borges & Aldon, 2004): consecutive points
   ``p_{i-1}, p_i`` are in the same run unless ``|p_i - p_{i-1}|`` exceeds
   ``r_{i-1} sin(dphi) / sin(lambda - dphi) + 3 sigma_r``, the largest jump a wall seen at
   incidence no worse than ``90° - lambda`` can produce over the bearing gap ``dphi`` (which may
   span missing returns), plus noise.
2. :func:`split_runs` — iterative end-point split of every run at the point farthest from the
   chord while that distance exceeds a threshold; the split point starts the right piece, so no
   point is lost at a split.
3. :func:`merge_pieces` — neighbouring pieces of the same run are merged while the chi-square
   statistic of the difference of their polar fits (alpha wrapped, d >= 0 flip handled) is below
   a threshold; the merged piece is refitted.
4. :func:`refine_boundaries` — the boundary between two touching segments is re-placed where
   the points around it fit the two lines' cores best (the split can leave corner points on the
   wrong side, where they tilt the fit and block a merge), then merging runs once more.

Index bookkeeping: every stage works on half-open ranges ``[start, end)`` into the arrays of valid
points; the pieces of one scan are disjoint and in scan order.
"""

from __future__ import annotations

import numpy as np

from features.geometry import wrap_angle
from features.polar_fit import FIT_MAX_ITER, FIT_TOL, kernels


def find_runs(
    phi: np.ndarray, r: np.ndarray, lambda_rad: float, sigma_r: float
) -> tuple[np.ndarray, np.ndarray]:
    """Adaptive breakpoint detection; returns ``(starts, ends)`` of the runs of valid points.

    ``phi``, ``r`` hold only the valid points, in scan order. A bearing gap of ``lambda_rad`` or
    more always breaks.
    """
    n = phi.size
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    x = r * np.cos(phi)
    y = r * np.sin(phi)
    jump = np.hypot(np.diff(x), np.diff(y))
    dphi = np.abs(wrap_angle(np.diff(phi)))  # bearings may be given across the +-pi cut
    with np.errstate(divide="ignore", invalid="ignore"):
        d_max = r[:-1] * np.sin(dphi) / np.sin(lambda_rad - dphi) + 3.0 * sigma_r
    breaks = np.flatnonzero((jump > d_max) | (dphi >= lambda_rad)) + 1
    starts = np.concatenate(([0], breaks)).astype(np.int64)
    ends = np.concatenate((breaks, [n])).astype(np.int64)
    return starts, ends


def split_runs(
    x: np.ndarray,
    y: np.ndarray,
    run_starts: np.ndarray,
    run_ends: np.ndarray,
    threshold: float,
    min_points: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Iterative end-point split of each run (pieces shorter than ``min_points`` are not split)."""
    return kernels().split_runs(x, y, run_starts, run_ends, float(threshold), int(min_points))


def run_ids(run_starts: np.ndarray, piece_starts: np.ndarray) -> np.ndarray:
    """The run each piece belongs to."""
    return np.searchsorted(run_starts, piece_starts, side="right") - 1


def merge_pieces(
    phi: np.ndarray,
    r: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    run_id: np.ndarray,
    sigma_r: float,
    chi2_threshold: float,
):
    """Merge collinear neighbours; returns (starts, ends, alpha, d, cov, sigma, status).

    ``sigma_r < 0`` estimates the range noise per piece from its residuals.
    """
    return kernels().merge_adjacent(
        phi,
        r,
        starts,
        ends,
        np.ascontiguousarray(run_id, dtype=np.int64),
        float(sigma_r),
        float(chi2_threshold),
        FIT_TOL,
        FIT_MAX_ITER,
    )


def refine_boundaries(phi, r, x, y, merged, run_id, sigma_r: float, window: int = 4):
    """Re-place boundaries between touching segments (in place on ``merged``'s arrays).

    ``merged`` is the tuple returned by :func:`merge_pieces`; returns how many boundaries moved.
    """
    starts, ends, alpha, d, cov, sigma, status = merged
    return kernels().refine_boundaries(
        phi,
        r,
        x,
        y,
        starts,
        ends,
        np.ascontiguousarray(run_id, dtype=np.int64),
        alpha,
        d,
        cov,
        sigma,
        status,
        float(sigma_r),
        FIT_TOL,
        FIT_MAX_ITER,
        int(window),
    )

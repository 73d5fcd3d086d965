"""Segmentation of a scan into straight segments.

The stages, each a compiled kernel working on the scan's valid points in scan order:

1. :func:`find_runs` — an adaptive breakpoint detector (Borges & Aldon, 2004): consecutive points
   ``p_{i-1}, p_i`` are in the same run unless ``|p_i - p_{i-1}|`` exceeds
   ``r_{i-1} sin(dphi) / sin(lambda - dphi) + 3 sigma_r``, the largest jump a wall seen at
   incidence no worse than ``90° - lambda`` can produce over the bearing gap ``dphi`` (which may
   span missing returns), plus noise.
2. :func:`split_runs` — iterative end-point split of every run at the point farthest from the
   chord while that distance exceeds a threshold; the split point starts the right piece, so no
   point is lost at a split.
3. :func:`merge_pieces` — touching pieces of one run are merged, smallest statistic first, while
   the chi-square statistic of the difference of their (alpha, d) (alpha wrapped, the d >= 0 flip
   handled) is below a threshold. A piece of 1-2 points is judged by the normalised range
   residuals of its points against its neighbour's line instead. Decisions use *quick fits*: the
   PCA line with the eq. 11 covariance evaluated there.
4. :func:`refine_boundaries` — the boundary between two touching segments is re-placed where
   the points around it fit the two lines' cores best (the split can leave corner points on the
   wrong side, where they tilt the fit and block a merge); merging then runs once more.
5. End beams that are not the segment's own are cut (``ExtractionConfig.own_beams``): after
   the final fit, the worse end beam is cut and the segment refitted while an end beam's
   deleted residual (its range against the line of the other beams) exceeds what its range
   noise (χ²(1) at ``merge_probability``) and its own systematic error that the line does
   not carry (the constant and range sources' parts the fit does not absorb, the incidence
   and quantization bounds, eqs. 20, 23-24 and 29; the incidence held at the ±70° the paper
   calibrated) allow, at most ``boundary_window`` beams an end; a cut whose refit fails is
   undone. A beam of the next wall at a corner seen
   end-on, a mixed pixel at a depth jump and a grazing beam beyond the model go; a segment
   whose end beams are its own keeps exactly its fit (docs/architecture.md, step 6).

A full-circle scan is first rotated to start at a breakpoint (:func:`seam_start`), so that a
wall seen across the seam between the last and the first beam stays one run.

The final lines are fitted by Gauss-Newton (eqs. 7-11) in :func:`segment_scan`, which composes
the stages in one compiled call per scan. Index bookkeeping: half-open ranges ``[start, end)``
into the arrays of valid points; the segments of one scan are disjoint and in scan order.
"""

from __future__ import annotations

import math

import numpy as np

from features.geometry import wrap_angle
from features.polar_fit import FIT_MAX_ITER, FIT_TOL, kernels
from features.systematic import CALIBRATED_INCIDENCE


def find_runs(
    phi: np.ndarray, r: np.ndarray, lambda_rad: float, sigma_r: float
) -> tuple[np.ndarray, np.ndarray]:
    """Adaptive breakpoint detection; ``(starts, ends)`` of the runs of the valid points."""
    phi = np.ascontiguousarray(phi, dtype=float)
    r = np.ascontiguousarray(r, dtype=float)
    return kernels().find_runs(phi, r, float(lambda_rad), float(sigma_r))


def seam_start(phi: np.ndarray, r: np.ndarray, lambda_rad: float, sigma_r: float) -> int:
    """Where to start a full-circle scan so that its seam (last beam -> first beam) is judged
    like any other pair of neighbours.

    A scan is full-circle when its bearings cover 2 pi and the seam's bearing gap is below
    ``lambda_rad`` (otherwise this returns 0). It then starts at its first breakpoint, so a wall
    seen across the seam is one run. Without any breakpoint (a closed room) it starts at the
    longest range: along a straight wall r = d / cos(alpha - phi) has no interior maximum, so
    that beam is the end of a wall.
    """
    if phi.size < 3:
        return 0
    gap = abs(wrap_angle(phi[0] - phi[-1]))
    if gap >= lambda_rad:  # a scan with a wide seam (such as 180°) is not full-circle
        return 0
    cover = float(np.sum(np.abs(wrap_angle(np.diff(phi))))) + gap
    if cover < 2.0 * np.pi - 1e-9:
        return 0
    starts, _ = find_runs(phi, r, lambda_rad, sigma_r)
    return int(starts[1]) if starts.size > 1 else int(np.argmax(r))


def split_runs(x, y, run_starts, run_ends, threshold: float, min_points: int):
    """Iterative end-point split of each run (pieces shorter than ``min_points`` are not split)."""
    return kernels().split_runs(
        np.ascontiguousarray(x, dtype=float),
        np.ascontiguousarray(y, dtype=float),
        np.ascontiguousarray(run_starts, dtype=np.int64),
        np.ascontiguousarray(run_ends, dtype=np.int64),
        float(threshold),
        int(min_points),
    )


def run_ids(run_starts: np.ndarray, piece_starts: np.ndarray) -> np.ndarray:
    """The run each piece belongs to."""
    return np.searchsorted(run_starts, piece_starts, side="right") - 1


def merge_pieces(phi, r, starts, ends, run_id, sigma_r: float, chi2_threshold: float):
    """Merge collinear neighbours; returns (starts, ends, alpha, d, cov, sigma, status).

    The returned fits are quick fits (see the module docstring); ``sigma_r < 0`` estimates the
    range noise per piece from its residuals.
    """
    return kernels().merge_adjacent(
        np.ascontiguousarray(phi, dtype=float),
        np.ascontiguousarray(r, dtype=float),
        np.ascontiguousarray(starts, dtype=np.int64),
        np.ascontiguousarray(ends, dtype=np.int64),
        np.ascontiguousarray(run_id, dtype=np.int64),
        float(sigma_r),
        float(chi2_threshold),
    )


def refine_boundaries(phi, r, merged, run_id, sigma_r: float, window: int = 4) -> int:
    """Re-place boundaries between touching segments, in place on ``merged``'s arrays.

    ``merged`` is the tuple returned by :func:`merge_pieces`; returns how many boundaries moved.
    """
    starts, ends, alpha, d, cov, sigma, status = merged
    return kernels().refine_boundaries(
        phi,
        r,
        r * np.cos(phi),
        r * np.sin(phi),
        starts,
        ends,
        np.ascontiguousarray(run_id, dtype=np.int64),
        alpha,
        d,
        cov,
        sigma,
        status,
        float(sigma_r),
        int(window),
    )


def segment_scan(phi: np.ndarray, r: np.ndarray, config, sigma_r: float, sigma_break: float):
    """All stages plus the final Gauss-Newton fits for one scan's valid points.

    Returns (starts, ends, alpha, d, cov (m, 2, 2), sigma, endpoints (m, 2, 2), length) of the
    segments passing ``config.min_points`` and ``config.min_length`` with a beam within
    ``config.max_incidence`` of their normal.
    """
    return kernels().segment_scan(
        phi,
        r,
        float(config.breakpoint_lambda),
        float(sigma_break),
        float(config.split_threshold),
        int(config.min_points),
        float(config.min_length),
        float(sigma_r),
        float(config.merge_chi2),
        int(config.boundary_window),
        FIT_TOL,
        FIT_MAX_ITER,
        float(config.own_chi2),
        float(abs(config.systematic.r_b)),
        float(config.systematic.k),
        float(config.systematic.w),
        float(config.systematic.b),
        math.tan(CALIBRATED_INCIDENCE),
        0.0 if config.max_incidence >= 0.5 * math.pi else math.cos(config.max_incidence),
    )

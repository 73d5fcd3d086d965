"""How good the line map is: the drawn walls against the laser returns of the log, and in
simulation against the world's true walls.

*Support by returns* (:func:`wall_support`): every drawn wall is cut into pieces of ``step``
(5 cm); a piece is backed when a laser return of the run — every scan's returns carried into
the world with the run's own trajectory (:func:`scan_returns`) — lies within ``distance``
(10 cm) of its middle. The figure is the backed fraction of the drawn length, with the
unsupported metres: a wall drawn across a corridor, or past the end of a real one, is
unsupported.

*Against the truth* (:func:`walls_against_truth`): the true walls cut the same way, a piece
*found* when a drawn wall passes within ``distance`` of its middle; *missing* is the true
length not found, *phantom* the drawn length farther than ``distance`` from every true wall.
"""

from __future__ import annotations

import math

import numpy as np

#: a return this close (m) to a piece of a drawn wall backs it
BACKING_DISTANCE = 0.10
#: the length (m) of the pieces a wall is judged in
PIECE = 0.05


def scan_returns(scans, poses, T_robot_laser, max_range: float = math.inf) -> np.ndarray:
    """(N, 2) the world points of the returns of ``scans`` ((step, bearings, ranges), as
    :class:`slam.io.map_export.ScanKeeper` keeps them) seen from the robot ``poses`` (K, 3) of
    their steps through the laser's mount; no-return beams and ranges beyond ``max_range``
    are left out."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    parts = []
    for k, bearings, ranges in scans:
        if k >= len(poses):
            continue
        x, y, th = poses[k]
        c, s = math.cos(th), math.sin(th)
        lx = x + c * T_robot_laser.x - s * T_robot_laser.y
        ly = y + s * T_robot_laser.x + c * T_robot_laser.y
        ok = np.isfinite(ranges) & (ranges > 0) & (ranges <= max_range)
        a = th + T_robot_laser.theta + bearings[ok]
        r = ranges[ok]
        parts.append(np.column_stack((lx + r * np.cos(a), ly + r * np.sin(a))))
    return np.vstack(parts) if parts else np.zeros((0, 2))


def pieces(segments, step: float = PIECE) -> tuple[np.ndarray, np.ndarray]:
    """The middles (P, 2) and lengths (P,) of ``segments`` (S, 2, 2) cut into pieces of at
    most ``step`` metres."""
    segments = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
    middles, lengths = [], []
    for a, b in segments:
        length = float(np.hypot(*(b - a)))
        n = max(1, math.ceil(length / step))
        f = (np.arange(n) + 0.5) / n
        middles.append(a + f[:, None] * (b - a))
        lengths.append(np.full(n, length / n))
    if not middles:
        return np.zeros((0, 2)), np.zeros(0)
    return np.vstack(middles), np.concatenate(lengths)


def _near(points: np.ndarray, targets: np.ndarray, distance: float) -> np.ndarray:
    """(P,) whether each of ``points`` has one of ``targets`` within ``distance``."""
    if len(points) == 0 or len(targets) == 0:
        return np.zeros(len(points), dtype=bool)
    from scipy.spatial import cKDTree

    found, _ = cKDTree(targets).query(points, k=1, distance_upper_bound=distance)
    return np.isfinite(found)


def wall_support(walls, returns, distance: float = BACKING_DISTANCE, step: float = PIECE) -> dict:
    """The support of the drawn ``walls`` (S, 2, 2) by the ``returns`` (N, 2) (module
    docstring): walls, drawn metres, backed fraction and unsupported metres."""
    middles, lengths = pieces(walls, step)
    backed = _near(middles, np.asarray(returns, dtype=float).reshape(-1, 2), distance)
    drawn = float(lengths.sum())
    return {
        "walls": int(np.asarray(walls).reshape(-1, 2, 2).shape[0]),
        "drawn_m": drawn,
        "backed_fraction": float(lengths[backed].sum() / drawn) if drawn > 0 else None,
        "unsupported_m": float(lengths[~backed].sum()),
        "backing_distance_m": distance,
    }


def backed_mask(walls, returns, distance: float = BACKING_DISTANCE, step: float = PIECE):
    """The pieces of ``walls`` (their middles (P, 2)) and whether each is backed by a return."""
    middles, _ = pieces(walls, step)
    return middles, _near(middles, np.asarray(returns, dtype=float).reshape(-1, 2), distance)


def walls_against_truth(
    walls, true_walls, distance: float = BACKING_DISTANCE, step: float = PIECE
) -> dict:
    """The drawn ``walls`` (S, 2, 2) against the world's ``true_walls`` (W, 2, 2) (module
    docstring): true and drawn metres, missing and phantom metres."""
    true_mid, true_len = pieces(true_walls, step)
    drawn_mid, drawn_len = pieces(walls, step)
    fine = 0.25 * distance  # both sides sampled finely: a point-to-segment distance to 2.5 cm
    found = _near(true_mid, pieces(walls, fine)[0], distance)
    real = _near(drawn_mid, pieces(true_walls, fine)[0], distance)
    return {
        "true_m": float(true_len.sum()),
        "drawn_m": float(drawn_len.sum()),
        "missing_m": float(true_len[~found].sum()),
        "phantom_m": float(drawn_len[~real].sum()),
        "distance_m": distance,
    }

"""Exact, vectorised ray casting of a planar world made of wall segments.

Each wall is tested only against the beams inside the bearing interval it subtends from the
sensor (found with ``searchsorted`` on the sorted bearings), so the work grows with the number
of (beam, wall) pairs that can hit rather than with beams x walls; the test itself is compiled
(numba).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from features.errors import FeatureError
from features.geometry import Pose2, wrap_angle


def pls_bearings(n_beams: int = 361, fov: float = np.pi) -> np.ndarray:
    """Bearings (rad, sensor frame, x forward) of a scanner sweeping ``fov`` centred on x.

    The PLS 101-112 reports 361 beams over 180° at 0.5°, from -90° to +90°.
    """
    return np.linspace(-0.5 * fov, 0.5 * fov, n_beams)


@njit(cache=True)
def _nearest_hits(rel, first_a, last_a, first_b, last_b, ux, uy, max_range, ranges, wall_ids):
    """Each beam's nearest wall hit, into ``ranges`` (inf where none) and ``wall_ids``.

    Wall w is tested against the beams ``first_a[w]:last_a[w]`` and ``first_b[w]:last_b[w]``
    (its bearing interval, and the same shifted by 2 pi) with the beam directions ``(ux, uy)``
    and its end points ``rel[w]`` relative to the sensor. A hit lies ahead of the beam (t > 0)
    and on the wall (0 <= s <= 1); among equally near hits the first tested wins."""
    for first, last in ((first_a, last_a), (first_b, last_b)):
        for w in range(rel.shape[0]):
            px, py = rel[w, 0, 0], rel[w, 0, 1]
            ex = rel[w, 1, 0] - px
            ey = rel[w, 1, 1] - py
            for beam in range(first[w], last[w]):
                denom = ux[beam] * ey - uy[beam] * ex  # u x e
                if not abs(denom) > 1e-12:
                    continue
                t = (px * ey - py * ex) / denom  # distance along the beam
                s = (px * uy[beam] - py * ux[beam]) / denom  # position along the wall, 0..1
                if t > 1e-9 and s >= -1e-12 and s <= 1 + 1e-12 and t <= max_range:
                    if t < ranges[beam]:
                        ranges[beam] = t
                        wall_ids[beam] = w


def cast_rays(
    T_world_sensor: Pose2, bearings: np.ndarray, walls_world: np.ndarray, max_range: float = 50.0
) -> tuple[np.ndarray, np.ndarray]:
    """Distances from the sensor to the nearest wall along each beam.

    Parameters
    ----------
    T_world_sensor : Pose2
        Sensor pose in the world.
    bearings : (N,) array
        Beam bearings in the sensor frame, radians, ascending, within a span of 2 pi.
    walls_world : (W, 2, 2) array
        Wall segments, ``walls_world[w] = [[x0, y0], [x1, y1]]`` in metres.
    max_range : float
        Beyond this the beam has no return.

    Returns
    -------
    ranges : (N,) array
        True ranges in metres, ``nan`` where no wall is hit within ``max_range``.
    wall_ids : (N,) int array
        Index of the wall hit, -1 for no return.
    """
    bearings = np.asarray(bearings, dtype=float)
    walls_world = np.asarray(walls_world, dtype=float).reshape(-1, 2, 2)
    if bearings.ndim != 1 or np.any(np.diff(bearings) <= 0.0):
        raise FeatureError("cast_rays needs strictly ascending 1-D bearings")
    if bearings.size and bearings[-1] - bearings[0] >= 2.0 * np.pi:
        raise FeatureError("cast_rays needs bearings spanning less than 2 pi")
    n = bearings.size
    ranges = np.full(n, np.inf)
    wall_ids = np.full(n, -1)
    if n == 0 or walls_world.shape[0] == 0:
        return np.full(n, np.nan), wall_ids
    # wall end points relative to the sensor, and the bearings (sensor frame) they subtend
    rel = walls_world - np.array([T_world_sensor.x, T_world_sensor.y])
    ang = np.arctan2(rel[..., 1], rel[..., 0]) - T_world_sensor.theta  # (W, 2)
    a0 = wrap_angle(ang[:, 0])
    span = wrap_angle(ang[:, 1] - ang[:, 0])  # signed, |span| < pi for a wall not through us
    lo = np.minimum(a0, a0 + span)
    hi = np.maximum(a0, a0 + span)
    # express the interval in the bearings' own range; an interval may cross the +-pi cut
    base = bearings[0]
    shift = np.floor((lo - base) / (2 * np.pi)) * 2 * np.pi
    lo, hi = lo - shift, hi - shift
    heading = T_world_sensor.theta + bearings
    _nearest_hits(
        rel,
        np.searchsorted(bearings, lo, side="left"),
        np.searchsorted(bearings, hi, side="right"),
        np.searchsorted(bearings, lo - 2 * np.pi, side="left"),
        np.searchsorted(bearings, hi - 2 * np.pi, side="right"),
        np.cos(heading),
        np.sin(heading),
        float(max_range),
        ranges,
        wall_ids,
    )
    no_return = ~np.isfinite(ranges)
    ranges[no_return] = np.nan
    return ranges, wall_ids


def incidence_angles(
    T_world_sensor: Pose2, bearings: np.ndarray, walls_world: np.ndarray, wall_ids: np.ndarray
) -> np.ndarray:
    """Unsigned angle (rad, 0..pi/2) between each beam and the normal of the wall it hits;
    ``nan`` where there is no return."""
    walls_world = np.asarray(walls_world, dtype=float).reshape(-1, 2, 2)
    heading = T_world_sensor.theta + np.asarray(bearings, dtype=float)
    e = walls_world[:, 1] - walls_world[:, 0]
    normal = np.column_stack((-e[:, 1], e[:, 0])) / np.linalg.norm(e, axis=1)[:, None]
    ids = np.where(wall_ids >= 0, wall_ids, 0)
    cos_beta = np.abs(np.cos(heading) * normal[ids, 0] + np.sin(heading) * normal[ids, 1])
    beta = np.arccos(np.clip(cos_beta, 0.0, 1.0))
    return np.where(wall_ids >= 0, beta, np.nan)

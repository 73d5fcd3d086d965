"""Exact, vectorised ray casting of a planar world made of wall segments.

Each wall is tested only against the beams inside the bearing interval it subtends from the
sensor (found with ``searchsorted`` on the sorted bearings), so the work grows with the number
of (beam, wall) pairs that can hit rather than with beams x walls.
"""

from __future__ import annotations

import numpy as np

from features.errors import FeatureError
from features.geometry import Pose2, wrap_angle


def pls_bearings(n_beams: int = 361, fov: float = np.pi) -> np.ndarray:
    """Bearings (rad, sensor frame, x forward) of a scanner sweeping ``fov`` centred on x.

    The PLS 101-112 reports 361 beams over 180° at 0.5°, from -90° to +90°.
    """
    return np.linspace(-0.5 * fov, 0.5 * fov, n_beams)


def _candidate_pairs(bearings, lo, hi):
    """(beam, wall) index pairs with the beam bearing in [lo_w, hi_w] (both within (-pi, pi])."""
    first = np.searchsorted(bearings, lo, side="left")
    last = np.searchsorted(bearings, hi, side="right")
    counts = np.maximum(last - first, 0)
    walls = np.repeat(np.arange(lo.size), counts)
    offsets = np.arange(walls.size) - np.repeat(np.cumsum(counts) - counts, counts)
    return np.repeat(first, counts) + offsets, walls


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
    beam_a, wall_a = _candidate_pairs(bearings, lo, hi)
    beam_b, wall_b = _candidate_pairs(bearings, lo - 2 * np.pi, hi - 2 * np.pi)
    beam = np.concatenate((beam_a, beam_b))
    wall = np.concatenate((wall_a, wall_b))
    if beam.size:
        heading = T_world_sensor.theta + bearings[beam]
        ux, uy = np.cos(heading), np.sin(heading)
        px, py = rel[wall, 0, 0], rel[wall, 0, 1]
        ex = rel[wall, 1, 0] - px
        ey = rel[wall, 1, 1] - py
        denom = ux * ey - uy * ex  # u x e
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (px * ey - py * ex) / denom  # distance along the beam
            s = (px * uy - py * ux) / denom  # position along the wall, 0..1
        hit = (np.abs(denom) > 1e-12) & (t > 1e-9) & (s >= -1e-12) & (s <= 1 + 1e-12)
        hit &= t <= max_range
        beam, wall, t = beam[hit], wall[hit], t[hit]
        # nearest hit per beam: sort by (beam, t) and keep each beam's first
        order = np.lexsort((t, beam))
        beam, wall, t = beam[order], wall[order], t[order]
        first = np.ones(beam.size, dtype=bool)
        first[1:] = beam[1:] != beam[:-1]
        ranges[beam[first]] = t[first]
        wall_ids[beam[first]] = wall[first]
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

"""Exact, vectorised ray casting of a planar world made of wall segments."""

from __future__ import annotations

import numpy as np

from features.geometry import Pose2


def pls_bearings(n_beams: int = 361, fov: float = np.pi) -> np.ndarray:
    """Bearings (rad, sensor frame, x forward) of a scanner sweeping ``fov`` centred on x.

    The PLS 101-112 reports 361 beams over 180° at 0.5°, from -90° to +90°.
    """
    return np.linspace(-0.5 * fov, 0.5 * fov, n_beams)


def cast_rays(
    T_world_sensor: Pose2, bearings: np.ndarray, walls_world: np.ndarray, max_range: float = 50.0
) -> tuple[np.ndarray, np.ndarray]:
    """Distances from the sensor to the nearest wall along each beam.

    Parameters
    ----------
    T_world_sensor : Pose2
        Sensor pose in the world.
    bearings : (N,) array
        Beam bearings in the sensor frame, radians.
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
    heading = T_world_sensor.theta + bearings
    ux, uy = np.cos(heading)[:, None], np.sin(heading)[:, None]  # (N, 1)
    px = walls_world[None, :, 0, 0] - T_world_sensor.x  # wall start relative to the sensor
    py = walls_world[None, :, 0, 1] - T_world_sensor.y
    ex = walls_world[None, :, 1, 0] - walls_world[None, :, 0, 0]
    ey = walls_world[None, :, 1, 1] - walls_world[None, :, 0, 1]
    denom = ux * ey - uy * ex  # u x e
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (px * ey - py * ex) / denom  # distance along the beam
        s = (px * uy - py * ux) / denom  # position along the wall, 0..1
    hit = (np.abs(denom) > 1e-12) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0) & (t <= max_range)
    t = np.where(hit, t, np.inf)
    wall_ids = np.argmin(t, axis=1) if walls_world.shape[0] else np.zeros(bearings.size, int)
    ranges = (
        t[np.arange(bearings.size), wall_ids]
        if walls_world.shape[0]
        else np.full(bearings.size, np.inf)
    )
    no_return = ~np.isfinite(ranges)
    ranges = np.where(no_return, np.nan, ranges)
    wall_ids = np.where(no_return, -1, wall_ids)
    return ranges, wall_ids

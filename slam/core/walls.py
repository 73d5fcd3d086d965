"""The walls of the line map: what each landmark's observations covered.

Every observation of a landmark is kept as the step that saw it and its segment's end points
in the sensor frame. :func:`wall_segments` carries them into the world with the poses of those
steps *as they stand* (after a graph solve or a loop closure, the poses solved), projects them
on the landmark's line and joins the intervals that overlap or lie within ``join`` metres of
each other; a gap that no scan saw splits the wall. So two collinear walls of two rooms, or
the two sides of a doorway, are drawn apart, however the association joined them.
"""

from __future__ import annotations

import numpy as np

from slam.core.extents import intervals_to_world
from slam.core.models import lines_to_world

#: intervals of one wall closer than this (m) are drawn as one segment
WALL_JOIN = 0.25


class Walls:
    """Each landmark's observations: landmark, step and the sensor-frame end points (2, 2)."""

    def __init__(self) -> None:
        self.landmark: list[int] = []
        self.step: list[int] = []
        self.ends: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.landmark)

    def observe(self, j: int, k: int, endpoints_sensor) -> None:
        """Landmark j was seen at step k as the segment ``endpoints_sensor`` (2, 2)."""
        self.landmark.append(int(j))
        self.step.append(int(k))
        self.ends.append(np.asarray(endpoints_sensor, dtype=float).reshape(2, 2))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N,) landmarks, (N,) steps and (N, 2, 2) sensor-frame end points."""
        n = len(self)
        return (
            np.array(self.landmark, dtype=int),
            np.array(self.step, dtype=int),
            np.array(self.ends, dtype=float).reshape(n, 2, 2),
        )


def wall_segments(
    walls: Walls, lines, refs, poses, T_robot_laser, join: float = WALL_JOIN
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The walls of the map: ``lines`` (L, 2) in their local forms about ``refs`` (L, 2),
    ``poses`` (K, 3) every step's robot pose (world). Returns the segments' world end points
    (S, 2, 2), the landmark of each (S,) and each one's interval (S, 2) along its line's
    direction ``(-sin alpha, cos alpha)`` from the foot of the landmark's reference point;
    sorted by landmark, then along the line."""
    owner, steps, ends = walls.arrays()
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    refs = np.asarray(refs, dtype=float).reshape(-1, 2)
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    keep = (owner < len(lines)) & (steps < len(poses))
    owner, steps, ends = owner[keep], steps[keep], ends[keep]
    if owner.size == 0:
        return np.zeros((0, 2, 2)), np.zeros(0, dtype=int), np.zeros((0, 2))
    # the sensor pose of each observation, and its end points in the world, relative to the
    # landmark's reference point (only differences of positions enter)
    x, y, th = poses[steps, 0], poses[steps, 1], poses[steps, 2]
    c, s = np.cos(th), np.sin(th)
    lx, ly, lth = T_robot_laser.x, T_robot_laser.y, T_robot_laser.theta
    xs = x + c * lx - s * ly - refs[owner, 0]
    ys = y + s * lx + c * ly - refs[owner, 1]
    cs, ss = np.cos(th + lth), np.sin(th + lth)
    ex = xs[:, None] + cs[:, None] * ends[:, :, 0] - ss[:, None] * ends[:, :, 1]
    ey = ys[:, None] + ss[:, None] * ends[:, :, 0] + cs[:, None] * ends[:, :, 1]
    alpha = lines[owner, 0]
    u = np.column_stack((-np.sin(alpha), np.cos(alpha)))
    t = np.sort(ex * u[:, :1] + ey * u[:, 1:], axis=1)  # (N, 2)
    order = np.lexsort((t[:, 0], owner))
    segments, owners, intervals = [], [], []
    j_run, lo, hi = -1, 0.0, 0.0
    for n in order:  # sorted by landmark, then by start: join what overlaps
        j, a, b = int(owner[n]), float(t[n, 0]), float(t[n, 1])
        if j == j_run and a <= hi + join:
            hi = max(hi, b)
            continue
        if j_run >= 0:
            owners.append(j_run)
            intervals.append((lo, hi))
        j_run, lo, hi = j, a, b
    owners.append(j_run)
    intervals.append((lo, hi))
    owners = np.array(owners, dtype=int)
    intervals = np.array(intervals, dtype=float).reshape(-1, 2)
    a = lines[owners, 0]
    normal = np.column_stack((np.cos(a), np.sin(a)))
    along = np.column_stack((-normal[:, 1], normal[:, 0]))
    foot = refs[owners] + lines[owners, 1:2] * normal
    segments = np.stack((foot + intervals[:, :1] * along, foot + intervals[:, 1:] * along), axis=1)
    return segments, owners, intervals


def world_walls(walls: Walls, lines, refs, covs, poses, T_robot_laser) -> dict:
    """The map in the world, from landmarks in their local forms (``lines`` (L, 2) about
    ``refs`` (L, 2), ``covs`` (L, 2, 2)) and each step's robot pose ``poses`` (K, 3): the
    landmarks' world forms ``lines`` and ``covs``, and the walls (:func:`wall_segments`) with
    their landmark ``owner`` and their ``intervals`` along the world lines (measured from the
    foot of the world origin)."""
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    refs = np.asarray(refs, dtype=float).reshape(-1, 2)
    world, world_covs = lines_to_world(lines, refs, covs)
    segments, owner, intervals = wall_segments(walls, lines, refs, poses, T_robot_laser)
    return {
        "lines": world,
        "covs": world_covs,
        "segments": segments,
        "owner": owner,
        "intervals": intervals_to_world(intervals, lines[owner], refs[owner]),
    }

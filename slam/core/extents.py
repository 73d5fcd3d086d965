"""The map's extents: the interval of each landmark's wall seen so far, and the projections of
observed segments on the landmarks' lines that grow them. Every coordinate along a line is
measured from the foot of its reference point (the lines' local form, :mod:`slam.core.models`)."""

from __future__ import annotations

import math

import numpy as np

from features import Pose2


class Extents:
    """The extent of each landmark's wall: an interval of the coordinate along the line's
    direction ``(-sin alpha, cos alpha)`` from its reference point, grown as more of the wall
    is seen (the span the association's overlap rule reads)."""

    def __init__(self) -> None:
        self.lo: list[float] = []
        self.hi: list[float] = []

    def __len__(self) -> int:
        return len(self.lo)

    def add(self, interval) -> None:
        self.lo.append(float(interval[0]))
        self.hi.append(float(interval[1]))

    def extend(self, j: int, interval) -> None:
        self.lo[j] = min(self.lo[j], float(interval[0]))
        self.hi[j] = max(self.hi[j], float(interval[1]))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.lo), np.array(self.hi)

    def segment(self, j: int, line, ref) -> np.ndarray:
        """(2, 2) world end points of landmark j's extent on its current line (local form about
        ``ref``)."""
        alpha, d = line
        n = np.array([math.cos(alpha), math.sin(alpha)])
        u = np.array([-n[1], n[0]])
        foot = np.asarray(ref, dtype=float) + d * n
        return np.array([foot + self.lo[j] * u, foot + self.hi[j] * u])

    def near(self, lines, refs, position, radius: float) -> np.ndarray:
        """The landmarks whose mapped segment (on ``lines``, the landmarks' current lines (L,
        2) about ``refs`` (L, 2)) passes within ``radius`` (m) of ``position`` (2,): the only
        ones the next scans can see. Lines beyond the extents held (landmarks created by this
        scan) are not among them."""
        n = len(self)
        if n == 0:
            return np.zeros(0, dtype=int)
        lines = np.array(lines[:n])
        lo, hi = self.arrays()
        normal = np.column_stack((np.cos(lines[:, 0]), np.sin(lines[:, 0])))
        t = np.column_stack((-normal[:, 1], normal[:, 0]))
        foot = lines[:, 1:2] * normal
        p = np.asarray(position, dtype=float) - np.asarray(refs, dtype=float)[:n]
        along = np.clip(np.einsum("ij,ij->i", p - foot, t), lo, hi)
        nearest = foot + along[:, None] * t
        return np.flatnonzero(np.hypot(*(nearest - p).T) <= radius)


def project_on_lines(endpoints_world: np.ndarray, lines: np.ndarray, refs=None) -> np.ndarray:
    """Intervals (m, L, 2) of m segments' end points (m, 2, 2, world) projected on L lines'
    directions, from each line's reference point ``refs`` (L, 2; None: the world origin)."""
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    u = np.column_stack((-np.sin(lines[:, 0]), np.cos(lines[:, 0])))  # (L, 2)
    t = np.einsum("mkc,lc->mlk", endpoints_world, u)  # (m, L, 2)
    if refs is not None:
        t = t - np.einsum("lc,lc->l", np.asarray(refs, dtype=float).reshape(-1, 2), u)[:, None]
    return np.sort(t, axis=2)


def endpoints_to_world(endpoints_sensor, pose, T_robot_laser: Pose2) -> np.ndarray:
    """(m, 2, 2) sensor-frame end points -> world frame with the estimated robot pose."""
    T_world_laser = Pose2(*pose).compose(T_robot_laser)
    pts = np.asarray(endpoints_sensor, dtype=float).reshape(-1, 2)
    return T_world_laser.transform_points(pts).reshape(-1, 2, 2)


def intervals_to_world(intervals, lines, refs) -> np.ndarray:
    """(N, 2) intervals along lines (N, 2) in their local forms about ``refs`` (N, 2), measured
    from the foot of the reference point, as intervals along the same lines in their world
    form (d >= 0), measured from the foot of the world origin (its direction flips with the
    normal where the world form is the other normal form)."""
    intervals = np.asarray(intervals, dtype=float).reshape(-1, 2)
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    refs = np.asarray(refs, dtype=float).reshape(-1, 2)
    ca, sa = np.cos(lines[:, 0]), np.sin(lines[:, 0])
    shift = -sa * refs[:, 0] + ca * refs[:, 1]  # u . ref
    d_w = lines[:, 1] + ca * refs[:, 0] + sa * refs[:, 1]
    world = intervals + shift[:, None]
    flipped = d_w < 0.0
    world[flipped] = -world[flipped][:, ::-1]
    return world

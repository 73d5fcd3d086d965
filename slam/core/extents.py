"""The map's extents: the interval of each landmark's wall seen so far, and the projections of
observed segments on world lines that grow them."""

from __future__ import annotations

import math

import numpy as np

from features import Pose2


class Extents:
    """World-frame extent of each landmark's wall: an interval of the coordinate along the
    line's direction ``(-sin alpha, cos alpha)``, grown as more of the wall is seen."""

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

    def segment(self, j: int, line_world) -> np.ndarray:
        """(2, 2) world end points of landmark j's extent on its current line estimate."""
        alpha, d = line_world
        n = np.array([math.cos(alpha), math.sin(alpha)])
        u = np.array([-n[1], n[0]])
        return np.array([d * n + self.lo[j] * u, d * n + self.hi[j] * u])

    def near(self, lines_world, position, radius: float) -> np.ndarray:
        """The landmarks whose mapped segment (on ``lines_world``, the landmarks' current
        lines, (L, 2)) passes within ``radius`` (m) of ``position`` (2,): the only ones the
        next scans can see. Lines beyond the extents held (landmarks created by this scan)
        are not among them."""
        n = len(self)
        if n == 0:
            return np.zeros(0, dtype=int)
        lines = np.array(lines_world[:n])
        lo, hi = self.arrays()
        normal = np.column_stack((np.cos(lines[:, 0]), np.sin(lines[:, 0])))
        t = np.column_stack((-normal[:, 1], normal[:, 0]))
        foot = lines[:, 1:2] * normal
        p = np.asarray(position, dtype=float)
        along = np.clip(np.einsum("ij,ij->i", p - foot, t), lo, hi)
        nearest = foot + along[:, None] * t
        return np.flatnonzero(np.hypot(*(nearest - p).T) <= radius)


def project_on_lines(endpoints_world: np.ndarray, lines_world: np.ndarray) -> np.ndarray:
    """Intervals (m, L, 2) of m segments' end points (m, 2, 2) projected on L lines' directions."""
    u = np.column_stack((-np.sin(lines_world[:, 0]), np.cos(lines_world[:, 0])))  # (L, 2)
    t = np.einsum("mkc,lc->mlk", endpoints_world, u)  # (m, L, 2)
    return np.sort(t, axis=2)


def endpoints_to_world(endpoints_sensor, pose, T_robot_laser: Pose2) -> np.ndarray:
    """(m, 2, 2) sensor-frame end points -> world frame with the estimated robot pose."""
    T_world_laser = Pose2(*pose).compose(T_robot_laser)
    pts = np.asarray(endpoints_sensor, dtype=float).reshape(-1, 2)
    return T_world_laser.transform_points(pts).reshape(-1, 2, 2)

"""Geometry basics: angle wrapping, SE(2) poses and the (alpha, d) normal form of a line.

Frames are named in variables (``T_world_robot``, ``line_sensor``). A line in the normal form of
eq. 1 of Diosi & Kleeman (2003) is ``x cos(alpha) + y sin(alpha) = d`` with ``d >= 0`` and
``alpha`` in (-pi, pi].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from features.errors import FeatureError

TWO_PI = 2.0 * np.pi


def wrap_angle(angle):
    """Wrap angles (radians, scalar or array) to the half-open interval (-pi, pi]."""
    if isinstance(angle, float):  # a scalar without numpy: Python's % follows np.mod
        wrapped = math.pi - (math.pi - angle) % TWO_PI
        return wrapped + TWO_PI if wrapped <= -math.pi else wrapped
    wrapped = np.pi - np.mod(np.pi - np.asarray(angle, dtype=float), TWO_PI)
    # rounding can land an input just above -pi on -pi itself: that is +pi in (-pi, pi]
    wrapped = np.where(wrapped <= -np.pi, wrapped + TWO_PI, wrapped)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def normalize_line(alpha: float, d: float) -> tuple[float, float]:
    """Return the same line with ``d >= 0`` and ``alpha`` wrapped to (-pi, pi].

    ``(alpha, d)`` and ``(alpha + pi, -d)`` describe the same line (eq. 1).
    """
    if d < 0.0:
        alpha, d = alpha + np.pi, -d
    return wrap_angle(alpha), float(d)


@dataclass(frozen=True, slots=True)
class Pose2:
    """A rigid transform in the plane, ``T_parent_child``: metres and radians.

    ``x, y`` is the child origin in the parent frame, ``theta`` the child's heading.
    """

    x: float
    y: float
    theta: float

    def compose(self, other: Pose2) -> Pose2:
        """``T_a_c = T_a_b * T_b_c`` with ``self = T_a_b`` and ``other = T_b_c``."""
        c, s = np.cos(self.theta), np.sin(self.theta)
        return Pose2(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            wrap_angle(self.theta + other.theta),
        )

    def inverse(self) -> Pose2:
        c, s = np.cos(self.theta), np.sin(self.theta)
        return Pose2(-c * self.x - s * self.y, s * self.x - c * self.y, wrap_angle(-self.theta))

    def transform_points(self, points_child: np.ndarray) -> np.ndarray:
        """Map an (N, 2) array of points from the child frame into the parent frame."""
        points_child = np.asarray(points_child, dtype=float)
        c, s = np.cos(self.theta), np.sin(self.theta)
        rotation = np.array([[c, -s], [s, c]])
        return points_child @ rotation.T + np.array([self.x, self.y])

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.theta])


def line_to_parent(
    alpha_child: float, d_child: float, T_parent_child: Pose2
) -> tuple[float, float]:
    """Express a line given in the child frame in the parent frame (normal form, d >= 0).

    A point p_child on the line maps to p_parent = R p_child + t, so the normal rotates by theta
    and the distance grows by the projection of the translation on the normal.
    """
    alpha_parent = alpha_child + T_parent_child.theta
    d_parent = (
        d_child + T_parent_child.x * np.cos(alpha_parent) + T_parent_child.y * np.sin(alpha_parent)
    )
    return normalize_line(alpha_parent, d_parent)


def line_to_child(
    alpha_parent: float, d_parent: float, T_parent_child: Pose2
) -> tuple[float, float]:
    """Inverse of :func:`line_to_parent`: express a parent-frame line in the child frame."""
    return line_to_parent(alpha_parent, d_parent, T_parent_child.inverse())


def line_through_points(p0, p1) -> tuple[float, float]:
    """Normal form (alpha, d >= 0) of the infinite line through two distinct points."""
    (x0, y0), (x1, y1) = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    if x0 == x1 and y0 == y1:
        raise FeatureError("a line needs two distinct points")
    alpha = np.arctan2(x1 - x0, -(y1 - y0))  # a normal of the direction (dx, dy)
    return normalize_line(float(alpha), float(x0 * np.cos(alpha) + y0 * np.sin(alpha)))


def line_segments(lines, extents) -> np.ndarray:
    """(K, 2, 2) end points of K lines ``(alpha, d)`` over their extents ``[t0, t1]``, the
    coordinate along each line's direction ``(-sin alpha, cos alpha)`` from the foot of its
    normal."""
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    extents = np.asarray(extents, dtype=float).reshape(-1, 2)
    normal = np.column_stack((np.cos(lines[:, 0]), np.sin(lines[:, 0])))
    along = np.column_stack((-normal[:, 1], normal[:, 0]))
    foot = lines[:, 1, None] * normal
    return np.stack((foot + extents[:, :1] * along, foot + extents[:, 1:] * along), axis=1)

"""SE(2) relative poses: ``a⁻¹ · b`` of poses (x, y, θ), and with its first-order covariance
from the joint covariance of the two poses — the one implementation that the relations metric,
the filter's pose clones and the graph's finished solution share."""

from __future__ import annotations

import numpy as np

from features import wrap_angle


def relative_poses(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3) ``a⁻¹ · b`` for (N, 3) SE(2) poses."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    return np.column_stack((c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[:, 2] - a[:, 2])))


def relative_jacobians(p_i: np.ndarray, p_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """∂(p_i⁻¹ p_j)/∂p_i and ∂/∂p_j, world (x, y, θ) perturbations, the relative pose as
    (x, y, θ) in p_i's frame."""
    c, s = np.cos(p_i[2]), np.sin(p_i[2])
    dx, dy = p_j[0] - p_i[0], p_j[1] - p_i[1]
    J_i = np.array([[-c, -s, -s * dx + c * dy], [s, -c, -c * dx - s * dy], [0.0, 0.0, -1.0]])
    J_j = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return J_i, J_j


def relative_with_covariance(p_i, p_j, joint) -> tuple[np.ndarray, np.ndarray]:
    """``p_i⁻¹ p_j`` as (x, y, θ) in p_i's frame and its (3, 3) covariance, first order, from
    the (6, 6) joint covariance of (p_i, p_j) (world frame, in that order)."""
    J = np.hstack(relative_jacobians(p_i, p_j))
    rel = relative_poses(np.reshape(p_i, (1, 3)), np.reshape(p_j, (1, 3)))[0]
    return rel, J @ joint @ J.T

"""SE(2) relative poses: ``a⁻¹ · b`` of poses (x, y, θ), and with its first-order covariance
from the joint covariance of the two poses — the one implementation that the relations metric,
the filter's pose clones and the graph's finished solution share; compositions and inverses
with their Jacobians, and the discrepancy of two measurements of one revisit around its loop
(loop closure's confirmation)."""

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


def compose_jacobians(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``a · b`` of two (3,) SE(2) poses and its Jacobians w.r.t. ``a`` and ``b`` (each pose's
    (x, y, θ) perturbed as such)."""
    c, s = np.cos(a[2]), np.sin(a[2])
    x, y = b[0], b[1]
    ab = np.array([a[0] + c * x - s * y, a[1] + s * x + c * y, wrap_angle(a[2] + b[2])])
    J_a = np.array([[1.0, 0.0, -s * x - c * y], [0.0, 1.0, c * x - s * y], [0.0, 0.0, 1.0]])
    J_b = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return ab, J_a, J_b


def inverse_jacobian(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a⁻¹`` of a (3,) SE(2) pose and its Jacobian w.r.t. ``a``."""
    c, s = np.cos(a[2]), np.sin(a[2])
    x, y = a[0], a[1]
    inv = np.array([-c * x - s * y, s * x - c * y, wrap_angle(-a[2])])
    J = np.array([[-c, -s, s * x - c * y], [s, -c, c * x + s * y], [0.0, 0.0, -1.0]])
    return inv, J


def loop_discrepancy(u, C_u, r, C_r, v, C_v, g, C_g) -> tuple[np.ndarray, np.ndarray]:
    """How far two measurements of a revisit disagree, and the covariance of that, first order.
    ``u`` is the pose of a scan a₁ seen from an old scan a₀, ``v`` that of a later scan b₁
    seen from an old scan b₀, ``r`` the pose of b₀ seen from a₀ and ``g`` that of b₁ seen from
    a₁, each (3,) with its (3, 3) covariance, all four independent. Around the loop
    a₁ → a₀ → b₀ → b₁ the two matches put b₁ at ``u⁻¹ · r · v`` from a₁; the discrepancy is that
    minus ``g`` ((x, y, θ) in a₁'s frame, the angle wrapped)."""
    inv_u, J_inv = inverse_jacobian(np.asarray(u, float))
    w, Jw_inv, Jw_r = compose_jacobians(inv_u, np.asarray(r, float))
    f, Jf_w, Jf_v = compose_jacobians(w, np.asarray(v, float))
    J_u, J_r = Jf_w @ Jw_inv @ J_inv, Jf_w @ Jw_r
    e = f - np.asarray(g, float)
    e[2] = wrap_angle(e[2])
    cov = J_u @ C_u @ J_u.T + J_r @ C_r @ J_r.T + Jf_v @ C_v @ Jf_v.T + C_g
    return e, cov

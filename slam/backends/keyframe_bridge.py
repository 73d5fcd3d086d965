"""The steps between two keyframes, smoothed: each step's pose given both keyframes around it,
and the joint covariance of any two steps.

With keyframes the graph holds a pose variable per keyframe; the odometry between two keyframes a
and b is one between factor, composed from the increments (``slam.backends.graph``). A step s
between them is connected to nothing else, so given the two keyframes its pose is the
linear-Gaussian *bridge* of the odometry chain a → s → b (a Rauch–Tung–Striebel smoother on that
chain). In world (x, y, θ) coordinates, with the forward composition ``f_s = K_a ⊕ δ_as`` and its
covariance ``W_as = Fu C_as Fuᵀ`` given K_a (``C_as`` the composed odometry covariance in K_a's
frame, ``Fu`` its rotation into the world):

    p_s = f_s + G_s (K_b ⊖ f_b),          G_s = W_as F_sbᵀ W_ab⁻¹,
    Cov(p_s, p_t | K_a, K_b) = W_as F_stᵀ − G_s W_ab G_tᵀ     (s ≤ t),

where ``F_st = ∂(p_s ⊕ δ_st)/∂p_s`` (an identity plus the lever arm of t's position about s's)
and ``W_ab`` the whole interval's composed covariance. Linearised about the estimate, each step
moves with the keyframes as ``dp_s = (F_as − G_s F_ab) dK_a + G_s dK_b + η_s`` — which, with
the joint marginal of the keyframes from the graph, gives the joint covariance of any two
steps (:func:`joint_of_steps`). After the last keyframe only the forward part exists
(``G = 0``). All angles radians, positions metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from features import wrap_angle
from slam.core.models import motion


def lever(p_from: np.ndarray, p_to: np.ndarray) -> np.ndarray:
    """``∂(p_from ⊕ δ)/∂p_from`` (world coordinates) for the δ that reaches ``p_to``."""
    return np.array(
        [
            [1.0, 0.0, -(p_to[1] - p_from[1])],
            [0.0, 1.0, p_to[0] - p_from[0]],
            [0.0, 0.0, 1.0],
        ]
    )


def world_spread(K: np.ndarray, C: np.ndarray) -> np.ndarray:
    """The world-frame covariance of ``K ⊕ δ`` due to δ's covariance ``C`` (K's frame)."""
    c, s = np.cos(K[2]), np.sin(K[2])
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R @ C @ R.T


@dataclass(frozen=True)
class BridgedStep:
    """Step ``k``'s smoothed pose and how it moves with its keyframes: ``dp = A dK_a + B dK_b
    + η``; ``key_a``/``key_b`` (``key_b`` None after the last keyframe), ``forward`` its
    forward composition ``K_a ⊕ δ_as``, ``W`` the world covariance of that composition given
    K_a, ``G`` the gain on the far keyframe, ``W_ab`` the whole interval's (None without a far
    keyframe)."""

    k: int
    pose: np.ndarray
    key_a: int
    key_b: int | None
    A: np.ndarray
    B: np.ndarray
    forward: np.ndarray
    W: np.ndarray
    G: np.ndarray
    W_ab: np.ndarray | None = None


def keyframe_step(k: int, K: np.ndarray) -> BridgedStep:
    """A pose variable's own step: it moves with its keyframe alone."""
    eye, zero = np.eye(3), np.zeros((3, 3))
    return BridgedStep(k, np.asarray(K, dtype=float), k, None, eye, zero, K, zero, zero)


def bridge(
    k: int,
    K_a: np.ndarray,
    key_a: int,
    delta_as: np.ndarray,
    C_as: np.ndarray,
    K_b: np.ndarray | None = None,
    key_b: int | None = None,
    delta_ab: np.ndarray | None = None,
    C_ab: np.ndarray | None = None,
) -> BridgedStep:
    """Step ``k``, reached from keyframe ``K_a`` by the composed odometry ``delta_as``
    (covariance ``C_as``), smoothed with the next keyframe ``K_b`` that the whole interval's
    odometry ``delta_ab`` (``C_ab``) reaches (see the module docstring); without ``K_b``
    forward only."""
    forward, F_as, _ = motion(K_a, delta_as)
    W_as = world_spread(K_a, C_as)
    if K_b is None:
        zero = np.zeros((3, 3))
        return BridgedStep(k, forward, key_a, None, F_as, zero, forward, W_as, zero)
    f_b, F_ab, _ = motion(K_a, delta_ab)
    W_ab = world_spread(K_a, C_ab)
    G = W_as @ lever(forward, f_b).T @ np.linalg.inv(W_ab)
    residual = np.asarray(K_b, dtype=float) - f_b
    residual[2] = wrap_angle(residual[2])
    pose = forward + G @ residual
    pose[2] = wrap_angle(pose[2])
    return BridgedStep(k, pose, key_a, key_b, F_as - G @ F_ab, G, forward, W_as, G, W_ab)


def conditional_cross(s: BridgedStep, t: BridgedStep) -> np.ndarray:
    """Cov(η_s, η_t): zero in different intervals; in one interval the bridge's conditional
    cross-covariance (module docstring), whichever step comes first; Cov(η_s) for s = t."""
    if s.key_a != t.key_a or s.key_a == s.k or t.key_a == t.k:
        return np.zeros((3, 3))  # different intervals, or a keyframe's own step (no η)
    if s.k > t.k:
        return conditional_cross(t, s).T
    cross = s.W @ lever(s.forward, t.forward).T
    if s.key_b is not None:
        cross = cross - s.G @ s.W_ab @ t.G.T
    return cross


def conditional_cov(s: BridgedStep) -> np.ndarray:
    """Cov(η_s) = W_as − G W_ab Gᵀ (W_as after the last keyframe)."""
    return s.W if s.key_b is None else s.W - s.G @ s.W_ab @ s.G.T


def joint_of_steps(
    s: BridgedStep, t: BridgedStep, keys_cov: dict[tuple[int, int], np.ndarray]
) -> np.ndarray:
    """(6, 6) world covariance of (p_s, p_t), in that order: ``M Σ_K Mᵀ + Cov(η)``;
    ``keys_cov[(k, l)]`` the keyframes' joint marginal blocks (world)."""
    terms = {}
    for row, step in enumerate((s, t)):
        for key, M in ((step.key_a, step.A), (step.key_b, step.B)):
            if key is not None:
                terms[(row, key)] = terms.get((row, key), np.zeros((3, 3))) + M
    P = np.zeros((6, 6))
    for (r1, k1), M1 in terms.items():
        for (r2, k2), M2 in terms.items():
            P[3 * r1 : 3 * r1 + 3, 3 * r2 : 3 * r2 + 3] += M1 @ keys_cov[(k1, k2)] @ M2.T
    P[:3, :3] += conditional_cov(s)
    P[3:, 3:] += conditional_cov(t)
    cross = conditional_cov(s) if s.k == t.k else conditional_cross(s, t)
    P[:3, 3:] += cross
    P[3:, :3] += cross.T
    return 0.5 * (P + P.T)

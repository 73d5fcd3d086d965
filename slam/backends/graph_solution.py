"""The finished batch solution of the line graph: each step's pose and the relative pose of
two steps with its covariance, read from the keyframes' joint marginal and the keyframe bridge
(:mod:`slam.backends.keyframe_bridge`) for the steps between keyframes."""

from __future__ import annotations

import numpy as np

from slam.backends.graph_factors import GraphError, body_jacobian, one_line
from slam.backends.keyframe_bridge import BridgedStep, bridge, joint_of_steps, keyframe_step
from slam.core.se2 import relative_with_covariance


class GraphSolution:
    """A solved graph: ``values`` (gtsam.Values), ``marginals`` (gtsam.Marginals) and, from
    the estimator, ``chain`` (per step: its pose variable's step and the odometry composed
    since, mean and covariance) and ``following`` (per pose variable: the next one and the
    odometry composed between them); ``X`` the pose keys' shorthand. The joint marginals asked
    for are kept."""

    def __init__(self, values, marginals, chain, following, X):
        self.values, self.marginals = values, marginals
        self.chain, self.following, self.X = chain, following, X
        self._joints: dict[tuple, dict] = {}

    def key_pose(self, key: int) -> np.ndarray:
        """The solved pose (x, y, θ) of the pose variable of step ``key``."""
        p = self.values.atPose2(self.X(key))
        return np.array([p.x(), p.y(), p.theta()])

    def keys_cov(self, keys) -> dict[tuple[int, int], np.ndarray]:
        """The joint marginal of the pose variables ``keys`` as world (x, y, θ) blocks."""
        keys = tuple(sorted(set(keys)))
        cache = self._joints
        if keys in cache:
            return cache[keys]
        try:
            joint = self.marginals.jointMarginalCovariance([self.X(k) for k in keys])
            body = joint.fullMatrix()
        except (RuntimeError, IndexError) as exc:
            raise GraphError(f"joint marginal failed: {one_line(exc)}") from None
        G = [body_jacobian(self.key_pose(k)[2]) for k in keys]
        cache[keys] = {
            (k, m): G[a] @ body[3 * a : 3 * a + 3, 3 * b : 3 * b + 3] @ G[b].T
            for a, k in enumerate(keys)
            for b, m in enumerate(keys)
        }
        return cache[keys]

    def bridged(self, k: int) -> BridgedStep:
        """Step k as a :class:`~slam.backends.keyframe_bridge.BridgedStep` of the solution."""
        key, delta, cov = self.chain[k]
        K_a = self.key_pose(key)
        if key == k:  # a pose variable's own step
            return keyframe_step(k, K_a)
        if key not in self.following:  # after the last keyframe
            return bridge(k, K_a, key, delta, cov)
        key_b, delta_ab, cov_ab = self.following[key]
        return bridge(k, K_a, key, delta, cov, self.key_pose(key_b), key_b, delta_ab, cov_ab)

    def step_pose(self, k: int, covariance: bool = False):
        """Step k's pose in the finished solution: a pose variable's estimate, or between two
        keyframes the bridge of the odometry given both; with ``covariance`` also its world
        (x, y, θ) covariance."""
        step = self.bridged(k)
        if not covariance:
            return step.pose
        return step.pose, self.joint(step, step)[:3, :3]

    def relative_poses(self, pairs) -> tuple[np.ndarray, np.ndarray]:
        """For step pairs ``(i, j)``: the pose of j seen from i, (N, 3) as (x, y, θ) in i's
        frame, and its (N, 3, 3) covariance from the joint marginal of the keyframes around
        both and the bridges between (:func:`~slam.backends.keyframe_bridge.joint_of_steps`)."""
        rels, covs = [], []
        for i, j in pairs:
            s, t = self.bridged(int(i)), self.bridged(int(j))
            rel, cov = relative_with_covariance(s.pose, t.pose, self.joint(s, t))
            rels.append(rel)
            covs.append(cov)
        return np.reshape(rels, (-1, 3)), np.reshape(covs, (-1, 3, 3))

    def joint(self, s: BridgedStep, t: BridgedStep) -> np.ndarray:
        """(6, 6) world covariance of two bridged steps (keyframes' joint marginal and
        bridges, :func:`~slam.backends.keyframe_bridge.joint_of_steps`)."""
        keys = [s.key_a, t.key_a] + [b for b in (s.key_b, t.key_b) if b is not None]
        return joint_of_steps(s, t, self.keys_cov(keys))

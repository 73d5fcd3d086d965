"""The bridge of the steps between keyframes against gtsam holding every step as a variable."""

from __future__ import annotations

import numpy as np
import pytest

from slam.backends.graph_factors import Pose2_, body_jacobian
from slam.backends.keyframe_bridge import bridge, joint_of_steps, keyframe_step
from slam.core.models import motion
from slam.core.se2 import relative_jacobians


def compose_cov(delta_a, C_a, delta_b, C_b):
    composed, Fa, Fu = motion(delta_a, delta_b)
    return composed, Fa @ C_a @ Fa.T + Fu @ C_b @ Fu.T


def chain_graph(rng):
    """K_a -> s -> t -> K_b -> K_c by odometry, priors on K_a and a measurement of K_b and
    K_c (the 'rest of the map'): every step a gtsam variable. Returns the increments, their
    covariances, the solution and its marginals."""
    import gtsam

    X = gtsam.symbol_shorthand.X
    deltas = [np.array([0.6, 0.05, 0.2]), np.array([0.5, -0.04, -0.1]), np.array([0.7, 0.1, 0.3])]
    deltas.append(np.array([0.8, 0.0, 0.1]))
    covs = [np.diag([0.02, 0.01, 0.004]) ** 2 * (1 + rng.uniform(size=3)) for _ in deltas]
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    pose = np.array([1.0, 2.0, 0.4])
    graph.add(
        gtsam.PriorFactorPose2(
            X(0), Pose2_(pose), gtsam.noiseModel.Diagonal.Sigmas([0.05, 0.05, 0.02])
        )
    )
    values.insert(X(0), Pose2_(pose))
    for k, (d, C) in enumerate(zip(deltas, covs, strict=True)):
        G = body_jacobian(d[2])
        noise = gtsam.noiseModel.Gaussian.Covariance(G.T @ C @ G)
        graph.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), Pose2_(d), noise))
        pose = motion(pose, d)[0]
        values.insert(X(k + 1), Pose2_(pose))
    # the rest of the map pulls K_b (variable 3) and K_c (4) somewhat off the odometry
    for k, shift in ((3, [0.03, -0.02, 0.01]), (4, [-0.02, 0.03, -0.015])):
        p = values.atPose2(X(k))
        target = Pose2_([p.x() + shift[0], p.y() + shift[1], p.theta() + shift[2]])
        graph.add(
            gtsam.PriorFactorPose2(
                X(k), target, gtsam.noiseModel.Diagonal.Sigmas([0.04, 0.04, 0.01])
            )
        )
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    return deltas, covs, result, gtsam.Marginals(graph, result), X


def xyt(p):
    return np.array([p.x(), p.y(), p.theta()])


def world_joint(marginals, result, X, keys):
    body = marginals.jointMarginalCovariance([X(k) for k in keys]).fullMatrix()
    G = [body_jacobian(xyt(result.atPose2(X(k)))[2]) for k in keys]
    return {
        (k, m): G[a] @ body[3 * a : 3 * a + 3, 3 * b : 3 * b + 3] @ G[b].T
        for a, k in enumerate(keys)
        for b, m in enumerate(keys)
    }


def test_the_bridge_is_gtsams_posterior_of_the_steps_it_left_out():
    """Keyframes 0 and 3 (the graph with keyframes holds only them and the composed odometry
    between); the bridge's steps 1 and 2 equal gtsam's estimates and joint marginal with
    every step a variable — to first order: the tolerance is a small fraction of the
    standard deviations (1 % of the position sd, the nonlinearity of 0.2 rad turns)."""
    rng = np.random.default_rng(0)
    deltas, covs, result, marginals, X = chain_graph(rng)
    K_a, K_b = xyt(result.atPose2(X(0))), xyt(result.atPose2(X(3)))
    d_as, C_as = deltas[0], covs[0]
    d_at, C_at = compose_cov(d_as, C_as, deltas[1], covs[1])
    d_ab, C_ab = compose_cov(d_at, C_at, deltas[2], covs[2])
    s = bridge(1, K_a, 0, d_as, C_as, K_b, 3, d_ab, C_ab)
    t = bridge(2, K_a, 0, d_at, C_at, K_b, 3, d_ab, C_ab)
    truth = world_joint(marginals, result, X, [1, 2])
    sd = np.sqrt(np.diag(truth[(1, 1)]))
    np.testing.assert_allclose(s.pose, xyt(result.atPose2(X(1))), atol=0.01 * sd.min() + 1e-6)
    np.testing.assert_allclose(t.pose, xyt(result.atPose2(X(2))), atol=0.01 * sd.min() + 1e-6)
    keys = world_joint(marginals, result, X, [0, 3])
    P = joint_of_steps(s, t, keys)
    expected = np.block([[truth[(1, 1)], truth[(1, 2)]], [truth[(2, 1)], truth[(2, 2)]]])
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    np.testing.assert_allclose(P / scale, expected / scale, atol=0.01)
    # in the other order: the same joint, its blocks swapped; a step with itself: one block
    swapped = joint_of_steps(t, s, keys)
    np.testing.assert_allclose(swapped, np.block([[P[3:, 3:], P[3:, :3]], [P[:3, 3:], P[:3, :3]]]))
    same = joint_of_steps(s, s, keys)
    np.testing.assert_allclose(same, np.block([[P[:3, :3], P[:3, :3]], [P[:3, :3], P[:3, :3]]]))


def test_steps_in_two_intervals_and_a_relative_pose():
    """Step 1 (between keyframes 0 and 3) and step 4 (a keyframe): their joint covariance,
    and the relative pose's covariance through its Jacobians, equal gtsam's."""
    rng = np.random.default_rng(1)
    deltas, covs, result, marginals, X = chain_graph(rng)
    K = {k: xyt(result.atPose2(X(k))) for k in (0, 3, 4)}
    d_at, C_at = compose_cov(deltas[0], covs[0], deltas[1], covs[1])
    d_ab, C_ab = compose_cov(d_at, C_at, deltas[2], covs[2])
    s = bridge(1, K[0], 0, deltas[0], covs[0], K[3], 3, d_ab, C_ab)
    t = keyframe_step(4, K[4])
    keys = world_joint(marginals, result, X, [0, 3, 4])
    P = joint_of_steps(s, t, keys)
    truth = world_joint(marginals, result, X, [1, 4])
    expected = np.block([[truth[(1, 1)], truth[(1, 4)]], [truth[(4, 1)], truth[(4, 4)]]])
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    np.testing.assert_allclose(P / scale, expected / scale, atol=0.01)
    # the relative pose of 4 seen from 1: Jacobians against numerical differentiation
    J_i, J_j = relative_jacobians(s.pose, t.pose)

    def rel(p_i, p_j):
        c, sn = np.cos(p_i[2]), np.sin(p_i[2])
        dx, dy = p_j[:2] - p_i[:2]
        return np.array([c * dx + sn * dy, -sn * dx + c * dy, p_j[2] - p_i[2]])

    eps = 1e-7
    for col in range(3):
        e = np.zeros(3)
        e[col] = eps
        np.testing.assert_allclose(
            (rel(s.pose + e, t.pose) - rel(s.pose - e, t.pose)) / (2 * eps), J_i[:, col], atol=1e-6
        )
        np.testing.assert_allclose(
            (rel(s.pose, t.pose + e) - rel(s.pose, t.pose - e)) / (2 * eps), J_j[:, col], atol=1e-6
        )


@pytest.mark.parametrize("seed", [0, 1])
def test_after_the_last_keyframe_the_step_is_the_forward_composition(seed):
    rng = np.random.default_rng(seed)
    K_a = rng.normal(size=3)
    d, C = np.array([0.4, 0.1, 0.2]), np.diag([0.01, 0.02, 0.003])
    s = bridge(5, K_a, 0, d, C)
    np.testing.assert_allclose(s.pose, motion(K_a, d)[0])
    np.testing.assert_allclose(s.A, motion(K_a, d)[1])
    np.testing.assert_allclose(s.B, 0.0)


def test_a_batch_run_reports_the_bridged_steps_and_their_relative_poses():
    """With keyframes every 0.5 m, batch reports the steps between keyframes as bridged; the
    relative poses its estimator gives are those of the reported trajectory, and their
    covariances are symmetric positive definite."""
    from scenarios.library import build_scenario
    from slam.evaluation.relations import relative_poses
    from slam.line_slam import SlamConfig, build_line_slam
    from slam.pipeline import run
    from slam.sources import SimulatedSource

    source = SimulatedSource(build_scenario("corridor-loop"), seed=4, steps=120)
    config = SlamConfig(backend="batch", keyframes=(0.5, np.radians(20.0)))
    slam = build_line_slam(config, source.pose0, source.T_robot_laser)
    result = run(source, slam)
    estimator = slam.estimator
    assert estimator.pose_variables < 119  # keyframes: fewer pose variables than steps
    pairs = np.array([(k, k + 7) for k in range(0, 110, 5)] + [(60, 3), (5, 5 + 1)])
    rel, covs = estimator.relative_poses(pairs)
    np.testing.assert_allclose(
        rel, relative_poses(result.estimate[pairs[:, 0]], result.estimate[pairs[:, 1]]), atol=1e-9
    )
    np.testing.assert_allclose(covs, np.swapaxes(covs, 1, 2), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(covs) > 0)
    # keyframe pairs: the relative pose's covariance from gtsam's own joint marginal
    gtsam = estimator.gtsam
    solution, marginals = estimator.solution.values, estimator.solution.marginals
    keys = sorted(estimator.solution.following)[2:9:3]
    for a, b in ((keys[0], keys[1]), (keys[2], keys[0])):
        _, (cov,) = estimator.relative_poses(np.array([(a, b)]))
        pa, pb = solution.atPose2(estimator.X(a)), solution.atPose2(estimator.X(b))
        joint = marginals.jointMarginalCovariance([estimator.X(a), estimator.X(b)]).fullMatrix()
        J = np.hstack((-pb.between(pa).AdjointMap(), np.eye(3)))
        rel = pa.between(pb)
        G = body_jacobian(rel.theta())
        np.testing.assert_allclose(cov, G @ (J @ joint @ J.T) @ G.T, rtol=1e-9, atol=1e-15)
        assert gtsam is not None
    # a pair and its reverse describe one relative pose: covariances related by its Jacobian
    _, (forward,) = estimator.relative_poses(np.array([(13, 57)]))
    _, (reverse,) = estimator.relative_poses(np.array([(57, 13)]))
    assert np.all(np.linalg.eigvalsh(forward) > 0) and np.all(np.linalg.eigvalsh(reverse) > 0)
    assert np.trace(forward[:2, :2]) == pytest.approx(np.trace(reverse[:2, :2]), rel=0.5)
    assert forward[2, 2] == pytest.approx(reverse[2, 2], rel=1e-9)  # the turn's variance
    # a keyframe's own reported covariance is gtsam's marginal in world coordinates
    k = keys[1]
    body = marginals.marginalCovariance(estimator.X(k))
    G = body_jacobian(result.estimate[k][2])
    np.testing.assert_allclose(result.estimate_cov[k], G @ body @ G.T, rtol=1e-9, atol=1e-15)

"""The gtsam back end: factor Jacobians, exactness on noise-free data, iSAM2 vs batch."""

from __future__ import annotations

import numpy as np
import pytest

from features import Pose2, wrap_angle
from scenarios.library import build_scenario
from sensors.odometry import Odometry, OdometryModel
from slam.backends.graph import GraphEstimator
from slam.backends.graph_factors import GraphError, Pose2_, scan_factor
from slam.backends.options import GraphConfig
from slam.core.estimator import EstimatorError
from slam.core.models import lines_to_world
from slam.evaluation.metrics import ate_rmse
from slam.line_slam import SlamConfig, build_line_slam
from slam.pipeline import run
from slam.sources import SimulatedSource

gtsam = pytest.importorskip("gtsam")
from gtsam.symbol_shorthand import L, X  # noqa: E402

MOUNT = Pose2(0.2, -0.05, 0.1)


def test_scan_factor_jacobians_match_numerical_derivatives():
    """Analytic Jacobians (pose: body-frame tangent; lines: additive) against central
    differences through Values.retract, to 1e-6."""
    lines = [np.array([0.4, 5.0]), np.array([-2.0, 3.0]), np.array([1.9, 2.5])]
    z = [[0.35, 3.9], [-2.2, 2.2], [1.7, 1.3], [0.3, 4.0]]
    slots = [0, 1, 2, 0]  # landmark 0 is seen twice
    covs = [np.diag([1e-4, 4e-4])] * 4
    factor = scan_factor(X(0), [L(0), L(1), L(2)], slots, z, covs, MOUNT)
    values = gtsam.Values()
    values.insert(X(0), Pose2_([1.0, 0.5, 0.3]))
    for j, line in enumerate(lines):
        values.insert(L(j), line)
    linear = factor.linearize(values)
    A, b = linear.jacobian()  # whitened: A = W [J_pose | J_l0 | J_l1 | J_l2]
    h = 1e-6
    numeric = []
    for i in range(3 + 2 * 3):
        delta = gtsam.VectorValues()
        d = np.zeros(9)
        d[i] = h
        delta.insert(X(0), d[:3])
        for j in range(3):
            delta.insert(L(j), d[3 + 2 * j : 5 + 2 * j])
        plus = factor.whitenedError(values.retract(delta))
        delta_m = gtsam.VectorValues()
        delta_m.insert(X(0), -d[:3])
        for j in range(3):
            delta_m.insert(L(j), -d[3 + 2 * j : 5 + 2 * j])
        minus = factor.whitenedError(values.retract(delta_m))
        numeric.append((plus - minus) / (2 * h))
    np.testing.assert_allclose(A, np.column_stack(numeric), atol=1e-6)


def noise_free(steps: int):
    """A 12 m x 6 m room driven round once, with exact odometry and exact ranges."""
    from scenarios.library import Scenario
    from scenarios.world import WaypointPath, World, polyline

    room = World(polyline([(-2, -1), (10, -1), (10, 5), (-2, 5)], closed=True))
    path = WaypointPath([(0, 0), (8, 0), (8, 3.5), (0, 3.5), (0, 0.5)])
    scenario = Scenario("room", "test room", room, path, odometry=OdometryModel(0, 0, 0, 0))
    scanner = scenario.scanner.ideal().noiseless()
    return scenario, SimulatedSource(scenario, seed=0, steps=steps, scanner=scanner)


def line_slam(backend: str, source):
    """The recipe with ``backend`` and the default (inflated) profile, at the source's start."""
    return build_line_slam(SlamConfig(backend=backend), source.pose0, source.T_robot_laser)


def test_noise_free_data_gives_the_exact_trajectory_and_map():
    _, source = noise_free(60)
    result = run(source, line_slam("batch", source))  # finished: the batch re-solve
    assert len(result.landmarks) == 4
    # exact ranges, exact odometry: only the round-off of the fits remains
    np.testing.assert_allclose(result.estimate[:, :2], result.truth[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(result.estimate[:, 2] - result.truth[:, 2]), 0, atol=1e-7)
    truth = source.true_lines[result.landmark_labels]
    np.testing.assert_allclose(wrap_angle(result.landmarks[:, 0] - truth[:, 0]), 0, atol=1e-7)
    np.testing.assert_allclose(result.landmarks[:, 1], truth[:, 1], atol=1e-6)


def test_isam2_after_full_relinearisation_equals_batch():
    scenario = build_scenario("corridor")
    source = SimulatedSource(scenario, seed=4, steps=80)
    slam = line_slam("isam2", source)
    run(source, slam)
    backend = slam.estimator
    assert isinstance(backend, GraphEstimator)
    for _ in range(5):  # relinearise everything at the current estimate
        backend.isam.update()
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.0)
    full = gtsam.ISAM2(params)
    full.update(backend.graph, backend.isam.calculateEstimate())
    for _ in range(20):  # each update relinearises everything (threshold 0): Gauss-Newton steps
        full.update()
    isam_est = full.calculateEstimate()
    poses, _, _, lines, _ = backend.batch()
    for k in range(0, backend.k + 1, 7):
        p = isam_est.atPose2(X(k))
        np.testing.assert_allclose([p.x(), p.y(), p.theta()], poses[k], atol=1e-6)
    for j in range(backend.n_landmarks):
        np.testing.assert_allclose(isam_est.atVector(L(j)), lines[j], atol=1e-6)


def well_posed_graph() -> GraphEstimator:
    """Two poses through the estimator's interface: X(0) with its prior, the odometry to X(1)."""
    estimator = GraphEstimator(np.zeros(3), MOUNT)
    estimator.predict(Odometry(0.1, np.array([1.0, 0.0, 0.0]), np.diag([1e-2, 1e-2, 1e-3])))
    correction = estimator.correct([])  # no line: just the iSAM2 update
    assert correction.landmarks.size == 0 and estimator.k == 1
    return estimator


@pytest.mark.parametrize("defect", ["a landmark with no factor", "a pose with no estimate"])
def test_an_unconstrained_graph_is_a_clear_error(defect):
    estimator = well_posed_graph()
    poses, _, _, lines, _ = estimator.batch()  # well posed: solves
    np.testing.assert_allclose(poses, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], atol=1e-9)
    assert lines.shape == (0, 2)
    if defect == "a landmark with no factor":
        # a landmark variable with an estimate and no factor: nothing constrains it
        values = gtsam.Values()
        values.insert(L(0), np.array([0.0, 1.0]))
        estimator.isam.update(gtsam.NonlinearFactorGraph(), values)
        estimator.lines.append(np.array([0.0, 1.0]))
        estimator.line_covs.append(np.eye(2))
        assert estimator.n_landmarks == 1
    else:
        # a factor on a pose the estimate does not hold
        estimator.graph.add(
            gtsam.BetweenFactorPose2(
                X(1), X(2), Pose2_([1, 0, 0]), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
            )
        )
    # the batch solve must fail with GraphError, an EstimatorError (one line in the CLI)
    assert issubclass(GraphError, EstimatorError)
    with pytest.raises(GraphError) as error:
        estimator.batch()
    assert "\n" not in str(error.value)


@pytest.mark.slow
def test_ekf_map_lies_within_3_sigma_of_batch_and_batch_is_as_accurate():
    scenario = build_scenario("corridor-loop")
    results = {}
    for name in ("ekf", "batch"):
        source = SimulatedSource(scenario, seed=0)
        results[name] = run(source, line_slam(name, source))  # batch: finished by LM
    ekf, batch = results["ekf"], results["batch"]
    # the two maps need not have the same landmarks (association runs on each back end's own
    # estimates): pair each batch landmark with the EKF landmark of the same true line closest
    # to it, and test the difference against the two covariances
    inside = []
    for j, label in enumerate(batch.landmark_labels):
        same = np.flatnonzero(ekf.landmark_labels == label)
        if same.size == 0:
            continue
        diff = ekf.landmarks[same] - batch.landmarks[j]
        diff[:, 0] = wrap_angle(diff[:, 0])
        cov = ekf.landmark_covs[same] + batch.landmark_covs[j]
        d2 = np.einsum("ni,nij,nj->n", diff, np.linalg.inv(cov), diff)
        inside.append(d2.min() <= 11.8)  # 3 sigma in 2-D: chi2(2) at 0.997
    assert len(inside) >= 30 and np.mean(inside) >= 0.9
    assert ate_rmse(batch.estimate, batch.truth) <= ate_rmse(ekf.estimate, ekf.truth)


@pytest.mark.slow
def test_isam2_gates_with_joint_marginals_and_keeps_to_the_ekf_on_office_seed_126():
    """A run whose iSAM2 diverged (ATE 41 m, ANEES 37,234, while the EKF on the same data ends
    at 0.18 m) when its gate read block-diagonal marginals: a wrong joint association at step
    60 flipped the heading. With the joint marginal of the pose and the nearby landmarks the
    gate refuses it, and iSAM2 ends as accurate as the EKF (within 50 %)."""
    from slam.jobs.compare import RunTask, run_task

    out = run_task(RunTask("office", 126, (("isam2", "inflated"), ("ekf", "inflated"))))
    isam2, ekf = (out["pairs"][f"{b}/inflated"]["summary"] for b in ("isam2", "ekf"))
    assert isam2["ate_rmse_m"] < 1.5 * ekf["ate_rmse_m"] < 0.5
    assert isam2["nees_pose_mean"] < 10.0


def test_two_landmarks_of_one_wall_merge_and_a_parallel_wall_does_not():
    """A wall seen from two poses as two new landmarks (as after a drift beyond the gate) is
    merged into one; the merged pair then agrees to 1 mm; a wall 0.3 m behind it, as sure of
    itself, is left alone."""
    from slam.core.estimator import Observation

    R = np.diag([1e-4, 1e-4])
    est = GraphEstimator(np.zeros(3), Pose2(0.0, 0.0, 0.0))
    # the wall x = 3 (alpha 0, d 3) and a parallel one at x = 3.3, seen from the origin
    est.correct([Observation(np.array([0.0, 3.0]), R), Observation(np.array([0.0, 3.3]), R)])
    est.predict(Odometry(1.0, np.array([0.5, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-6])))
    est.correct([Observation(np.array([0.0, 2.5]), R)])  # the wall x = 3 again, as new
    for _ in range(3):
        est.extents.add([-1.0, 1.0])
    assert est.merge_same_walls() == [(0, 2)]
    assert est.merged == {2: 0}
    world = lines_to_world(est.landmarks(), est.landmark_refs())  # each about its own point
    np.testing.assert_allclose(world[2], world[0], atol=1e-3)
    assert abs(world[1, 1] - world[0, 1]) > 0.25  # the parallel wall stays
    assert est.merge_same_walls() == []  # each pair once


def contradicting(max_recoveries: int, match: str) -> None:
    """A wall 3 m ahead, then, after 1 m of odometry sure to 1 µm, the same wall 1 km ahead,
    each line sure to 0.1 mm: the last correction must end in a one-line GraphError."""
    from slam.core.estimator import Observation

    est = GraphEstimator(
        np.zeros(3), Pose2(0.0, 0.0, 0.0), options=GraphConfig(max_recoveries=max_recoveries)
    )
    sure = np.diag([1e-8, 1e-8])
    est.correct([Observation(np.array([0.0, 3.0]), sure)])
    est.predict(Odometry(1.0, np.array([1.0, 0.0, 0.0]), np.diag([1e-12, 1e-12, 1e-12])))
    with pytest.raises(GraphError, match=match) as info:
        est.correct([Observation(np.array([0.0, 1002.0]), sure, landmark=0)])
    assert "\n" not in str(info.value)


def test_factors_that_contradict_each_other_end_in_a_one_line_error():
    """No solution fits both lines: the divergence check sees it, the whole graph re-solved
    cannot repair it, and the estimator says so instead of returning a map hundreds of metres
    off."""
    contradicting(3, "re-solved is no better")


def test_a_graph_that_keeps_diverging_ends_in_a_one_line_error():
    """With no re-solve left, the first divergence ends the run and says how often."""
    contradicting(0, "diverged at step 1, after 0 re-solved")


def test_a_batch_solve_that_fails_keeps_the_run_with_its_incremental_estimate(tmp_path):
    """A graph built so that its final batch solve fails — a factor on a landmark the solver
    has no value for, added to the batch graph — is finished with iSAM2's incremental estimate:
    the run keeps its trajectory and map, says why, and its files are written."""
    import gtsam
    from gtsam.symbol_shorthand import L

    from slam.io.outputs import write_run_outputs

    source = SimulatedSource(build_scenario("corridor"), seed=1, steps=40)
    slam = line_slam("batch", source)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    slam.estimator.graph.add(gtsam.PriorFactorVector(L(999), np.array([0.3, 2.0]), noise))
    result = run(source, slam)
    assert "fallback" in result.graph and "batch solve failed" in result.graph["fallback"]
    assert not slam.estimator.solved
    assert ate_rmse(result.estimate, result.truth) < 0.5  # the incremental estimate, reported
    assert len(result.landmarks) > 3 and len(result.walls) >= len(result.landmarks)
    files = write_run_outputs(result, {"graph": result.graph}, tmp_path)
    assert {"trajectory.tum", "map.json", "summary.json"} <= set(files)

"""Loop closure: the constraints it finds agree with the truth, and a false one injected into
the graph (in simulation and on a real log) leaves the map intact."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from features import Pose2, wrap_angle
from scenarios.library import build_scenario
from sensors.odometry import relative_pose
from slam.evaluation.metrics import ate_rmse
from slam.frontend.loop_closure import LoopClosureConfig, LoopClosureError, LoopConstraint
from slam.line_slam import SlamConfig, build_line_slam
from slam.pipeline import run
from slam.sources import SimulatedSource

RAW = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "carmen-raw"


class FalseClosure:
    """An observer that, at step ``at``, adds a constraint claiming the robot is back where it
    was at step ``to`` (it is not), with a confident covariance (1 cm, 0.5°)."""

    def __init__(self, at: int, to: int):
        self.at, self.to = at, to

    def on_step(self, k, step, record, slam):
        if k == self.at:
            cov = np.diag([1e-4, 1e-4, np.radians(0.5) ** 2])
            slam.estimator.add_constraints([LoopConstraint(self.to, k, np.zeros(3), cov, 0.0)])

    def finish(self, slam):
        pass


@pytest.mark.slow
def test_closures_found_in_simulation_agree_with_the_truth_and_a_false_one_does_no_harm():
    scenario = build_scenario("corridor-loop")
    config = SlamConfig(backend="isam2", front_end="icp", loop_closure=True)
    results, closers = {}, {}
    for name, observer in (("clean", None), ("false", FalseClosure(at=500, to=150))):
        source = SimulatedSource(scenario, seed=1, steps=600)
        slam = build_line_slam(config, source.pose0, source.T_robot_laser)
        results[name] = run(source, slam, observer)
        closers[name] = slam.loop_closer
    truth = results["clean"].truth
    found = closers["clean"].constraints
    assert len(found) >= 20  # the second lap revisits the first
    # each closure against the true relative pose, with its own covariance: at most the
    # chi2(3) 99.9 % quantile for 95 % of them (a few may be off: the kernel is robust)
    nees = []
    for c in found:
        e = c.delta - relative_pose(Pose2(*truth[c.k_from]), Pose2(*truth[c.k_to]))
        e[2] = wrap_angle(e[2])
        nees.append(e @ np.linalg.solve(c.cov, e))
    assert np.mean(np.array(nees) <= chi2.ppf(0.999, 3)) >= 0.95
    clean, false = (ate_rmse(results[k].estimate, truth) for k in ("clean", "false"))
    # steps 150 and 500 are 12 m apart: a Gaussian constraint would pull them together; under
    # the Cauchy kernel the map stays within 20 % (and 3 cm) of the clean run's accuracy
    assert false < max(1.2 * clean, clean + 0.03), (clean, false)
    np.testing.assert_array_less(
        np.hypot(*(truth[150, :2] - truth[500, :2])), 20.0
    )  # the claim is false by far more than the tolerance above


@pytest.mark.slow
@pytest.mark.skipif(not RAW.is_dir(), reason="../shared/datasets/carmen-raw is not beside")
def test_a_false_closure_on_a_real_log_leaves_the_map_intact():
    """ACES, its first 900 scans with loop closure: a false constraint (scan 800 "is" scan 100,
    several metres away) changes the trajectory by less than 5 cm anywhere."""
    from sensors.carmen import read_carmen
    from slam.jobs.replay import replay_log

    log = read_carmen(RAW / "aces.clf.bz2")
    config = SlamConfig(backend="isam2", front_end="icp", loop_closure=True)
    clean, _, _, _ = replay_log(log, config, "log", steps=900)
    false, _, _, _ = replay_log(log, config, "log", steps=900, observer=FalseClosure(800, 100))
    apart = np.hypot(*(clean.estimate[800, :2] - clean.estimate[100, :2]))
    assert apart > 2.0  # the claim is false
    moved = np.hypot(*(false.estimate[:, :2] - clean.estimate[:, :2]).T)
    assert moved.max() < 0.05, moved.max()


def test_impossible_parameters_are_refused():
    with pytest.raises(LoopClosureError):
        LoopClosureConfig(search_radius=0.0)


def test_loop_closure_needs_a_back_end_that_holds_past_poses():
    from features import LineslamError

    with pytest.raises(LineslamError, match="cannot hold"):
        SlamConfig(backend="ekf", loop_closure=True)


def test_the_gate_allows_for_the_drift_of_the_travel_between_the_scans():
    """A match 0.5 m from an estimate that claims 5 cm: refused right after the keyframe, and
    accepted after 100 m of travel (2 % of it is 2 m of allowance)."""
    from slam.frontend.loop_closure import LoopCloser

    class Estimate:
        def relative_pose(self, k_from, k_to):
            return np.array([1.0, 0.0, 0.0]), np.diag([0.05**2, 0.05**2, 0.01**2])

    closer = LoopCloser(Pose2(0.0, 0.0, 0.0))
    match = LoopConstraint(0, 9, np.array([1.5, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-5]), 0.0)
    # 0.5 m against sqrt(0.05² + 0.01²): d² = 96; with 2 m more: d² = 0.06 (gate 16.3)
    assert closer._distance(match, Estimate(), travel=0.0) > closer._gate
    assert closer._distance(match, Estimate(), travel=100.0) < closer._gate


def test_a_match_that_needs_the_drift_allowance_waits_for_a_second_one_that_agrees():
    """Two scans' matches that agree around their loop (the map off by the same 0.6 m for
    both) are accepted together, though 2 m of travel apart; a lone one, or one that puts the
    robot elsewhere, is not."""
    from slam.core.se2 import relative_poses
    from slam.frontend.loop_closure import LoopCloser

    # the estimate: old keyframes 0 and 1, the current scans 10, 20 and 30, each sure to 1 cm
    world = {0: (0.0, 0.0, 0.0), 1: (1.0, 0.0, 0.0), 10: (2.0, 0.0, 0.0)}
    world.update({20: (3.0, 0.0, 0.0), 30: (4.0, 0.0, 0.0)})

    class Estimate:
        def relative_pose(self, k_from, k_to):
            a, b = (np.array([world[k]]) for k in (k_from, k_to))
            return relative_poses(a, b)[0], np.diag([1e-4, 1e-4, 1e-6])

    closer = LoopCloser(Pose2(0.0, 0.0, 0.0))
    closer._travel_at = {0: 0.0, 1: 1.0}
    cov = np.diag([1e-4, 1e-4, 1e-5])
    # the map is off by 0.6 m in x: each match puts the robot 0.6 m behind its estimate
    closer.travel = 100.0
    first = LoopConstraint(0, 10, np.array([1.4, 0.0, 0.0]), cov, 0.0)
    assert closer._confirmed(first, Estimate()) == []
    closer.searches, closer.travel = 1, 101.0
    other = LoopConstraint(0, 20, np.array([2.0, 1.0, 0.0]), cov, 0.0)  # 1 m to the left
    assert closer._confirmed(other, Estimate()) == []
    closer.searches, closer.travel = 2, 102.0
    second = LoopConstraint(1, 30, np.array([2.4, 0.0, 0.0]), cov, 0.0)  # from keyframe 1
    assert closer._confirmed(second, Estimate()) == [first, second]


def test_the_loop_discrepancy_is_zero_around_a_true_loop_and_its_covariance_first_order():
    """Two matches of the same revisit measured exactly: no discrepancy. Its covariance is
    the inputs' carried by the Jacobians, against central differences (step 1e-6, agreement
    to 1e-6 relative: the function is smooth)."""
    from slam.core.se2 import loop_discrepancy, relative_poses

    rng = np.random.default_rng(12)
    a0, a1, b0, b1 = (np.array([*rng.uniform(-5, 5, 2), rng.uniform(-3, 3)]) for _ in range(4))

    def rel(p, q):
        return relative_poses(p[None], q[None])[0]

    u, r, v, g = rel(a0, a1), rel(a0, b0), rel(b0, b1), rel(a1, b1)
    covs = [np.diag(rng.uniform(1e-4, 1e-2, 3)) for _ in range(4)]
    e, cov = loop_discrepancy(u, covs[0], r, covs[1], v, covs[2], g, covs[3])
    np.testing.assert_allclose(e, 0.0, atol=1e-12)
    inputs = [u, r, v]
    expected = covs[3].copy()
    for i, C in enumerate(covs[:3]):
        J = np.empty((3, 3))
        for j in range(3):
            step = np.zeros(3)
            step[j] = 1e-6
            plus = [x + step if n == i else x for n, x in enumerate(inputs)]
            minus = [x - step if n == i else x for n, x in enumerate(inputs)]
            zero = np.zeros((3, 3))
            e_plus = loop_discrepancy(plus[0], zero, plus[1], zero, plus[2], zero, g, zero)[0]
            e_minus = loop_discrepancy(minus[0], zero, minus[1], zero, minus[2], zero, g, zero)[0]
            J[:, j] = (e_plus - e_minus) / 2e-6
        expected += J @ C @ J.T
    np.testing.assert_allclose(cov, expected, rtol=1e-6, atol=1e-12)


def test_an_uncertain_estimate_tries_the_keyframes_beyond_the_nearest_in_turn():
    """Ten old keyframes 0.5 m apart: an estimate sure to 10 cm tries the three nearest; one
    unsure by 1 m (more than the keyframe spacing) tries two more as well, the ones tried least
    recently, so that the next search moves on to others."""
    from slam.frontend.loop_closure import LoopCloser

    class Estimate:
        def __init__(self, sd):
            self.pose_cov = np.diag([sd**2, sd**2, 1e-4])

        def pose_at(self, step):
            return np.array([0.5 * step, 0.0, 0.0])

    closer = LoopCloser(Pose2(0.0, 0.0, 0.0))
    closer.keyframes = [(k, 0.0, None, None) for k in range(10)]
    closer.travel = 100.0  # all of them far enough back in travel
    tried: list[int] = []
    closer._reference = lambda index, old, key_pose, estimator: None
    closer._verify = lambda k_from, k_to, pose_from, pose_to, ref, src: tried.append(k_from)
    searches = []
    for sd in (0.1, 1.0, 1.0, 1.0):
        tried.clear()
        assert closer._search(99, np.zeros(3), Estimate(sd), None) == []
        searches.append(list(tried))
    assert searches == [[0, 1, 2], [0, 1, 2, 3, 4], [0, 1, 2, 5, 6], [0, 1, 2, 7, 8]]


def test_a_negative_number_of_explored_keyframes_is_refused():
    with pytest.raises(LoopClosureError):
        LoopClosureConfig(explore=-1)


def test_a_closure_kernel_as_wide_as_its_verified_distance_closes_the_loop():
    """The map drifted 0.5 m, five of its odometry's sd of 10 cm (a loop's drift the gate's
    allowance admits); a verified closure of sd 3 cm says so. Under a Cauchy kernel of 1 the
    solve takes the closure for an outlier and stays within 5 cm of the drifted pose; with
    the kernel as wide as the closure's whitened distance when it was accepted
    (:meth:`LoopCloser._kernel`: 16.7) it closes the loop to within 1 cm of the
    information-weighted optimum, 0.459 m."""
    import gtsam

    from slam.backends.graph_factors import Pose2_, loop_factor
    from slam.frontend.loop_closure import LoopCloser

    delta, cov = np.array([10.5, 0.0, 0.0]), np.diag([0.03**2, 0.03**2, 1e-6])

    class Estimate:
        def relative_pose(self, k_from, k_to):
            return np.array([10.0, 0.0, 0.0]), np.diag([0.1**2, 0.1**2, 1e-4])

    closer = LoopCloser(Pose2(0.0, 0.0, 0.0))
    kernel = closer._kernel(LoopConstraint(0, 1, delta, cov, 0.0), Estimate()).kernel
    assert kernel == pytest.approx(0.5 / 0.03)
    solved = {}
    for width in (1.0, kernel):
        graph = gtsam.NonlinearFactorGraph()
        graph.add(
            gtsam.PriorFactorPose2(
                0, gtsam.Pose2(0, 0, 0), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)
            )
        )
        odometry = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.01]))
        graph.add(gtsam.BetweenFactorPose2(0, 1, Pose2_((10.0, 0.0, 0.0)), odometry))
        graph.add(loop_factor(0, 1, delta, cov, width))
        values = gtsam.Values()
        values.insert(0, gtsam.Pose2(0, 0, 0))
        values.insert(1, gtsam.Pose2(10.0, 0, 0))
        solved[width] = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize().atPose2(1).x()
    assert abs(solved[1.0] - 10.0) < 0.05
    assert abs(solved[kernel] - 10.459) < 0.01

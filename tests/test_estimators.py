"""The estimator contract: the same behavioural tests on every estimator of the registry.

(An unconstrained variable — a graph notion — is tested on the graph in ``test_graph.py``.)"""

from __future__ import annotations

import numpy as np
import pytest

from features import Pose2, wrap_angle
from scenarios.library import Scenario, build_scenario
from scenarios.world import WaypointPath, World, polyline
from sensors.odometry import OdometryModel
from slam.backends.registry import ESTIMATOR_NAMES, LIVE_ESTIMATORS, build_estimator
from slam.core.estimator import EstimatorError, Observation
from slam.core.models import lines_to_world
from slam.jobs.online import map_live
from slam.line_slam import SlamConfig, build_line_slam
from slam.pipeline import run
from slam.sources import SimulatedSource

MOUNT = Pose2(0.2, -0.05, 0.1)


def noise_free(steps: int):
    """A 12 m x 6 m room driven round once, with exact odometry and exact ranges."""
    room = World(polyline([(-2, -1), (10, -1), (10, 5), (-2, 5)], closed=True))
    path = WaypointPath([(0, 0), (8, 0), (8, 3.5), (0, 3.5), (0, 0.5)])
    scenario = Scenario("room", "test room", room, path, odometry=OdometryModel(0, 0, 0, 0))
    scanner = scenario.scanner.ideal().noiseless()
    return SimulatedSource(scenario, seed=0, steps=steps, scanner=scanner)


@pytest.mark.parametrize("keyframes", [None, (0.5, np.radians(20.0))], ids=["every", "keyframes"])
@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_a_noise_free_room_is_recovered_exactly(name, keyframes):
    """Every step's pose, a keyframe's and (with a keyframe rule) those between, composed from
    the odometry since its keyframe."""
    source = noise_free(60)
    config = SlamConfig(backend=name, keyframes=keyframes)
    slam = build_line_slam(config, source.pose0, source.T_robot_laser)
    result = run(source, slam)
    if keyframes is not None:  # the room is 60 steps of ~0.4 m: about half are keyframes
        assert 10 < slam.n_keyframes < 50
        assert np.sum(result.nis_dof > 0) <= slam.n_keyframes
    assert len(result.landmarks) == 4  # the room's four walls, each once
    # exact ranges, exact odometry: only the round-off of the fits remains (1e-6 m, 1e-7 rad)
    np.testing.assert_allclose(result.estimate[:, :2], result.truth[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(result.estimate[:, 2] - result.truth[:, 2]), 0, atol=1e-7)
    truth = source.true_lines[result.landmark_labels]
    np.testing.assert_allclose(wrap_angle(result.landmarks[:, 0] - truth[:, 0]), 0, atol=1e-7)
    np.testing.assert_allclose(result.landmarks[:, 1], truth[:, 1], atol=1e-6)


def _state(estimator):
    return (
        estimator.pose,
        estimator.pose_cov,
        estimator.landmarks(),
        estimator.landmark_covs(),
        estimator.n_landmarks,
    )


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
@pytest.mark.parametrize(
    "bad",
    [
        Observation(np.array([0.1, 2.0]), 1e-4 * np.eye(2), landmark=7),  # no landmark 7
        Observation(np.array([np.nan, 2.0]), 1e-4 * np.eye(2), landmark=0),
        Observation(np.array([0.1, 2.0]), -1e-4 * np.eye(2)),  # not a covariance
        Observation(("a", "b"), 1e-4 * np.eye(2)),  # the right shape, not numbers
        Observation(np.array([0.1, 2.0, 3.0]), 1e-4 * np.eye(2)),  # the wrong shape
    ],
    ids=[
        "unknown landmark",
        "non-finite line",
        "negative covariance",
        "non-numeric line",
        "misshapen line",
    ],
)
def test_a_failed_correction_leaves_the_estimator_untouched(name, bad):
    estimator = build_estimator(name, np.zeros(3), MOUNT)
    good = Observation(np.array([0.3, 3.0]), np.diag([1e-4, 4e-4]))
    estimator.correct([good])  # one landmark
    before = _state(estimator)
    with pytest.raises(EstimatorError):
        estimator.correct([Observation(good.z, good.R, landmark=0), bad])
    after = _state(estimator)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", LIVE_ESTIMATORS)
def test_a_live_session_reports_the_finished_estimator(name):
    """Mapping live (scans without truth) finishes the estimator: the session's landmark
    covariances are the estimator's final marginals (for iSAM2: every one renewed, none
    stale), and equal to what the pipeline reports for the same scans."""
    scenario = build_scenario("corridor")
    source = SimulatedSource(scenario, seed=3, steps=70)
    scans = [step.scan for step in source]
    config = SlamConfig(backend=name)
    slam = build_line_slam(config, np.zeros(3), Pose2(0.0, 0.0, 0.0))
    result, stats = map_live(iter(scans), slam)
    assert stats["scans_received"] == 70 and stats["landmarks"] == len(result.landmarks) >= 3
    covs = np.array(stats["map_covs"])
    if name == "isam2":
        from gtsam.symbol_shorthand import L

        fresh = np.array([slam.estimator.isam.marginalCovariance(L(j)) for j in range(len(covs))])
    else:
        fresh = slam.estimator.landmark_covs()
    np.testing.assert_allclose(result.landmark_covs_local, fresh, rtol=1e-12, atol=0)
    # the session reports them in the world form, about the world origin
    refs = slam.estimator.landmark_refs()
    _, world = lines_to_world(slam.estimator.landmarks(), refs, fresh)
    np.testing.assert_allclose(covs, world, rtol=1e-12, atol=0)
    np.testing.assert_allclose(stats["pose"], result.estimate[-1], rtol=0, atol=0)


def test_the_filterpy_engine_gives_the_same_run():
    """filterpy's ExtendedKalmanFilter end to end (dense predict, Joseph update) and the
    block-sparse engine agree to 1e-9 on a corridor-loop run: the same estimates, covariances,
    map (both are the same algebra; only round-off differs)."""
    scenario = build_scenario("corridor-loop")
    results = {}
    for engine in ("sparse", "filterpy"):
        source = SimulatedSource(scenario, seed=2, steps=120)
        config = SlamConfig(noise="bias-state", ekf_engine=engine)
        results[engine] = run(source, build_line_slam(config, source.pose0, source.T_robot_laser))
    a, b = results["sparse"], results["filterpy"]
    np.testing.assert_allclose(b.estimate, a.estimate, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.estimate_cov, a.estimate_cov, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.landmarks, a.landmarks, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.bias, a.bias, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(b.nis_dof, a.nis_dof)


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("name", LIVE_ESTIMATORS)
def test_a_stop_inside_a_step_ends_the_session_after_that_step(name, sig):
    """SIGINT (Ctrl-C) or SIGTERM (a service manager stopping the session) while a scan is being
    mapped (here: from the observer, inside the step) is held until the step is done; the
    session then ends, finished, with every scan it mapped, and the handler before it is back."""
    import os
    import signal

    signum = getattr(signal, sig)

    class Stop:
        def on_step(self, k, step, record, slam):
            if k == 12:
                os.kill(os.getpid(), signum)

        def finish(self, slam):
            pass

    source = SimulatedSource(build_scenario("corridor"), seed=3, steps=40)
    slam = build_line_slam(SlamConfig(backend=name), np.zeros(3), Pose2(0.0, 0.0, 0.0))
    # as in a terminal (a test run started in the background, e.g. by nohup, ignores SIGINT)
    handler = signal.default_int_handler if sig == "SIGINT" else signal.getsignal(signum)
    before = signal.signal(signum, handler)
    try:
        result, stats = map_live(iter([s.scan for s in source]), slam, observer=Stop())
        assert signal.getsignal(signum) is handler  # restored
    finally:
        signal.signal(signum, before)
    assert stats["interrupted"] and stats["scans_received"] == 13
    assert np.all(np.isfinite(np.array(stats["map_covs"]))) and stats["landmarks"] >= 1


GOOD_R = np.array([[1e-4, 1e-6], [1e-6, 2e-4]])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"z": np.array([0.1, np.nan])}, "observation 1 has a non-finite line or covariance"),
        (
            {"R": np.array([[1e-4, 2e-6], [1e-6, 2e-4]])},
            "observation 1's covariance is not symmetric",
        ),
        (
            {"R": np.array([[1e-4, 0.0], [0.0, -1e-4]])},
            "observation 1's covariance is not symmetric",
        ),
        (
            {"landmark": 7},
            r"observation 1 refers to landmark 7, which does not exist \(3 landmarks\)",
        ),
        ({"landmark": -1}, "observation 1 refers to landmark -1, which does not exist"),
        ({"z": np.zeros(3)}, r"observation 1 needs a \(2,\) line and a \(2, 2\) covariance"),
        ({"sensitivity": np.zeros((2, 1))}, r"observation 1 needs a \(2, 2\) sensitivity"),
        # two faults: the one named first in the rules' order is said
        ({"z": np.array([np.inf, 1.0]), "landmark": 9}, "observation 1 has a non-finite line"),
        ({"R": -GOOD_R, "landmark": 9}, "observation 1's covariance is not symmetric"),
    ],
)
def test_an_impossible_observation_is_refused_by_its_first_fault(change, message):
    from dataclasses import replace

    from slam.core.estimator import check_observations

    def good(j):
        return Observation(np.array([0.1, 2.0]), GOOD_R, np.zeros((2, 2)), j)

    observations = [good(0), replace(good(None), **change), good(2)]
    check_observations([good(0), good(None), good(2)], 3, 2)  # the same, without the fault
    with pytest.raises(EstimatorError, match=message):
        check_observations(observations, 3, 2)

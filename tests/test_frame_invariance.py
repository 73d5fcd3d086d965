"""Where the world origin lies changes nothing: landmarks held about a point of their wall are
as well conditioned 5 km from the origin as at it, a simulated run mapped from a far frame is
the same run, and a log moved into another frame maps the same trajectory and the same walls."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from features import Pose2
from scenarios.library import build_scenario
from sensors.carmen import move_log, read_carmen
from slam import SimulatedSource, SlamConfig, build_line_slam, run
from slam.backends.ekf import LineEKF
from slam.cli import main
from slam.core.models import observe_line
from slam.sources import MovedSource
from tests.test_replay import write_simulated_log

FAR = Pose2(5000.0, -3000.0, math.radians(37.0))
RAW = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "carmen-raw"


def back(T: Pose2, poses) -> np.ndarray:
    """(K, 3) poses of the frame ``T`` carried back to the original one."""
    inv = T.inverse()
    return np.array([inv.compose(Pose2(*p)).as_array() for p in poses])


def carried(T: Pose2, segments) -> np.ndarray:
    return T.transform_points(np.asarray(segments).reshape(-1, 2)).reshape(-1, 2, 2)


def correlation(C) -> float:
    return float(C[0, 1] / math.sqrt(C[0, 0] * C[1, 1]))


def test_a_far_landmark_is_as_well_conditioned_as_a_near_one():
    """A wall 3 m ahead seen from the origin and from 5 km away (the same relative geometry):
    its local form has the same covariance to 1e-12 both times, with alpha and d nearly
    uncorrelated; the world form about the far origin is the ill-conditioned one (rho -> -1)."""
    R = np.diag([1e-4, 4e-4])
    covs, worlds = [], []
    for T in (Pose2(0.0, 0.0, 0.0), FAR):
        ekf = LineEKF(T.as_array(), np.diag([1e-6, 1e-6, 1e-8]), Pose2(0.0, 0.0, 0.0))
        ekf.add_landmark(np.array([0.2, 3.0]), R, point=np.array([3.0, 0.5]))
        covs.append(ekf.landmark_cov(0))
        from slam.core.models import lines_to_world

        worlds.append(lines_to_world(ekf.landmarks(), ekf.refs, ekf.landmark_covs())[1][0])
    np.testing.assert_allclose(covs[1], covs[0], rtol=1e-9, atol=1e-15)
    assert abs(correlation(covs[1])) < 0.5
    assert abs(correlation(worlds[1])) > 0.999  # what the world form would have held


def test_a_far_pose_predicts_the_same_observation():
    """The measurement model about the reference point: the same relative geometry gives the
    same prediction and Jacobians 5 km from the origin, to round-off of 5 km coordinates."""
    line, ref = np.array([0.3, -0.2]), np.array([2.0, 1.0])
    pose = np.array([0.5, -0.4, 0.1])
    near = observe_line(pose, line, Pose2(0.2, 0.0, 0.0), ref)
    T = Pose2(5000.0, -3000.0, 0.0)  # a translation: alpha and the heading stay as they are
    far = observe_line(pose + [T.x, T.y, 0.0], line, Pose2(0.2, 0.0, 0.0), ref + [T.x, T.y])
    for a, b in zip(near, far, strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    ("scenario", "backend", "seed"), [("corridor", "ekf", 0), ("l-corridor", "isam2", 0)]
)
def test_a_simulated_run_mapped_from_a_far_frame_is_the_same_run(scenario, backend, seed):
    """The same measurements mapped with the start at (5 km, -3 km, 37°): the trajectory, the
    landmarks and the walls are the original ones carried by the transform (1e-6 m: the
    round-off of 5 km coordinates through 150 steps; iSAM2's relinearisation decisions too)."""
    source = SimulatedSource(build_scenario(scenario), seed=seed, steps=150)
    near = run(
        source, build_line_slam(SlamConfig(backend=backend), source.pose0, source.T_robot_laser)
    )
    moved = MovedSource(source, FAR)
    far = run(moved, build_line_slam(SlamConfig(backend=backend), moved.pose0, moved.T_robot_laser))
    assert len(far.landmarks) == len(near.landmarks)
    np.testing.assert_allclose(back(FAR, far.estimate)[:, :2], near.estimate[:, :2], atol=1e-6)
    np.testing.assert_allclose(far.walls, carried(FAR, near.walls), atol=1e-6)
    np.testing.assert_array_equal(far.wall_owner, near.wall_owner)
    np.testing.assert_allclose(far.landmark_covs_local, near.landmark_covs_local, atol=1e-9)


def test_a_moved_log_maps_the_same(tmp_path, capsys):
    """A raw-style CARMEN log of the simulator and the same log moved to (5 km, -3 km, 37°)
    (:func:`sensors.carmen.move_log`), each replayed with replay's defaults: the same relations
    error (to 1 mm), the same landmarks, and walls that are the original ones moved (1 mm)."""
    from slam.evaluation.relations import relations_from_trajectory, write_relations

    log = tmp_path / "raw.log"
    source, truth = write_simulated_log(log, "odometry", steps=200)
    stamps = 1000.0 + np.asarray(source.stamps)
    relations = tmp_path / "sim.relations"
    write_relations(
        relations, relations_from_trajectory(stamps, truth, [(k, k + 30) for k in range(0, 170, 4)])
    )
    far_log = tmp_path / "far.log"
    assert move_log(log, far_log, FAR) == 2 * 200
    np.testing.assert_allclose(
        back(FAR, read_carmen(far_log).reference_poses()),
        read_carmen(log).reference_poses(),
        atol=1e-9,
    )
    summaries = []
    for path, out in ((log, tmp_path / "near"), (far_log, tmp_path / "far")):
        argv = ["replay", str(path), "--relations", str(relations), "--out", str(out)]
        assert main([*argv, "--json", "--quiet"]) == 0
        capsys.readouterr()
        import json

        summaries.append(json.loads((out / "summary.json").read_text()))
    near, far = summaries
    assert far["relations"]["trans_abs_mean_m"] == pytest.approx(
        near["relations"]["trans_abs_mean_m"], abs=1e-3
    )
    assert far["landmarks"] == near["landmarks"]
    import json

    walls = [
        np.array(
            [
                s
                for lm in json.loads((tmp_path / d / "map.json").read_text())["landmarks"]
                for s in lm["segments"]
            ]
        )
        for d in ("near", "far")
    ]
    np.testing.assert_allclose(walls[1], carried(FAR, walls[0]), atol=1e-3)


@pytest.mark.slow
@pytest.mark.skipif(not (RAW / "fr079.clf.bz2").exists(), reason="../shared/datasets is absent")
def test_the_fr079_raw_log_moved_far_away_maps_the_same(tmp_path, capsys):
    """FR079 as published and moved by (4 km, -2.5 km, 37°): replay's defaults give the same
    relations error to 1 mm, and both maps' walls are backed by returns (>= 97 %)."""
    import json

    relations = RAW.parent / "relations" / "fr079.relations"
    far_log = tmp_path / "fr079-far.clf"
    move_log(RAW / "fr079.clf.bz2", far_log, Pose2(4000.0, -2500.0, math.radians(37.0)))
    out = []
    for path in (RAW / "fr079.clf.bz2", far_log):
        assert main(["replay", str(path), "--relations", str(relations), "--json", "--quiet"]) == 0
        out.append(json.loads(capsys.readouterr().out))
    near, far = out
    assert far["relations"]["trans_abs_mean_m"] == pytest.approx(
        near["relations"]["trans_abs_mean_m"], abs=1e-3
    )
    assert near["map"]["backed_fraction"] >= 0.97 and far["map"]["backed_fraction"] >= 0.97

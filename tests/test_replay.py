"""Replaying CARMEN logs: the log source's odometry modes, ``lineslam replay`` end to end on a
log written from the simulator (known truth), the relations metric through replay, errors, and
a short stretch of a shipped log."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from features import ExtractionConfig, Pose2, wrap_angle
from scenarios.library import build_scenario
from sensors.carmen import read_carmen
from sensors.odometry import OdometryModel
from sensors.pls_model import ScannerErrorModel
from slam.cli import main
from slam.evaluation.metrics import ate_rmse
from slam.io.outputs import read_tum
from slam.io.report import _scanner
from slam.jobs.replay import ReplayError, lms_extraction, log_extraction, parse_odometry_noise
from slam.pipeline import dead_reckoning
from slam.sources import REPLAY_ODOMETRY, LogSource, SimulatedSource, SourceError

CARMEN = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "carmen"
STEPS = 250  # the corridor-loop's first 250 steps: 100 m with loop-free corridor driving


def write_simulated_log(
    path: Path,
    robot_poses: str,
    seed: int = 0,
    steps: int = STEPS,
    laser_type: str | None = "PLS",
    decimals: int = 3,
    scanner: ScannerErrorModel | None = None,
):
    """A CARMEN log of the simulated PLS on corridor-loop: FLASER lines (361 beams, no return as
    81.91 m, ranges with ``decimals`` decimals) whose robot pose is the truth
    (``robot_poses="truth"``, like a corrected log) or the dead-reckoned noisy odometry
    (``"odometry"``, like a raw log); ``laser_type`` is the PARAM line's scanner (``None``: no
    such line); ``scanner`` replaces the scenario's. Returns the source."""
    scenario = build_scenario("corridor-loop")
    source = SimulatedSource(scenario, seed=seed, steps=steps, scanner=scanner)
    truth = np.array([p.as_array() for p in source.poses])
    robot = truth if robot_poses == "truth" else dead_reckoning(truth[0], source.odometry)
    mount = scenario.T_robot_laser
    lines = ["# written by lineslam's tests\n"]
    if laser_type is not None:
        lines.append(f"PARAM laser_front_laser_type {laser_type} host 0\n")
    lines.append(f"PARAM robot_frontlaser_offset {mount.x} host 0\n")
    for k, step in enumerate(source):
        ranges = np.where(np.isfinite(step.scan.ranges), step.scan.ranges, 81.91)
        laser = Pose2(*robot[k]).compose(mount).as_array()
        t = 1000.0 + step.stamp
        lines.append(
            f"FLASER 361 {' '.join(f'{r:.{decimals}f}' for r in ranges)} "
            f"{' '.join(f'{v:.6f}' for v in (*laser, *robot[k]))} {t:.6f} sim {t:.6f}\n"
        )
    path.write_text("".join(lines))
    return source, truth


def test_log_source_odometry_modes(tmp_path):
    path = tmp_path / "sim.log"
    write_simulated_log(path, "truth", steps=40)
    log = read_carmen(path)
    assert len(log) == 40 and log.T_robot_laser.x == pytest.approx(0.2)
    exact = LogSource(log, "synthetic", OdometryModel(0.0, 0.0, 0.0, 0.0), seed=0)
    assert np.allclose(dead_reckoning(exact.pose0, exact.odometry), exact.reference, atol=1e-9)
    a = LogSource(log, "synthetic", seed=3)
    b = LogSource(log, "synthetic", seed=3)
    c = LogSource(log, "synthetic", seed=4)
    assert np.array_equal(a.odometry[5].delta, b.odometry[5].delta)
    assert not np.array_equal(a.odometry[5].delta, c.odometry[5].delta)
    steps = list(a)
    assert steps[0].odometry is None and steps[3].truth_pose is not None
    raw = LogSource(log, "log")
    assert np.allclose(dead_reckoning(raw.pose0, raw.odometry), raw.reference, atol=1e-9)
    assert all(s.truth_pose is None for s in raw)
    assert raw.model is REPLAY_ODOMETRY  # the replay model unless told otherwise
    with pytest.raises(SourceError, match="odometry must be one of"):
        LogSource(log, "gps")


def test_odometry_noise_option():
    m = parse_odometry_noise("alpha1=0.01, wheel_base_error=0.02")
    assert m.alpha1 == 0.01 and m.wheel_base_error == 0.02
    assert m.alpha3 == REPLAY_ODOMETRY.alpha3  # the rest keep the replay defaults
    assert parse_odometry_noise(None) is parse_odometry_noise("") is REPLAY_ODOMETRY
    for bad, match in (
        ("alpha9=1", "NAME=VALUE"),
        ("alpha1", "NAME=VALUE"),
        ("alpha1=x", "not a number"),
        ("alpha1=-1", "non-negative"),
    ):
        with pytest.raises(ReplayError, match=match):
            parse_odometry_noise(bad)


def test_replay_of_a_corrected_style_log_with_synthetic_odometry(tmp_path, capsys):
    """Known truth: the log's poses are the simulator's true poses; the replay's ATE against
    them is what SLAM on the simulator gets (a few cm) and far below odometry's."""
    path = tmp_path / "sim.log"
    write_simulated_log(path, "truth")
    out = tmp_path / "out"
    args = ["replay", str(path), "--odometry", "synthetic", "--seed", "1", "--out", str(out)]
    assert main([*args, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["scanner"] == "pls" and s["odometry"] == "synthetic" and s["steps"] == STEPS
    assert s["read"]["malformed_lines"] == 0 and s["read"]["clock"] == "ipc"
    # replay's default (batch) on the simulated corridor-loop, seed 1: 0.107 m against the
    # synthetic odometry's 0.334 m (0.086 m with the lines' end beams not tested for
    # ownership, ExtractionConfig.own_beams); a third of the odometry's error or less
    assert s["ate_rmse_m"] < 0.15 and s["ate_rmse_m"] < s["odometry_ate_rmse_m"] / 3
    # the log's duration over the run time (its speed is measured in make bench, not here)
    assert s["real_time_factor"] == pytest.approx(s["log_duration_s"] / s["runtime_s"])
    assert set(s["files"]) == {
        "summary.json",
        "trajectory.tum",
        "truth.tum",
        "odometry.tum",
        "map.json",
        "map.pgm",
        "map.yaml",
        "map.geojson",
        "map.png",
        "trajectory_as_it_was.tum",  # batch: each pose as it stood at its step
    }
    assert all((out / name).is_file() for name in s["files"])
    stamps, poses = read_tum(out / "trajectory.tum")
    ref_stamps, ref = read_tum(out / "truth.tum")
    assert np.array_equal(stamps, ref_stamps) and stamps[0] == pytest.approx(1000.0)
    assert ate_rmse(poses, ref) == pytest.approx(s["ate_rmse_m"], abs=1e-5)
    assert len(json.loads((out / "map.json").read_text())["landmarks"]) == s["landmarks"]


def test_replay_of_a_raw_style_log_scored_by_relations(tmp_path, capsys):
    """The log carries noisy odometry (raw log); relations from the simulator's truth at the
    log's ipc stamps score the replay: SLAM's relative poses beat the odometry's."""
    from slam.evaluation.relations import relations_from_trajectory, write_relations

    path = tmp_path / "raw.log"
    source, truth = write_simulated_log(path, "odometry")
    stamps = 1000.0 + np.asarray(source.stamps)
    pairs = [(k, k + 40) for k in range(0, STEPS - 40, 3)]
    rel = relations_from_trajectory(stamps, truth, pairs)
    rel_file = tmp_path / "sim.relations"
    write_relations(rel_file, rel)
    out = tmp_path / "out"
    # the log's odometry noise is the simulator's (OdometryModel's defaults): say so
    sim = "alpha1=0.002,alpha2=0.0005,alpha3=0.002,alpha4=0.0001"
    argv = ["replay", str(path), "--relations", str(rel_file), "--odometry-noise", sim]
    argv += ["--out", str(out), "--json"]
    assert main(argv) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["odometry"] == "log" and s.get("ate_rmse_m") is None  # no reference
    r = s["relations"]
    assert r["matched"] == r["total"] == len(pairs)
    # the same metric on the odometry the log carries
    assert (
        main(
            [
                "eval",
                "--relations",
                str(rel_file),
                "--trajectory",
                str(out / "odometry.tum"),
                "--json",
            ]
        )
        == 0
    )
    odo = json.loads(capsys.readouterr().out)["relations"]
    assert r["trans_abs_mean_m"] < 0.1  # over 40 steps: measured 4.3 cm; odometry 12.3 cm
    assert r["trans_abs_mean_m"] < 0.5 * odo["trans_abs_mean_m"]
    assert r["rot_abs_mean_deg"] < 0.5 * odo["rot_abs_mean_deg"]
    # the batch back end (replay's default) gives each relation its relative-pose NEES
    n = r["nees"]
    assert n["count"] == len(pairs) and n["interval"][0] < 3.0 < n["interval"][1]
    table = np.loadtxt(out / "relations.csv", delimiter=",", skiprows=1)
    assert table.shape == (len(pairs), 5) and np.all(np.isfinite(table[:, 4]))
    assert n["undefined"] == 0
    # plausible for the simulator's own odometry model and the inflated policy: near 3, not
    # orders of magnitude off (measured 1.24, 84 % inside the interval)
    assert 0.3 < n["mean"] < 30
    assert table[:, 4].mean() == pytest.approx(n["mean"])
    inside = (table[:, 4] >= n["interval"][0]) & (table[:, 4] <= n["interval"][1])
    assert inside.mean() == pytest.approx(n["in_interval_fraction"])
    assert (out / "relations_nees.png").stat().st_size > 0


def test_the_ekf_reports_the_relative_pose_nees_from_its_pose_clones(tmp_path, capsys):
    """A filter keeps the joint covariance of the two poses of each relation (pose clones):
    replay with the EKF gives every relation its NEES, plausible for the simulator's own
    odometry model, and holds fewer clones than relations at once."""
    from slam.evaluation.relations import relations_from_trajectory, write_relations

    path = tmp_path / "raw.log"
    source, truth = write_simulated_log(path, "odometry")
    stamps = 1000.0 + np.asarray(source.stamps)
    pairs = [(k, k + 40) for k in range(0, STEPS - 40, 3)] + [(60, 20)]  # one back in time
    write_relations(tmp_path / "sim.relations", relations_from_trajectory(stamps, truth, pairs))
    sim = "alpha1=0.002,alpha2=0.0005,alpha3=0.002,alpha4=0.0001"
    argv = ["replay", str(path), "--relations", str(tmp_path / "sim.relations"), "--backend"]
    argv += ["ekf", "--odometry-noise", sim, "--out", str(tmp_path / "out"), "--json"]
    assert main(argv) == 0
    r = json.loads(capsys.readouterr().out)["relations"]
    n = r["nees"]
    assert n["count"] == len(pairs) and n["undefined"] == 0
    # near 3 for its own odometry model, not orders of magnitude off (measured 0.89, 89 %)
    assert 0.3 < n["mean"] < 30
    # a clone per relation start, released after its last end: 14 starts fall in a span of
    # 40 steps, and the relation back in time holds one from step 20 to 60
    assert r["clones_max"] == 15
    table = np.loadtxt(tmp_path / "out" / "relations.csv", delimiter=",", skiprows=1)
    assert np.all(np.isfinite(table[:, 4]))


@pytest.mark.parametrize(
    ("q_r", "decimals", "quantum"), [(0.05, 3, 0.05), (0.0, 2, 0.01), (0.0, 3, 0.001)]
)
def test_a_log_that_does_not_name_its_scanner_gets_the_quantum_its_ranges_show(
    tmp_path, q_r, decimals, quantum
):
    """Known answers: in a log without the scanner PARAM line, the simulated PLS's ranges
    (5 cm quanta) read as a 5 cm LMS (the quantizer's noise, 2.4 cm); an unquantized scanner's
    written with 2 or 3 decimals read as a 1 cm or 1 mm LMS (1 cm noise). With the PARAM line
    the log is a PLS's whatever its ranges."""
    path = tmp_path / "sim.log"
    scanner = ScannerErrorModel(q_r=q_r)
    write_simulated_log(path, "truth", steps=5, laser_type=None, decimals=decimals, scanner=scanner)
    extraction, name = log_extraction(read_carmen(path), "inflated")
    assert name == "lms" and extraction.systematic.q_r == quantum
    assert extraction == lms_extraction("inflated", quantum=quantum)
    assert extraction.sigma_r == (0.024 if quantum == 0.05 else 0.01)
    assert extraction.split_threshold == 0.05
    steps = {0.05: "5 cm", 0.01: "1 cm", 0.001: "1 mm"}[quantum]
    assert _scanner({"scanner": name, "range_quantum_m": quantum}) == (
        f", scanner lms ({steps} range steps)"
    )
    write_simulated_log(
        path, "truth", steps=5, laser_type="PLS", decimals=decimals, scanner=scanner
    )
    # a recorded PLS's profile keeps lines at any incidence, the simulated PLS's drops those
    # seen only beyond the calibrated 70°
    extraction, name = log_extraction(read_carmen(path), "inflated")
    assert (name, extraction.max_incidence) == ("pls", math.pi / 2)
    assert extraction == dataclasses.replace(ExtractionConfig(), max_incidence=math.pi / 2)
    with pytest.raises(ReplayError, match="quantum"):
        lms_extraction("inflated", quantum=0.0)


def test_replay_errors_are_one_line(tmp_path, capsys):
    garbage = tmp_path / "garbage.log"
    garbage.write_bytes(b"\x00\x01 not a log at all\n" * 20)
    good = tmp_path / "good.log"
    ranges = " ".join(["2.0"] * 181)
    good.write_text(
        "".join(f"FLASER 181 {ranges} 0 0 0 0 0 0 {t}.0 h {t}.0\n" for t in range(1, 6))
    )
    # errors the library raises: exit code 1; a malformed argument (argparse): exit code 2
    cases = [
        (["replay", str(tmp_path / "missing.log")], 1, "no such file"),
        (["replay", str(garbage)], 1, "no usable FLASER"),
        (["replay", str(garbage), "--odometry-noise", "alpha1=x"], 1, "not a number"),
        (["replay", str(garbage), "--relations", str(tmp_path / "none")], 1, "cannot read"),
        (["replay", str(garbage), "--seed", "-1"], 2, "--seed: must be at least 0"),
        (["replay", str(garbage), "--tolerance", "0.1"], 1, "--tolerance applies to --relations"),
        (["replay", str(good), "--odometry-noise", "alpha1=1,alpha1=2"], 1, "more than once"),
        (
            ["replay", str(good), "--odometry", "none", "--odometry-noise", "alpha1=0.5"],
            1,
            "--odometry-noise applies to the log's odometry",
        ),
    ]
    for argv, code, message in cases:
        assert main(argv) == code, argv
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err, (argv, err)


@pytest.mark.skipif(
    not CARMEN.is_dir(), reason="../shared/datasets/carmen is not beside the project"
)
def test_a_stretch_of_the_aces_log_beats_its_synthetic_odometry(capsys):
    """Real data: the first 120 scans (about 120 m of corridors) of aces-corrected, synthetic
    odometry (seed 0): SLAM's ATE against the logged reference is below odometry's."""
    argv = [
        "replay",
        str(CARMEN / "aces-corrected.log.gz"),
        "--odometry",
        "synthetic",
        "--steps",
        "120",
        "--json",
    ]
    assert main(argv) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["scanner"] == "lms" and s["steps"] == 120
    assert s["range_quantum_m"] == 0.05  # ACES's ranges sit on a 5 cm grid
    assert s["ate_rmse_m"] < 0.5 * s["odometry_ate_rmse_m"]


def test_replay_records_to_rerun_and_writes_evo_readable_tum(tmp_path, capsys):
    """--rrd records the replay (trajectory estimate and reference, one scan per step); the TUM
    files keep the rules of evo's reader: 8 single-space-separated numbers per line, no
    trailing delimiter, a unit quaternion about z — and evo's own reader reads back the poses
    and stamps that were written."""
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    path = tmp_path / "sim.log"
    source, truth = write_simulated_log(path, "truth", steps=60)
    rrd, out = tmp_path / "replay.rrd", tmp_path / "out"
    argv = ["replay", str(path), "--odometry", "synthetic", "--rrd", str(rrd)]
    assert main([*argv, "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    entities = {c.entity_path for c in RrdReader(str(rrd)).stream().to_chunks()}
    for e in (
        "synthetic/world/trajectory/estimate",
        "synthetic/world/trajectory/truth",
        "synthetic/world/scan",
        "synthetic/metrics/nees_pose",
    ):
        assert f"/{e}" in entities or e in entities, e
    for name in ("trajectory.tum", "truth.tum", "odometry.tum"):
        rows = (out / name).read_text().splitlines()
        assert len(rows) == 60
        for row in rows:
            fields = row.split(" ")
            assert len(fields) == 8 and all(fields) and row == row.strip()
            t, x, y, z, qx, qy, qz, qw = (float(v) for v in fields)
            assert z == qx == qy == 0.0 and qz**2 + qw**2 == pytest.approx(1.0, abs=1e-8)
    # what was written: the log's stamps; the reference is the simulator's truth (the log's
    # poses); the odometry is the replay's synthetic odometry (seed 0) dead-reckoned from the
    # start, which is the reference's first pose
    stamps = 1000.0 + np.asarray(source.stamps)
    replayed = LogSource(read_carmen(path), "synthetic", seed=0)
    written = {
        "truth.tum": truth,
        "odometry.tum": dead_reckoning(replayed.pose0, replayed.odometry),
        "trajectory.tum": read_tum(out / "trajectory.tum")[1],
    }
    evo = pytest.importorskip("evo.tools.file_interface")
    for name, poses in written.items():
        trajectory = evo.read_tum_trajectory_file(str(out / name))
        assert trajectory.num_poses == 60
        np.testing.assert_allclose(trajectory.timestamps, stamps, rtol=0, atol=1e-6)
        xyz = trajectory.positions_xyz
        np.testing.assert_allclose(xyz[:, :2], poses[:, :2], rtol=0, atol=2e-6)
        assert np.all(xyz[:, 2] == 0.0)
        w, qx, qy, qz = trajectory.orientations_quat_wxyz.T
        assert np.all(qx == 0.0) and np.all(qy == 0.0)
        yaw = 2.0 * np.arctan2(qz, w)
        np.testing.assert_allclose(wrap_angle(yaw - poses[:, 2]), 0.0, atol=2e-6)


def test_relations_that_cannot_match_are_refused_before_the_log_is_mapped(tmp_path):
    """Relations stamped outside the log are refused before the first scan is mapped (a
    replay of a whole log takes minutes), with the metric's own message."""
    from slam.evaluation.relations import Relations, RelationsError
    from slam.jobs.replay import replay_log
    from slam.line_slam import SlamConfig

    path = tmp_path / "raw.log"
    write_simulated_log(path, "odometry", steps=20)
    far = Relations(np.array([5.0e6]), np.array([5.0e6 + 1.0]), np.zeros((1, 3)))

    class Watch:
        steps = 0

        def on_step(self, k, step, record, slam):
            Watch.steps += 1

        def finish(self, slam):
            pass

    for backend in ("ekf", "batch"):
        with pytest.raises(RelationsError, match="none of the 1 relations lies within"):
            replay_log(
                read_carmen(path), SlamConfig(backend=backend), observer=Watch(), relations=far
            )
    assert Watch.steps == 0


def test_laser_only_mapping_of_a_scanner_standing_still_stays_put(tmp_path, capsys):
    """A PLS standing still in the corridor for five minutes (750 scans, 0.4 s apart), its
    log's poses ignored (--odometry none): the trajectory stays within 5 cm and 1° of where it
    started (2.8 mm and 0.06° measured). Laser-only mapping keeps its reference scan while the
    scanner stays within 5 cm and 1° of it, so the matches' errors do not add up; matched scan
    to scan, the same data drifted about 6 cm in two minutes along the corridor's axis."""
    from sensors.simulated_pls import SimulatedPLS

    scenario = build_scenario("corridor")
    pls = SimulatedPLS(scenario.scanner)
    rng = np.random.default_rng(4)
    pose = Pose2(3.0, 0.1, 0.05)
    lines = ["PARAM laser_front_laser_type PLS host 0\n"]
    for k in range(750):
        scan = pls.measure(scenario.world.walls, pose, rng, 0.4 * k).scan
        ranges = np.where(np.isfinite(scan.ranges), scan.ranges, 81.91)
        p = " ".join(f"{v:.6f}" for v in (*pose.as_array(), *pose.as_array()))
        t = 1000.0 + 0.4 * k
        lines.append(f"FLASER 361 {' '.join(f'{r:.3f}' for r in ranges)} {p} {t:.6f} sim {t:.6f}\n")
    log = tmp_path / "still.log"
    log.write_text("".join(lines))
    out = tmp_path / "out"
    assert main(["replay", str(log), "--odometry", "none", "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["odometry"] == "none" and s["steps"] == 750
    matching = s["config"]["front_end"]["matching"]
    assert matching["reference_distance"] == 0.05
    assert matching["reference_turn"] == pytest.approx(np.radians(1.0))
    assert s["front_end"]["reference_scans"] < 10  # one, and a new one only when it moved
    _, poses = read_tum(out / "trajectory.tum")
    drift = poses - pose.as_array()
    assert np.max(np.hypot(drift[:, 0], drift[:, 1])) < 0.05
    assert np.max(np.abs(np.degrees(wrap_angle(drift[:, 2])))) < 1.0


def test_laser_only_mapping_follows_a_moving_robot(tmp_path, capsys):
    """The simulator's corridor-loop log with its odometry ignored: laser-only mapping scores
    its relations within 15 cm (0.084 m measured: the corridors' long walls leave the matches
    least sure along them)."""
    from slam.evaluation.relations import relations_from_trajectory, write_relations

    path = tmp_path / "raw.log"
    source, truth = write_simulated_log(path, "odometry")
    stamps = 1000.0 + np.asarray(source.stamps)
    rel = tmp_path / "sim.relations"
    write_relations(
        rel,
        relations_from_trajectory(stamps, truth, [(k, k + 40) for k in range(0, STEPS - 40, 3)]),
    )
    argv = ["replay", str(path), "--relations", str(rel), "--odometry", "none", "--json", "--quiet"]
    assert main(argv) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["relations"]["trans_abs_mean_m"] < 0.15
    # without the front end nothing carries the motion: refused in one line
    argv = ["replay", str(path), "--odometry", "none", "--front-end", "none", "--quiet"]
    assert main(argv) == 1
    assert "needs the icp front end" in capsys.readouterr().err


def test_a_map_is_checked_against_its_own_log_and_refused_against_another(tmp_path, capsys):
    """``eval --map`` of a run against the log it mapped: the returns back its walls; against
    a log none of whose scans has a pose in the run's trajectory: a one-line error, not a
    score of nothing."""
    log, other = tmp_path / "sim.log", tmp_path / "other.log"
    write_simulated_log(log, "truth", steps=40)
    shifted = []  # the same scans, an hour later
    for line in log.read_text().splitlines():
        f = line.split()
        if f and f[0] == "FLASER":
            f[-3], f[-1] = (f"{float(f[i]) + 3600.0:.6f}" for i in (-3, -1))
        shifted.append(" ".join(f))
    other.write_text("\n".join(shifted) + "\n")
    out = tmp_path / "run"
    assert main(["replay", str(log), "--odometry", "synthetic", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["eval", "--map", str(out), "--log", str(log), "--json"]) == 0
    checked = json.loads(capsys.readouterr().out)["map"]
    assert checked["scans_used"] == 40 and checked["backed_fraction"] > 0.9
    assert main(["eval", "--map", str(out), "--log", str(other)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no scan of" in err[0] and "Traceback" not in err[0]


def test_a_replay_interrupted_by_ctrl_c_writes_what_it_mapped(tmp_path, capsys, monkeypatch):
    """A Ctrl-C in the middle of a replay (here a KeyboardInterrupt from the source at its 40th
    scan, as a SIGINT arrives) ends it between scans: the scans mapped so far are finished and
    written, the summary says it was interrupted, one line says so, and the exit is 130."""
    import slam.jobs.replay as replay_job

    log = tmp_path / "sim.log"
    write_simulated_log(log, "truth", steps=STEPS)
    whole = replay_job.LogSource.__iter__

    def cut_short(self):
        for k, step in enumerate(whole(self)):
            if k == 40:
                raise KeyboardInterrupt
            yield step

    monkeypatch.setattr(replay_job.LogSource, "__iter__", cut_short)
    out = tmp_path / "out"
    argv = ["replay", str(log), "--odometry", "synthetic", "--out", str(out), "--quiet"]
    assert main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "lineslam: interrupted after 40 steps; written"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["steps"] == 40
    assert len((out / "trajectory.tum").read_text().splitlines()) == 40

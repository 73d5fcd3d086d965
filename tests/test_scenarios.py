"""The scenario library and the reproduction of the paper's experiments."""

from __future__ import annotations

import json

import numpy as np
import pytest

from features import wrap_angle
from scenarios.library import DEFAULT_SCENARIO, SCENARIOS, build_scenario, list_scenarios
from scenarios.world import ScenarioError, WaypointPath
from sensors.simulated_pls import SimulatedPLS
from slam.cli import main


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_every_scenario_builds_stays_clear_and_sees_two_non_parallel_walls(name):
    scenario = build_scenario(name)
    stamps, poses = scenario.timeline()
    if name == "paper-corner":
        # one pose per stop, without the arc's two ends: there the robot looks along one arm,
        # as in the paper (its Fig. 10 has no lines 10 and 20 for want of points)
        poses = poses[:: scenario.path.scans_per_stop][1:-1]
    assert len(poses) >= 5
    points = np.array([[p.x, p.y] for p in poses])
    assert scenario.world.distance_to_walls(points).min() >= 0.3
    pls = SimulatedPLS(scenario.scanner)
    directions = scenario.world.wall_directions()
    for T in scenario.laser_poses(poses):
        _, ids, _ = pls.true_scan(scenario.world.walls, T)
        walls, counts = np.unique(ids[ids >= 0], return_counts=True)
        seen = directions[walls[counts >= 5]]  # a wall is seen when 5+ beams hit it
        gap = np.abs((seen[:, None] - seen[None, :] + np.pi / 2) % np.pi - np.pi / 2)
        assert gap.size and gap.max() > np.deg2rad(20.0), (name, T)


def test_paths_are_continuous_at_the_set_speed_and_face_forward():
    path = WaypointPath([(0, 0), (5, 0), (5, 4), (1, 4)], speed=0.5, turn_radius=0.6)
    stamps, poses = path.sample(0.2)
    xy = np.array([[p.x, p.y] for p in poses])
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert np.all(steps <= 0.5 * 0.2 + 1e-9) and np.all(steps[:-1] > 0.095)
    heading = np.array([p.theta for p in poses])
    motion = np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0]))
    assert np.all(np.abs(wrap_angle(motion - heading[:-1])) < 0.2)
    assert path.length == pytest.approx(5 + 4 + 4 - 2 * 2 * 0.6 + 2 * np.pi / 2 * 0.6, rel=1e-9)
    np.testing.assert_allclose(xy[-1], [1, 4], atol=1e-9)


def test_corridor_loop_is_the_default_and_closes():
    scenario = build_scenario(DEFAULT_SCENARIO)
    assert scenario.name == "corridor-loop"
    _, poses = scenario.timeline()
    assert np.hypot(poses[0].x - poses[-1].x, poses[0].y - poses[-1].y) < 1e-6
    assert 150 < scenario.length_m < 175  # twice round the 28 m x 13 m centre line


def test_unknown_scenario_is_a_clear_error(capsys):
    with pytest.raises(ScenarioError, match="choose one of"):
        build_scenario("moon-base")
    assert {row["name"] for row in list_scenarios()} == set(SCENARIOS)
    assert main(["scenarios", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == list(SCENARIOS) and all(r["length_m"] > 0 for r in rows)


@pytest.mark.slow
def test_paper_command_writes_every_file(tmp_path, capsys):
    out = tmp_path / "paper"
    assert main(["paper", "--out", str(out), "--scans", "60", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    expected = {
        "paper.json",
        "paper.md",
        "fig2_quantizer.png",
        "fig5_bias_vs_distance.png",
        "fig6_7_bias_vs_incidence.png",
        "fig10_line_space.png",
        "fig11_opening_angle_exp1.png",
        "fig12_opening_angle_exp2.png",
        "fig13_opening_angle_exp3.png",
    }
    assert set(summary["files"]) == expected
    assert all((out / f).stat().st_size > 0 for f in expected)
    data = json.loads((out / "paper.json").read_text())
    fig2 = data["fig2"]
    assert len(fig2["true_range_m"]) == len(fig2["mean_error_m"]) == len(fig2["std_m"]) > 20
    names = [e["name"] for e in data["experiments"]]
    assert names == ["exp1", "exp2", "exp3"]
    for e in data["experiments"]:
        assert {"R_m", "step_deg", "positions", "fraction_inside"} <= set(e)
        for p in e["positions"]:
            assert len(p["std_alpha_deg"]) == len(p["predicted_std_alpha_deg"]) == 2
            for m, q in zip(p["std_alpha_deg"], p["predicted_std_alpha_deg"], strict=True):
                if m is None:  # an arm seen (nearly) edge-on near an end of the arc
                    ends = min(p["index"] - 1, len(e["positions"]) - p["index"])
                    assert ends * e["step_deg"] <= 10.0, (e["name"], p["index"])
                    continue
                # eq. 11 predicts the scatter of the arm angles (60 scans: the sd of a std is
                # ~9 %; the quantizer is not white noise, hence the wide band)
                assert 0.5 < m / q < 2.0, (e["name"], p["index"], m, q)
            if p["opening_error_deg"] is not None:
                arms = p["arms"]
                assert p["bound_deg"] == pytest.approx(
                    np.degrees(arms[0]["bound_alpha"] + arms[1]["bound_alpha"])
                )
    exp2 = data["experiments"][1]
    assert len(exp2["positions"]) == 10  # R = 2 m every 10° over 90°, as in the paper
    assert "exp2" in (out / "paper.md").read_text()
    # the printed fractions are paper.json's, and each is the share of positions in the bound
    assert data["scans"] == 60 and data["seed"] == 2003
    assert summary["fraction_inside"] == {
        e["name"]: e["fraction_inside"] for e in data["experiments"]
    }
    markdown = (out / "paper.md").read_text()
    for e in data["experiments"]:
        scored = [p for p in e["positions"] if p["opening_error_deg"] is not None]
        inside = [abs(p["opening_error_deg"]) <= p["bound_deg"] for p in scored]
        assert scored and e["fraction_inside"] == pytest.approx(np.mean(inside))
        # paper.md: one table row per position, "yes"/"no" as in paper.json
        section = markdown.split(f"## {e['name']}:")[1].split("\n## ")[0]
        rows = [r for r in section.splitlines() if r[:2] == "| " and r[2:3].isdigit()]
        assert len(rows) == len(e["positions"])
        verdicts = [r.rstrip(" |").rsplit("| ", 1)[1] for r in rows]
        assert [v for v in verdicts if v in ("yes", "no")] == ["yes" if i else "no" for i in inside]
        assert f"at {e['fraction_inside']:.0%} of the positions" in section
    # the figures: images with something drawn on them
    import matplotlib.image as mpimg

    for name in sorted(f for f in expected if f.endswith(".png")):
        image = mpimg.imread(out / name)
        assert image.ndim == 3 and min(image.shape[:2]) > 100, name
        assert np.unique(image.reshape(-1, image.shape[2]), axis=0).shape[0] > 50, name
        assert np.mean(np.all(image[:, :, :3] > 0.99, axis=2)) < 0.97, name  # not blank


def test_paper_reproduces_fig5_slope_and_the_band_jump():
    from scenarios.paper import fig5_bias_vs_distance, fig6_7_bias_vs_incidence
    from sensors.pls_model import ScannerErrorModel

    rng = np.random.default_rng(5)
    model = ScannerErrorModel(warmup_drift=0.0)
    fig5 = fig5_bias_vs_distance(rng, model, 4000)
    # 73 distances x 4000 draws: the fitted slope's standard error is ~0.003
    assert fig5["fitted_slope"] == pytest.approx(0.03, abs=0.01)
    fig67 = fig6_7_bias_vs_incidence(rng, model, 4000)
    without = np.array(fig67["without_jump_m"])
    np.testing.assert_allclose(without, fig67["predicted_m"], atol=3e-3)  # 2|tan b| cm
    # the Fig. 7 jump near ±50°: k sqrt(cos 50°) x 1 m = 2.4 cm, less the extra error the
    # band start's sqrt(cos beta) scaling adds between 45° and 52° (~0.5 cm)
    assert -0.025 < fig67["band_jump_m"] < -0.015


def test_an_ideal_scanner_measures_the_corner_exactly():
    """No systematic error, no noise, no quantization: every opening error is 0 and every
    predicted std is 0 (eq. 11 with the ranges exact still uses sigma_r, so only the measured
    scatter vanishes)."""
    from scenarios.paper import corner_experiment
    from sensors.pls_model import ScannerErrorModel

    ideal = ScannerErrorModel(warmup_drift=0.0).ideal().noiseless()
    e = corner_experiment("exp2", 2.0, 10.0, np.random.default_rng(0), ideal, n_scans=10)
    for p in e["positions"]:
        if p["opening_error_deg"] is not None:
            assert abs(p["opening_error_deg"]) < 1e-6
            assert all(m < 1e-6 for m in p["std_alpha_deg"])
    assert e["fraction_inside"] == 1.0


def test_stops_paths_and_sharp_turns():
    from features import Pose2
    from scenarios.world import StopsPath

    stops = StopsPath((Pose2(0, 0, 0), Pose2(1, 0, 0.5)), scans_per_stop=3, scan_period=0.04)
    stamps, poses = stops.sample()
    assert len(poses) == 6 and poses[3] == Pose2(1, 0, 0.5)
    np.testing.assert_allclose(np.diff(stamps), 0.04)
    with pytest.raises(ScenarioError, match="at least one"):
        StopsPath(())
    # a turn sharper than 170° is made on the spot: the path reaches the waypoint
    path = WaypointPath([(0, 0), (2, 0), (0, 0.001)])
    assert path.length == pytest.approx(4.0, abs=1e-3)

"""Rerun recordings and figures: read back, verified, matching the summaries."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slam.cli import main
from viz.rerun_log import band_polylines, ellipse_polylines


def read_chunks(path):
    from rerun.chunk import RrdReader

    return RrdReader(str(path)).stream().to_chunks()


def scalars(chunks, entity):
    values, steps = [], []
    for c in chunks:
        if c.entity_path == entity:
            rb = c.to_record_batch()
            values += [v[0] for v in rb.column("Scalars:scalars").to_pylist()]
            steps += rb.column("step").to_pylist()
    order = np.argsort(steps)
    return np.array(steps)[order], np.array(values)[order]


def rows(chunks, entity):
    return sum(c.num_rows for c in chunks if c.entity_path == entity)


def verify(path):
    rerun = Path(sys.executable).with_name("rerun")
    return subprocess.run(
        [str(rerun), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out", str(out), "--steps", "60", "--quiet", "--json"]) == 0
    return out


def test_demo_writes_every_file(demo):
    for name in ("demo.rrd", "summary.json", "report.md", "maps.png", "nees.png"):
        assert (demo / name).stat().st_size > 0, name
    summaries = json.loads((demo / "summary.json").read_text())
    assert [(s["backend"], s["noise"]) for s in summaries] == [
        (backend, noise)
        for backend in ("ekf", "isam2")
        for noise in ("naive", "inflated", "bias-state", "correlated")
    ]
    assert set(summaries[2]["bias"]) == {"k", "w"}
    assert all(s["steps"] == 60 and "nees_pose_mean" in s for s in summaries)
    report = (demo / "report.md").read_text()
    assert "maps.png" in report and "| ekf | inflated |" in report and "| isam2 | naive |" in report
    # the numbers: finite and in their ranges, with a band around 3 for the pose NEES
    for s in summaries:
        for key in ("ate_rmse_m", "final_position_error_m", "nees_pose_mean", "runtime_s"):
            assert np.isfinite(s[key]) and s[key] >= 0, (s["backend"], s["noise"], key)
        assert 0.0 <= s["nees_pose_in_band_fraction"] <= 1.0
        assert 0.0 <= s["association_precision"] <= 1.0 and s["associations"] > 0
        assert s["nees_band"][0] < 3.0 < s["nees_band"][1] and s["landmarks"] > 0
        # an EKF has a NIS; a graph reports none
        assert (s["nis_per_dof_mean"] is None) == (s["backend"] == "isam2")
    for name, b in summaries[2]["bias"].items():  # ekf / bias-state: the states were learnt
        assert np.isfinite(b["estimate"]) and 0 < b["std"] < b["prior_std"], (name, b)
    # the report's table says what summary.json says, row by row
    table = {}
    for row in report.splitlines():
        cells = [c.strip() for c in row.strip("|").split("|")]
        if len(cells) == 9 and cells[0] in ("ekf", "isam2"):
            table[(cells[0], cells[1])] = cells
    assert list(table) == [(s["backend"], s["noise"]) for s in summaries]
    for s in summaries:
        cells = table[(s["backend"], s["noise"])]
        assert float(cells[2]) == pytest.approx(s["final_position_error_m"], abs=5e-4)
        assert float(cells[3]) == pytest.approx(s["ate_rmse_m"], abs=5e-4)
        assert float(cells[4].split()[0]) == pytest.approx(s["nees_pose_mean"], abs=0.05)
        assert int(cells[6]) == s["landmarks"]


def test_demo_figures_are_images_of_the_expected_size(demo):
    import matplotlib.image as mpimg

    from viz.rerun_log import RUN_COLOURS

    maps, nees = mpimg.imread(demo / "maps.png"), mpimg.imread(demo / "nees.png")
    assert maps.shape[:2] == (495, 3080) and nees.shape[:2] == (440, 880)  # 4 maps
    # not blank: many distinct colours were drawn
    assert np.unique(maps.reshape(-1, maps.shape[2]), axis=0).shape[0] > 50
    assert np.unique(nees.reshape(-1, nees.shape[2]), axis=0).shape[0] > 50
    for image in (maps, nees):
        assert np.mean(np.all(image[:, :, :3] > 0.99, axis=2)) < 0.99  # not all white

    def pixels_of(image, run):  # pixels drawn in the run's colour
        colour = np.array(RUN_COLOURS[run]) / 255.0
        return int(np.sum(np.all(np.abs(image[:, :, :3] - colour) < 2 / 255, axis=2)))

    # one map per policy, side by side, each drawn in its own run's colour and no other's
    runs = ("naive", "inflated", "bias-state", "correlated")
    width = maps.shape[1] // 4
    for k, run in enumerate(runs):
        panel = maps[:, k * width : (k + 1) * width]
        assert pixels_of(panel, run) > 200, run
        assert all(pixels_of(panel, other) == 0 for other in runs if other != run), run
    # the NEES figure draws every run
    assert all(pixels_of(nees, run) > 50 for run in runs)


def test_demo_recording_has_the_entities_and_the_summary_numbers(demo):
    assert verify(demo / "demo.rrd").returncode == 0
    chunks = read_chunks(demo / "demo.rrd")
    entities = {c.entity_path for c in chunks}
    assert "/bias-state/bias/k/estimate" in entities and "/bias-state/bias/w/truth" in entities
    for run in ("naive", "inflated", "bias-state"):
        for e in (
            "world/truth/walls",
            "world/scan",
            "world/lines",
            "world/map/lines",
            "world/map/uncertainty",
            "world/robot/pose",
            "world/robot/uncertainty",
            "world/trajectory/estimate",
            "world/trajectory/truth",
            "world/trajectory/odometry",
            "line_space/landmarks",
            "line_space/observations",
            "metrics/nees_pose",
            "metrics/nis_per_dof",
            "metrics/position_error_m",
            "metrics/nees_band/low",
            "metrics/nees_band/high",
        ):
            assert f"/{run}/{e}" in entities, (run, e)
        assert rows(chunks, f"/{run}/world/scan") == 60  # one scan per step
    summaries = {
        s["noise"]: s
        for s in json.loads((demo / "summary.json").read_text())
        if s["backend"] == "ekf"
    }
    for run, s in summaries.items():
        steps, nees = scalars(chunks, f"/{run}/metrics/nees_pose")
        np.testing.assert_array_equal(steps, np.arange(1, 60))  # step 0 is the known start
        assert nees.mean() == pytest.approx(s["nees_pose_mean"], rel=1e-12)
        _, low = scalars(chunks, f"/{run}/metrics/nees_band/low")
        assert low[0] == pytest.approx(s["nees_band"][0])


def test_run_writes_a_recording(tmp_path, capsys):
    rrd = tmp_path / "run.rrd"
    assert (
        main(
            [
                "run",
                "--scenario",
                "corridor",
                "--steps",
                "30",
                "--rrd",
                str(rrd),
                "--view-rate",
                "0",
                "--json",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert verify(rrd).returncode == 0
    chunks = read_chunks(rrd)
    assert rows(chunks, "/inflated/world/scan") == 30
    _, err = scalars(chunks, "/inflated/metrics/position_error_m")
    assert err[-1] == pytest.approx(summary["final_position_error_m"], rel=1e-12)
    # its cost is measured by the benchmark (timing does not belong in tests); here: reported
    assert summary["viz_overhead_fraction"] > 0


def test_ellipses_and_bands_are_drawn_at_two_sigma():
    cov = np.array([[0.04, 0.01], [0.01, 0.09]])
    pts = ellipse_polylines([[1.0, 2.0]], [cov])[0] - [1.0, 2.0]
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", pts, np.linalg.inv(cov), pts), 4.0)
    line, lcov = np.array([0.3, 2.0]), np.array([[1e-4, 2e-5], [2e-5, 4e-4]])
    upper, lower = band_polylines([line], [lcov], [[-1.0, 2.0]], n=4)
    normal = np.array([np.cos(0.3), np.sin(0.3)])
    half = 0.5 * (upper - lower) @ normal
    t = np.linspace(-1.0, 2.0, 4)
    np.testing.assert_allclose(half, 2 * np.sqrt(4e-4 + t**2 * 1e-4 - 2 * t * 2e-5))


def test_lines_are_coloured_by_their_association_class(tmp_path):
    """The colour of every logged segment is the colour of its class in the trace."""
    from rerun.chunk import RrdReader  # noqa: F401  (read_chunks uses it)

    from scenarios.library import build_scenario
    from slam.io.outputs import run_trace
    from slam.line_slam import SlamConfig, build_line_slam
    from slam.pipeline import run
    from slam.sources import SimulatedSource
    from viz.rerun_log import LINE_COLOURS, Recording, blueprint
    from viz.trace import MATCHED, NEW_LANDMARK, TraceObserver

    scenario = build_scenario("corridor")
    source = SimulatedSource(scenario, seed=3, steps=25)
    trace = TraceObserver()
    slam = build_line_slam(SlamConfig(backend="ekf"), source.pose0, source.T_robot_laser)
    result = run(source, slam, trace)
    recording = Recording(rrd_path=tmp_path / "c.rrd", blueprint=blueprint(["inflated"]))
    recording.log_run("inflated", run_trace(trace.data, result))
    recording.close()
    colours = []
    for c in read_chunks(tmp_path / "c.rrd"):
        if c.entity_path == "/inflated/world/lines":
            rb = c.to_record_batch()
            name = next(n for n in rb.schema.names if n.endswith(":colors"))
            colours += [v for step in rb.column(name).to_pylist() for v in step]
    classes = np.concatenate(trace.data["line_classes"])
    packed = [int.from_bytes(bytes([*rgb, 255]), "big") for rgb in LINE_COLOURS[classes]]
    assert colours == packed
    assert set(classes) >= {MATCHED, NEW_LANDMARK}  # matched and new lines both occur
    # every landmark of the map was created by exactly one line drawn as new
    assert np.sum(classes == NEW_LANDMARK) == result.landmarks.shape[0]


def test_a_run_without_landmarks_still_records(tmp_path, capsys):
    rrd = tmp_path / "empty.rrd"
    assert (
        main(
            [
                "run",
                "--scenario",
                "paper-corner",
                "--steps",
                "10",
                "--rrd",
                str(rrd),
                "--view-rate",
                "0",
            ]
        )
        == 0
    )
    assert verify(rrd).returncode == 0
    assert rows(read_chunks(rrd), "/inflated/world/scan") == 10


def test_a_recording_path_that_cannot_be_written_is_a_one_line_error(tmp_path, capsys):
    assert main(["run", "--scenario", "corridor", "--steps", "5", "--rrd", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "is a folder" in err and "Traceback" not in err


def test_the_relations_nees_histogram_is_fractions_per_bin_against_chi2():
    """The relations figure's histogram: the fraction of relations per bin against χ²(3)'s
    probability of that bin. Known answer: values beyond the edges land in the end bins, and
    non-finite ones are left out. On 20,000 draws of χ²(3) (seed 7) every one of 40
    logarithmic bins is within 4.5 binomial sd of its probability (a false alarm in any bin
    has odds below 1e-4), and both sum to 1."""
    from scipy.stats import chi2

    from viz.slam_figures import nees_histogram

    observed, expected = nees_histogram([1e-9, 5.0, 1e9, np.nan, np.inf], [0.1, 1.0, 10.0])
    np.testing.assert_allclose(observed, [1 / 3, 2 / 3])
    np.testing.assert_allclose(expected, [chi2.cdf(1.0, 3), chi2.sf(1.0, 3)])
    draws = np.random.default_rng(7).chisquare(3, 20_000)
    observed, expected = nees_histogram(draws, np.logspace(-3, 3, 41))
    assert observed.sum() == pytest.approx(1.0) and expected.sum() == pytest.approx(1.0)
    sd = np.sqrt(expected * (1 - expected) / draws.size)
    assert np.all(np.abs(observed - expected) <= 4.5 * sd + 1 / draws.size)

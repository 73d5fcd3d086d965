"""The run loop and ``lineslam run`` on simulated scenarios."""

from __future__ import annotations

import io
import json
import sys

import numpy as np
import pytest

from slam.cli import main
from slam.io.outputs import read_tum
from slam.pipeline import ProgressObserver

SUMMARY_KEYS = {
    "scenario",
    "backend",
    "noise",
    "seed",
    "steps",
    "landmarks",
    "association_precision",
    "association_recall",
    "ate_rmse_m",
    "final_position_error_m",
    "final_heading_error_deg",
    "nees_pose_mean",
    "nees_pose_in_band_fraction",
    "nis_per_dof_mean",
    "map_alpha_rmse_deg",
    "map_d_rmse_m",
    "runtime_s",
    "steps_per_s",
}


def test_run_writes_summary_trajectories_and_map(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(
            [
                "run",
                "--scenario",
                "corridor",
                "--steps",
                "60",
                "--seed",
                "2",
                "--out",
                str(out),
                "--json",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert SUMMARY_KEYS <= set(summary)
    assert summary["steps"] == 60 and summary["scenario"] == "corridor"
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["ate_rmse_m"] == summary["ate_rmse_m"]
    t_est, est = read_tum(out / "trajectory.tum")
    t_true, true = read_tum(out / "truth.tum")
    t_odo, _ = read_tum(out / "odometry.tum")
    np.testing.assert_array_equal(t_est, t_true)
    np.testing.assert_array_equal(t_est, t_odo)
    # ATE recomputed from the files matches the summary (TUM keeps 6 decimals)
    ate = np.sqrt(np.mean(np.sum((est[:, :2] - true[:, :2]) ** 2, axis=1)))
    assert ate == pytest.approx(summary["ate_rmse_m"], abs=1e-5)
    landmarks = json.loads((out / "map.json").read_text())["landmarks"]
    assert len(landmarks) == summary["landmarks"] > 3
    assert all(
        np.shape(lm["cov"]) == (2, 2) and lm["extent"][0] < lm["extent"][1] for lm in landmarks
    )


def test_a_run_without_landmarks_reports_undefined_numbers_as_such(capsys):
    """The corner tool never yields a line long enough for a landmark: nothing to associate."""
    assert main(["run", "--scenario", "paper-corner", "--steps", "20"]) == 0
    text = capsys.readouterr().out
    assert "precision n/a" in text and "NIS/dof n/a" in text
    assert main(["run", "--scenario", "paper-corner", "--steps", "20", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["association_precision"] is None and summary["landmarks"] == 0


def test_bad_run_arguments_are_one_line_errors(capsys):
    assert main(["run", "--scenario", "moon-base"]) == 1
    err = capsys.readouterr().err
    assert "unknown scenario" in err and err.count("\n") == 1
    # a malformed argument is argparse's: one line and exit code 2
    for argv, message in (
        (["run", "--steps", "1"], "--steps: must be at least 2, got 1"),
        (["run", "--seed", "-1"], "--seed: must be at least 0, got -1"),
        (["run", "--backend", "kalman"], "--backend: invalid choice"),
        (["demo", "--backends", "foo"], "--backends: unknown: foo"),
        (["compare", "--noise", "naive,inflated,naive"], "--noise: given more than once: naive"),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and "Traceback" not in err, (argv, err)


@pytest.mark.slow
def test_corridor_loop_targets_and_naive_vs_inflated(capsys):
    """The run targets on the default scenario: after two laps the inflated filter is within
    0.3 m of the truth with >= 99 % correct associations; and it is far more consistent than
    the naive one, which ignores the scanner's systematic errors (NEES reported honestly)."""
    results = {}
    for noise in ("inflated", "naive"):
        assert main(["run", "--noise", noise, "--seed", "0", "--json"]) == 0
        results[noise] = json.loads(capsys.readouterr().out)
    inflated, naive = results["inflated"], results["naive"]
    assert inflated["final_position_error_m"] <= 0.3
    assert inflated["association_precision"] >= 0.99
    assert inflated["ate_rmse_m"] < 0.1 * inflated["odometry_ate_rmse_m"]
    assert naive["nees_pose_mean"] > 5 * inflated["nees_pose_mean"]


def test_correlated_policies_map_and_a_consider_graph_is_a_one_line_error(capsys):
    """Both correlated policies map the office's first steps with the EKF (the recorded
    association precision >= 99 %: the same walls as the inflated filter), and the graph back
    ends refuse the consider treatment with one line and exit code 1, before any work."""
    for noise in ("correlated", "correlated-consider"):
        argv = ["run", "--scenario", "office", "--steps", "150", "--noise", noise, "--json"]
        assert main(argv) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["noise"] == noise and summary["association_precision"] >= 0.99
    assert main(["run", "--backend", "isam2", "--noise", "correlated-consider"]) == 1
    err = capsys.readouterr().err
    assert "consider" in err and err.count("\n") == 1
    assert main(["compare", "--backends", "batch", "--noise", "correlated-consider"]) == 1
    err = capsys.readouterr().err
    assert "consider" in err and err.count("\n") == 1


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_progress_bar_draws_only_on_a_terminal(monkeypatch):
    """A run's bar draws on a terminal; into a log or a pipe (stderr not a terminal) it writes
    nothing, and ``quiet`` silences it everywhere."""
    for stream, quiet, drawn in (
        (_Terminal(), False, True),
        (io.StringIO(), False, False),
        (_Terminal(), True, False),
    ):
        monkeypatch.setattr(sys, "stderr", stream)
        bar = ProgressObserver(5, "run", quiet=quiet)
        for k in range(5):
            bar.on_step(k, None, None, None)
        bar.finish(None)
        assert bool(stream.getvalue()) is drawn

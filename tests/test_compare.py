"""Monte Carlo comparison: engines give identical numbers, aggregates, failures, outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slam.cli import main
from slam.jobs.compare import RunTask, aggregate, run_sweep, verdict

PAIRS = (("ekf", "naive"), ("ekf", "inflated"))
TIMING = {"runtime_s", "steps_per_s"}


def numbers(results):
    """The results without wall-clock timings (which no two runs share)."""
    out = []
    for r in results:
        pairs = {}
        for key, p in r["pairs"].items():
            p = dict(p)
            if "summary" in p:
                p["summary"] = {k: v for k, v in p["summary"].items() if k not in TIMING}
            pairs[key] = p
        out.append(dict(r, pairs=pairs))
    return out


@pytest.fixture(scope="module")
def in_process():
    tasks = [RunTask("corridor", 10 + i, PAIRS, steps=40) for i in range(3)]
    return tasks, run_sweep(tasks)


@pytest.mark.slow
def test_the_same_seeds_give_identical_numbers_on_every_engine(in_process):
    from concurrent.futures import ProcessPoolExecutor

    tasks, reference = in_process
    with ProcessPoolExecutor(max_workers=2) as pool:
        pooled = run_sweep(tasks, pool)
    assert numbers(pooled) == numbers(reference)
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        with distributed.Client(cluster) as client:
            on_dask = run_sweep(tasks, client.get_executor(pure=False))
    assert numbers(on_dask) == numbers(reference)
    # and different seeds give different runs (each run draws its own scanner)
    assert reference[0]["scanner"] != reference[1]["scanner"]


def test_aggregate_band_and_statistics(in_process):
    _, results = in_process
    summary = aggregate(results, PAIRS)
    assert summary["runs"] == 3
    from scipy.stats import chi2

    expected = chi2.ppf([0.025, 0.975], 9) / 3  # 3 runs: N ANEES ~ chi2(3 N)
    for pair in summary["pairs"]:
        np.testing.assert_allclose(pair["band"], expected)
        nees = np.array([r["pairs"][f"ekf/{pair['noise']}"]["nees_pose"][1:] for r in results])
        assert pair["anees_pose"][0] is None  # step 0 is the known start
        np.testing.assert_allclose(pair["anees_pose"][1:], nees.mean(axis=0))
        ate = [r["pairs"][f"ekf/{pair['noise']}"]["summary"]["ate_rmse_m"] for r in results]
        assert pair["ate_rmse_m_mean"] == pytest.approx(np.mean(ate))
        assert pair["ate_rmse_m_p90"] == pytest.approx(np.percentile(ate, 90))
        assert pair["failures"] == [] and pair["runs_ok"] == 3


def test_a_failed_run_is_counted_not_dropped(in_process):
    _, results = in_process
    broken = [dict(r, pairs=dict(r["pairs"])) for r in results]
    broken[1]["pairs"]["ekf/naive"] = {"ok": False, "error": "FilterError: diverged"}
    summary = aggregate(broken, PAIRS)
    naive = summary["pairs"][0]
    assert naive["runs_ok"] == 2 and naive["failures"] == [
        {"seed": 11, "error": "FilterError: diverged"}
    ]


def test_verdicts():
    assert verdict(3.0, (2.0, 4.0)) == "consistent"
    assert verdict(9.0, (2.0, 4.0)) == "optimistic"
    assert verdict(1.0, (2.0, 4.0)) == "conservative"


def test_a_worker_lost_mid_sweep_is_retried():
    """An executor whose first submission dies (as a killed worker would) still completes."""
    from concurrent.futures import Future

    class Flaky:
        def __init__(self):
            self.calls = 0

        def submit(self, fn, task):
            self.calls += 1
            future = Future()
            if self.calls == 1:
                future.set_exception(RuntimeError("worker lost"))
            else:
                future.set_result({"seed": task.seed, "pairs": {}})
            return future

    tasks = [RunTask("corridor", s, (), steps=2) for s in (1, 2)]
    executor = Flaky()
    out = run_sweep(tasks, executor)
    assert [r["seed"] for r in out] == [1, 2] and executor.calls == 3


def test_compare_command_writes_its_files(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert (
        main(
            [
                "compare",
                "--scenario",
                "corridor",
                "--runs",
                "2",
                "--steps",
                "30",
                "--workers",
                "1",
                "--out",
                str(out),
                "--json",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    keys = {
        "backend",
        "noise",
        "anees_pose_mean",
        "in_band_fraction",
        "first_exceed_step",
        "nis_per_dof_mean",
        "ate_rmse_m_mean",
        "ate_rmse_m_p90",
        "failures",
        "anees_pose",
    }
    assert summary["runs"] == 2 and len(summary["band"]) == 2
    assert all(keys <= set(p) for p in summary["pairs"])
    for name in ("summary.json", "report.md", "anees.png", "ate.png"):
        assert (out / name).stat().st_size > 0
    assert "verdict" in (out / "report.md").read_text().lower()
    # summary.json is what was printed; the numbers are finite and agree with each other
    assert json.loads((out / "summary.json").read_text()) == summary
    from scipy.stats import chi2

    np.testing.assert_allclose(summary["band"], chi2.ppf([0.025, 0.975], 6) / 2)  # 2 runs
    assert [(p["backend"], p["noise"]) for p in summary["pairs"]] == [
        ("ekf", "naive"),
        ("ekf", "inflated"),
        ("ekf", "bias-state"),
        ("ekf", "correlated"),
    ]
    for p in summary["pairs"]:
        assert p["runs_ok"] == 2 and p["failures"] == [] and p["band"] == summary["band"]
        anees = p["anees_pose"]
        assert len(anees) == 30 and anees[0] is None  # step 0 is the known start
        assert np.all(np.isfinite(anees[1:])) and min(anees[1:]) > 0
        assert p["anees_pose_mean"] == pytest.approx(np.mean(anees[1:]))
        assert p["verdict"] == verdict(p["anees_pose_mean"], p["band"])
        assert len(p["ate_rmse_m"]) == 2 and np.all(np.isfinite(p["ate_rmse_m"]))
        assert p["ate_rmse_m_mean"] == pytest.approx(np.mean(p["ate_rmse_m"]))
        assert 0.0 <= p["in_band_fraction"] <= 1.0 and np.isfinite(p["nis_per_dof_mean"])
    # the report's table says what summary.json says
    report = (out / "report.md").read_text()
    for p in summary["pairs"]:
        row = next(r for r in report.splitlines() if r.startswith(f"| ekf | {p['noise']} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert float(cells[2].split()[0]) == pytest.approx(p["anees_pose_mean"], abs=5e-3)
        assert float(cells[6].split("/")[0]) == pytest.approx(p["ate_rmse_m_mean"], abs=5e-4)
        assert cells[-1] == p["verdict"]
    # the figures: images of the drawn runs, not blank
    import matplotlib.image as mpimg

    for name in ("anees.png", "ate.png"):
        image = mpimg.imread(out / name)
        assert image.ndim == 3 and image.shape[1] > image.shape[0], name  # landscape
        assert np.unique(image.reshape(-1, image.shape[2]), axis=0).shape[0] > 50, name
        assert np.mean(np.all(image[:, :, :3] > 0.99, axis=2)) < 0.99, name
    # a malformed argument is argparse's one-line error (exit code 2)
    assert main(["compare", "--noise", "optimistic", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--noise: unknown: optimistic" in err and err.count("\n") == 1
    # an error the library raises (an unknown scenario) is exit code 1
    assert main(["compare", "--scenario", "moon-base", "--out", str(out)]) == 1
    assert "unknown scenario" in capsys.readouterr().err


def test_a_diverged_run_is_a_failure():
    """A run whose ATE is 41 m where its odometry's is 0.9 m diverged; one 2 % off its
    odometry's did not."""
    from slam.evaluation.metrics import divergence

    assert "diverged" in divergence({"ate_rmse_m": 41.0, "odometry_ate_rmse_m": 0.9})
    assert "diverged" in divergence({"ate_rmse_m": float("nan"), "odometry_ate_rmse_m": 0.9})
    assert divergence({"ate_rmse_m": 0.92, "odometry_ate_rmse_m": 0.9}) is None
    assert divergence({"ate_rmse_m": 0.5, "odometry_ate_rmse_m": 0.02}) is None  # 10 cm floor
    assert divergence({"odometry_ate_rmse_m": 0.9}) is None  # no truth: nothing to say


def test_the_scanner_kinds_share_the_draw_and_drop_what_they_say():
    from features import LineslamError
    from sensors.pls_model import SCANNER_KINDS
    from slam.jobs.compare import simulated_scanner

    drawn, ideal, white = (simulated_scanner(kind, 7) for kind in SCANNER_KINDS)
    assert drawn.r_b != 0.0 and drawn.k > 0.0 and drawn.w > 0.0 and drawn.warmup_drift > 0.0
    for clean in (ideal, white):  # no systematic error, the same noise and band width
        assert (clean.r_b, clean.k, clean.w, clean.warmup_drift) == (0.0, 0.0, 0.0, 0.0)
        assert (clean.sigma_n, clean.band_width) == (drawn.sigma_n, drawn.band_width)
    assert ideal.q_r == drawn.q_r == 0.05 and white.q_r == 0.0
    with pytest.raises(LineslamError, match="unknown scanner 'perfect'"):
        simulated_scanner("perfect", 7)


def test_a_white_scanner_reports_the_true_range_plus_white_noise_of_sigma_n():
    """What ``--scanner white`` promises the naive policy: range errors N(0, sigma_n^2),
    independent of the range and the incidence. Over 40 scans of a corridor (about 10,000
    beams) the sample variance lies inside its chi-square 99.9 % interval, the mean within
    3.3 standard errors of 0, and the error is uncorrelated with the range (|r| < 0.05)."""
    from scipy.stats import chi2

    from scenarios.library import build_scenario
    from sensors.simulated_pls import SimulatedPLS
    from slam.jobs.compare import simulated_scanner

    scenario = build_scenario("corridor")
    scanner = simulated_scanner("white", 3)
    pls = SimulatedPLS(scanner)
    walls = np.asarray(scenario.world.walls, dtype=float)
    _, poses = scenario.timeline()
    rng = np.random.default_rng(11)
    errors, ranges = [], []
    for pose in poses[:400:10]:
        sim = pls.measure(walls, pose.compose(scenario.T_robot_laser), rng)
        hit = np.isfinite(sim.true_ranges) & np.isfinite(sim.scan.ranges)
        errors.append(sim.scan.ranges[hit] - sim.true_ranges[hit])
        ranges.append(sim.true_ranges[hit])
    e, r = np.concatenate(errors), np.concatenate(ranges)
    n = e.size
    assert n > 5000
    low, high = chi2.ppf([0.0005, 0.9995], n - 1) / (n - 1)
    assert low < np.var(e, ddof=1) / scanner.sigma_n**2 < high
    assert abs(np.mean(e)) < 3.3 * scanner.sigma_n / np.sqrt(n)
    assert abs(np.corrcoef(e, r)[0, 1]) < 0.05


def test_compare_names_its_scanner_in_its_files(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["compare", "--scenario", "corridor", "--runs", "2", "--steps", "20"]
    argv += ["--noise", "naive", "--scanner", "white", "--workers", "1", "--out", str(out)]
    assert main(argv) == 0
    assert "runs of corridor, white scanner in" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scanner"] == "white"
    assert "a scanner of white range noise alone" in (out / "report.md").read_text()
    # an unknown kind: a one-line error and a non-zero exit, before any work
    assert main(["compare", "--scanner", "perfect", "--out", str(tmp_path / "no")]) == 2
    assert "invalid choice: 'perfect'" in capsys.readouterr().err
    assert not (tmp_path / "no").exists()


def test_a_scheduler_address_dask_cannot_read_is_one_line(capsys):
    pytest.importorskip("dask.distributed")
    from slam.cli import main

    argv = ["compare", "--scenario", "corridor", "--runs", "2", "--steps", "10"]
    assert main([*argv, "--backends", "ekf", "--noise", "naive", "--scheduler", "garbage"]) == 1
    err = capsys.readouterr().err
    assert "cannot reach the Dask scheduler" in err and err.count("\n") == 1


def test_a_ctrl_c_ends_a_sweep_with_the_runs_finished_by_then(tmp_path, capsys, monkeypatch):
    """A Ctrl-C during the third of four runs: compare writes the two finished runs' summary,
    report and figures, says so in one line and exits 130; before any run finished it writes
    nothing and says it was interrupted."""
    import slam.jobs.compare

    real, calls = slam.jobs.compare.run_task, []

    def interrupted_at_third(task):
        calls.append(task.seed)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(slam.jobs.compare, "run_task", interrupted_at_third)
    out = tmp_path / "cmp"
    argv = ["compare", "--scenario", "corridor", "--runs", "4", "--steps", "12", "--workers"]
    argv += ["1", "--noise", "inflated", "--out", str(out), "--quiet"]
    assert main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["lineslam compare: interrupted after 2 runs; written"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 2 and summary["interrupted"] is True
    assert summary["pairs"][0]["runs_ok"] == 2 and (out / "report.md").is_file()
    calls.clear()
    calls.extend([0, 0])  # the next run is the third: interrupted before any finished
    empty = tmp_path / "none"
    assert main([*argv[:-3], "--out", str(empty), "--quiet"]) == 130
    assert capsys.readouterr().err.strip() == "lineslam compare: interrupted"
    assert not (empty / "summary.json").exists()


def test_an_interrupted_sweep_on_an_executor_cancels_the_runs_not_finished():
    """On an executor the interrupt arrives as a run's result; the runs not finished are
    cancelled, the finished ones returned in seed order; without ``interruptible`` the
    interrupt goes on."""
    from concurrent.futures import Future

    class Stopped:
        def __init__(self):
            self.futures = []

        def submit(self, fn, task):
            future = Future()
            if task.seed <= 2:
                future.set_result({"seed": task.seed, "pairs": {}})
            elif task.seed == 3:
                future.set_exception(KeyboardInterrupt())
            self.futures.append(future)  # seed 4 never finishes
            return future

    tasks = [RunTask("corridor", s, (), steps=2) for s in (1, 2, 3, 4)]
    executor = Stopped()
    out = run_sweep(tasks, executor, interruptible=True)
    seeds = [r["seed"] for r in out]
    assert seeds == sorted(seeds) and set(seeds) <= {1, 2}
    assert executor.futures[3].cancelled()
    with pytest.raises(KeyboardInterrupt):
        run_sweep(tasks, Stopped())

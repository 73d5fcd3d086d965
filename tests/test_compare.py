"""Monte Carlo comparison: engines give identical numbers, aggregates, failures, outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slam.cli import main
from slam.sweep import RunTask, aggregate, run_sweep, verdict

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
    assert main(["compare", "--noise", "optimistic", "--out", str(out)]) == 1

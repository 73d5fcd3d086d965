"""The main job, ``lineslam demo``: the noise policies side by side on the default scenario.

The same simulated data (scenario, seed) is run through each back end asked for (the EKF and
iSAM2 by default) with each noise policy (naive, inflated, bias-state and correlated by
default); the demo
writes ``demo.rrd`` (the first back end's runs, one prefix per policy, one blueprint),
``summary.json`` (one object per run, the keys of ``lineslam run``), ``report.md`` with the
table, and PNG figures (maps with 2σ bands and trajectories, NEES over time with the χ² band).
The rows are independent and run on a pool of local processes (``--workers``), the longest
first; each row's runtime is its own run's.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from features.noise import COMPARED_POLICIES
from scenarios.library import DEFAULT_SCENARIO, build_scenario
from slam.config import SlamConfig
from slam.evaluation.metrics import summarize
from slam.io.outputs import run_trace, write_json
from slam.io.report import demo_report, demo_table
from slam.jobs.compare import local_cores
from slam.line_slam import build_line_slam
from slam.pipeline import Observers, ProgressObserver, run
from slam.sources import SimulatedSource
from viz.trace import TraceObserver

POLICIES = COMPARED_POLICIES


def demo_row(scenario_name, seed, steps, backend_name, noise, base, version, trace, quiet=True):
    """One row of the demo: ``noise`` with ``backend_name`` on the scenario's seeded data, the
    other settings those of ``base``; returns (summary, the run's trace for the recording and
    figures, or None without ``trace``). Picklable arguments and result: a row may run in a
    worker process."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):  # the rows are the parallel work
        return _demo_row(
            scenario_name, seed, steps, backend_name, noise, base, version, trace, quiet
        )


def _demo_row(scenario_name, seed, steps, backend_name, noise, base, version, trace, quiet):
    scenario = build_scenario(scenario_name)
    # load the compiled kernels before anything is timed
    warm = SimulatedSource(scenario, seed=seed, steps=3)
    run(warm, build_line_slam(SlamConfig(noise=noise), warm.pose0, warm.T_robot_laser))
    source = SimulatedSource(scenario, seed=seed, steps=steps)
    config = replace(base, backend=backend_name, noise=noise)
    slam = build_line_slam(config, source.pose0, source.T_robot_laser)
    observer = TraceObserver() if trace else None
    progress = ProgressObserver(len(source), f"{backend_name}/{noise}", quiet)
    result = run(source, slam, Observers(observer, progress) if trace else progress)
    meta = {"scenario": scenario.name, **slam.config.summary(), "seed": seed}
    meta["version"] = version
    summary = summarize(result, meta, source.true_lines, source.true_walls)
    summary["trace_s"] = observer.seconds if trace else 0.0
    return summary, (run_trace(observer.data, result) if trace else None)


def run_rows(scenario_name, seed, steps, backends, policies, quiet, version, base, workers):
    """Every back end x policy row (:func:`demo_row`; the first back end's with their traces),
    on ``workers`` processes (1: in this one), the rows expected to take longest started
    first; returns {(backend, policy): (summary, trace)} in the table's order."""
    rows = [(b, n) for b in backends for n in policies]
    if workers <= 1 or len(rows) == 1:
        return {
            (b, n): demo_row(
                scenario_name, seed, steps, b, n, base, version, b == backends[0], quiet
            )
            for b, n in rows
        }
    from concurrent.futures import ProcessPoolExecutor

    # a smoother costs more than a filter, and the correlated and bias-state policies add states
    cost = {"correlated": 3, "correlated-consider": 3, "bias-state": 2}
    order = sorted(rows, key=lambda r: -((r[0] not in ("ekf", "ekf-fej")) * 10 + cost.get(r[1], 1)))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {
            r: pool.submit(
                demo_row, scenario_name, seed, steps, r[0], r[1], base, version, r[0] == backends[0]
            )
            for r in order
        }
        out = {}
        for r in rows:
            out[r] = futures[r].result()
            if not quiet:
                print(f"{r[0]}/{r[1]}: {out[r][0]['runtime_s']:.1f} s", flush=True)
    return out


def log_recording(path, scenario, runs: dict) -> float:
    """Write the runs into one .rrd with the demo blueprint; returns the seconds it took."""
    from viz.rerun_log import Recording, blueprint

    start = time.perf_counter()
    recording = Recording(rrd_path=path, blueprint=blueprint(list(runs), bias="bias-state" in runs))
    for noise, (_, trace) in runs.items():
        recording.log_walls(noise, scenario.world.walls)
        recording.log_run(noise, trace)
    recording.close()
    return time.perf_counter() - start


def run_demo(
    out_dir: Path,
    seed: int = 0,
    steps: int | None = None,
    quiet: bool = False,
    version: str = "",
    backends=("ekf", "isam2"),
    policies=POLICIES,
    ekf_engine: str = "sparse",
    base: SlamConfig | None = None,
    workers: int | None = None,
) -> dict:
    """Run the demo and write every file; returns a summary for the CLI. The recording and the
    figures show the runs of the first back end (the EKF by default); the others add rows to
    the table and summary.json. ``base`` is the configuration of every run (its back end and
    noise policy replaced by each row's), with the EKF engine ``ekf_engine``; the rows run on
    ``workers`` processes (:func:`run_rows`; None: the machine's cores)."""
    base = SlamConfig() if base is None else base
    base = replace(base, ekf=replace(base.ekf, engine=ekf_engine))
    from viz.slam_figures import write_demo_figures

    if workers is None:
        workers = local_cores()
    rows = run_rows(
        DEFAULT_SCENARIO, seed, steps, backends, policies, quiet, version, base, workers
    )
    scenario = build_scenario(DEFAULT_SCENARIO)
    runs = {n: rows[(backends[0], n)] for n in policies}
    others = [rows[(b, n)][0] for b in backends[1:] for n in policies]
    log_s = log_recording(out_dir / "demo.rrd", scenario, runs)
    run_s = sum(s["runtime_s"] - s["trace_s"] for s, _ in runs.values())
    trace_s = sum(s["trace_s"] for s, _ in runs.values())
    overhead = (log_s + trace_s) / run_s
    summaries = [s for s, _ in runs.values()]
    for s in summaries:
        s["viz_overhead_fraction"] = overhead
    summaries += others
    write_json(out_dir / "summary.json", summaries)
    figures = write_demo_figures(
        scenario.world.walls, {k: t for k, (_, t) in runs.items()}, out_dir
    )
    (out_dir / "report.md").write_text(demo_report(summaries, overhead))
    files = ["demo.rrd", "summary.json", "report.md"] + [p.name for p in figures]
    return {
        "out": str(out_dir),
        "files": files,
        "runs": summaries,
        "viz_overhead_fraction": overhead,
        "table": demo_table(summaries),
        "nees_check": {k: float(np.nanmean(t["nees_pose"])) for k, (_, t) in runs.items()},
    }

"""The main job, ``lineslam demo``: the noise policies side by side on the default scenario.

The same simulated data (scenario, seed) is run through each back end asked for (the EKF and
iSAM2 by default) with each noise policy (naive, inflated, bias-state and correlated by
default); the demo
writes ``demo.rrd`` (the first back end's runs, one prefix per policy, one blueprint),
``summary.json`` (one object per run, the keys of ``lineslam run``), ``report.md`` with the
table, and PNG figures (maps with 2σ bands and trajectories, NEES over time with the χ² band).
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
from slam.line_slam import build_line_slam
from slam.pipeline import Observers, ProgressObserver, run
from slam.sources import SimulatedSource
from viz.trace import TraceObserver

POLICIES = COMPARED_POLICIES


def run_policies(
    scenario_name: str,
    seed: int,
    steps: int | None,
    policies,
    quiet: bool,
    version: str,
    backend_name: str = "ekf",
    base: SlamConfig | None = None,
):
    """Run every policy on the same data with one back end, the other settings those of
    ``base`` (the default configuration); returns {policy: (summary, trace)}."""
    base = SlamConfig() if base is None else base
    scenario = build_scenario(scenario_name)
    # load the compiled kernels before anything is timed
    warm = SimulatedSource(scenario, seed=seed, steps=3)
    run(warm, build_line_slam(SlamConfig(noise=policies[0]), warm.pose0, warm.T_robot_laser))
    out = {}
    for noise in policies:
        source = SimulatedSource(scenario, seed=seed, steps=steps)
        config = replace(base, backend=backend_name, noise=noise)
        slam = build_line_slam(config, source.pose0, source.T_robot_laser)
        trace = TraceObserver()
        progress = ProgressObserver(len(source), f"{backend_name}/{noise}", quiet)
        result = run(source, slam, Observers(trace, progress))
        meta = {"scenario": scenario.name, **slam.config.summary(), "seed": seed}
        meta["version"] = version
        summary = summarize(result, meta, source.true_lines, source.true_walls)
        summary["trace_s"] = trace.seconds
        out[noise] = (summary, run_trace(trace.data, result))
    return scenario, out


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
) -> dict:
    """Run the demo and write every file; returns a summary for the CLI. The recording and the
    figures show the runs of the first back end (the EKF by default); the others add rows to
    the table and summary.json. ``base`` is the configuration of every run (its back end and
    noise policy replaced by each row's), with the EKF engine ``ekf_engine``."""
    base = SlamConfig() if base is None else base
    base = replace(base, ekf=replace(base.ekf, engine=ekf_engine))
    from viz.slam_figures import write_demo_figures

    shown, *rest = backends
    scenario, runs = run_policies(
        DEFAULT_SCENARIO, seed, steps, policies, quiet, version, shown, base
    )
    others = []
    for name in rest:
        _, extra = run_policies(DEFAULT_SCENARIO, seed, steps, policies, quiet, version, name, base)
        others += [s for s, _ in extra.values()]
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

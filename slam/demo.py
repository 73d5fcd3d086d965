"""The main job, ``lineslam demo``: naive vs inflated EKF-SLAM on the default scenario.

The same simulated data (scenario, seed) is run through the EKF with the ``naive`` and the
``inflated`` noise policy; the demo prints a table, and writes ``demo.rrd`` (both runs under
``naive/`` and ``inflated/`` with one blueprint), ``summary.json`` (one object per run, the keys
of ``lineslam run``), ``report.md`` and PNG figures (maps with 2σ bands and trajectories, NEES
over time with the χ² band).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from scenarios.library import DEFAULT_SCENARIO, build_scenario
from slam.run import (
    EKFBackend,
    Observers,
    ProgressObserver,
    SimulatedSource,
    TraceObserver,
    default_extraction,
    finish_backend,
    make_backend,
    run_slam,
    summarize,
)

POLICIES = ("naive", "inflated", "bias-state")


def run_policies(
    scenario_name: str,
    seed: int,
    steps: int | None,
    policies,
    quiet: bool,
    version: str,
    backend_name: str = "ekf",
):
    """Run every policy on the same data with one back end; returns {policy: (summary, trace)}."""
    scenario = build_scenario(scenario_name)
    # load the compiled kernels before anything is timed
    warm = SimulatedSource(scenario, seed=seed, steps=3)
    run_slam(
        warm,
        EKFBackend(warm.poses[0].as_array(), scenario.T_robot_laser),
        default_extraction(policies[0]),
    )
    out = {}
    for noise in policies:
        source = SimulatedSource(scenario, seed=seed, steps=steps)
        extraction = default_extraction(noise)
        backend = make_backend(
            backend_name, source.poses[0].as_array(), scenario.T_robot_laser, extraction
        )
        trace = TraceObserver()
        progress = ProgressObserver(len(source), f"{backend_name}/{noise}", quiet)
        result = run_slam(source, backend, extraction, Observers(trace, progress))
        result = finish_backend(result, backend, backend_name)
        meta = {
            "scenario": scenario.name,
            "backend": backend_name,
            "noise": noise,
            "association": "jcbb",
            "update": "stacked",
            "seed": seed,
            "version": version,
        }
        summary = summarize(result, meta, source.true_lines)
        summary["trace_s"] = trace.seconds
        out[noise] = (summary, trace.trace(result))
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


def table(summaries: list[dict]) -> str:
    def f(v, spec, scale=1.0):
        return "n/a" if v is None else format(v * scale, spec)

    head = (
        "| back end | noise | final pos. err [m] | ATE [m] | NEES mean (band) | in band |"
        " landmarks | assoc. precision | runtime [s] |\n|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = "".join(
        f"| {s['backend']} | {s['noise']} | {f(s.get('final_position_error_m'), '.3f')} | "
        f"{f(s.get('ate_rmse_m'), '.3f')} | {f(s.get('nees_pose_mean'), '.1f')} "
        f"({s['nees_band'][0]:.2f}–{s['nees_band'][1]:.2f}) | "
        f"{f(s.get('nees_pose_in_band_fraction'), '.0f', 100)} % | {s['landmarks']} | "
        f"{f(s.get('association_precision'), '.1f', 100)} % | {s['runtime_s']:.1f} |\n"
        for s in summaries
    )
    return head + rows


def report(summaries: list[dict], overhead: float) -> str:
    by = {s["noise"]: s for s in summaries if s["backend"] == "ekf"}
    naive, inflated, bias = by.get("naive"), by.get("inflated"), by.get("bias-state")
    lines = [
        "# lineslam demo",
        "",
        f"Scenario `{summaries[0]['scenario']}`, seed {summaries[0]['seed']}, "
        f"{summaries[0]['steps']} steps; the same simulated data (a PLS with systematic range "
        "errors) run through the EKF with each noise policy.",
        "",
        table(summaries),
        "![maps](maps.png)",
        "",
        "![NEES](nees.png)",
        "",
        "## Reading",
        "",
    ]
    if naive and inflated and naive.get("nees_pose_mean") is not None:
        lines.append(
            f"The naive filter (line covariance from eq. 11 only) is over-confident: its pose "
            f"NEES averages {naive['nees_pose_mean']:.0f} against 3 for a consistent filter, and "
            f"only {naive['nees_pose_in_band_fraction']:.0%} of its steps lie in the 95 % band. "
            f"Inflating every line's covariance by its systematic bound brings the mean NEES to "
            f"{inflated['nees_pose_mean']:.1f} with {inflated['nees_pose_in_band_fraction']:.0%} "
            f"of the steps in the band. The tight naive gate also fails to recognise walls seen "
            f"again: it builds {naive['landmarks']} landmarks where the inflated filter needs "
            f"{inflated['landmarks']}. Final position errors: naive "
            f"{naive['final_position_error_m']:.3f} m, inflated "
            f"{inflated['final_position_error_m']:.3f} m (ATE {naive['ate_rmse_m']:.3f} vs "
            f"{inflated['ate_rmse_m']:.3f} m)."
        )
    if bias and bias.get("nees_pose_mean") is not None and bias.get("bias"):
        k, w = bias["bias"]["k"], bias["bias"]["w"]
        lines += [
            "",
            f"The bias-state filter estimates the scanner's range slope and incidence "
            f"coefficient as states instead of inflating for them (k = {k['estimate']:.4f} ± "
            f"{k['std']:.4f}, w = {100 * w['estimate']:.2f} ± {100 * w['std']:.2f} cm): mean NEES "
            f"{bias['nees_pose_mean']:.1f} with {bias['nees_pose_in_band_fraction']:.0%} of the "
            f"steps in the band, ATE {bias['ate_rmse_m']:.3f} m, {bias['landmarks']} landmarks.",
        ]
    lines += [
        "",
        f"Logging the recording took {overhead:.0%} of the runs' time. Open it with "
        "`rerun demo.rrd`.",
        "",
    ]
    return "\n".join(lines)


def run_demo(
    out_dir: Path,
    seed: int = 0,
    steps: int | None = None,
    quiet: bool = False,
    version: str = "",
    backends=("ekf", "isam2"),
    policies=POLICIES,
) -> dict:
    """Run the demo and write every file; returns a summary for the CLI. The recording and the
    figures show the EKF runs; the other back ends add rows to the table and summary.json."""
    from viz.slam_figures import write_demo_figures

    scenario, runs = run_policies(DEFAULT_SCENARIO, seed, steps, policies, quiet, version)
    others = []
    for name in backends:
        if name != "ekf":
            _, extra = run_policies(DEFAULT_SCENARIO, seed, steps, policies, quiet, version, name)
            others += [s for s, _ in extra.values()]
    log_s = log_recording(out_dir / "demo.rrd", scenario, runs)
    run_s = sum(s["runtime_s"] - s["trace_s"] for s, _ in runs.values())
    trace_s = sum(s["trace_s"] for s, _ in runs.values())
    overhead = (log_s + trace_s) / run_s
    summaries = [s for s, _ in runs.values()]
    for s in summaries:
        s["viz_overhead_fraction"] = overhead
    summaries += others
    (out_dir / "summary.json").write_text(json.dumps(summaries, indent=2) + "\n")
    figures = write_demo_figures(
        scenario.world.walls, {k: t for k, (_, t) in runs.items()}, out_dir
    )
    (out_dir / "report.md").write_text(report(summaries, overhead))
    files = ["demo.rrd", "summary.json", "report.md"] + [p.name for p in figures]
    return {
        "out": str(out_dir),
        "files": files,
        "runs": summaries,
        "viz_overhead_fraction": overhead,
        "table": table(summaries),
        "nees_check": {k: float(np.nanmean(t["nees_pose"])) for k, (_, t) in runs.items()},
    }

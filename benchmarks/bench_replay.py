"""Benchmark of replaying real logs: the three "corrected" logs fr079, aces and
infinite-corridor with synthetic odometry (the replay's default noise model, seed 0), through
the EKF and iSAM2 under the naive and inflated policies. Reported per run: ATE against the
logged (GMapping) reference, odometry's ATE, landmarks, run time and the real-time factor (the
log's duration over the run time); the EKF/inflated replay of fr079 is repeated three times
and its median real-time factor is the headline figure (target >= 10x). Writes the
``slam.replay`` section of ``benchmarks/results.json``. Skips when ../shared/datasets is absent."""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from bench_features import RESULTS, write_section

CARMEN = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "carmen"
LOGS = ("fr079", "aces", "infinite-corridor")


#: a replay that takes longer than this is stopped and reported as such (seconds)
TIME_LIMIT = 900.0


def run_cli(argv: list[str], time_limit: float) -> dict:
    """Run a lineslam command (``--json``) in its own process from the project root; its JSON
    summary, or ``{"error": [last stderr line]}``, or ``{"timed_out_after_s": ...}``."""
    try:
        run = subprocess.run(
            argv,
            capture_output=True,
            text=True,
            timeout=time_limit,
            env=os.environ,
            cwd=Path(__file__).resolve().parents[1],
        )
    except subprocess.TimeoutExpired:
        return {"timed_out_after_s": time_limit}
    if run.returncode != 0:
        return {"error": run.stderr.strip().splitlines()[-1:]}
    return json.loads(run.stdout)


def replay(name: str, backend: str, noise: str) -> dict:
    """One replay in its own process (stopped after TIME_LIMIT seconds)."""
    argv = [sys.executable, "-m", "slam.cli", "replay", str(CARMEN / f"{name}-corrected.log.gz")]
    argv += ["--odometry", "synthetic", "--backend", backend, "--noise", noise, "--seed", "0"]
    argv += ["--json", "--quiet"]
    row = {"log": name, "backend": backend, "noise": noise}
    outcome = run_cli(argv, TIME_LIMIT)
    if "error" in outcome or "timed_out_after_s" in outcome:
        return {**row, **outcome}
    s = outcome
    return {
        **row,
        "steps": s["steps"],
        "landmarks": s["landmarks"],
        "ate_rmse_m": s["ate_rmse_m"],
        "odometry_ate_rmse_m": s["odometry_ate_rmse_m"],
        "final_position_error_m": s["final_position_error_m"],
        "nees_pose_mean": s["nees_pose_mean"],
        "runtime_s": s["runtime_s"],
        "log_duration_s": s["log_duration_s"],
        "real_time_factor": s["real_time_factor"],
    }


def describe(r: dict) -> str:
    head = f"{r['log']:18s} {r['backend']:6s} {r['noise']:9s}"
    if "timed_out_after_s" in r:
        return f"{head} stopped after {r['timed_out_after_s']:.0f} s"
    if "error" in r:
        return f"{head} failed: {r['error']}"
    rtf = r["real_time_factor"]
    return (
        f"{head} ATE {r['ate_rmse_m']:6.2f} m (odometry {r['odometry_ate_rmse_m']:6.2f} m)  "
        f"{r['landmarks']:4d} landmarks  {r['runtime_s']:6.1f} s  "
        + (f"{rtf:5.0f}x real time" if rtf is not None else "duration unknown")
    )


def main() -> None:
    if not CARMEN.is_dir():
        print(f"bench_replay: skipped, {CARMEN} is absent", file=sys.stderr)
        return
    replay("aces", "ekf", "inflated")  # compile and cache the kernels once
    print(describe(replay("aces", "ekf", "inflated")), flush=True)
    headline = [replay("fr079", "ekf", "inflated") for _ in range(3)]
    rows = [headline[0]]
    for name in LOGS:
        for backend in ("ekf", "isam2"):
            for noise in ("naive", "inflated"):
                if (name, backend, noise) == ("fr079", "ekf", "inflated"):
                    r = headline[0]
                else:
                    r = replay(name, backend, noise)
                    rows.append(r)
                print(describe(r), flush=True)
    factor = statistics.median(h["real_time_factor"] for h in headline)
    write_section(
        RESULTS,
        "slam.replay",
        {
            "odometry": "synthetic, the replay's default model (slam.sources.REPLAY_ODOMETRY), "
            "seed 0",
            "fr079_ekf_inflated_real_time_factor_median_of_3": factor,
            "fr079_ekf_inflated_runtime_s": [h["runtime_s"] for h in headline],
            "target_real_time_factor": 10.0,
            "runs": rows,
        },
    )
    print(f"fr079, EKF, inflated: {factor:.0f}x real time (median of 3; target 10x)")


if __name__ == "__main__":
    main()

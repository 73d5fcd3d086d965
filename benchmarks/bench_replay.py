"""Benchmark of replaying real logs (issue 9): the three "corrected" logs fr079, aces and
infinite-corridor with synthetic odometry (the replay's default noise model, seed 0), through
the EKF and iSAM2 under the naive and inflated policies. Reported per run: ATE against the
logged (GMapping) reference, odometry's ATE, landmarks, run time and the real-time factor (the
log's duration over the run time); the EKF/inflated replay of fr079 is repeated three times
and its median real-time factor is the headline figure (target >= 10x). Writes the
``slam.replay`` section of ``benchmarks/results.json``. Skips when ../shared/datasets is absent."""

from __future__ import annotations

import contextlib
import io
import json
import statistics
import sys
from pathlib import Path

from bench_features import RESULTS, write_section

CARMEN = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "carmen"
LOGS = ("fr079", "aces", "infinite-corridor")


def replay(name: str, backend: str, noise: str) -> dict:
    from slam.cli import main

    argv = ["replay", str(CARMEN / f"{name}-corrected.log.gz"), "--odometry", "synthetic"]
    argv += ["--backend", backend, "--noise", noise, "--seed", "0", "--json", "--quiet"]
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        if main(argv) != 0:
            raise SystemExit(f"replay of {name} with {backend}/{noise} failed")
    s = json.loads(buffer.getvalue())
    return {
        "log": name,
        "backend": backend,
        "noise": noise,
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


def main() -> None:
    if not CARMEN.is_dir():
        print(f"bench_replay: skipped, {CARMEN} is absent", file=sys.stderr)
        return
    replay("aces", "ekf", "inflated")  # compile and cache the kernels once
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
                rtf = r["real_time_factor"]
                print(
                    f"{name:18s} {backend:6s} {noise:9s} ATE {r['ate_rmse_m']:6.2f} m "
                    f"(odometry {r['odometry_ate_rmse_m']:6.2f} m)  {r['landmarks']:4d} landmarks  "
                    f"{r['runtime_s']:6.1f} s  "
                    + (f"{rtf:5.0f}x real time" if rtf is not None else "duration unknown"),
                    flush=True,
                )
    factor = statistics.median(h["real_time_factor"] for h in headline)
    write_section(
        RESULTS,
        "slam.replay",
        {
            "odometry": "synthetic, the replay's default model (slam.replay.REPLAY_ODOMETRY), "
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

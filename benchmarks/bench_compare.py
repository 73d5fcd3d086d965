"""Benchmark of ``lineslam compare``: 100 runs of corridor-loop, EKF, naive and
inflated, on the local process pool (the machine's cores). Target: <= 120 s. Writes the
``slam.compare`` section of ``benchmarks/results.json`` with the time and the verdicts."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_features import RESULTS, write_section


def main() -> None:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "slam.cli",
                "compare",
                "--scenario",
                "corridor-loop",
                "--runs",
                "100",
                "--backends",
                "ekf",
                "--noise",
                "naive,inflated",
                "--out",
                out,
                "--quiet",
            ],
            check=True,
            capture_output=True,
        )
        elapsed = time.perf_counter() - start
        summary = json.loads((Path(out) / "summary.json").read_text())
    section = {
        "command": "compare --scenario corridor-loop --runs 100 --backends ekf "
        "--noise naive,inflated",
        "elapsed_s": elapsed,
        "target_s": 120.0,
        "band": summary["band"],
        "pairs": [
            {
                k: p[k]
                for k in (
                    "backend",
                    "noise",
                    "anees_pose_mean",
                    "in_band_fraction",
                    "first_exceed_step",
                    "ate_rmse_m_mean",
                    "ate_rmse_m_p90",
                    "verdict",
                )
            }
            | {"failures": len(p["failures"])}
            for p in summary["pairs"]
        ],
    }
    print(f"compare, 100 runs x 2 policies: {elapsed:.0f} s (target 120 s)")
    for p in section["pairs"]:
        print(
            f"  {p['noise']}: ANEES {p['anees_pose_mean']:.2f} (band {summary['band'][0]:.2f}-"
            f"{summary['band'][1]:.2f}), {p['in_band_fraction']:.0%} of steps in band, "
            f"ATE {p['ate_rmse_m_mean']:.3f} m: {p['verdict']}"
        )
    write_section(RESULTS, "slam.compare", section)


if __name__ == "__main__":
    main()

"""Benchmark of ``lineslam compare``: by default 100 runs of corridor-loop, EKF, naive and
inflated, on the local process pool (the machine's cores), against the target of <= 120 s,
written to the ``slam.compare`` section of ``benchmarks/results.json`` with the time and the
verdicts. ``--scenario``, ``--backends``, ``--noise``, ``--seed``, ``--scanner``, ``--config``,
``--workers`` and ``--section`` run and record another comparison (e.g. the correlated
policies' 100 runs, or the white scanner's with the naive policy's ``sigma_r`` set to its
noise);
``--repeats`` times it that many times (the median is recorded, and every repeat's figures
must agree: the same seeds give the same numbers)."""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

from bench_features import RESULTS, machine, write_section

TARGET_S = 120.0
PAIR_KEYS = (
    "backend",
    "noise",
    "anees_pose_mean",
    "in_band_fraction",
    "first_exceed_step",
    "nis_per_dof_mean",
    "ate_rmse_m_mean",
    "ate_rmse_m_p90",
    "map_d_median_m_mean",
    "verdict",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="corridor-loop")
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--backends", default="ekf")
    parser.add_argument("--noise", default="naive,inflated")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scanner", default="drawn", help="lineslam compare --scanner")
    parser.add_argument("--config", default=None, help="lineslam compare --config FILE")
    parser.add_argument("--workers", type=int, default=None, help="default: the machine's cores")
    parser.add_argument("--section", default="slam.compare")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    argv = ["compare", "--scenario", args.scenario, "--runs", str(args.runs)]
    argv += ["--backends", args.backends, "--noise", args.noise, "--seed", str(args.seed)]
    if args.scanner != "drawn":
        argv += ["--scanner", args.scanner]
    if args.config is not None:
        argv += ["--config", args.config]
    if args.workers is not None:
        argv += ["--workers", str(args.workers)]
    times, summaries = [], []
    began = datetime.now(UTC)
    for _ in range(max(1, args.repeats)):
        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "slam.cli", *argv, "--out", out, "--quiet"],
                check=True,
                capture_output=True,
            )
            times.append(time.perf_counter() - start)
            summaries.append(json.loads((Path(out) / "summary.json").read_text()))
    summary = summaries[0]
    if any(s["pairs"] != summary["pairs"] for s in summaries[1:]):
        raise SystemExit("bench_compare: the repeats disagree (the same seeds must agree)")
    elapsed = statistics.median(times)
    default = args.section == "slam.compare"
    section = {
        "command": "lineslam " + " ".join(argv),
        "elapsed_s": elapsed,
        "elapsed_s_repeats": times,
        **({"target_s": TARGET_S} if default else {}),
        "measured_utc": f"{began:%Y-%m-%d %H:%M}-{datetime.now(UTC):%H:%M}",
        "machine": machine(),
        "band": summary["band"],
        "pairs": [
            {k: p.get(k) for k in PAIR_KEYS} | {"failures": len(p["failures"])}
            for p in summary["pairs"]
        ],
    }
    target = f" (target {TARGET_S:.0f} s)" if default else ""
    print(f"compare, {args.runs} runs of {args.scenario}: {elapsed:.0f} s{target}")
    for p in section["pairs"]:
        print(
            f"  {p['backend']} / {p['noise']}: ANEES {p['anees_pose_mean']:.2f} (band "
            f"{summary['band'][0]:.2f}-{summary['band'][1]:.2f}), {p['in_band_fraction']:.0%} "
            f"of steps in band, ATE {p['ate_rmse_m_mean']:.3f} m: {p['verdict']}"
        )
    write_section(RESULTS, args.section, section)


if __name__ == "__main__":
    main()

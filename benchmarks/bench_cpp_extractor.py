"""Benchmark of ``features.extract_lines`` against kam3k/laser_line_extraction's C++ extractor.

Both extract lines from the same 60 scans of ``bench_features.py`` (361 beams, 5 cm-quantized
PLS scans of a 40 m corridor with recesses; no return given to the C++ code as 0 m, below its
0.4 m minimum range), pinned to the same core and alternated round by round: each round runs
the C++ harness (``benchmarks/cpp/lle_bench.cpp``, its parameters the ROS node's defaults,
built with ``g++ -O3 -DNDEBUG -march=native`` against Eigen and Boost) for ``--repeats`` passes
over the scans, then ``extract_lines`` (full uncertainty: eq. 11 covariances, systematic bounds,
inflated covariance, end beams owned) for as many. The figures are the medians over all passes.
The C++ extractor gives lines with a covariance of their own, without systematic bounds.

``--source DIR`` is a checkout of https://github.com/kam3k/laser_line_extraction (its
``include/`` and ``src/line*.cpp`` are compiled; nothing of it is kept here); without one, or
without g++, Eigen 3 and Boost headers (Debian: ``libeigen3-dev libboost-dev``), the benchmark
says so and exits 0. Writes the ``features.extract_lines_vs_cpp`` section of results.json.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from datetime import UTC, datetime
from pathlib import Path

from bench_features import (
    RESULTS,
    corridor_scans,
    extraction_rates,
    machine,
    pin_to_one_core,
    write_section,
)

from features import ExtractionConfig, extract_lines

HERE = Path(__file__).resolve().parent
EIGEN = Path("/usr/include/eigen3")
CXXFLAGS = ["-O3", "-DNDEBUG", "-march=native"]


def build(source: Path, out: Path) -> Path | None:
    """The harness built against ``source``; None (with the reason printed) when it cannot be."""
    missing = [
        what
        for what, ok in (
            ("g++", shutil.which("g++")),
            ("Eigen 3 headers (libeigen3-dev)", EIGEN.is_dir()),
            ("Boost headers (libboost-dev)", Path("/usr/include/boost/array.hpp").is_file()),
            (f"{source}/src/line_extraction.cpp", (source / "src/line_extraction.cpp").is_file()),
        )
        if not ok
    ]
    if missing:
        print(f"bench_cpp_extractor: skipped: no {', '.join(missing)}")
        return None
    exe = out / "lle_bench"
    argv = ["g++", *CXXFLAGS, "-I", str(source / "include"), "-I", str(EIGEN)]
    argv += [str(source / "src/line.cpp"), str(source / "src/line_extraction.cpp")]
    argv += [str(HERE / "cpp" / "lle_bench.cpp"), "-o", str(exe)]
    subprocess.run(argv, check=True)
    return exe


def write_scans(scans, path: Path) -> None:
    with open(path, "w") as fh:
        fh.write(f"{len(scans)} {scans[0].angles.size}\n")
        fh.write(" ".join(repr(float(b)) for b in scans[0].angles) + "\n")
        for s in scans:
            ranges = [float(r) if r == r else 0.0 for r in s.ranges]  # nan: no return
            fh.write(" ".join(repr(r) for r in ranges) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, required=False)
    parser.add_argument(
        "--commit", default=None, help="the commit --source holds, when it is not a git checkout"
    )
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.source is None:
        print("bench_cpp_extractor: skipped: no --source (a laser_line_extraction checkout)")
        return
    pinning = pin_to_one_core()
    scans = corridor_scans()
    config = ExtractionConfig()
    with tempfile.TemporaryDirectory() as tmp:
        exe = build(args.source, Path(tmp))
        if exe is None:
            return
        data = Path(tmp) / "scans.txt"
        write_scans(scans, data)
        cpu = next(iter(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else None
        prefix = ["taskset", "-c", str(cpu)] if cpu is not None and shutil.which("taskset") else []
        extraction_rates(scans, config, 2)  # compile and warm
        start = datetime.now(UTC)
        cpp_rates, our_rates, cpp_lines = [], [], None
        for _ in range(args.rounds):
            run = subprocess.run(
                [*prefix, str(exe), str(data), str(args.repeats)],
                check=True,
                capture_output=True,
                text=True,
            )
            rows = run.stdout.split("\n")
            cpp_rates += [float(r) for r in rows if r and not r.startswith("lines")]
            cpp_lines = float(next(r for r in rows if r.startswith("lines")).split()[1])
            our_rates += extraction_rates(scans, config, args.repeats)
    our_lines = statistics.mean(len(extract_lines(s, config)) for s in scans)
    cpp, own = statistics.median(cpp_rates), statistics.median(our_rates)
    commit = subprocess.run(
        ["git", "-C", str(args.source), "rev-parse", "HEAD"], capture_output=True, text=True
    )
    section = {
        "measured_with": f"python benchmarks/bench_cpp_extractor.py --source DIR --rounds "
        f"{args.rounds} --repeats {args.repeats}",
        "source_commit": commit.stdout.strip() if commit.returncode == 0 else args.commit,
        "cpp": {
            "project": "kam3k/laser_line_extraction",
            "cxxflags": CXXFLAGS,
            "scans_per_s_median": cpp,
            "lines_per_scan": cpp_lines,
        },
        "lineslam": {"scans_per_s_median": own, "lines_per_scan": our_lines},
        "ratio": own / cpp,
        "target_ratio": 2.0,
        "n_scans": len(scans),
        "machine": machine(pinning),
        "utc_start": start.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "utc_end": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    write_section(args.out, "features.extract_lines_vs_cpp", section)
    print(
        f"extract_lines {own:.0f} scans/s, laser_line_extraction {cpp:.0f} scans/s: "
        f"{own / cpp:.2f}x ({our_lines:.1f} and {cpp_lines:.1f} lines/scan)"
    )


if __name__ == "__main__":
    sys.exit(main())

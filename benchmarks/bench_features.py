"""Benchmark of ``features.extract_lines`` with full uncertainty.

Workload: 361-beam PLS scans (0.5°, noise into a 5 cm truncating quantizer) of a 40 m corridor
with door recesses every 2.5 m, from 60 seeded poses; ~10 lines per scan. Each repeat extracts
lines (segmentation, polar fits, eq. 11 covariances, systematic bounds, inflated covariance) from
every scan once; the figure is the median over repeats of scans per second, on one core (the
process is pinned to one CPU where the OS allows it).

Writes the ``features.extract_lines`` section of ``benchmarks/results.json``; other benchmarks
add their own. Usage: ``python benchmarks/bench_features.py [--repeats N] [--out PATH]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from features import ExtractionConfig, Pose2, Scan, extract_lines
from scenarios.library import corridor_world
from sensors.quantizer import quantize_ranges
from sensors.raycast import cast_rays, pls_bearings

TARGET_SCANS_PER_S = 3000.0
RESULTS = Path(__file__).with_name("results.json")


def corridor_scans(n_scans: int = 60, seed: int = 2003) -> list[Scan]:
    rng = np.random.default_rng(seed)
    walls = corridor_world(length=40.0, width=2.4, recess_depth=0.4, recess_spacing=2.5).walls
    bearings = pls_bearings()
    scans = []
    for _ in range(n_scans):
        pose = Pose2(rng.uniform(4.0, 30.0), rng.uniform(-0.5, 0.5), rng.uniform(-0.6, 0.6))
        true_ranges, _ = cast_rays(pose, bearings, walls)
        scans.append(Scan(bearings, quantize_ranges(true_ranges, rng)))
    return scans


def pin_to_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        cpu = max(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned (no sched_setaffinity)"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def cpu_flags() -> set[str]:
    """The CPU's feature flags (/proc/cpuinfo); empty where they cannot be read."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def machine(affinity=None) -> dict:
    """What a figure was measured on: the CPU (and whether it has AVX-512, which changes the
    compiled kernels' and BLAS's rounding, and so a chaotic run's last digits), the cores, the
    versions and the date."""
    import numba

    return {
        "cpu": cpu_model(),
        "avx512": "avx512f" in cpu_flags(),
        "cores_visible": os.cpu_count(),
        **({"affinity": affinity} if affinity is not None else {}),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "date": datetime.now(UTC).strftime("%Y-%m-%d"),
    }


def extraction_rates(scans, config, repeats: int) -> list[float]:
    """Scans per second of ``extract_lines`` over every scan once, ``repeats`` times."""
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for scan in scans:
            extract_lines(scan, config)
        rates.append(len(scans) / (time.perf_counter() - start))
    return rates


def bench_extract_lines(repeats: int) -> dict:
    scans = corridor_scans()
    config = ExtractionConfig()  # inflated policy: every uncertainty term is computed
    lines_per_scan = [len(extract_lines(s, config)) for s in scans]  # also compiles the kernels
    rates = extraction_rates(scans, config, repeats)
    return {
        "workload": "361-beam 5 cm-quantized PLS scans of a 40 m corridor with recesses",
        "n_scans": len(scans),
        "repeats": repeats,
        "lines_per_scan_mean": float(np.mean(lines_per_scan)),
        "lines_per_scan_range": [int(min(lines_per_scan)), int(max(lines_per_scan))],
        "scans_per_s_median": statistics.median(rates),
        "scans_per_s_min": min(rates),
        "scans_per_s_max": max(rates),
        "us_per_scan_median": 1e6 / statistics.median(rates),
        "target_scans_per_s": TARGET_SCANS_PER_S,
        "meets_target": statistics.median(rates) >= TARGET_SCANS_PER_S,
    }


def write_section(path: Path, name: str, section: dict) -> None:
    results = json.loads(path.read_text()) if path.exists() else {}
    results[name] = section
    path.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=25)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    pinning = pin_to_one_core()
    result = bench_extract_lines(args.repeats)
    result["machine"] = machine(pinning)
    write_section(args.out, "features.extract_lines", result)
    print(
        f"extract_lines: {result['scans_per_s_median']:.0f} scans/s median over "
        f"{args.repeats} repeats (min {result['scans_per_s_min']:.0f}, max "
        f"{result['scans_per_s_max']:.0f}); {result['us_per_scan_median']:.0f} µs/scan; "
        f"{result['lines_per_scan_mean']:.1f} lines/scan; target {TARGET_SCANS_PER_S:.0f} "
        f"{'met' if result['meets_target'] else 'NOT met'} ({pinning})"
    )


if __name__ == "__main__":
    main()

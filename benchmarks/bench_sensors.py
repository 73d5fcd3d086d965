"""Benchmarks of the simulated PLS: ray casting and one full simulated scan.

Ray casting: 361 beams against worlds of ~100 and ~400 walls from 200 seeded poses; one full
scan adds incidence angles, the error model, noise and quantization. Also times
``lineslam paper`` at its full size (3000 scans per position; must be under 3 minutes).
Median of repeats; writes the ``sensors.simulated_pls`` section of ``benchmarks/results.json``.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
from bench_features import RESULTS, pin_to_one_core, write_section

from features import Pose2
from scenarios.library import loop_world
from scenarios.world import World, polyline, wall_with_recesses
from sensors.raycast import cast_rays, pls_bearings
from sensors.simulated_pls import SimulatedPLS


def big_world() -> World:
    """A 100 m corridor with recesses every 2 m on both sides: ~400 walls."""
    south = wall_with_recesses((0, -1), (100, -1), 0.3, 0.8, 2.0, 0.5, side=-1.0)
    north = wall_with_recesses((0, 1), (100, 1), 0.3, 0.8, 2.0, 1.5, side=1.0)
    return World(np.concatenate((polyline(south), polyline(north))))


def time_per_call(fn, poses, repeats=7) -> float:
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for pose in poses:
            fn(pose)
        rates.append((time.perf_counter() - start) / len(poses))
    return statistics.median(rates)


def main() -> None:
    pinning = pin_to_one_core()
    rng = np.random.default_rng(3)
    bearings = pls_bearings()
    section = {"affinity": pinning}
    for name, world, xlim, ylim in (
        ("loop_world", loop_world(), (0.5, 29.5), (0.5, 1.5)),
        ("corridor_100m", big_world(), (1.0, 99.0), (-0.7, 0.7)),
    ):
        poses = [
            Pose2(rng.uniform(*xlim), rng.uniform(*ylim), rng.uniform(-np.pi, np.pi))
            for _ in range(200)
        ]
        cast = time_per_call(lambda p, w=world: cast_rays(p, bearings, w.walls), poses)
        pls = SimulatedPLS()
        scan = time_per_call(lambda p, w=world, s=pls: s.measure(w.walls, p, rng), poses)
        section[name] = {
            "walls": world.n_walls,
            "cast_rays_us_median": cast * 1e6,
            "simulated_scan_us_median": scan * 1e6,
        }
        print(
            f"{name}: {world.n_walls} walls, cast_rays {cast * 1e6:.0f} µs, "
            f"full simulated scan {scan * 1e6:.0f} µs (median of 7 x 200 poses)"
        )
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "slam.cli", "paper", "--out", out],
            check=True,
            capture_output=True,
        )
        section["paper_full_s"] = time.perf_counter() - start
    print(f"lineslam paper (3000 scans per position): {section['paper_full_s']:.1f} s")
    write_section(RESULTS, "sensors.simulated_pls", section)


if __name__ == "__main__":
    main()

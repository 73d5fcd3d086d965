"""Benchmarks of the gtsam back end.

- iSAM2: the corridor loop driven three times (1,216 poses); the median time of the iSAM2
  update per scan over poses 900-1,100, and of the marginals the association gate needs; and
  the loop's steps/s (the run's time without its finish, the renewal of every marginal).
  Target: update <= 5 ms per scan at 1,000 poses.
- Batch Levenberg-Marquardt over the whole corridor-loop graph (811 poses). Target: <= 2 s.
- Stacked vs per-line CustomFactor: time to linearise 8 lines as one factor or as 8 factors.
Writes the ``slam.graph`` section of ``benchmarks/results.json``.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import replace

import numpy as np
from bench_features import RESULTS, pin_to_one_core, write_section

from features import Pose2
from scenarios.library import build_scenario
from scenarios.world import WaypointPath
from slam.backends.graph_factors import Pose2_, scan_factor
from slam.line_slam import SlamConfig, build_line_slam
from slam.pipeline import run
from slam.sources import SimulatedSource


def three_laps():
    scenario = build_scenario("corridor-loop")
    w = scenario.path.waypoints
    corners = w[1:5]
    waypoints = np.vstack((w[:1], corners, corners, corners, w[-1:]))
    return replace(
        scenario, path=WaypointPath(waypoints, scenario.path.speed, scenario.path.turn_radius)
    )


def graph_slam(mode: str, source: SimulatedSource):
    """The recipe with the graph estimator in ``mode`` (``isam2`` or ``batch``)."""
    return build_line_slam(
        SlamConfig(backend=mode, noise="inflated"), source.pose0, source.T_robot_laser
    )


def run_loop_only(source: SimulatedSource, slam) -> tuple:
    """``run``, and the seconds of the loop alone: the run's time without the estimator's
    finish (for iSAM2, renewing every landmark's marginal), which ``run`` counts in it."""
    estimator = slam.estimator
    finish, spent = estimator.finish, []

    def timed_finish(result):
        start = time.perf_counter()
        out = finish(result)
        spent.append(time.perf_counter() - start)
        return out

    estimator.finish = timed_finish
    try:
        result = run(source, slam)
    finally:
        del estimator.finish
    return result, result.runtime_s - sum(spent)


def factor_linearisation() -> dict:
    import gtsam
    from gtsam.symbol_shorthand import L, X

    mount = Pose2(0.2, 0.0, 0.0)
    values = gtsam.Values()
    values.insert(X(0), Pose2_([1.0, 0.5, 0.3]))
    z, covs = [], []
    for j in range(8):
        values.insert(L(j), np.array([0.7 * j - 2.5, 2.0 + j]))
        z.append([0.7 * j - 2.8, 1.5 + j])
        covs.append(np.diag([1e-4, 4e-4]))
    stacked = scan_factor(X(0), [L(j) for j in range(8)], list(range(8)), z, covs, mount)
    single = [scan_factor(X(0), [L(j)], [0], [z[j]], [covs[j]], mount) for j in range(8)]

    def per_call(fn, n=2000):
        start = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - start) / n

    return {
        "stacked_8_lines_us": per_call(lambda: stacked.linearize(values)) * 1e6,
        "single_8_factors_us": per_call(lambda: [f.linearize(values) for f in single]) * 1e6,
    }


def main() -> None:
    pinning = pin_to_one_core()
    section = {"affinity": pinning, "targets": {"isam2_update_ms": 5.0, "batch_lm_s": 2.0}}
    scenario = three_laps()
    source = SimulatedSource(scenario, seed=0)
    slam = graph_slam("isam2", source)
    _, loop_seconds = run_loop_only(source, slam)
    window = slam.estimator.timings[900:1100]
    section["poses"] = len(source)
    section["isam2_update_ms_median_900_1100"] = 1e3 * statistics.median(t[0] for t in window)
    section["isam2_marginals_ms_median_900_1100"] = 1e3 * statistics.median(t[1] for t in window)
    section["isam2_steps_per_s"] = len(source) / loop_seconds
    source = SimulatedSource(build_scenario("corridor-loop"), seed=0)
    slam = graph_slam("batch", source)
    run(source, slam)  # finishing a batch run solves the whole graph by LM
    section["batch_lm_s_corridor_loop"] = slam.estimator.batch_seconds["lm"]
    section["batch_marginals_s_corridor_loop"] = slam.estimator.batch_seconds["marginals"]
    section.update(factor_linearisation())
    print(
        f"iSAM2 at {section['poses']} poses: update "
        f"{section['isam2_update_ms_median_900_1100']:.2f} ms, marginals "
        f"{section['isam2_marginals_ms_median_900_1100']:.2f} ms per scan (median, poses "
        f"900-1100); batch LM on corridor-loop {section['batch_lm_s_corridor_loop']:.2f} s "
        f"(+ marginals {section['batch_marginals_s_corridor_loop']:.2f} s); linearising 8 "
        f"lines: stacked {section['stacked_8_lines_us']:.0f} µs, 8 factors "
        f"{section['single_8_factors_us']:.0f} µs"
    )
    write_section(RESULTS, "slam.graph", section)


if __name__ == "__main__":
    main()

"""Benchmarks of the EKF back end.

- One EKF step with 100 landmarks: block-sparse predict, gating of 8 observed lines against all
  landmarks (individual compatibility), and one stacked update of the 8 pairs. Median over
  repeats of 200 steps, one core. Target: <= 1 ms.
- The same with a sequential update (one update per line).
- The two EKF engines (``sparse`` and ``filterpy``) at 100 and 300 landmarks: one predict and
  one stacked update of 6 lines, median over repeats (:data:`ENGINE_REPEATS`), one core.
- A whole ``corridor-loop`` run (811 steps: simulation, extraction, association, EKF): steps/s,
  and the cost of recording it for rerun (per-step trace plus writing the .rrd) as a fraction
  of the run's time (target < 20 %).
Writes the ``slam.ekf`` section of ``benchmarks/results.json``; ``--engines-only`` measures
just the engines and adds their keys to the section already there.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from bench_features import RESULTS, pin_to_one_core, write_section

from features import Pose2
from scenarios.library import build_scenario
from slam.backends.ekf import EKF_ENGINES, LineEKF
from slam.core.extents import Extents
from slam.core.models import observe_line
from slam.frontend.association import AssociationConfig, individual_compatibility
from slam.line_slam import SlamConfig, build_line_slam
from slam.pipeline import run
from slam.sources import SimulatedSource

MOUNT = Pose2(0.2, 0.0, 0.0)
#: repeats of the engine measurement, by (engine, landmarks): filterpy's dense predict and
#: Joseph update are O(n^3), ~100x the sparse engine's cost at 300 landmarks
ENGINE_REPEATS = {
    ("sparse", 100): 50,
    ("sparse", 300): 50,
    ("filterpy", 100): 50,
    ("filterpy", 300): 15,
}


def filter_with(
    n_landmarks: int, rng, engine: str = "sparse"
) -> tuple[LineEKF, Extents, np.ndarray]:
    ekf = LineEKF([0.0, 0.0, 0.0], np.diag([0.01, 0.01, 0.001]), MOUNT, engine=engine)
    extents = Extents()
    lines = np.column_stack(
        (rng.uniform(-np.pi, np.pi, n_landmarks), rng.uniform(1, 20, n_landmarks))
    )
    for line in lines:
        z, _, _ = observe_line(ekf.x[:3], line, MOUNT)
        ekf.add_landmark(z, np.diag([1e-3, 4e-3]))
        extents.add((-5.0, 5.0))
        ekf.predict(np.array([0.05, 0.0, 0.01]), np.diag([1e-4, 1e-4, 1e-5]))
    return ekf, extents, lines


def time_steps(n_landmarks: int, mode: str, steps=200, repeats=7) -> float:
    rng = np.random.default_rng(0)
    config = AssociationConfig()
    R = np.array([[4e-4, 0.0], [0.0, 1e-3]])
    per_step = []
    for _ in range(repeats):
        ekf, extents, lines = filter_with(n_landmarks, rng)
        observed = rng.choice(n_landmarks, 8, replace=False)
        start = time.perf_counter()
        for _ in range(steps):
            ekf.predict(np.array([0.02, 0.0, 0.001]), np.diag([1e-5, 1e-5, 1e-6]))
            z = np.array([observe_line(ekf.x[:3], ekf.landmark(j), MOUNT)[0] for j in observed])
            ends = np.zeros((8, 2, 2))
            individual_compatibility(ekf, z, np.repeat(R[None], 8, 0), ends, extents, config)
            pairs = [(int(j), z[k], R) for k, j in enumerate(observed)]
            if mode == "stacked":
                ekf.update(pairs)
            else:
                for pair in pairs:
                    ekf.update([pair])
        per_step.append((time.perf_counter() - start) / steps)
    return statistics.median(per_step)


def time_engine_step(engine: str, n_landmarks: int, repeats: int, n_lines: int = 6) -> float:
    """Median seconds of one predict plus one stacked update of ``n_lines`` lines, with the
    filter's ``engine`` and ``n_landmarks`` landmarks (seeded; one untimed step first). The
    lines are made before the clock starts."""
    rng = np.random.default_rng(1)
    ekf, _, _ = filter_with(n_landmarks, rng, engine)
    R = np.array([[4e-4, 0.0], [0.0, 1e-3]])
    times = []
    for k in range(repeats + 1):
        observed = rng.choice(n_landmarks, n_lines, replace=False)
        noise = rng.normal(0.0, [2e-2, 3e-2], (n_lines, 2))
        pairs = [  # noisy lines seen from the pose before the predict (2 cm back)
            (int(j), observe_line(ekf.x[:3], ekf.landmark(j), MOUNT)[0] + noise[i], R)
            for i, j in enumerate(observed)
        ]
        start = time.perf_counter()
        ekf.predict(np.array([0.02, 0.0, 0.001]), np.diag([1e-5, 1e-5, 1e-6]))
        ekf.update(pairs)
        if k:  # the first step is the warm-up
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def engine_steps() -> dict:
    """The ``engine_step_ms_<engine>_<landmarks>`` keys (and the repeats behind them)."""
    out = {}
    for n in (100, 300):
        for engine in EKF_ENGINES:
            repeats = ENGINE_REPEATS[engine, n]
            ms = time_engine_step(engine, n, repeats) * 1e3
            out[f"engine_step_ms_{engine}_{n}"] = ms
            print(
                f"EKF engine {engine}, {n} landmarks: predict + stacked update of 6 lines "
                f"{ms:.3f} ms (median of {repeats})"
            )
    out["engine_step_repeats"] = {f"{e}_{n}": r for (e, n), r in ENGINE_REPEATS.items()}
    return out


def ekf_slam(source: SimulatedSource):
    return build_line_slam(
        SlamConfig(backend="ekf", noise="inflated"), source.pose0, source.T_robot_laser
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--engines-only",
        action="store_true",
        help="measure only the two EKF engines and add their keys to the slam.ekf section",
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    pinning = pin_to_one_core()
    if args.engines_only:
        results = json.loads(args.out.read_text()) if args.out.exists() else {}
        section = results.get("slam.ekf", {})
        section.update(engine_steps())
        write_section(args.out, "slam.ekf", section)
        return
    section = {"affinity": pinning, "target_ms": 1.0}
    for n in (10, 100, 300):
        for mode in ("stacked", "sequential"):
            ms = time_steps(n, mode) * 1e3
            section[f"step_ms_{n}_landmarks_{mode}"] = ms
            print(f"EKF step, {n} landmarks, 8 lines, {mode} update: {ms:.3f} ms")
    section.update(engine_steps())
    scenario = build_scenario("corridor-loop")
    runs = []
    for _ in range(3):
        source = SimulatedSource(scenario, seed=0)
        result = run(source, ekf_slam(source))
        runs.append(len(result.stamps) / result.runtime_s)
    section["corridor_loop_steps_per_s_median"] = statistics.median(runs)
    # rerun logging overhead: tracing every step plus writing the recording, against the run
    import tempfile

    from slam.io.outputs import run_trace
    from viz.rerun_log import Recording, blueprint
    from viz.trace import TraceObserver

    overheads = []
    for _ in range(3):
        source = SimulatedSource(scenario, seed=0)
        trace = TraceObserver()
        result = run(source, ekf_slam(source), trace)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            recording = Recording(rrd_path=f"{tmp}/run.rrd", blueprint=blueprint(["inflated"]))
            recording.log_walls("inflated", scenario.world.walls)
            recording.log_run("inflated", run_trace(trace.data, result))
            recording.close()
            logging = time.perf_counter() - start
        overheads.append((logging + trace.seconds) / (result.runtime_s - trace.seconds))
    section["rerun_overhead_fraction_median"] = statistics.median(overheads)
    print(
        f"rerun logging overhead: {section['rerun_overhead_fraction_median']:.0%} of the run "
        "(median of 3; target < 20 %)"
    )
    section["meets_target"] = section["step_ms_100_landmarks_stacked"] <= 1.0
    print(
        f"corridor-loop full run (simulation + extraction + JCBB + EKF): "
        f"{section['corridor_loop_steps_per_s_median']:.0f} steps/s (median of 3)"
    )
    write_section(args.out, "slam.ekf", section)


if __name__ == "__main__":
    main()

"""Benchmarks of the EKF back end.

- One EKF step with 100 landmarks: block-sparse predict, gating of 8 observed lines against all
  landmarks (individual compatibility), and one stacked update of the 8 pairs. Median over
  repeats of 200 steps, one core. Target: <= 1 ms.
- The same with a sequential update (one update per line).
- A whole ``corridor-loop`` run (811 steps: simulation, extraction, association, EKF): steps/s,
  and the cost of recording it for rerun (per-step trace plus writing the .rrd) as a fraction
  of the run's time (target < 20 %).
Writes the ``slam.ekf`` section of ``benchmarks/results.json``.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
from bench_features import RESULTS, pin_to_one_core, write_section

from features import Pose2
from scenarios.library import build_scenario
from slam.association import AssociationConfig, Extents, individual_compatibility
from slam.ekf import LineEKF
from slam.models import observe_line
from slam.run import EKFBackend, SimulatedSource, default_extraction, run_slam

MOUNT = Pose2(0.2, 0.0, 0.0)


def filter_with(n_landmarks: int, rng) -> tuple[LineEKF, Extents, np.ndarray]:
    ekf = LineEKF([0.0, 0.0, 0.0], np.diag([0.01, 0.01, 0.001]), MOUNT)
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


def main() -> None:
    pinning = pin_to_one_core()
    section = {"affinity": pinning, "target_ms": 1.0}
    for n in (10, 100, 300):
        for mode in ("stacked", "sequential"):
            ms = time_steps(n, mode) * 1e3
            section[f"step_ms_{n}_landmarks_{mode}"] = ms
            print(f"EKF step, {n} landmarks, 8 lines, {mode} update: {ms:.3f} ms")
    scenario = build_scenario("corridor-loop")
    runs = []
    for _ in range(3):
        source = SimulatedSource(scenario, seed=0)
        backend = EKFBackend(source.poses[0].as_array(), scenario.T_robot_laser)
        result = run_slam(source, backend, default_extraction("inflated"))
        runs.append(len(result.stamps) / result.runtime_s)
    section["corridor_loop_steps_per_s_median"] = statistics.median(runs)
    # rerun logging overhead: tracing every step plus writing the recording, against the run
    import tempfile

    from slam.run import TraceObserver
    from viz.rerun_log import Recording, blueprint

    overheads = []
    for _ in range(3):
        source = SimulatedSource(scenario, seed=0)
        backend = EKFBackend(source.poses[0].as_array(), scenario.T_robot_laser)
        trace = TraceObserver()
        result = run_slam(source, backend, default_extraction("inflated"), trace)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            recording = Recording(rrd_path=f"{tmp}/run.rrd", blueprint=blueprint(["inflated"]))
            recording.log_walls("inflated", scenario.world.walls)
            recording.log_run("inflated", trace.trace(result))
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
    write_section(RESULTS, "slam.ekf", section)


if __name__ == "__main__":
    main()

"""Monte Carlo comparison of back ends and noise policies (``lineslam compare``).

Run i draws its own scanner (systematic parameters within the bounds the inflated policy assumes),
odometry noise and measurement noise, all from the seed ``S + i``; a sweep may instead simulate a
scanner without systematic errors (:func:`simulated_scanner`), the test of what
the estimator itself holds when its noise model is the simulation's; the same simulated data goes
through every back end x policy pair (the data are regenerated from the same seed, so they are
identical). Runs execute on any ``concurrent.futures``-style executor: a local process pool, or a
Dask cluster's executor (:func:`make_executor`). A run that raises inside a back end, or that
diverged (:func:`slam.evaluation.metrics.divergence`), is recorded as a failure with its seed; a
task whose *worker* died is resubmitted."""

from __future__ import annotations

import math
import os
import traceback
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
from threadpoolctl import threadpool_limits

from features import LineslamError, SystematicParams
from features.extraction import SharedExtraction
from scenarios.library import build_scenario
from sensors.pls_model import SCANNER_KINDS, ScannerErrorModel
from slam.config import SlamConfig
from slam.core.statistics import chi2_band
from slam.evaluation.metrics import divergence, per_step_metrics, summarize
from slam.line_slam import build_line_slam
from slam.pipeline import run
from slam.sources import SimulatedSource

VERDICTS = ("consistent", "optimistic", "conservative")


def simulated_scanner(kind: str, seed: int) -> ScannerErrorModel:
    """The scanner of the run with ``seed``, of ``kind`` (:data:`sensors.pls_model.SCANNER_KINDS`):
    ``drawn``, its systematic errors drawn from the seed within the inflated policy's bounds;
    ``ideal``, that scanner without them (noise and quanta stay); ``white``, without quanta
    too: what the estimator holds when its noise model is the simulation's (``white`` is
    exactly the naive policy's model when its ``sigma_r`` is the scanner's ``sigma_n``)."""
    if kind not in SCANNER_KINDS:
        kinds = ", ".join(SCANNER_KINDS)
        raise LineslamError(f"unknown scanner {kind!r}; choose one of {kinds}")
    drawn = ScannerErrorModel.draw(np.random.default_rng([seed, 1]), SystematicParams())
    return {"drawn": drawn, "ideal": drawn.ideal(), "white": drawn.white()}[kind]


@dataclass(frozen=True)
class RunTask:
    """Everything one Monte Carlo run needs (picklable; the seed is explicit)."""

    scenario: str
    seed: int
    pairs: tuple  # ((backend, noise), ...)
    steps: int | None = None
    ekf_engine: str = "sparse"
    #: the configuration of every pair (its back end and noise policy replaced by the pair's)
    base: SlamConfig = field(default_factory=SlamConfig)
    #: the simulated scanner (:func:`simulated_scanner`)
    scanner: str = "drawn"


def run_task(task: RunTask) -> dict:
    """One Monte Carlo run: the task's scanner and noise from ``task.seed``, every pair on the
    same data, with one BLAS thread (the matrices are small and the runs are the parallel
    work: a worker's own BLAS threads only contend with the other workers). Never raises for a
    back end's failure: it is recorded per pair."""
    with threadpool_limits(limits=1, user_api="blas"):
        return _run_task(task)


def _run_task(task: RunTask) -> dict:
    scenario = build_scenario(task.scenario)
    scanner = simulated_scanner(task.scanner, task.seed)
    out = {
        "seed": task.seed,
        "scanner": {
            "r_b": scanner.r_b,
            "k": scanner.k,
            "w": scanner.w,
            "band_width": scanner.band_width,
            "warmup_drift": scanner.warmup_drift,
            "sigma_n": scanner.sigma_n,
            "q_r": scanner.q_r,
        },
        "pairs": {},
    }
    source = None
    extract = SharedExtraction()  # the pairs' scans are the same: segmented and fitted once
    for backend_name, noise in task.pairs:
        key = f"{backend_name}/{noise}"
        try:  # every pair on the same steps, simulated once
            if source is None:
                source = SimulatedSource(
                    scenario, seed=task.seed, steps=task.steps, scanner=scanner
                )
            ekf = replace(task.base.ekf, engine=task.ekf_engine)
            config = replace(task.base, backend=backend_name, noise=noise, ekf=ekf)
            slam = build_line_slam(config, source.pose0, source.T_robot_laser, extract=extract)
            result = run(source, slam)
            meta = slam.config.summary()
            summary = summarize(result, meta, source.true_lines, source.true_walls)
            why = divergence(summary)
            if why is not None:  # a failure, counted with its seed
                out["pairs"][key] = {"ok": False, "error": why, "trace": ""}
                continue
            steps = per_step_metrics(result)
            nees = [float(v) if math.isfinite(v) else None for v in steps["nees_pose"]]
            out["pairs"][key] = {"ok": True, "summary": summary, "nees_pose": nees}
        except (LineslamError, np.linalg.LinAlgError, ValueError, RuntimeError) as exc:
            out["pairs"][key] = {
                "ok": False,
                "error": f"{type(exc).__name__}: {exc}",
                "trace": traceback.format_exc(limit=3),
            }
    return out


def run_sweep(
    tasks: list[RunTask], executor=None, progress=None, retries: int = 2, interruptible=False
) -> list[dict]:
    """Run the tasks (on ``executor`` if given, else here), in seed order; a task whose worker
    died is resubmitted up to ``retries`` times. With ``interruptible`` a Ctrl-C ends the
    sweep: the runs finished by then are returned, in seed order, and the others are
    cancelled (fewer results than tasks says so)."""
    done: dict[int, dict] = {}
    try:
        if executor is None:
            for task in tasks:
                done[task.seed] = run_task(task)
                if progress is not None:
                    progress()
        else:
            _run_on(executor, tasks, done, progress, retries)
    except KeyboardInterrupt:
        if not interruptible:
            raise
    return [done[t.seed] for t in tasks if t.seed in done]


def _run_on(executor, tasks, done: dict, progress, retries: int) -> None:
    """:func:`run_sweep` on ``executor``: each result into ``done`` by seed as it arrives;
    the runs not yet finished are cancelled when this ends by an exception (a Ctrl-C)."""
    from concurrent.futures import FIRST_COMPLETED, wait

    pending = {executor.submit(run_task, t): (t, 0) for t in tasks}
    try:
        while pending:
            finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for future in finished:
                task, tries = pending.pop(future)
                try:
                    done[task.seed] = future.result()
                    if progress is not None:
                        progress()
                except Exception as exc:  # the worker, not the run, failed: retry
                    if tries >= retries:
                        raise LineslamError(
                            f"run with seed {task.seed} failed {tries + 1} times: {exc}"
                        ) from None
                    pending[executor.submit(run_task, task)] = (task, tries + 1)
    finally:
        for future in pending:
            future.cancel()


def verdict(anees_mean: float, band) -> str:
    low, high = band
    if anees_mean > high:
        return "optimistic"
    if anees_mean < low:
        return "conservative"
    return "consistent"


def aggregate(results: list[dict], pairs) -> dict:
    """Per pair: ANEES per step with the chi2 band for the runs that succeeded, and the
    accuracy, consistency and failure statistics."""
    out = []
    for backend, noise in pairs:
        key = f"{backend}/{noise}"
        ok = [r["pairs"][key] for r in results if r["pairs"][key]["ok"]]
        failures = [
            {"seed": r["seed"], "error": r["pairs"][key]["error"]}
            for r in results
            if not r["pairs"][key]["ok"]
        ]
        entry = {"backend": backend, "noise": noise, "runs_ok": len(ok), "failures": failures}
        if ok:
            nees = np.array(  # (runs, steps); None (no NEES, e.g. at the start) -> nan
                [[np.nan if v is None else v for v in p["nees_pose"]] for p in ok], dtype=float
            )
            with warnings.catch_warnings():  # step 0 (the known start) has no NEES
                warnings.simplefilter("ignore", RuntimeWarning)
                anees = np.nanmean(nees, axis=0)
            band = chi2_band(3, runs=len(ok))
            valid = np.isfinite(anees)
            inside = (anees >= band[0]) & (anees <= band[1])
            above = anees > band[1]
            first_exceed = None  # first step from which ANEES stays above the band
            for k in range(len(anees)):
                if valid[k] and np.all(above[k:][valid[k:]]):
                    first_exceed = int(k)
                    break
            summaries = [p["summary"] for p in ok]

            def col(name, summaries=summaries):
                return np.array(
                    [x[name] for x in summaries if x.get(name) is not None], dtype=float
                )

            ate = col("ate_rmse_m")
            nis = col("nis_per_dof_mean")
            entry.update(
                band=list(band),
                anees_pose=[None if not math.isfinite(v) else float(v) for v in anees],
                anees_pose_mean=float(np.nanmean(anees)),
                in_band_fraction=float(np.mean(inside[valid])),
                first_exceed_step=first_exceed,
                nis_per_dof_mean=float(nis.mean()) if nis.size else None,
                ate_rmse_m_mean=float(ate.mean()),
                ate_rmse_m_p90=float(np.percentile(ate, 90)),
                ate_rmse_m=ate.tolist(),
                final_position_error_m_mean=float(col("final_position_error_m").mean()),
                map_d_median_m_mean=float(col("map_d_median_m").mean()),
                map_alpha_median_deg_mean=float(col("map_alpha_median_deg").mean()),
                nees_landmark_median_mean=float(col("nees_landmark_median").mean()),
                association_precision_mean=float(col("association_precision").mean()),
                verdict=verdict(float(np.nanmean(anees)), band),
            )
            if summaries[0].get("bias"):
                entry["bias"] = bias_statistics([x["bias"] for x in summaries])
        out.append(entry)
    return {"runs": len(results), "band": out[0].get("band") if out else None, "pairs": out}


def bias_statistics(biases: list[dict]) -> dict:
    """Per estimated scanner parameter over the runs: mean estimate, mean sd, the mean squared
    error in sigmas (1 if the sd is honest) and the fraction of runs within 3 sigma of the
    truth."""
    out = {}
    for name in biases[0]:
        est = np.array([b[name]["estimate"] for b in biases])
        sd = np.array([b[name]["std"] for b in biases])
        z = np.array([b[name].get("error_sigmas") for b in biases], dtype=float)
        out[name] = {
            "estimate_mean": float(est.mean()),
            "std_mean": float(sd.mean()),
            "truth_mean": float(np.mean([b[name].get("truth", np.nan) for b in biases])),
            "error_sigmas_sq_mean": float(np.nanmean(z**2)) if np.isfinite(z).any() else None,
            "within_3_sigma": float(np.mean(np.abs(z[np.isfinite(z)]) < 3.0))
            if np.isfinite(z).any()
            else None,
        }
    return out


def local_cores() -> int:
    """The cores this process may run on (its CPU affinity where the system has one): the
    default number of local worker processes."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity else os.cpu_count() or 1


def make_executor(workers: int = 1, scheduler: str | None = None, dask_local: int | None = None):
    """The executor of a sweep and a function that shuts it down. With ``scheduler``
    (``tcp://HOST:PORT``) or ``dask_local`` (a local cluster of that many workers on
    127.0.0.1): a Dask client's executor. Else ``workers`` local processes, or no executor at
    all (the runs in this process) for ``workers == 1``."""
    if scheduler or dask_local:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise LineslamError(
                "Dask is not installed: pip install 'lineslam[dask]' (or use --workers)"
            ) from None
        try:
            if scheduler:
                client = Client(scheduler, timeout="10s")
                cluster = None
            else:
                cluster = LocalCluster(
                    n_workers=dask_local,
                    threads_per_worker=1,
                    host="127.0.0.1",
                    dashboard_address=None,
                )
                client = Client(cluster)
        except (OSError, TimeoutError, ValueError) as exc:  # ValueError: an address it cannot read
            raise LineslamError(f"cannot reach the Dask scheduler: {exc}") from None

        def close():
            client.close()
            if cluster is not None:
                cluster.close()

        return client.get_executor(pure=False), close
    if workers == 1:
        return None, lambda: None
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=workers)
    return pool, pool.shutdown

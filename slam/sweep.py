"""Monte Carlo comparison of back ends and noise policies (``lineslam compare``).

Run i draws its own scanner (systematic parameters within the bounds the inflated policy
assumes), odometry noise and measurement noise, all from the seed ``S + i``; the same simulated
data goes through every back end x policy pair (the data are regenerated from the same seed, so
they are identical). Runs execute on any ``concurrent.futures``-style executor: a local process
pool, or a Dask cluster's executor. A run that raises inside a back end is recorded as a
failure; a task whose *worker* died is resubmitted.
"""

from __future__ import annotations

import math
import traceback
import warnings
from dataclasses import dataclass

import numpy as np

from features import LineslamError

VERDICTS = ("consistent", "optimistic", "conservative")


@dataclass(frozen=True)
class RunTask:
    """Everything one Monte Carlo run needs (picklable; the seed is explicit)."""

    scenario: str
    seed: int
    pairs: tuple  # ((backend, noise), ...)
    steps: int | None = None


def run_task(task: RunTask) -> dict:
    """One Monte Carlo run: a drawn scanner and noise from ``task.seed``, every pair on the
    same data. Never raises for a back end's failure: it is recorded per pair."""
    from features import SystematicParams
    from scenarios.library import build_scenario
    from sensors.pls_model import ScannerErrorModel
    from slam.metrics import per_step_metrics
    from slam.run import (
        SimulatedSource,
        default_extraction,
        finish_backend,
        make_backend,
        run_slam,
        summarize,
    )

    scenario = build_scenario(task.scenario)
    scanner = ScannerErrorModel.draw(np.random.default_rng([task.seed, 1]), SystematicParams())
    out = {
        "seed": task.seed,
        "scanner": {
            "r_b": scanner.r_b,
            "k": scanner.k,
            "w": scanner.w,
            "band_width": scanner.band_width,
            "warmup_drift": scanner.warmup_drift,
        },
        "pairs": {},
    }
    for backend_name, noise in task.pairs:
        key = f"{backend_name}/{noise}"
        try:
            source = SimulatedSource(scenario, seed=task.seed, steps=task.steps, scanner=scanner)
            extraction = default_extraction(noise)
            backend = make_backend(
                backend_name, source.poses[0].as_array(), scenario.T_robot_laser, extraction
            )
            result = finish_backend(run_slam(source, backend, extraction), backend, backend_name)
            summary = summarize(
                result, {"backend": backend_name, "noise": noise}, source.true_lines
            )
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


def run_sweep(tasks: list[RunTask], executor=None, progress=None, retries: int = 2) -> list[dict]:
    """Run the tasks (on ``executor`` if given, else here), in seed order; a task whose worker
    died is resubmitted up to ``retries`` times."""
    if executor is None:
        results = []
        for task in tasks:
            results.append(run_task(task))
            if progress is not None:
                progress()
        return results
    pending = {executor.submit(run_task, t): (t, 0) for t in tasks}
    done: dict[int, dict] = {}
    while pending:
        from concurrent.futures import FIRST_COMPLETED, wait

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
    return [done[t.seed] for t in tasks]


def verdict(anees_mean: float, band) -> str:
    low, high = band
    if anees_mean > high:
        return "optimistic"
    if anees_mean < low:
        return "conservative"
    return "consistent"


def aggregate(results: list[dict], pairs) -> dict:
    """Per pair: ANEES per step with the chi2 band for the runs that succeeded, and the
    accuracy, consistency and failure statistics of issue 7."""
    from slam.metrics import chi2_band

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


def compare_markdown(summary: dict, meta: dict) -> str:
    lines = [
        "# lineslam compare",
        "",
        f"Scenario `{meta['scenario']}`, {summary['runs']} runs (seeds {meta['seed']}–"
        f"{meta['seed'] + summary['runs'] - 1}), each with its own scanner drawn within the "
        "inflated policy's bounds, its own odometry and measurement noise; the same data for "
        "every pair.",
        "",
        "| back end | noise | ANEES (95 % band) | steps in band | first step above | NIS/dof |"
        " ATE mean / p90 [m] | final err. [m] | map d median [cm] | failures | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in summary["pairs"]:
        if not p["runs_ok"]:
            lines.append(
                f"| {p['backend']} | {p['noise']} | — | — | — | — | — | — | — | "
                f"{len(p['failures'])} | all runs failed |"
            )
            continue
        nis = "n/a" if p["nis_per_dof_mean"] is None else f"{p['nis_per_dof_mean']:.2f}"
        lines.append(
            f"| {p['backend']} | {p['noise']} | {p['anees_pose_mean']:.2f} ({p['band'][0]:.2f}–"
            f"{p['band'][1]:.2f}) | {p['in_band_fraction']:.0%} | {p['first_exceed_step']} | "
            f"{nis} | {p['ate_rmse_m_mean']:.3f} / {p['ate_rmse_m_p90']:.3f} | "
            f"{p['final_position_error_m_mean']:.3f} | {100 * p['map_d_median_m_mean']:.1f} | "
            f"{len(p['failures'])} | {p['verdict']} |"
        )
    biased = [p for p in summary["pairs"] if p.get("bias")]
    if biased:
        lines += [
            "",
            "Scanner parameters estimated as states (bias-state), over the runs: the mean "
            "estimate ± the mean sd, the true mean, the mean squared error in sigmas (1 when "
            "the sd is honest), and the runs within 3σ. The truth of k is the global slope of "
            "the range error: 0 for the banded scanners drawn here.",
            "",
            "| back end | parameter | estimate ± sd | truth | error² [σ²] | within 3σ |",
            "|---|---|---|---|---|---|",
        ]
        for p in biased:
            for name, b in p["bias"].items():
                scale, unit = (1.0, "") if name == "k" else (100.0, " cm")
                sq = (
                    "n/a"
                    if b["error_sigmas_sq_mean"] is None
                    else f"{b['error_sigmas_sq_mean']:.1f}"
                )
                within = "n/a" if b["within_3_sigma"] is None else f"{b['within_3_sigma']:.0%}"
                lines.append(
                    f"| {p['backend']} | {name} | {scale * b['estimate_mean']:.4f} ± "
                    f"{scale * b['std_mean']:.4f}{unit} | {scale * b['truth_mean']:.4f}{unit} | "
                    f"{sq} | {within} |"
                )
    lines += ["", "![ANEES](anees.png)", "", "![ATE](ate.png)", "", "## Verdicts", ""]
    for p in summary["pairs"]:
        if not p["runs_ok"]:
            continue
        words = {
            "consistent": "its mean ANEES lies inside the band: its covariance matches its errors",
            "optimistic": "its mean ANEES lies above the band: it believes itself more accurate "
            "than it is",
            "conservative": "its mean ANEES lies below the band: it is more accurate than it "
            "believes",
        }[p["verdict"]]
        lines.append(
            f"- **{p['backend']} / {p['noise']}: {p['verdict']}** — {words} (ANEES "
            f"{p['anees_pose_mean']:.2f} against {p['band'][0]:.2f}–{p['band'][1]:.2f}; "
            f"{p['in_band_fraction']:.0%} of the steps inside)."
        )
    return "\n".join(lines) + "\n"

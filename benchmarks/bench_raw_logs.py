"""Benchmark of mapping the raw Freiburg logs as users have them (``.clf.bz2``, wheel
odometry): each log x configuration is replayed in its own process with ``lineslam replay
--relations`` and scored by the relations metric (mean ± std of the translational and
rotational error, relations matched), with the landmarks, the run time and the real-time
factor. The matrix is every back end x noise policy with replay's defaults otherwise (the ICP
front end, keyframes, loop closure where the back end holds it), and the EKF on the odometry
alone (no front end, every scan) for reference; ``--backends``, ``--noise`` and ``--logs``
narrow it (``--no-reference`` drops the odometry rows; ``--laser-only`` maps with the laser
alone, ``--odometry none``), ``--workers`` replays that many at once
(the times are then pessimistic). Batch and EKF rows also carry the relative-pose NEES of the
relations against χ²(3) (batch: from the joint marginals; EKF: from its pose clones), its mean,
median and the fraction inside the 95 % interval, and EKF rows the most clones held at once.
Writes the ``slam.raw_logs`` section of ``benchmarks/results.json`` (``--section`` another);
skips when ../shared/datasets is absent."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench_features import RESULTS, write_section
from bench_replay import run_cli

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
LOGS = ("aces", "fr079", "intel")
#: a replay that takes longer than this is stopped and reported as such (seconds)
TIME_LIMIT = 3600.0
BACKENDS = ("ekf", "isam2", "batch")
NOISE = ("naive", "inflated", "bias-state")


def replay(
    name: str,
    backend: str,
    noise: str,
    reference: bool = False,
    limit: float = TIME_LIMIT,
    odometry: str = "log",
) -> dict:
    """One replay of a raw log in its own process (stopped after TIME_LIMIT seconds): with
    replay's defaults, or with ``reference`` on the odometry alone (no front end, no
    keyframes); ``odometry`` ``none`` maps with the laser alone."""
    argv = [
        sys.executable,
        "-m",
        "slam.cli",
        "replay",
        str(DATASETS / "carmen-raw" / f"{name}.clf.bz2"),
    ]
    argv += ["--relations", str(DATASETS / "relations" / f"{name}.relations")]
    argv += ["--backend", backend, "--noise", noise]
    argv += ["--front-end", "none", "--keyframes", "every"] if reference else []
    argv += ["--odometry", odometry, "--json", "--quiet"]
    row = {
        "log": name,
        "backend": backend,
        "noise": noise,
        "reference": reference,
        "odometry": odometry,
    }
    s = run_cli(argv, limit)
    if "error" in s or "timed_out_after_s" in s:
        return {**row, **s}
    r = s["relations"]
    return {
        **row,
        "steps": s["steps"],
        "landmarks": s["landmarks"],
        "relations_matched": r["matched"],
        "relations_total": r["total"],
        "trans_abs_mean_m": r["trans_abs_mean_m"],
        "trans_abs_std_m": r["trans_abs_std_m"],
        "rot_abs_mean_deg": r["rot_abs_mean_deg"],
        "rot_abs_std_deg": r["rot_abs_std_deg"],
        "runtime_s": s["runtime_s"],
        "real_time_factor": s["real_time_factor"],
        "front_end": s.get("front_end"),
        "keyframes": s.get("keyframes"),
        "loop_closure": s.get("loop_closure"),
        # the relative-pose NEES against chi2(3) (batch: the joint marginals; EKF: its clones)
        "clones_max": r.get("clones_max"),
        "relative_nees_mean": (r.get("nees") or {}).get("mean"),
        "relative_nees_median": (r.get("nees") or {}).get("median"),
        "relative_nees_in_95_fraction": (r.get("nees") or {}).get("in_interval_fraction"),
        "relative_nees_above_fraction": (r.get("nees") or {}).get("above_fraction"),
    }


def describe(r: dict) -> str:
    head = (
        f"{r['log']:6s} {r['backend']:6s} {r['noise']:10s}"
        + (" odometry alone" if r["reference"] else "")
        + (" laser only" if r.get("odometry") == "none" else "")
    )
    if "timed_out_after_s" in r:
        return f"{head} stopped after {r['timed_out_after_s']:.0f} s"
    if "error" in r:
        return f"{head} failed: {r['error']}"
    nees = ""
    if r.get("relative_nees_mean") is not None:
        nees = (
            f"  NEES mean {r['relative_nees_mean']:.2f}, "
            f"{r['relative_nees_in_95_fraction']:.0%} in its 95 % interval"
        )
    return (
        f"{head} relations {r['trans_abs_mean_m']:.3f} ± {r['trans_abs_std_m']:.3f} m, "
        f"{r['rot_abs_mean_deg']:.2f} ± {r['rot_abs_std_deg']:.2f}° "
        f"({r['relations_matched']}/{r['relations_total']})  {r['landmarks']} landmarks  "
        f"{r['runtime_s']:.0f} s ({r['real_time_factor']:.1f}x real time){nees}"
    )


def main() -> None:
    from concurrent.futures import ThreadPoolExecutor

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", default=",".join(LOGS))
    parser.add_argument("--noise", default=",".join(NOISE), help="comma-separated policies")
    parser.add_argument("--backends", default=",".join(BACKENDS), help="comma-separated")
    parser.add_argument("--workers", type=int, default=1, help="replays at once (1)")
    parser.add_argument("--time-limit", type=float, default=TIME_LIMIT, help="s per replay")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--section", default="slam.raw_logs", help="results.json section")
    parser.add_argument(
        "--no-reference", action="store_true", help="without the odometry-alone EKF rows"
    )
    parser.add_argument(
        "--laser-only",
        action="store_true",
        help="map with the laser alone (--odometry none; no odometry-alone rows)",
    )
    args = parser.parse_args()
    odometry = "none" if args.laser_only else "log"
    if not (DATASETS / "carmen-raw").is_dir():
        print(f"bench_raw_logs: skipped, {DATASETS / 'carmen-raw'} is absent", file=sys.stderr)
        return
    jobs = []
    for name in args.logs.split(","):
        if not (args.no_reference or args.laser_only):
            jobs.append((name, "ekf", "inflated", True, args.time_limit))
        for noise in args.noise.split(","):
            jobs += [
                (name, backend, noise, False, args.time_limit, odometry)
                for backend in args.backends.split(",")
            ]
    with ThreadPoolExecutor(args.workers) as pool:  # each replay is its own process
        rows = []
        for r in pool.map(lambda job: replay(*job), jobs):
            rows.append(r)
            print(describe(r), flush=True)
    write_section(
        args.out,
        args.section,
        {
            "logs": "../shared/datasets/carmen-raw (raw wheel odometry), scored by "
            "../shared/datasets/relations",
            "measured_with": "lineslam replay LOG.clf.bz2 --relations R --backend B --noise N "
            f"--odometry {odometry} --json (replay's defaults otherwise); {args.workers} "
            "replays at once",
            "runs": rows,
        },
    )


if __name__ == "__main__":
    main()

"""Benchmark of mapping the raw Freiburg logs as users have them (``.clf.bz2``, wheel
odometry): each log x configuration is replayed in its own process with ``lineslam replay
--relations`` and scored by the relations metric (mean ± std of the translational and
rotational error, relations matched), with the landmarks, the run time and the real-time
factor. A configuration is back end / noise policy / front end / loop closure; the default
matrix is the EKF and iSAM2 with the point-to-line ICP front end (iSAM2 also with loop
closure), inflated noise, and the odometry-only EKF for reference. ``--backends``, ``--noise``
and ``--logs`` widen or narrow it. Writes the ``slam.raw_logs`` section of
``benchmarks/results.json``; skips when ../shared/datasets is absent."""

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
#: (back end, front end, loop closure) of the default matrix
DEFAULT = (
    ("ekf", "none", False),
    ("ekf", "icp", False),
    ("isam2", "icp", False),
    ("isam2", "icp", True),
)


def replay(name: str, backend: str, noise: str, front_end: str, loop_closure: bool) -> dict:
    """One replay of a raw log in its own process (stopped after TIME_LIMIT seconds)."""
    argv = [
        sys.executable,
        "-m",
        "slam.cli",
        "replay",
        str(DATASETS / "carmen-raw" / f"{name}.clf.bz2"),
    ]
    argv += ["--relations", str(DATASETS / "relations" / f"{name}.relations")]
    argv += ["--backend", backend, "--noise", noise, "--front-end", front_end]
    argv += ["--loop-closure"] if loop_closure else []
    argv += ["--json", "--quiet"]
    row = {
        "log": name,
        "backend": backend,
        "noise": noise,
        "front_end": front_end,
        "loop_closure": loop_closure,
    }
    s = run_cli(argv, TIME_LIMIT)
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
        "front_end_report": s.get("front_end"),
        "loop_closure_report": s.get("loop_closure"),
    }


def describe(r: dict) -> str:
    head = (
        f"{r['log']:6s} {r['backend']:6s} {r['noise']:9s} front end {r['front_end']:4s} "
        f"loops {'yes' if r['loop_closure'] else 'no ':3s}"
    )
    if "timed_out_after_s" in r:
        return f"{head} stopped after {r['timed_out_after_s']:.0f} s"
    if "error" in r:
        return f"{head} failed: {r['error']}"
    return (
        f"{head} relations {r['trans_abs_mean_m']:.3f} ± {r['trans_abs_std_m']:.3f} m, "
        f"{r['rot_abs_mean_deg']:.2f} ± {r['rot_abs_std_deg']:.2f}° "
        f"({r['relations_matched']}/{r['relations_total']})  {r['landmarks']} landmarks  "
        f"{r['runtime_s']:.0f} s ({r['real_time_factor']:.1f}x real time)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", default=",".join(LOGS))
    parser.add_argument("--noise", default="inflated", help="comma-separated noise policies")
    parser.add_argument(
        "--backends",
        default=None,
        help="comma-separated back ends, each with the ICP front end (and loop closure for "
        "isam2 and batch); default: the matrix of DEFAULT",
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if not (DATASETS / "carmen-raw").is_dir():
        print(f"bench_raw_logs: skipped, {DATASETS / 'carmen-raw'} is absent", file=sys.stderr)
        return
    if args.backends:
        from slam.registry import ESTIMATORS

        matrix = [(b, "icp", ESTIMATORS[b].pose_constraints) for b in args.backends.split(",")]
    else:
        matrix = list(DEFAULT)
    rows = []
    for name in args.logs.split(","):
        for noise in args.noise.split(","):
            for backend, front_end, loops in matrix:
                r = replay(name, backend, noise, front_end, loops)
                rows.append(r)
                print(describe(r), flush=True)
    write_section(
        args.out,
        "slam.raw_logs",
        {
            "logs": "../shared/datasets/carmen-raw (raw wheel odometry), scored by "
            "../shared/datasets/relations",
            "runs": rows,
        },
    )


if __name__ == "__main__":
    main()

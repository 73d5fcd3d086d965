"""Benchmark of the line map on the raw Freiburg logs, as published and moved into a far world
frame: each log is replayed with ``lineslam replay --relations`` at its defaults, once as it
is and once with every pose moved by (4 km, -2.5 km, 37°) (:func:`sensors.carmen.move_log`),
or with ``--frames all`` into each of :data:`FRAMES` (the section ``slam.map_quality_frames``),
and scored by the relations error, the real-time factor and the map's support by the log's
returns (the fraction of drawn wall length within 10 cm of a return, and the unsupported
metres: ``summary.json`` ``map``). ``--workers`` replays that many at once (the times are then
pessimistic). Writes the ``slam.map_quality`` section of ``benchmarks/results.json``; skips
when ../shared/datasets is absent."""

from __future__ import annotations

import argparse
import math
import platform
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from bench_features import RESULTS, write_section
from bench_replay import run_cli

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
LOGS = ("aces", "fr079", "intel")
#: the far frame the moved logs are carried to: (x m, y m, theta deg)
FAR = (4000.0, -2500.0, 37.0)
#: the frames of ``--frames all``: the far one, a near one, two turned by 90° and -60°, and the
#: log turned about the origin: round-off that differs from frame to frame can change
#: a decision of the mapper (a closure accepted or not), and a log's figure is then the spread
FRAMES = (
    FAR,
    (100.0, 50.0, 10.0),
    (-300.0, 200.0, 90.0),
    (1000.0, 1000.0, -60.0),
    (0.0, 0.0, 180.0),
)
TIME_LIMIT = 3600.0


def replay(name: str, path: Path, frame: str) -> dict:
    """One default replay of ``path`` (the log ``name``) in its own process."""
    argv = [sys.executable, "-m", "slam.cli", "replay", str(path)]
    argv += ["--relations", str(DATASETS / "relations" / f"{name}.relations"), "--json", "--quiet"]
    row = {"log": name, "frame": frame}
    s = run_cli(argv, TIME_LIMIT)
    if "error" in s or "timed_out_after_s" in s:
        return {**row, **s}
    r, m = s["relations"], s["map"]
    return {
        **row,
        "trans_abs_mean_m": r["trans_abs_mean_m"],
        "trans_abs_std_m": r["trans_abs_std_m"],
        "rot_abs_mean_deg": r["rot_abs_mean_deg"],
        "relations_matched": r["matched"],
        "landmarks": s["landmarks"],
        "walls": m["walls"],
        "drawn_m": m["drawn_m"],
        "backed_fraction": m["backed_fraction"],
        "unsupported_m": m["unsupported_m"],
        "loop_closures": s["loop_closure"]["closures"],
        "runtime_s": s["runtime_s"],
        "real_time_factor": s["real_time_factor"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", default=",".join(LOGS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--frames", choices=("far", "all"), default="far")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if not (DATASETS / "carmen-raw").exists():
        print("bench_map: ../shared/datasets is absent; skipped")
        return
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from features import Pose2
    from sensors.carmen import move_log

    frames = (FAR,) if args.frames == "far" else FRAMES
    logs = [s.strip() for s in args.logs.split(",") if s.strip()]
    start = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    with tempfile.TemporaryDirectory() as tmp:
        jobs = []
        for name in logs:
            raw = DATASETS / "carmen-raw" / f"{name}.clf.bz2"
            jobs.append((name, raw, "as published"))
            for i, (x, y, deg) in enumerate(frames):
                moved = Path(tmp) / f"{name}-moved-{i}.clf"
                move_log(raw, moved, Pose2(x, y, math.radians(deg)))
                jobs.append((name, moved, f"moved by {(x, y, deg)}"))
        with ThreadPoolExecutor(max_workers=args.workers) as pool:
            rows = list(pool.map(lambda job: replay(*job), jobs))
    section = {
        "measured_with": "lineslam replay LOG --relations R --json (every option at its "
        "default), each log as published and moved by "
        + ("(4 km, -2.5 km, 37 deg)" if args.frames == "far" else f"each of {FRAMES} (m, m, deg)")
        + f"; {args.workers} replays at once",
        "machine": {
            "processor": platform.processor() or platform.machine(),
            "python": sys.version.split()[0],
        },
        "utc_start": start,
        "utc_end": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "runs": rows,
    }
    name = "slam.map_quality" if args.frames == "far" else "slam.map_quality_frames"
    write_section(args.out, name, section)
    for r in rows:
        if "error" in r or "timed_out_after_s" in r:
            print(f"{r['log']:6} {r['frame']:36} {r.get('error') or r}")
            continue
        print(
            f"{r['log']:6} {r['frame']:36} relations {r['trans_abs_mean_m']:.4f} m, "
            f"{r['walls']} walls, {r['drawn_m']:.0f} m drawn, "
            f"{100 * r['backed_fraction']:.1f} % backed ({r['unsupported_m']:.1f} m unsupported), "
            f"{r['real_time_factor']:.0f}x real time"
        )


if __name__ == "__main__":
    main()

"""Benchmark of the raw Freiburg logs at a lower scan rate: each log thinned to every 3rd and
every 4th scan (:func:`sensors.carmen.thin_log`; about 0.6 and 0.8 s between scans, as a
building logged at one scan in 0.7 s has it), replayed with replay's defaults and scored by the
relations both of whose stamps are kept scans; the whole log is scored by the same relations,
so that each thinned row has its own baseline. A thinned log turns tens of degrees between two
scans, with the wheels' turn up to 15° from the scanner's: what it measures is the front end's
basin, its score over what the reference saw, and its rescue (``slam/frontend/scan_matching.py``).

``--config FILE`` replays with a configuration (for example the rescue off:
``[front_end.matching] rescue_turns = []``; ``--thinned-only`` leaves the whole-log rows
out), ``--section`` names the results.json section
(``slam.sparse_logs``), ``--workers`` replays that many at once. Skips when ../shared/datasets
is absent."""

from __future__ import annotations

import argparse
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from bench_features import RESULTS, write_section
from bench_raw_logs import DATASETS, LOGS, TIME_LIMIT
from bench_replay import run_cli

from sensors.carmen import read_carmen, thin_log
from slam.evaluation.relations import Relations, match_stamps, read_relations, write_relations

EVERY = (3, 4)
#: a relation's stamp is a kept scan's within this (s): the stamps as printed, to the
#: microsecond, against a millisecond between Intel's bunched scans
EXACT = 1e-5


def thinned(name: str, every: int, work: Path) -> tuple[Path, Path, int]:
    """The log thinned to every ``every``-th scan and the relations whose two stamps are
    kept scans (exactly: a log whose stamps come in bursts a millisecond apart, as Intel's,
    would otherwise pair a relation with a neighbouring scan). Returns the two paths and the
    number of relations."""
    log_path = work / f"{name}-every{every}.clf"
    thin_log(DATASETS / "carmen-raw" / f"{name}.clf.bz2", log_path, every)
    stamps = np.array([r.scan.stamp for r in read_carmen(log_path).readings])
    relations = read_relations(DATASETS / "relations" / f"{name}.relations")
    keep = (match_stamps(stamps, relations.t1, EXACT) >= 0) & (
        match_stamps(stamps, relations.t2, EXACT) >= 0
    )
    rel_path = work / f"{name}-every{every}.relations"
    write_relations(
        rel_path, Relations(relations.t1[keep], relations.t2[keep], relations.delta[keep])
    )
    return log_path, rel_path, int(keep.sum())


def replay(log: Path, relations: Path, config: Path | None, limit: float) -> dict:
    """One default replay in its own process, scored by ``relations``."""
    argv = [sys.executable, "-m", "slam.cli", "replay", str(log), "--relations", str(relations)]
    argv += ["--config", str(config)] if config else []
    s = run_cli(argv + ["--json", "--quiet"], limit)
    if "error" in s or "timed_out_after_s" in s:
        return s
    r = s["relations"]
    return {
        "scans": s["steps"],
        "trans_abs_mean_m": r["trans_abs_mean_m"],
        "rot_abs_mean_deg": r["rot_abs_mean_deg"],
        "relative_nees_in_95_fraction": (r.get("nees") or {}).get("in_interval_fraction"),
        "front_end": s.get("front_end"),
        "loop_closure": s.get("loop_closure"),
        "runtime_s": s["runtime_s"],
    }


def describe(row: dict) -> str:
    def one(r: dict) -> str:
        if "error" in r or "timed_out_after_s" in r:
            return f"failed: {r.get('error') or r}"
        fe = r.get("front_end") or {}
        return (
            f"{r['trans_abs_mean_m']:.3f} m, {r['rot_abs_mean_deg']:.2f}° "
            f"(rescued {fe.get('rescued', 0)}, odometry alone {fe.get('odometry', 0)})"
        )

    whole = f"; whole log {one(row['whole'])}" if row["whole"] else ""
    return (
        f"{row['log']:6s} every {row['every']} ({row['relations']} relations): thinned "
        f"{one(row['thinned'])}{whole}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", default=",".join(LOGS))
    parser.add_argument("--every", default=",".join(map(str, EVERY)), help="comma-separated")
    parser.add_argument("--config", type=Path, default=None, help="a TOML for every replay")
    parser.add_argument(
        "--thinned-only", action="store_true", help="no whole-log rows (a configuration's)"
    )
    parser.add_argument("--workers", type=int, default=2, help="replays at once (2)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--section", default="slam.sparse_logs", help="results.json section")
    args = parser.parse_args()
    if not (DATASETS / "carmen-raw").is_dir():
        print(f"skipped: {DATASETS / 'carmen-raw'} is absent")
        return
    logs = [n for n in args.logs.split(",") if n]
    every = [int(n) for n in args.every.split(",") if n]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        cases = [(name, n, *thinned(name, n, work)) for name in logs for n in every]
        jobs = [(log, rel) for _, _, log, rel, _ in cases]
        if not args.thinned_only:
            jobs += [
                (DATASETS / "carmen-raw" / f"{name}.clf.bz2", rel) for name, _, _, rel, _ in cases
            ]
        with ThreadPoolExecutor(max_workers=max(1, args.workers)) as pool:
            out = list(pool.map(lambda job: replay(*job, args.config, TIME_LIMIT), jobs))
    rows = []
    for k, (name, n, _, _, count) in enumerate(cases):
        row = {"log": name, "every": n, "relations": count}
        row.update(thinned=out[k], whole=out[len(cases) + k] if len(out) > len(cases) else None)
        rows.append(row)
        print(describe(row))
    write_section(
        args.out,
        args.section,
        {
            "rows": rows,
            "config": args.config.read_text() if args.config else "defaults",
            "workers": args.workers,
        },
    )


if __name__ == "__main__":
    main()

"""Benchmark of the scan-matching front end's own covariance on the raw Freiburg logs: each log's
scans through the front end alone (``slam.frontend.scan_matching.ScanMatcher`` with the log's range
quantum, as ``replay`` builds it, fused with the wheel odometry), the increments composed with
their covariances from each relation's first stamp to its second, and the composed relative
pose scored against the relation: translational error, the composed covariance's position sd
and the relative-pose NEES against χ²(3), binned by the number of scans the relation spans.
No map is involved: the figures say whether the per-match floor of the front end's covariance
grows with the span as the errors do. Relations whose second stamp comes before the first in
the log's scan order, or that span more than ``--max-scans`` scans, are left out (counted).
Writes the ``slam.front_end_relations`` section of ``benchmarks/results.json``; skips when
../shared/datasets is absent."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
from bench_features import RESULTS, write_section

from sensors.carmen import read_carmen
from slam.core.models import composed_with_covariance
from slam.evaluation.relations import (
    DEFAULT_TOLERANCE,
    matched_pairs,
    nees_summary,
    read_relations,
    relative_nees,
    relative_poses,
)
from slam.frontend.scan_matching import ScanMatchConfig, ScanMatcher
from slam.jobs.replay import log_extraction
from slam.sources import LogSource

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
LOGS = ("aces", "fr079", "intel")
#: span bins, in scans: [lo, hi)
BINS = ((1, 4), (4, 8), (8, 16), (16, 64))


def front_end_chain(name: str) -> tuple[np.ndarray, list, dict]:
    """The log's stamps, the front end's increments (delta, cov) from each scan to the next,
    and the front end's report."""
    log = read_carmen(DATASETS / "carmen-raw" / f"{name}.clf.bz2")
    source = LogSource(log, "log")
    extraction, _ = log_extraction(log, "inflated")
    matcher = ScanMatcher(
        source.T_robot_laser, ScanMatchConfig.for_scanner(extraction.systematic.q_r)
    )
    increments = []
    for step in source:
        odometry = matcher.increment(step.odometry, step.scan)
        if step.odometry is not None:
            increments.append((odometry.delta, odometry.cov))
    return source.stamps, increments, matcher.report()


def composed(increments, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """The increments from step i to step j composed (mean and first-order covariance)."""
    pose, cov = np.zeros(3), np.zeros((3, 3))
    for delta, C in increments[i:j]:
        pose, cov = composed_with_covariance(pose, cov, delta, C)
    return pose, cov


def bench_log(name: str, max_scans: int) -> dict:
    start = time.perf_counter()
    stamps, increments, report = front_end_chain(name)
    relations = read_relations(DATASETS / "relations" / f"{name}.relations")
    i, j, ok = matched_pairs(stamps, relations, DEFAULT_TOLERANCE)
    forward = ok & (j > i)
    kept = forward & (j - i <= max_scans)
    rows = np.flatnonzero(kept)
    est, covs = zip(*(composed(increments, i[r], j[r]) for r in rows), strict=True)
    est, covs = np.array(est), np.array(covs)
    nees = relative_nees(relations.delta[rows], est, covs)
    err = relative_poses(relations.delta[rows], est)  # the relations metric's error
    trans = np.hypot(err[:, 0], err[:, 1])
    sd = np.sqrt(covs[:, 0, 0] + covs[:, 1, 1])
    span = (j - i)[rows]
    bins = []
    for a, b in BINS:
        m = (span >= a) & (span < b)
        if not m.any():
            continue
        summary = nees_summary(nees[m])
        bins.append(
            {
                "scans": [a, b],
                "relations": int(m.sum()),
                "scans_median": float(np.median(span[m])),
                "trans_err_median_m": float(np.median(trans[m])),
                "trans_err_rms_m": float(math.sqrt(np.mean(trans[m] ** 2))),
                "predicted_sd_median_m": float(np.median(sd[m])),
                "nees_median": summary["median"],
                "nees_mean": summary["mean"],
                "inside": summary["in_interval_fraction"],
                "above": summary["above_fraction"],
                "below": summary["below_fraction"],
            }
        )
    return {
        "relations": len(relations),
        "scored": int(rows.size),
        "left_out_backwards": int((ok & ~forward).sum()),
        "left_out_longer": int((forward & ~kept).sum()),
        "front_end": report,
        "bins": bins,
        "seconds": time.perf_counter() - start,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", default=",".join(LOGS))
    parser.add_argument("--max-scans", type=int, default=64)
    args = parser.parse_args()
    if not DATASETS.is_dir():
        print(f"bench_front_end: skipped ({DATASETS} is absent)")
        return
    section = {"max_scans": args.max_scans, "logs": {}}
    for name in args.logs.split(","):
        result = bench_log(name, args.max_scans)
        section["logs"][name] = result
        print(f"{name}: {result['scored']} relations scored ({result['front_end']})")
        for b in result["bins"]:
            print(
                f"  {b['scans'][0]:>2}-{b['scans'][1]:<2} scans: {b['relations']:4d} relations, "
                f"error {100 * b['trans_err_median_m']:.1f} cm (median) against a predicted sd "
                f"of {100 * b['predicted_sd_median_m']:.1f} cm; NEES median "
                f"{b['nees_median']:.2f}, {b['below']:.0%} below / {b['inside']:.0%} inside / "
                f"{b['above']:.0%} above"
            )
    write_section(RESULTS, "slam.front_end_relations", section)


if __name__ == "__main__":
    main()

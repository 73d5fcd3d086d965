"""Benchmark of the reference relations' own error on the raw Freiburg logs, and of the default
replay's relative-pose consistency with it counted.

For every relation spanning less than ``--max-span`` seconds, three measurements of the same
relative pose: the reference, the log's wheel odometry, and a point-to-line ICP of the two scans
alone (the replay's scan matcher for the log's scanner; a relation whose match fails is left
out). Grubbs' three-cornered hat (:mod:`slam.evaluation.reference_noise`) gives each one's error
sd. An ICP's answer depends on its seed where the scans constrain it weakly (along a corridor),
and shares the seed's error there: seeded with the odometry it shares the odometry's, which the
hat counts to the reference; seeded with the reference it shares the reference's, which the hat
counts to the odometry. Both are run, and the two estimates of the reference's error bracket
it. Then the default ``lineslam replay LOG --relations R`` (in process, for the joint
covariances) is scored by its relative-pose NEES per span bin, as it is and with the lower of
the two estimates of the reference's error (per component) added to each relation's
covariance, whatever its span (the reference's error is taken not to grow with the span).
Writes the ``slam.reference_noise`` section of
``benchmarks/results.json``; skips when ../shared/datasets is absent."""

from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from bench_features import RESULTS, write_section

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
LOGS = ("aces", "fr079", "intel")


def sd_row(variance) -> dict:
    """Variances (x, y m², θ rad²) as sds in cm and degrees (None where an estimate is < 0:
    two of the three errors are correlated)."""
    v = [float(x) for x in variance]
    sd = [math.sqrt(x) if x >= 0 else None for x in v]
    return {
        "x_cm": None if sd[0] is None else 100 * sd[0],
        "y_cm": None if sd[1] is None else 100 * sd[1],
        "theta_deg": None if sd[2] is None else math.degrees(sd[2]),
    }


def measure(name: str, max_span: float) -> dict:
    from sensors.carmen import read_carmen
    from slam.config import resolve
    from slam.core.se2 import relative_poses
    from slam.evaluation.reference_noise import nees_with_reference, reference_noise
    from slam.evaluation.relations import (
        DEFAULT_TOLERANCE,
        matched_pairs,
        nees_by_span,
        nees_summary,
        read_relations,
    )
    from slam.frontend.scan_matching import conjugate, laser_points
    from slam.jobs.replay import log_extraction, replay_log

    log = read_carmen(DATASETS / "carmen-raw" / f"{name}.clf.bz2")
    relations = read_relations(DATASETS / "relations" / f"{name}.relations")
    config = resolve("replay", None, {}, None)
    extraction, _ = log_extraction(log, config.noise, config.extraction.scanner)
    matcher = config.front_end.matcher(extraction.systematic.q_r)
    T_robot_laser = log.T_robot_laser
    T_laser_robot = T_robot_laser.inverse()
    stamps = np.array([r.scan.stamp for r in log.readings])
    odometry = np.array([r.T_world_robot for r in log.readings])
    i, j, ok = matched_pairs(stamps, relations, DEFAULT_TOLERANCE, 0.0)
    span = np.abs(relations.t2 - relations.t1)
    short = np.flatnonzero(ok & (span < max_span) & (i != j))
    pairs = []  # (relation, odometry's relative pose, the two scans' points), once
    for k in short:
        a, b = i[k], j[k]
        d_odo = relative_poses(odometry[a][None], odometry[b][None])[0]
        src = laser_points(log.readings[b].scan, matcher.min_range)
        dst = laser_points(log.readings[a].scan, matcher.min_range)
        pairs.append((k, d_odo, src, dst))
    hats = {}
    for seeded_by in ("odometry", "reference"):
        ref, odo, icp = [], [], []
        for k, d_odo, src, dst in pairs:
            guess = d_odo if seeded_by == "odometry" else relations.delta[k]
            seed, _ = conjugate(T_laser_robot, guess)
            x, _, _, n, score = matcher.match(src, dst, seed)
            if not matcher.good(n, score):
                continue
            d_icp, _ = conjugate(T_robot_laser, x)
            ref.append(relations.delta[k])
            odo.append(d_odo)
            icp.append(np.asarray(d_icp))
        hats[seeded_by] = reference_noise(np.array(ref), np.array(odo), np.array(icp))
    var_ref = np.clip(np.minimum(*(h["variance"]["reference"] for h in hats.values())), 0.0, None)

    started = time.perf_counter()
    result, summary, _, slam = replay_log(log, config, "log", relations=relations)
    runtime = time.perf_counter() - started
    # against the references as they are: the replay's own figures; with their error counted:
    # the same relative poses and covariances, the reference's variance added
    i, j, ok = matched_pairs(result.stamps, relations, DEFAULT_TOLERANCE, 0.0)
    steps = np.column_stack((i[ok], j[ok]))
    est, covs = slam.estimator.relative_poses(steps)
    counted = nees_with_reference(relations.delta[ok], est, covs, var_ref)
    counted[steps[:, 0] == steps[:, 1]] = np.nan  # both stamps on one pose: no relative pose
    spans = relations.t2[ok] - relations.t1[ok]

    def brief(s):
        return {"mean": s["mean"], "median": s["median"], "in_95": s["in_interval_fraction"]}

    def bins(by_span):
        return [
            {"span_s": b["span_s"], "count": b["count"], "in_95": b.get("in_interval_fraction")}
            for b in by_span
        ]

    return {
        "log": name,
        "short_relations": int(short.size),
        "max_span_s": max_span,
        "icp_seeded_by": {
            seeded_by: {
                "measured": h["count"],
                "sd": {who: sd_row(v) for who, v in h["variance"].items()},
            }
            for seeded_by, h in hats.items()
        },
        "reference_sd_counted": sd_row(var_ref),
        "replay": {
            "trans_abs_mean_m": summary["relations"]["trans_abs_mean_m"],
            "runtime_s": runtime,
            "nees": brief(summary["relations"]["nees"]),
            "nees_by_span": bins(summary["relations"]["nees_by_span"]),
            "nees_reference_counted": brief(nees_summary(counted)),
            "nees_by_span_reference_counted": bins(nees_by_span(spans, counted)),
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", default=",".join(LOGS))
    parser.add_argument("--max-span", type=float, default=1.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    if not DATASETS.is_dir():
        print(f"skipped: {DATASETS} is absent")
        return
    names = args.logs.split(",")
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    with ProcessPoolExecutor(args.workers) as pool:
        runs = list(pool.map(measure, names, [args.max_span] * len(names)))
    for run in runs:
        r = run["replay"]

        def text(sd):
            return ", ".join(
                "-" if sd[key] is None else f"{sd[key]:.{digits}f}"
                for key, digits in (("x_cm", 2), ("y_cm", 2), ("theta_deg", 3))
            )

        print(f"{run['log']}: {run['short_relations']} relations under {run['max_span_s']:g} s")
        for seeded_by, h in run["icp_seeded_by"].items():
            sd = h["sd"]
            print(
                f"  ICP seeded by the {seeded_by} ({h['measured']} matched): sd (x cm, y cm, "
                f"theta deg) reference {text(sd['reference'])}; odometry "
                f"{text(sd['odometry'])}; scan matching {text(sd['scan_matching'])}"
            )
        print(
            f"  NEES in 95 %: {r['nees']['in_95']:.3f} as it is, "
            f"{r['nees_reference_counted']['in_95']:.3f} with the reference's error "
            f"({text(run['reference_sd_counted'])}); by span "
            + ", ".join(
                f"{a['in_95']:.2f}/{b['in_95']:.2f}"
                for a, b in zip(r["nees_by_span"], r["nees_by_span_reference_counted"], strict=True)
            )
        )
    if not args.no_write:
        section = {
            "measured_with": "python benchmarks/bench_reference_noise.py "
            f"--max-span {args.max_span:g} (lineslam replay's defaults)",
            "method": "Grubbs' three-cornered hat over the relations under max-span: the "
            "reference, the log's odometry, an ICP of the two scans alone (seeded by the "
            "odometry, and by the reference); the NEES counts the lower reference estimate",
            "utc_start": started,
            "utc_end": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "runs": runs,
        }
        write_section(RESULTS, "slam.reference_noise", section)


if __name__ == "__main__":
    sys.exit(main())

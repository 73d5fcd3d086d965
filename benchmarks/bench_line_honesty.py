"""Benchmark of line honesty: how many extracted lines lie outside their own 3σ ellipse.

Every pose of each scenario's path (seeds 1, 2 and 3: enough lines that 1 % outside is told
from 0.27 %) is simulated with the scenario's own scanner model and with that scanner's
systematic errors removed (``ScannerErrorModel.ideal``: noise and 5 cm quanta stay), and the
lines extracted at the defaults (the end-beam rule ``ExtractionConfig.own_beams`` and the
calibrated incidence ``max_incidence``), with the end-beam rule alone and with neither rule,
are scored against the true lines of the walls their beams hit
(:mod:`slam.evaluation.line_honesty`): the fraction outside the χ²(2) 99.73 % quantile (11.83)
under the naive and the inflated policy. An honest covariance has 0.27 % outside.

Writes the ``features.line_honesty`` section of ``benchmarks/results.json``. Usage:
``python benchmarks/bench_line_honesty.py [--every N] [--seeds S,S,...] [--out PATH]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from datetime import UTC, datetime

from bench_features import RESULTS, machine, write_section

from features import ExtractionConfig
from scenarios.library import build_scenario, list_scenarios
from slam.evaluation.line_honesty import THREE_SIGMA_CHI2, LineScores, score_lines

POLICIES = ("naive", "inflated")
#: (own_beams, max_incidence) of the extractions compared: the defaults (both rules), the
#: end-beam rule alone, neither
RULES = (
    (True, ExtractionConfig().max_incidence),
    (True, 0.5 * math.pi),
    (False, 0.5 * math.pi),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--seeds", default="1,2,3")
    parser.add_argument("--out", default=RESULTS)
    args = parser.parse_args()
    seeds = [int(x) for x in args.seeds.split(",")]
    start = datetime.now(UTC)
    rows = []
    for name in (s["name"] for s in list_scenarios()):
        base = build_scenario(name)
        for scanner in ("scenario", "ideal"):
            scenario = base
            if scanner == "ideal":
                scenario = dataclasses.replace(base, scanner=base.scanner.ideal())
            for own, max_incidence in RULES:
                config = ExtractionConfig(own_beams=own, max_incidence=max_incidence)
                s = LineScores.joined(
                    [score_lines(scenario, config, POLICIES, args.every, seed) for seed in seeds]
                )
                row = {
                    "scenario": name,
                    "scanner": scanner,
                    "own_beams": own,
                    "max_incidence_deg": math.degrees(max_incidence),
                    **s.summary(),
                }
                rows.append(row)
                outside = ", ".join(
                    f"{p} {100 * v:.2f} %" for p, v in row["outside_3sigma"].items()
                )
                print(
                    f"{name:14s} {scanner:8s} own_beams={own!s:5s} max incidence "
                    f"{row['max_incidence_deg']:.0f}° {row['lines']:5d} lines, "
                    f"outside 3 sigma: {outside}"
                )
    write_section(
        args.out,
        "features.line_honesty",
        {
            "measured_with": f"python benchmarks/bench_line_honesty.py --every {args.every} "
            f"--seeds {args.seeds}",
            "threshold_chi2": THREE_SIGMA_CHI2,
            "runs": rows,
            "machine": machine(),
            "utc_start": start.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "utc_end": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        },
    )


if __name__ == "__main__":
    main()

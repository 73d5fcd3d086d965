"""The interim main job: lines with honest uncertainty from one simulated PLS scan.

Until the SLAM back ends exist (issues 4-5) ``lineslam demo`` runs the line extractor on one
scan of the default scenario (``corridor-loop``) from the simulated PLS — systematic range
errors, noise and 5 cm quantization — and reports every line with its eq. 11 standard
deviations, its worst-case systematic bound and how far it is from the true wall.
"""

from __future__ import annotations

import numpy as np

from features import (
    ExtractionConfig,
    NoisePolicy,
    extract_lines,
    line_through_points,
    line_to_child,
    wrap_angle,
)
from scenarios.library import DEFAULT_SCENARIO, build_scenario
from sensors.simulated_pls import SimulatedPLS

#: Which step of the default scenario's path the demo scans from (a corner of the loop).
DEMO_STEP = 150


def extract_demo_scan(seed: int = 7, policy: str = "inflated") -> dict:
    """Simulate one scan (seeded), extract lines, and compare them with the true walls."""
    rng = np.random.default_rng(seed)
    scenario = build_scenario(DEFAULT_SCENARIO)
    stamps, poses = scenario.timeline()
    T_world_laser = scenario.laser_poses([poses[DEMO_STEP]])[0]
    walls = scenario.world.walls
    pls = SimulatedPLS(scenario.scanner)
    sim = pls.measure(walls, T_world_laser, rng, stamp=float(stamps[DEMO_STEP]))
    scan, wall_ids = sim.scan, sim.wall_ids
    lines = extract_lines(scan, ExtractionConfig(policy=NoisePolicy.parse(policy)))
    rows = []
    for line in lines:
        hit, counts = np.unique(wall_ids[line.indices], return_counts=True)
        wall = int(hit[np.argmax(counts)])
        alpha_true, d_true = line_to_child(*line_through_points(*walls[wall]), T_world_laser)
        rows.append(
            {
                "alpha_deg": float(np.rad2deg(line.alpha)),
                "d_m": line.d,
                "n_points": line.n_points,
                "length_m": line.length,
                "sigma_alpha_deg": float(np.rad2deg(np.sqrt(line.cov_random[0, 0]))),
                "sigma_d_m": float(np.sqrt(line.cov_random[1, 1])),
                "bound_alpha_deg": float(np.rad2deg(line.bound.alpha)),
                "bound_d_m": line.bound.d,
                "error_alpha_deg": float(np.rad2deg(wrap_angle(line.alpha - alpha_true))),
                "error_d_m": line.d - d_true,
                "wall": wall,
            }
        )
    return {
        "source": f"one simulated PLS scan of the {DEFAULT_SCENARIO} scenario (systematic "
        "range errors, noise and 5 cm quantization)",
        "seed": seed,
        "policy": NoisePolicy.parse(policy).value,
        "pose_world": [T_world_laser.x, T_world_laser.y, T_world_laser.theta],
        "n_beams": scan.n_beams,
        "lines": rows,
    }


def describe_lines(result: dict) -> str:
    """The human summary printed by ``lineslam demo``."""
    head = (
        f"lineslam demo — {result['source']}\n"
        f"seed {result['seed']}, noise policy {result['policy']}, {result['n_beams']} beams, "
        f"{len(result['lines'])} lines\n\n"
        "  alpha[deg]   d[m]   pts  len[m]  σα[deg]  σd[cm]  boundα[deg] boundd[cm]"
        "  errα[deg] errd[cm]\n"
    )
    body = "".join(
        f"  {r['alpha_deg']:9.2f} {r['d_m']:6.3f} {r['n_points']:5d} {r['length_m']:6.2f}"
        f" {r['sigma_alpha_deg']:8.3f} {r['sigma_d_m'] * 100:7.2f} {r['bound_alpha_deg']:11.3f}"
        f" {r['bound_d_m'] * 100:10.2f} {r['error_alpha_deg']:10.3f} {r['error_d_m'] * 100:8.2f}\n"
        for r in result["lines"]
    )
    return head + body

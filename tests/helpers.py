"""Shared helpers of the test suite: synthetic segments and scans with known truth."""

from __future__ import annotations

import numpy as np

from features import Pose2, Scan, line_through_points, line_to_child
from sensors.quantizer import quantize_ranges
from sensors.raycast import cast_rays, pls_bearings


def segment(alpha: float, d: float, beta_first_deg: float, beta_last_deg: float, step_deg=0.5):
    """Noise-free bearings and ranges of the line (alpha, d) seen at incidence angles
    beta = phi - alpha from ``beta_first_deg`` to ``beta_last_deg`` (degrees)."""
    beta = np.deg2rad(np.arange(beta_first_deg, beta_last_deg + 1e-9, step_deg))
    phi = alpha + beta
    return phi, d / np.cos(beta)


def simulated_scan(walls, T_world_sensor: Pose2, rng, sigma_n=0.017, q_r=0.05, bearings=None):
    """A PLS-like scan (noise into a compensated truncating quantizer) plus the truth per beam.

    Returns (scan, wall_ids, true_ranges, true_lines_sensor) where ``true_lines_sensor[w]`` is
    wall w's (alpha, d) in the sensor frame.
    """
    bearings = pls_bearings() if bearings is None else bearings
    true_ranges, wall_ids = cast_rays(T_world_sensor, bearings, walls)
    ranges = quantize_ranges(true_ranges, rng, sigma_n=sigma_n, q_r=q_r)
    lines = [line_to_child(*line_through_points(*w), T_world_sensor) for w in walls]
    return Scan(bearings, ranges), wall_ids, true_ranges, lines

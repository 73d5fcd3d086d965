"""How honest the extractor's uncertainty is, against the truth of a simulation.

Every line extracted from a simulated scan is scored against the true line of the wall most of
its beams hit (:attr:`sensors.simulated_pls.SimulatedScan.wall_ids`; walls on one infinite
line are one line), in the laser frame: its error ``e = (alpha - alpha_true, d - d_true)``
and, per noise policy, ``eᵀ C⁻¹ e`` with ``C`` the covariance that policy gives the line. A
line is *outside* when that exceeds the χ²(2) quantile at 99.73 % (11.83: outside its own 3σ
ellipse); an honest covariance has 0.27 % of lines outside, a conservative one fewer. The
scans are those of a scenario's path (every ``every``-th pose) with its own scanner model,
seeded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from features import ExtractionConfig, LineslamError, NoisePolicy, Pose2, wrap_angle
from features.extraction import SharedExtraction
from features.geometry import line_to_child
from scenarios.library import Scenario
from scenarios.world import true_line_ids
from sensors.simulated_pls import SimulatedPLS
from slam.evaluation.metrics import most_hit_walls

#: the probability of a 3σ interval, and the χ²(2) quantile at it (-2 ln(1 - p))
THREE_SIGMA = 0.9973
THREE_SIGMA_CHI2 = -2.0 * math.log1p(-THREE_SIGMA)


@dataclass(frozen=True)
class LineScores:
    """The extracted lines of a set of scans against their true lines: ``errors`` (N, 2)
    (rad, m), ``nees`` per policy name (N,), ``n_points`` (N,) beams per line and ``purity``
    (N,) the fraction of a line's beams that hit its wall's infinite line (a beam without a
    return counts as not)."""

    errors: np.ndarray
    nees: dict
    n_points: np.ndarray
    purity: np.ndarray

    @classmethod
    def joined(cls, parts: list[LineScores]) -> LineScores:
        """The scores of several sets of scans (seeds) as one."""
        if not parts:
            raise LineslamError("joining line scores needs at least one set of them")
        return cls(
            np.concatenate([p.errors for p in parts]).reshape(-1, 2),
            {k: np.concatenate([p.nees[k] for p in parts]) for k in parts[0].nees},
            np.concatenate([p.n_points for p in parts]),
            np.concatenate([p.purity for p in parts]),
        )

    def outside(self, policy: str) -> float:
        """The fraction of lines outside their 3σ ellipse under ``policy``."""
        values = self.nees[policy]
        return float(np.mean(values > THREE_SIGMA_CHI2)) if values.size else float("nan")

    def summary(self) -> dict:
        """Counts and, per policy, the fraction outside 3σ and the median NEES."""
        return {
            "lines": int(self.errors.shape[0]),
            "impure_fraction": float(np.mean(self.purity < 1.0)) if self.purity.size else None,
            "outside_3sigma": {p: self.outside(p) for p in self.nees},
            "nees_median": {p: float(np.median(v)) for p, v in self.nees.items() if v.size},
        }


def true_line(walls_world: np.ndarray, wall: int, T_world_laser: Pose2) -> tuple[float, float]:
    """The infinite line of wall ``wall`` in the laser frame (normal form, d >= 0)."""
    (x0, y0), (x1, y1) = walls_world[wall]
    alpha = math.atan2(x1 - x0, -(y1 - y0))  # the normal of the direction (x1 - x0, y1 - y0)
    d = x0 * math.cos(alpha) + y0 * math.sin(alpha)
    if d < 0.0:
        alpha, d = alpha + math.pi, -d
    return line_to_child(alpha, d, T_world_laser)


def score_lines(
    scenario: Scenario,
    config: ExtractionConfig,
    policies=("naive", "inflated"),
    every: int = 10,
    seed: int = 0,
    steps: int | None = None,
) -> LineScores:
    """:class:`LineScores` of the lines extracted with ``config`` from the simulated scans of
    ``scenario`` at every ``every``-th pose of its path (the first ``steps`` poses)."""
    rng = np.random.default_rng(seed)
    _, poses = scenario.timeline()
    poses = poses[:steps:every]
    pls = SimulatedPLS(scenario.scanner)
    walls = np.asarray(scenario.world.walls, dtype=float)
    line_ids = true_line_ids(scenario.world.lines_world())
    extract = SharedExtraction()
    chosen = [NoisePolicy.parse(p) for p in policies]
    errors, n_points, purity = [], [], []
    nees = {p.value: [] for p in chosen}
    for pose in poses:
        T_world_laser = pose.compose(scenario.T_robot_laser)
        sim = pls.measure(walls, T_world_laser, rng, reflectivity=scenario.world.reflectivity)
        by_policy = {p: extract(sim.scan, replace(config, policy=p)) for p in chosen}
        lines = by_policy[chosen[0]]
        for n, wall in enumerate(most_hit_walls(lines, sim.wall_ids).tolist()):
            if wall < 0:
                continue
            line = lines[n]
            hits = sim.wall_ids[line.indices]
            hits = hits[hits >= 0]
            same_line = line_ids[hits] == line_ids[wall]  # collinear walls are one line
            alpha, d = true_line(walls, wall, T_world_laser)
            e = np.array([wrap_angle(line.alpha - alpha), line.d - d])
            errors.append(e)
            n_points.append(line.n_points)
            purity.append(float(np.sum(same_line)) / line.n_points)
            for p in chosen:
                nees[p.value].append(float(e @ np.linalg.solve(by_policy[p][n].cov, e)))
    return LineScores(
        np.array(errors).reshape(-1, 2),
        {p: np.array(v) for p, v in nees.items()},
        np.array(n_points, dtype=int),
        np.array(purity),
    )

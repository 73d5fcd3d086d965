"""What ``lineslam emulate`` streams: a scenario's simulated PLS scans at the scanner's rate,
and the robot's noisy dead reckoning, each from its own seeded draws."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import numpy as np

from scenarios.library import Scenario
from sensors.odometry import simulate_odometry
from sensors.simulated_pls import SimulatedPLS
from slam.core.models import dead_reckoning

#: the PLS's time between scans (s)
SCAN_PERIOD = 0.04


def emulated_scans(scenario: Scenario, seed: int) -> Iterator[np.ndarray]:
    """The ranges (m) of the scenario's scans, one every :data:`SCAN_PERIOD` along its path,
    by its simulated scanner (``numpy.random.default_rng(seed)``). The first scan is simulated
    at once: it loads the compiled ray caster, which would otherwise stall a serial loop for
    most of a second in the middle of the scanner's handshake."""
    stamps, poses = scenario.path.sample(SCAN_PERIOD)
    pls = SimulatedPLS(scenario.scanner)
    rng = np.random.default_rng(seed)

    def simulated():
        for stamp, pose in zip(stamps, scenario.laser_poses(poses), strict=True):
            yield pls.measure(scenario.world.walls, pose, rng, float(stamp)).scan.ranges

    stream = simulated()
    first = next(stream)
    return itertools.chain([first], stream)


def emulated_odometry(scenario: Scenario, seed: int) -> Iterator[tuple[float, float, float]]:
    """The laser's noisy dead reckoning (x, y, theta) at each scan of :func:`emulated_scans`
    (the scenario's odometry model, ``default_rng([seed, 2])``: the scans' draws stay the
    same with or without it); a live session puts it at the robot's origin."""
    stamps, poses = scenario.path.sample(SCAN_PERIOD)
    laser_poses = scenario.laser_poses(poses)
    rng = np.random.default_rng([seed, 2])
    increments = simulate_odometry(laser_poses, stamps, scenario.odometry, rng)
    return iter(map(tuple, dead_reckoning(laser_poses[0].as_array(), increments)))

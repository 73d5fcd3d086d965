"""Mapping a recorded CARMEN log: the log as a source of steps, and the replay of a whole log.

Two odometry modes:

- ``log`` — the robot poses logged on the laser lines are wheel odometry (raw logs): each step's
  increment is the relative pose between consecutive laser lines, with the covariance of the
  configured :class:`~sensors.odometry.OdometryModel`. There is no reference trajectory (score
  with the relations metric instead).
- ``synthetic`` — the logged poses are a SLAM result (the "corrected" logs): they become the
  reference trajectory, and the odometry is simulated from consecutive reference poses with the
  odometry model and a seed (:func:`sensors.odometry.simulate_odometry`); the summary's ATE is
  against the reference.

The scanners of these logs are SICK LMS 2xx reporting centimetres; :func:`lms_extraction` is
their extraction profile.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import fields, replace

import numpy as np

from features import ExtractionConfig, LineslamError, NoisePolicy, Pose2, SystematicParams
from sensors.carmen import CarmenLog
from sensors.odometry import Odometry, OdometryModel, relative_pose, simulate_odometry
from slam.run import StepInput

ODOMETRY_MODES = ("log", "synthetic")

#: Systematic range errors of a SICK LMS 2xx in centimetre mode (b = 0, q_r = 1 cm: it truncates
#: to whole centimetres). r_b, k and w were set so that, mapping with the logged reference poses
#: held fixed, the mean NIS per dof of the line updates is about 1: 1.04 on aces-corrected and
#: 0.93 on the first 1000 scans of fr079-corrected (half these values gave 1.6 and 1.5). r_b =
#: 3 cm is twice the data sheet's typical +-15 mm: the reference poses' own errors and the
#: clutter of real rooms add to the scanner's.
LMS_SYSTEMATIC = SystematicParams(r_b=0.03, k=0.02, w=0.014, b=0.0, q_r=0.01)
#: Range noise (m) of an LMS 2xx in centimetre mode: 5 mm (1 sigma, data sheet) and the 1 cm
#: quantum's 2.9 mm, with margin for the clutter of real rooms.
LMS_SIGMA_R = 0.01
#: The odometry noise model of replays (sub-sampled logs move about 1 m and turn up to 80° per
#: scan): rotation sigma 2.2 % of the rotation and 0.26°/m, translation sigma 1.4 % of the
#: distance.
REPLAY_ODOMETRY = OdometryModel(alpha1=0.0005, alpha2=2e-5, alpha3=0.0002, alpha4=2e-5)


class ReplayError(LineslamError):
    """A replay that cannot run as asked (bad odometry mode or noise model)."""


def log_extraction(log: CarmenLog, policy: str | NoisePolicy) -> tuple[ExtractionConfig, str]:
    """The extraction profile for a log's scanner and its name: a PLS when ``PARAM
    laser_front_laser_type`` says so, else an LMS (the scanner of every shipped log)."""
    if log.params.get("laser_front_laser_type", "").upper() == "PLS":
        return ExtractionConfig(policy=NoisePolicy.parse(policy)), "pls"
    return lms_extraction(policy), "lms"


def lms_extraction(policy: str | NoisePolicy, max_range: float = 50.0) -> ExtractionConfig:
    """The extraction profile of a SICK LMS 2xx (1 cm quanta, 0.5° or 1° beams). The split
    threshold of 5 cm is three times the LMS's noise plus its systematic spread."""
    return ExtractionConfig(
        max_range=max_range,
        sigma_r=LMS_SIGMA_R,
        split_threshold=0.05,
        systematic=LMS_SYSTEMATIC,
        policy=NoisePolicy.parse(policy),
    )


def parse_odometry_noise(text: str | None) -> OdometryModel:
    """``"alpha1=0.002,alpha3=0.004,wheel_base_error=0.01"`` -> an :class:`OdometryModel`
    (unnamed fields keep :data:`REPLAY_ODOMETRY`'s values; ``None`` or ``""`` gives it)."""
    if not text:
        return REPLAY_ODOMETRY
    names = {f.name for f in fields(OdometryModel)}
    values = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in names:
            raise ReplayError(
                f"--odometry-noise: {item.strip()!r} is not NAME=VALUE with NAME one of "
                + ", ".join(sorted(names))
            )
        try:
            values[name] = float(value)
        except ValueError:
            raise ReplayError(f"--odometry-noise: {name}={value!r} is not a number") from None
    try:
        return replace(REPLAY_ODOMETRY, **values)
    except LineslamError as exc:
        raise ReplayError(f"--odometry-noise: {exc}") from None


class LogSource:
    """Steps of a CARMEN log (see the module docstring for the odometry modes)."""

    def __init__(
        self,
        log: CarmenLog,
        odometry: str = "log",
        model: OdometryModel | None = None,
        seed: int = 0,
        steps: int | None = None,
    ):
        if odometry not in ODOMETRY_MODES:
            raise ReplayError(f"odometry must be one of {', '.join(ODOMETRY_MODES)}: {odometry!r}")
        self.log, self.mode = log, odometry
        self.model = REPLAY_ODOMETRY if model is None else model
        self.readings = log.readings[:steps] if steps is not None else log.readings
        if len(self.readings) < 2:
            raise ReplayError(f"{log.path}: a replay needs at least 2 scans")
        self.stamps = np.array([r.scan.stamp for r in self.readings])
        self.reference = np.array([r.T_world_robot for r in self.readings])
        poses = [Pose2(*p) for p in self.reference]
        if odometry == "synthetic":
            rng = np.random.default_rng(seed)
            self.odometry = simulate_odometry(poses, self.stamps, self.model, rng)
        else:
            self.odometry = []
            for k in range(1, len(poses)):
                delta = relative_pose(poses[k - 1], poses[k])
                self.odometry.append(
                    Odometry(float(self.stamps[k]), delta, self.model.increment_covariance(delta))
                )
        self.T_robot_laser = log.T_robot_laser
        self.pose0 = self.reference[0]
        self.true_lines = None  # a real world has no known lines
        self.wall_line_ids = None

    def __len__(self) -> int:
        return len(self.readings)

    def __iter__(self) -> Iterator[StepInput]:
        with_truth = self.mode == "synthetic"
        for k, reading in enumerate(self.readings):
            yield StepInput(
                float(self.stamps[k]),
                self.odometry[k - 1] if k else None,
                reading.scan,
                self.reference[k] if with_truth else None,
            )

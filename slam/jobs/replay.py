"""Replaying a recorded CARMEN log: the log's scanner profile, the odometry-noise option, and
:func:`replay_log`, the whole-log replay of ``lineslam replay``.

The scanners of the shipped logs are SICK LMS 2xx; :func:`lms_extraction` is their extraction
profile, for the range quantum read off each log (1 cm on Intel and FR079, 5 cm on ACES). A
scanner a log does not name as a SICK one (a ROS bag's LaserScan, a CARMEN log of another laser
type) maps with :func:`generic_extraction`. The odometry modes are those of
:class:`slam.sources.LogSource`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import fields, replace
from pathlib import Path

from features import ExtractionConfig, LineslamError, NoisePolicy, SystematicParams
from features.extraction import PLS_SIGMA_R, UNCALIBRATED_INCIDENCE, pls_profile
from sensors.carmen import CarmenLog
from sensors.odometry import OdometryModel
from sensors.quantizer import range_quantum
from slam.config import SlamConfig
from slam.core.estimator import PoseCloning, PoseGraph
from slam.core.result import RunResult
from slam.evaluation.metrics import summarize
from slam.evaluation.relations import (
    DEFAULT_TOLERANCE,
    FilterRelations,
    Relations,
    evaluate_relations,
    matched_pairs,
)
from slam.io.map_export import ScanKeeper
from slam.line_slam import LineSlam, build_line_slam
from slam.pipeline import Observers, run
from slam.sources import REPLAY_ODOMETRY, LogSource

#: Systematic range errors of a SICK LMS 2xx in centimetre mode (b = 0, q_r = 1 cm: it truncates
#: to whole centimetres). r_b, k and w were set so that, mapping the corrected logs with the
#: logged reference poses held fixed, the mean NIS per dof of the line updates is about 1 (the
#: figures are in docs/real-logs.md). r_b = 3 cm is twice the data sheet's typical +-15 mm: the
#: reference poses' own errors and the clutter of real rooms add to the scanner's.
LMS_SYSTEMATIC = SystematicParams(r_b=0.03, k=0.02, w=0.014, b=0.0, q_r=0.01)
#: The range step (m) of an LMS 2xx in centimetre mode, and of the PLS.
LMS_QUANTUM = 0.01
PLS_QUANTUM = SystematicParams().q_r
#: Range noise (m) of an LMS 2xx in centimetre mode: 5 mm (1 sigma, data sheet) and the 1 cm
#: quantum's 2.9 mm, with margin for the clutter of real rooms.
LMS_SIGMA_R = 0.01
#: Range noise (m) of a scanner nobody named: 3 cm (1 sigma), the accuracy low-cost 360°
#: scanners and small time-of-flight ones state (1-3 cm, or about 1 % of the range, at the
#: ranges of rooms).
GENERIC_SIGMA_R = 0.03
#: Systematic range errors of a scanner nobody named: a 3 cm offset, 1 % of the range, the
#: paper's 2 cm incidence term, no quantization bias and one signal band; ``q_r`` is set from
#: the ranges' step (1 mm when they come unquantized).
GENERIC_SYSTEMATIC = SystematicParams(
    r_b=0.03, k=0.01, w=0.02, b=0.0, q_r=0.001, band_width=math.inf
)
#: the CARMEN laser types (``PARAM laser_front_laser_type``) that are SICK LMS scanners; a log
#: that names none maps as an LMS, CARMEN's usual laser
LMS_TYPES = ("LMS", "LMS1XX", "LMS5XX", "SICK")


class ReplayError(LineslamError):
    """A replay that cannot run as asked (bad odometry mode or noise model)."""


def log_extraction(
    log: CarmenLog, policy: str | NoisePolicy, scanner: str = "auto"
) -> tuple[ExtractionConfig, str]:
    """The extraction profile for a log's scanner and its name. ``scanner`` ``auto``: what the
    log says (:func:`log_scanner`); ``pls``, ``lms`` or ``generic`` as named. The range
    quantum of an LMS or a generic scanner is read off the log's ranges
    (:func:`sensors.quantizer.range_quantum`)."""
    if scanner == "auto":
        scanner = log_scanner(log)
    if scanner == "pls":  # a real one's: lines at any incidence
        return pls_profile(policy, real=True), "pls"
    quantum = range_quantum(reading.scan.ranges for reading in log.readings)
    if scanner == "generic":
        return generic_extraction(policy, quantum=quantum), "generic"
    return lms_extraction(policy, quantum=LMS_QUANTUM if quantum is None else quantum), "lms"


def log_scanner(log: CarmenLog) -> str:
    """The scanner profile a log names: ``pls`` when ``PARAM laser_front_laser_type`` says
    PLS, ``lms`` when it names a SICK LMS or nothing (a CARMEN log's usual laser), ``generic``
    for any other laser type and for a ROS bag (a LaserScan says nothing of its scanner)."""
    if log.format != "carmen":
        return "generic"
    kind = log.params.get("laser_front_laser_type", "").upper()
    if kind == "PLS":
        return "pls"
    return "lms" if kind in ("", *LMS_TYPES) else "generic"


def generic_extraction(
    policy: str | NoisePolicy, quantum: float | None = None, max_range: float = 100.0
) -> ExtractionConfig:
    """The extraction profile of a scanner nobody named: range noise :data:`GENERIC_SIGMA_R`,
    systematic errors :data:`GENERIC_SYSTEMATIC` with ``q_r = quantum`` (1 mm for unquantized
    ranges, ``None``), a split threshold of 10 cm, about three times that noise, and lines at
    any incidence (:data:`UNCALIBRATED_INCIDENCE`). The scanner's own maximum range has
    already made the returns beyond it "no return" (a LaserScan's ``range_max``), so
    ``max_range`` is only an outer bound."""
    q_r = GENERIC_SYSTEMATIC.q_r if quantum is None else float(quantum)
    if not (math.isfinite(q_r) and q_r > 0.0):
        raise ReplayError(f"a range quantum must be a positive number of metres, got {quantum}")
    return ExtractionConfig(
        max_range=max_range,
        sigma_r=GENERIC_SIGMA_R,
        split_threshold=0.10,
        max_incidence=UNCALIBRATED_INCIDENCE,
        systematic=replace(GENERIC_SYSTEMATIC, q_r=q_r),
        policy=NoisePolicy.parse(policy),
    )


def lms_extraction(
    policy: str | NoisePolicy, max_range: float = 50.0, quantum: float = LMS_QUANTUM
) -> ExtractionConfig:
    """The extraction profile of a SICK LMS 2xx (0.5° or 1° beams) reporting ranges in steps
    of ``quantum`` (m): the systematic errors :data:`LMS_SYSTEMATIC` with ``q_r = quantum``,
    and the range noise :data:`LMS_SIGMA_R` for steps of 1 cm or finer; for steps of 5 cm
    (the PLS's range resolution) the quantizer dominates the noise, and it is the paper's
    2.4 cm for the quantizer's output (sec. 4.2). The split threshold stays 5 cm, three times
    the LMS's noise plus its systematic spread, whatever the quantum: a split that noise
    causes is undone by the merge's chi-square test, which reads the noise, while a corner the
    split misses is never found. Lines are kept at any incidence
    (:data:`UNCALIBRATED_INCIDENCE`)."""
    quantum = float(quantum)
    if not (math.isfinite(quantum) and quantum > 0.0):
        raise ReplayError(f"a range quantum must be a positive number of metres, got {quantum}")
    return ExtractionConfig(
        max_range=max_range,
        sigma_r=PLS_SIGMA_R if quantum >= PLS_QUANTUM else LMS_SIGMA_R,
        split_threshold=0.05,
        max_incidence=UNCALIBRATED_INCIDENCE,
        systematic=replace(LMS_SYSTEMATIC, q_r=quantum),
        policy=NoisePolicy.parse(policy),
    )


def odometry_mode(log: CarmenLog, asked: str | None) -> tuple[str, str | None]:
    """The odometry mode of a replay (:data:`slam.sources.ODOMETRY_MODES`) and a note for the
    user, or None: the mode ``asked``; unasked, ``log``, or ``none`` (laser-only) for a log
    without odometry, which the note says."""
    if asked is not None:
        return asked, None
    if log.has_odometry:
        return "log", None
    return (
        "none",
        f"{Path(log.path).name} holds no odometry: mapping it laser-only (--odometry none)",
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
        if name in values:
            raise ReplayError(f"--odometry-noise: {name} is given more than once")
        try:
            values[name] = float(value)
        except ValueError:
            raise ReplayError(f"--odometry-noise: {name}={value!r} is not a number") from None
    try:
        return replace(REPLAY_ODOMETRY, **values)
    except LineslamError as exc:
        raise ReplayError(f"--odometry-noise: {exc}") from None


def replay_log(
    log: CarmenLog,
    config: SlamConfig,
    odometry: str = "log",
    model: OdometryModel | None = None,
    seed: int = 0,
    steps: int | None = None,
    observer=None,
    provenance: dict | None = None,
    relations: Relations | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    keeper: ScanKeeper | None = None,
    interruptible: bool = False,
) -> tuple[RunResult, dict, LogSource, LineSlam]:
    """Map ``log`` (its first ``steps`` scans) with ``config``; returns the result, its
    summary (provenance, the reader's report, the log's duration and the real-time factor), the
    source and the finished recipe.

    With ``relations`` the summary also has ``relations`` (:func:`evaluate_relations`, its
    ``per_relation`` arrays included), with the relative-pose NEES where the estimator gives
    the joint covariance of two poses: a smoother's finished solution, or a filter's pose
    clones (:class:`slam.evaluation.relations.FilterRelations`, tracked during the run). The
    summary's ``map`` is the support of the drawn walls by the log's returns
    (:func:`slam.evaluation.map_quality.wall_support`), from the scans ``keeper`` keeps (one is
    made when none is given). With ``interruptible`` a Ctrl-C ends the replay between scans
    and what was mapped is finished (:func:`slam.pipeline.run`); the relations are then not
    scored (the log was not mapped to its end)."""
    if odometry == "none" and model is not None and model != REPLAY_ODOMETRY:
        raise ReplayError("--odometry-noise applies to the log's odometry, not to --odometry none")
    model = REPLAY_ODOMETRY if model is None else model
    if odometry == "none" and config.front_end.engine != "icp":
        raise ReplayError("laser-only mapping (--odometry none) needs the icp front end")
    if odometry == "none":
        config = dataclasses.replace(config, front_end=config.front_end.laser_only())
    source = LogSource(log, odometry, model, seed=seed, steps=steps)
    extraction, scanner = log_extraction(log, config.noise, config.extraction.scanner)
    slam = build_line_slam(config, source.pose0, source.T_robot_laser, extraction, scanner=scanner)
    tracker = None
    if relations is not None:  # refused now, not after the whole log, if they cannot match
        matched_pairs(source.stamps, relations, tolerance)
    if relations is not None and isinstance(slam.estimator, PoseCloning):
        tracker = FilterRelations(source.stamps, relations, tolerance)
        observer = tracker if observer is None else Observers(observer, tracker)
    if keeper is None:
        keeper = ScanKeeper()
    observer = keeper if observer is None else Observers(observer, keeper)
    result = run(source, slam, observer, interruptible=interruptible)
    duration = log.duration_s
    if duration is not None and steps is not None:
        duration = float(source.stamps.max() - source.stamps.min())  # a clock may step back
    meta = {
        "log": str(log.path),
        **slam.config.summary(),
        "scanner": scanner,
        "range_quantum_m": slam.extraction.systematic.q_r,
        "odometry": odometry,
        "odometry_noise": model.describe(),
        "reference": "the poses logged on the laser lines" if odometry == "synthetic" else None,
        "seed": seed,
        **(provenance or {}),
        "read": log.report(),
    }
    returns = keeper.returns(result.estimate, source.T_robot_laser)
    summary = summarize(result, meta, returns=returns)
    if relations is not None and not result.interrupted:
        summary["relations"] = _relations(result, slam, tracker, relations, tolerance, config)
    summary["log_duration_s"] = duration
    summary["real_time_factor"] = (
        duration / result.runtime_s if duration is not None and result.runtime_s > 0 else None
    )
    return result, summary, source, slam


def _relations(result, slam, tracker, relations, tolerance, config) -> dict:
    """The relations metric of a replay, with the relative-pose NEES where it is defined."""
    estimator = slam.estimator
    relative = None  # iSAM2 online: its trajectory is each pose as it stood then
    if isinstance(estimator, PoseGraph) and estimator.solved:
        relative = estimator.relative_poses
    if tracker is not None:
        relative = tracker.relative_poses
    out = evaluate_relations(
        result.stamps, result.estimate, relations, tolerance, relative=relative
    )
    if relative is None:
        out["nees"] = None
        out["nees_unavailable"] = (
            "the relative-pose NEES needs the joint covariance of two poses as the trajectory "
            f"reports them, which the {config.backend} back end does not keep; use --backend "
            "batch or ekf"
        )
    if tracker is not None:
        out["clones_max"] = tracker.max_open
    return out

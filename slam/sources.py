"""Sources of steps: each yields :class:`StepInput` (a scan and the odometry since the last),
and has ``pose0``, ``T_robot_laser``, ``odometry`` (the increments), ``true_lines``,
``wall_line_ids``, ``true_walls`` and ``bias_truth`` (None where the source knows no truth).

- :class:`SimulatedSource` — a scenario: true poses, noisy odometry, simulated PLS scans.
- :class:`LogSource` — a CARMEN log, its logged poses as odometry (``log``) or as the
  reference from which odometry is simulated (``synthetic``).
- :class:`LiveSource` — scans as they come (a scanner, or a recording of one), with odometry
  from a pose follower or, without one, a random walk.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from features import FeatureError, LineslamError, Pose2, Scan, wrap_angle
from scenarios.library import Scenario
from scenarios.world import true_line_ids
from sensors.carmen import CarmenLog
from sensors.odometry import Odometry, OdometryModel, relative_pose, simulate_odometry
from sensors.simulated_pls import SimulatedPLS

#: the odometry of a log: the logged poses as odometry, simulated from them as the reference,
#: or none (laser-only mapping: the scan matcher alone carries the motion)
ODOMETRY_MODES = ("log", "synthetic", "none")
#: The odometry noise model of replays (sub-sampled logs move about 1 m and turn up to 80° per
#: scan): rotation sigma 2.2 % of the rotation and 0.26°/m, translation sigma 1.4 % of the
#: distance.
REPLAY_ODOMETRY = OdometryModel(alpha1=0.0005, alpha2=2e-5, alpha3=0.0002, alpha4=2e-5)
#: Random-walk process noise per scan (x, y in m^2, theta in rad^2): 10 cm and 3° per scan.
RANDOM_WALK = np.diag([0.1**2, 0.1**2, np.radians(3.0) ** 2])
#: The covariance of laser-only mapping's increments (the front end takes the last increment
#: as their mean, ``constant_velocity``): 1 m and 30° per scan, so wide that the scan
#: matcher's estimate is what the fusion keeps wherever the scan constrains it
LASER_ONLY = np.diag([1.0, 1.0, np.radians(30.0) ** 2])


class SourceError(LineslamError):
    """A source that cannot produce steps as asked."""


@dataclass(frozen=True)
class StepInput:
    """One step of data. ``odometry`` is None at the first step; ``truth_pose`` (the robot's
    true pose) and ``wall_ids`` (the wall each beam hit, -1 for none) exist only in simulation
    (``truth_pose`` also for a log with a reference)."""

    stamp: float
    odometry: Odometry | None
    scan: Scan
    truth_pose: np.ndarray | None = None
    wall_ids: np.ndarray | None = None


class SimulatedSource:
    """Steps of a scenario: true poses, noisy odometry and simulated PLS scans (seeded). The
    steps are simulated on the first pass and kept: iterating again replays the same data
    (several estimators or policies on one Monte Carlo draw simulate it once)."""

    def __init__(self, scenario: Scenario, seed: int, steps: int | None = None, scanner=None):
        self.scenario = scenario
        self.rng = np.random.default_rng(seed)
        stamps, poses = scenario.timeline()
        if steps is not None:
            stamps, poses = stamps[:steps], poses[:steps]
        self.stamps, self.poses = stamps, poses
        self.odometry = simulate_odometry(poses, stamps, scenario.odometry, self.rng)
        self._scans_rng = self.rng.bit_generator.state  # the scans' draws start here
        self._kept: list[StepInput] | None = None  # the steps of the first complete pass
        self.pls = SimulatedPLS(scenario.scanner if scanner is None else scanner)
        self.T_robot_laser = scenario.T_robot_laser
        self.pose0 = poses[0].as_array()
        #: the simulated scanner's values of the bias-state parameters: w, and the global slope
        #: of its range error — k for a single-band scanner; 0 for a banded one, whose slope k
        #: resets at every band edge (a sawtooth without a global slope)
        errors = self.pls.errors
        self.bias_truth = {
            "k": errors.k if np.isinf(errors.band_width) else 0.0,
            "w": errors.w,
        }
        lines = scenario.world.lines_world()
        #: (W, 2, 2) the world's walls
        self.true_walls = np.asarray(scenario.world.walls, dtype=float)
        self.wall_line_ids = true_line_ids(lines)
        #: (K, 2) the true (alpha, d) of each true-line id (landmark labels are these ids)
        self.true_lines = np.array(
            [
                lines[np.flatnonzero(self.wall_line_ids == k)[0]]
                for k in range(self.wall_line_ids.max() + 1)
            ]
        )

    def __len__(self) -> int:
        return len(self.poses)

    def __iter__(self) -> Iterator[StepInput]:
        if self._kept is not None:
            yield from self._kept
            return
        self.rng.bit_generator.state = self._scans_rng  # a pass cut short replays the same data
        kept = []
        for step in self._simulate():
            kept.append(step)
            yield step
        self._kept = kept  # only a complete pass is kept

    def _simulate(self) -> Iterator[StepInput]:
        walls = self.scenario.world.walls
        for k, pose in enumerate(self.poses):
            T_world_laser = pose.compose(self.T_robot_laser)
            sim = self.pls.measure(
                walls,
                T_world_laser,
                self.rng,
                float(self.stamps[k]),
                self.scenario.world.reflectivity,
            )
            yield StepInput(
                float(self.stamps[k]),
                self.odometry[k - 1] if k else None,
                sim.scan,
                pose.as_array(),
                sim.wall_ids,
            )


class LogSource:
    """Steps of a CARMEN log.

    ``odometry="log"`` — the robot poses logged on the laser lines are wheel odometry (raw
    logs): each increment is the relative pose between consecutive laser lines, with the
    covariance of ``model`` (default :data:`REPLAY_ODOMETRY`); there is no reference.
    ``"synthetic"`` — the logged poses are a SLAM result (the "corrected" logs): they become
    the reference (``truth_pose``), and the odometry is simulated from them with ``model`` and
    ``seed``. ``"none"`` — laser-only mapping: the logged poses are ignored but the first,
    which places the world frame (the origin for a log without odometry, the only mode such a
    log allows), and every increment is "no motion" with the wide covariance
    :data:`LASER_ONLY`, so that the scan-matching front end alone carries the motion (with
    the last increment as its motion model: :meth:`slam.config.FrontEndSection.laser_only`).
    """

    def __init__(
        self,
        log: CarmenLog,
        odometry: str = "log",
        model: OdometryModel | None = None,
        seed: int = 0,
        steps: int | None = None,
    ):
        if odometry not in ODOMETRY_MODES:
            raise SourceError(f"odometry must be one of {', '.join(ODOMETRY_MODES)}: {odometry!r}")
        if odometry != "none" and not log.has_odometry:
            raise SourceError(
                f"{log.path} holds no odometry: map it laser-only with --odometry none"
            )
        self.log, self.mode = log, odometry
        self.model = REPLAY_ODOMETRY if model is None else model
        self.readings = log.readings[:steps] if steps is not None else log.readings
        if len(self.readings) < 2:
            raise SourceError(f"{log.path}: a replay needs at least 2 scans")
        self.stamps = np.array([r.scan.stamp for r in self.readings])
        self.reference = np.array([r.T_world_robot for r in self.readings])
        poses = [Pose2(*p) for p in self.reference]
        if odometry == "synthetic":
            rng = np.random.default_rng(seed)
            self.odometry = simulate_odometry(poses, self.stamps, self.model, rng)
        elif odometry == "none":
            self.odometry = [
                Odometry(float(t), np.zeros(3), LASER_ONLY.copy()) for t in self.stamps[1:]
            ]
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
        self.true_walls = None
        self.bias_truth = None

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


@dataclass
class RecordedSession:
    """The last session of a ``lineslam online`` recording: its scans (PLS telegrams decoded,
    361 beams over 180°), the odometry poses its scans were given (by stamp; empty for a
    session without odometry), the laser's mount (None for recordings made before mounts were
    recorded: the laser at the robot's origin), and notes on what was not mapped."""

    scans: list[Scan]
    poses: dict[float, tuple[float, float, float]]
    mount: tuple[float, float, float] | None
    notes: list[str]

    #: a follower's count of lines it could not read: a recording's poses are all read
    malformed = 0

    def pose_at(self, stamp: float):
        """The odometry pose the live session gave its scan of ``stamp`` (None if it had none):
        a follower that replays the session's odometry exactly."""
        return self.poses.get(stamp)


def recorded_session(path) -> RecordedSession:
    """The last session of the recording ``path`` (a file recorded into again holds one
    session after another, each begun by its mount record), with notes on what could not be
    read or is not mapped: where reading stopped before the end of the file
    (:func:`sensors.recording.read_recording`), how many telegrams were damaged (a bad CRC, a
    short frame, a count of values other than 361: skipped, since they hold no scan), and the
    earlier sessions left out. A session without a scan is a
    :class:`sensors.recording.RecordingError`."""
    from sensors import pls
    from sensors.recording import RecordingError, parse_pose, read_recording

    records, stopped = read_recording(path)
    starts = sorted({0, *(i for i, r in enumerate(records) if r.kind == "M" and i)})
    ends = [*starts[1:], len(records)]
    sessions = [records[a:b] for a, b in zip(starts, ends, strict=True)]
    counts = [sum(r.kind == "T" for r in part) for part in sessions]
    last = max((i for i, n in enumerate(counts) if n), default=len(sessions) - 1)
    session, earlier = sessions[last], [n for n in counts[:last] if n]
    bearings = np.linspace(-np.pi / 2, np.pi / 2, 361)
    scans, damaged, poses, mount = [], [], {}, None
    for r in session:
        try:
            if r.kind == "T":
                scans.append(Scan(bearings, pls.decode_measured_values(r.payload).ranges, r.stamp))
            elif r.kind == "O":
                poses[r.stamp] = parse_pose(r.payload, "odometry")
            elif r.kind == "M":
                mount = parse_pose(r.payload, "mount")
        except (pls.ProtocolError, FeatureError) as exc:
            damaged.append(str(exc))
        except RecordingError as exc:
            raise RecordingError(f"{path}: {exc}") from None
    notes = [] if stopped is None else [stopped]
    if damaged:
        n = len(damaged)
        notes.append(f"{n} damaged telegram{'s' * (n != 1)} skipped (the first: {damaged[0]})")
    if earlier:
        notes.append(
            f"holds {len(earlier) + 1} sessions: mapping the last; the earlier ones "
            f"({', '.join(str(n) for n in earlier)} scans) are not mapped"
        )
    if not scans:
        raise RecordingError(f"{path} holds no scan" + "".join(f"; {n}" for n in notes))
    return RecordedSession(scans, poses, mount, notes)


class LiveSource:
    """Scans as they come, with no truth. The odometry of a scan is the relative pose
    between the follower's poses at this scan and the last one that had a pose (covariance from
    ``model``); without a follower, or before its first pose, a zero increment with the
    :data:`RANDOM_WALK` process noise (line-only SLAM). The pose frame is the scanner's: it
    sits at the robot's origin. ``odometry`` lists the increments handed out so far,
    ``followed`` counts those the follower gave."""

    def __init__(self, scans: Iterable[Scan], follower=None, model: OdometryModel | None = None):
        self.scans, self.follower = scans, follower
        self.model = OdometryModel() if model is None else model
        self.T_robot_laser = Pose2(0.0, 0.0, 0.0)
        self.pose0 = np.zeros(3)
        self.true_lines = None
        self.wall_line_ids = None
        self.true_walls = None
        self.bias_truth = None
        self.odometry: list[Odometry] = []
        self.followed = 0

    def __iter__(self) -> Iterator[StepInput]:
        previous = None
        for k, scan in enumerate(self.scans):
            pose = None if self.follower is None else self.follower.pose_at(scan.stamp)
            odometry = None
            if k and pose is not None and previous is not None:
                delta = relative_pose(Pose2(*previous), Pose2(*pose))
                odometry = Odometry(scan.stamp, delta, self.model.increment_covariance(delta))
                self.followed += 1
            elif k:
                odometry = Odometry(scan.stamp, np.zeros(3), RANDOM_WALK)
            if pose is not None:
                previous = pose
            if odometry is not None:
                self.odometry.append(odometry)
            yield StepInput(float(scan.stamp), odometry, scan)


class MovedSource:
    """A source seen from another world frame: the same scans and odometry increments (what
    the robot measures does not depend on where the world's origin is), its start pose, its
    truth and its true walls carried by ``T_new_old``. SLAM of it is SLAM of ``source`` from
    that frame, with exactly the same measurements."""

    def __init__(self, source, T_new_old: Pose2):
        self.source, self.T = source, T_new_old
        self.T_robot_laser = source.T_robot_laser
        self.pose0 = T_new_old.compose(Pose2(*source.pose0)).as_array()
        self.odometry = source.odometry
        self.wall_line_ids = source.wall_line_ids
        self.bias_truth = source.bias_truth
        walls = source.true_walls
        self.true_walls = (
            None
            if walls is None
            else T_new_old.transform_points(np.asarray(walls).reshape(-1, 2)).reshape(-1, 2, 2)
        )
        lines = source.true_lines
        self.true_lines = None if lines is None else _moved_lines(lines, T_new_old)

    def __len__(self) -> int:
        return len(self.source)

    def __iter__(self) -> Iterator[StepInput]:
        for step in self.source:
            truth = step.truth_pose
            if truth is not None:
                truth = self.T.compose(Pose2(*truth)).as_array()
            yield StepInput(step.stamp, step.odometry, step.scan, truth, step.wall_ids)


def _moved_lines(lines, T: Pose2) -> np.ndarray:
    """World lines (alpha, d) in the frame ``T`` carries the world to (d >= 0)."""
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    alpha = lines[:, 0] + T.theta
    d = lines[:, 1] + T.x * np.cos(alpha) + T.y * np.sin(alpha)
    flip = d < 0.0
    return np.column_stack((wrap_angle(np.where(flip, alpha + np.pi, alpha)), np.abs(d)))

"""CARMEN text logs (plain, gzip, bzip2 or xz): ``FLASER``, ``ROBOTLASER1``, ``ODOM``, ``PARAM``.

Line formats (whitespace separated, ``#`` starts a comment):

- ``FLASER n r1 .. rn x y theta odom_x odom_y odom_theta ipc_timestamp host logger_timestamp``:
  ranges in metres; ``x y theta`` is the laser's pose in the world and ``odom_x ..`` the robot's
  (CARMEN's ``laser_pose`` and ``robot_pose``). Beam ``i`` is at ``-90° + i·180°/(n-1)`` for
  n = 181 or 361 and at ``-90° + i·180°/n`` for n = 180 or 360 (other n: ``n - 1`` steps over
  180°). The laser's forward offset on the robot is ``PARAM robot_frontlaser_offset``.
- ``ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r.. nrem
  rem.. laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv forward_safety
  side_safety turn_axis ipc_timestamp host logger_timestamp``: beam ``i`` at
  ``start_angle + i·resolution``, whatever n (CARMEN writes 180 beams of 1° over a 180° fov as
  well as 181, and the resolution rounded to 6 decimals: the fov is not checked against them;
  a line is refused only when its beams cannot be placed); the mount is the laser pose seen
  from the robot pose.
- ``ODOM x y theta tv rv accel ipc_timestamp host logger_timestamp``.
- ``PARAM name value ..``.

A range at or above the scanner's maximum (the line's ``max_range``, else ``PARAM
robot_front_laser_max``, else 50 m) is "no return" and becomes ``nan``. Malformed lines are
kept as ``(line number, reason)`` in :attr:`CarmenLog.malformed` and never stop the reader; a file
with no usable scan raises :class:`CarmenError`.

A compressed log is recognised by its magic bytes (not its name) and decompressed as it is
read, line by line. A log that ends early (a compressed file cut short, a read error, a torn
last line) keeps every whole line read before: :attr:`CarmenLog.ended_early` says where and
why; only a log with no usable scan is a :class:`CarmenError`. :meth:`CarmenLog.report` counts
the refused lines by reason.

Order and timestamps (:func:`choose_clock`): the scans are mapped in the order of their lines —
the order the logger wrote them as they arrived, so the order they were taken — and keep their
ipc timestamps whenever those are usable, because relations files are keyed by them. Clock
``ipc`` if the ipc stamps increase; else, if they are finite and at most 5 % of them repeat
another, still the ipc stamps, each kept as logged although the clock then steps back (clock
``ipc-unordered``: raw Intel's laser lines step back in time 631 times, by up to 0.9 s, while
the robot poses on those lines move on smoothly: sorted by stamp, its odometry would jump by
more than 0.4 m 35 times, in line order never); else the logger stamps if they increase
(``logger``); else the line index, one second per scan (``line-order``: the duration is then
unknown). :attr:`CarmenLog.clock` says which was used. A consumer that needs stamps in order
(a TUM file for a tool that sorts) sorts them itself; :func:`slam.evaluation.relations.match_stamps`
does.
"""

from __future__ import annotations

import bz2
import dataclasses
import gzip
import lzma
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from features import LineslamError, Pose2, Scan, wrap_angle

#: "no return" threshold (m) when neither the line nor a PARAM gives the scanner's maximum
DEFAULT_MAX_RANGE = 50.0
#: PARAM names that carry the front laser's maximum range (m), in order of preference
MAX_RANGE_PARAMS = ("robot_front_laser_max", "laser_front_laser_max_range")


class CarmenError(LineslamError):
    """A CARMEN log that cannot be used (unreadable, or no usable scan)."""


@dataclass(frozen=True, slots=True)
class LaserReading:
    """One laser line: its scan (stamp = the log's chosen clock), the world poses of the robot
    and of the laser logged on the line, and where it came from."""

    line_no: int
    kind: str
    scan: Scan
    T_world_robot: np.ndarray
    T_world_laser: np.ndarray
    ipc_stamp: float
    logger_stamp: float
    T_robot_laser: np.ndarray | None = None  # ROBOTLASER1 carries its mount on every line


@dataclass
class CarmenLog:
    path: str
    readings: list[LaserReading]
    #: (M, 4) ``ODOM`` lines: ipc timestamp, x, y, theta
    odometry: np.ndarray
    params: dict[str, str]
    malformed: list[tuple[int, str]]
    clock: str
    #: how many times the stamps step back (clock ``ipc-unordered``)
    clock_steps_back: int = 0
    lines: int = 0
    ignored: dict[str, int] = field(default_factory=dict)
    #: where and why the log ended before its end (a file cut short), else None
    ended_early: str | None = None
    #: whether the laser lines carry the robot's odometry poses (a ROS bag may have none: its
    #: poses are then the origin, and only laser-only mapping can place the scans)
    has_odometry: bool = True
    #: the file's format: ``"carmen"``, or ``"ros-bag"`` for a bag read into a log
    format: str = "carmen"
    #: where the robot's poses come from: ``"laser lines"``, or ``"ODOM lines"`` where the
    #: laser lines' poses never move and the ODOM lines' do (:func:`odometry_from_odom_lines`)
    odometry_source: str = "laser lines"

    def __len__(self) -> int:
        return len(self.readings)

    @property
    def stamps(self) -> np.ndarray:
        return np.array([r.scan.stamp for r in self.readings])

    @property
    def duration_s(self) -> float | None:
        """The log's real duration (None when its clock is broken, see :func:`choose_clock`)."""
        s = self.stamps
        if self.clock == "line-order":
            return None
        return float(s.max() - s.min()) if s.size > 1 else 0.0

    @property
    def T_robot_laser(self) -> Pose2:
        """The laser's mount on the robot: from ROBOTLASER1 lines, else ``PARAM
        robot_frontlaser_offset`` (forward only), else at the robot's origin."""
        for r in self.readings:
            if r.T_robot_laser is not None:
                return Pose2(*r.T_robot_laser)
        return Pose2(_param_float(self.params, "robot_frontlaser_offset", 0.0), 0.0, 0.0)

    def reference_poses(self) -> np.ndarray:
        """(N, 3) the robot pose logged on each laser line (world frame)."""
        return np.array([r.T_world_robot for r in self.readings])

    def report(self) -> dict:
        """What was read and what was not, for summaries."""
        return {
            "path": self.path,
            "scans": len(self.readings),
            "format": self.format,
            "odom_lines": int(self.odometry.shape[0]),
            "has_odometry": self.has_odometry,
            "odometry_source": self.odometry_source if self.has_odometry else None,
            "params": len(self.params),
            "malformed_lines": len(self.malformed),
            "malformed_examples": [f"line {n}: {why}" for n, why in self.malformed[:5]],
            "refused_by_reason": refusals(self.malformed),
            "ended_early": self.ended_early,
            "ignored_lines": dict(self.ignored),
            "clock": self.clock,
            "clock_steps_back": self.clock_steps_back,
            "duration_s": self.duration_s,
        }


def _param_float(params: dict[str, str], name: str, default: float) -> float:
    try:
        value = float(params[name])
    except (KeyError, ValueError):
        return default
    return value if math.isfinite(value) else default


def flaser_bearings(n: int) -> np.ndarray:
    """Bearings (rad) of an n-beam FLASER line, by the CARMEN convention (module docstring)."""
    steps = n if n in (180, 360) else n - 1
    return np.radians(-90.0 + np.arange(n) * 180.0 / steps)


class _Malformed(Exception):
    pass


def _floats(fields: list[str], start: int, count: int, what: str) -> list[float]:
    if len(fields) < start + count:
        raise _Malformed(f"{what}: expected at least {start + count} fields, got {len(fields)}")
    try:
        values = [float(v) for v in fields[start : start + count]]
    except ValueError as exc:
        raise _Malformed(f"{what}: {exc}") from None
    return values


def _check_pose(values, what: str) -> np.ndarray:
    pose = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(pose)):
        raise _Malformed(f"{what} is not finite")
    return pose


def _check_stamps(what: str, **stamps: float) -> None:
    """A line's stamps must be finite: a line with one that is not is refused, so that it does
    not cost the whole log its clock (:func:`choose_clock`)."""
    bad = [f"{name} {value}" for name, value in stamps.items() if not math.isfinite(value)]
    if bad:
        raise _Malformed(f"{what}: a timestamp is not finite ({', '.join(bad)})")


def _parse_flaser(fields: list[str]):
    n = _count(fields, 1, "FLASER beam count")
    ranges = np.array(_floats(fields, 2, n, "FLASER ranges"))
    tail = _floats(fields, 2 + n, 7, "FLASER poses and ipc timestamp")
    logger = _floats(fields, 2 + n + 8, 1, "FLASER logger timestamp")[0]
    laser = _check_pose(tail[0:3], "FLASER laser pose")
    robot = _check_pose(tail[3:6], "FLASER robot pose")
    _check_stamps("FLASER", ipc=tail[6], logger=logger)
    return flaser_bearings(n), ranges, None, laser, robot, tail[6], logger, None


def _parse_robotlaser(fields: list[str]):
    head = _floats(fields, 2, 5, "ROBOTLASER1 header")
    start_angle, resolution, max_range = head[0], head[2], head[3]  # the fov is not checked
    n = _count(fields, 8, "ROBOTLASER1 beam count")
    ranges = np.array(_floats(fields, 9, n, "ROBOTLASER1 ranges"))
    n_rem = _count(fields, 9 + n, "ROBOTLASER1 remission count")
    i = 10 + n + n_rem
    tail = _floats(fields, i, 12, "ROBOTLASER1 poses, velocities and ipc timestamp")
    logger = _floats(fields, i + 13, 1, "ROBOTLASER1 logger timestamp")[0]
    if not (math.isfinite(resolution) and resolution > 0.0 and math.isfinite(start_angle)):
        raise _Malformed(f"ROBOTLASER1 angular resolution {resolution} is not positive")
    if (n - 1) * resolution >= 2.0 * math.pi:
        raise _Malformed(f"ROBOTLASER1: {n} beams of {resolution} rad span a full turn or more")
    laser = _check_pose(tail[0:3], "ROBOTLASER1 laser pose")
    robot = _check_pose(tail[3:6], "ROBOTLASER1 robot pose")
    _check_stamps("ROBOTLASER1", ipc=tail[11], logger=logger)
    mount = Pose2(*robot).inverse().compose(Pose2(*laser)).as_array()
    bearings = start_angle + resolution * np.arange(n)
    return bearings, ranges, max_range, laser, robot, tail[11], logger, mount


def _count(fields: list[str], i: int, what: str) -> int:
    if len(fields) <= i:
        raise _Malformed(f"{what} missing")
    try:
        n = int(fields[i])
    except ValueError:
        raise _Malformed(f"{what} {fields[i]!r} is not an integer") from None
    if not 0 <= n <= 100_000:
        raise _Malformed(f"{what} {n} is impossible")
    if n < 2 and what.endswith("beam count"):
        raise _Malformed(f"{what} {n}: a scan needs at least 2 beams")
    return n


#: compressed formats by their magic bytes: the opener of each
COMPRESSIONS = (
    (b"\x1f\x8b", "gzip", gzip.open),
    (b"BZh", "bzip2", bz2.open),
    (b"\xfd7zXZ\x00", "xz", lzma.open),
)
#: what a failed read of a (compressed) text file raises
READ_ERRORS = (OSError, EOFError, lzma.LZMAError, UnicodeError)


def open_text(path: str | Path):
    """``path`` as a stream of text lines, decompressed as it is read when its magic bytes say
    gzip, bzip2 or xz; invalid UTF-8 is replaced, not fatal."""
    with open(path, "rb") as fh:
        head = fh.read(6)
    for magic, _, opener in COMPRESSIONS:
        if head.startswith(magic):
            return opener(path, "rt", encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")  # noqa: SIM115


def read_carmen(path: str | Path) -> CarmenLog:
    """Read a CARMEN log (plain, or compressed by gzip, bzip2 or xz); see the module doc."""
    path = Path(path)
    params: dict[str, str] = {}
    raw, odom, malformed = [], [], []
    ignored: dict[str, int] = {}
    n_lines = 0
    ended = None
    line = ""
    try:
        with open_text(path) as fh:
            for line_no, line in enumerate(fh, start=1):
                n_lines = line_no
                _read_line(line_no, line, params, raw, odom, malformed, ignored)
    except READ_ERRORS as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        if not n_lines:
            raise CarmenError(f"cannot read CARMEN log {path}: {reason}") from None
        # a file cut short (a logger killed, a download stopped): keep every whole line read;
        # the last line read may be torn, and is then refused as malformed
        ended = f"after line {n_lines}: {reason}"
    if ended is None and not line.endswith("\n") and malformed and malformed[-1][0] == n_lines:
        # a plain file cut short: its last line torn (no end of line) and refused
        ended = f"after line {n_lines - 1}: the last line is cut short (no end of line)"
    log = _assemble(path, params, raw, odom, malformed, ignored, n_lines)
    log.ended_early = ended
    return log


def refusals(malformed: list[tuple[int, str]]) -> dict[str, int]:
    """How many lines were refused for each reason (the reason with its numbers as N)."""
    counts: dict[str, int] = {}
    for _, why in malformed:
        key = re.sub(r"-?\d+(\.\d+)?(e-?\d+)?", "N", why)
        counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda item: -item[1]))


def _read_line(line_no, line, params, raw, odom, malformed, ignored) -> None:
    """Parse one line into the reader's lists (a malformed line is kept with its reason)."""
    fields = line.split()
    if not fields or fields[0].startswith("#"):
        return
    kind = fields[0]
    try:
        if kind == "PARAM":
            if len(fields) < 3:
                raise _Malformed("PARAM needs a name and a value")
            params[fields[1]] = fields[2]
        elif kind == "ODOM":
            v = _floats(fields, 1, 7, "ODOM")
            _check_stamps("ODOM", ipc=v[6])
            odom.append((v[6], *_check_pose(v[0:3], "ODOM pose")))
        elif kind == "FLASER":
            raw.append((line_no, kind, *_parse_flaser(fields)))
        elif kind == "ROBOTLASER1":
            raw.append((line_no, kind, *_parse_robotlaser(fields)))
        else:
            ignored[kind] = ignored.get(kind, 0) + 1
    except _Malformed as exc:
        malformed.append((line_no, str(exc)))


def _assemble(path, params, raw, odom, malformed, ignored, n_lines) -> CarmenLog:
    """The log from its parsed lines: scans in the order and with the stamps of
    :func:`choose_clock`, no-return ranges masked."""
    if not raw:
        if malformed:
            first = f"line {malformed[0][0]}: {malformed[0][1]}"
            detail = f"; {len(malformed)} malformed lines, the first {first}"
        else:
            detail = f" ({n_lines} lines read)"
        raise CarmenError(f"{path} holds no usable FLASER or ROBOTLASER1 scan{detail}")
    default_max = DEFAULT_MAX_RANGE
    for name in MAX_RANGE_PARAMS:
        default_max = _param_float(params, name, default_max)
    ipc = np.array([r[7] for r in raw])
    logger = np.array([r[8] for r in raw])
    order, stamps, clock, steps_back = choose_clock(ipc, logger)
    readings = []
    for k, t in zip(order, stamps, strict=True):
        line_no, kind, bearings, ranges, max_range, laser, robot, t_ipc, t_log, mount = raw[k]
        limit = max_range if max_range is not None and max_range > 0 else default_max
        with np.errstate(invalid="ignore"):
            ranges = np.where(np.isfinite(ranges) & (ranges > 0) & (ranges < limit), ranges, np.nan)
        readings.append(
            LaserReading(
                line_no, kind, Scan(bearings, ranges, t), robot, laser, t_ipc, t_log, mount
            )
        )
    odometry = np.array(odom, dtype=float).reshape(-1, 4)
    log = CarmenLog(
        str(path), readings, odometry, params, malformed, clock, steps_back, n_lines, ignored
    )
    return odometry_from_odom_lines(log)


def odometry_from_odom_lines(log: CarmenLog) -> CarmenLog:
    """``log`` with the robot's poses of its ODOM lines where its laser lines' poses never
    move (some loggers write zeros there) and the ODOM lines' do: each laser line's robot and
    laser poses are the ODOM pose at its ipc stamp (interpolated linearly between the two
    ODOM lines around it, the heading unwrapped; the first or last beyond them), the laser at
    the same mount on the robot as the line logged. A log whose laser lines' poses never move
    and that has no moving ODOM lines has no odometry (:attr:`CarmenLog.has_odometry`): its
    constant pose says nothing of the robot's motion."""
    robot = np.array([r.T_world_robot for r in log.readings])
    if len(robot) < 2 or np.any(np.ptp(robot, axis=0) > 0):
        return log
    odom = log.odometry[np.argsort(log.odometry[:, 0], kind="stable")]
    if len(odom) < 2 or not np.any(np.ptp(odom[:, 1:], axis=0) > 0):
        return dataclasses.replace(log, has_odometry=False)
    t = np.array([r.ipc_stamp for r in log.readings])
    heading = np.unwrap(odom[:, 3])
    poses = np.column_stack(
        (
            np.interp(t, odom[:, 0], odom[:, 1]),
            np.interp(t, odom[:, 0], odom[:, 2]),
            wrap_angle(np.interp(t, odom[:, 0], heading)),
        )
    )
    readings = []
    for r, pose in zip(log.readings, poses, strict=True):
        mount = Pose2(*r.T_world_robot).inverse().compose(Pose2(*r.T_world_laser))
        laser = Pose2(*pose).compose(mount).as_array()
        readings.append(dataclasses.replace(r, T_world_robot=pose, T_world_laser=laser))
    return dataclasses.replace(log, readings=readings, odometry_source="ODOM lines")


def choose_clock(ipc: np.ndarray, logger: np.ndarray) -> tuple[np.ndarray, np.ndarray, str, int]:
    """The order of the scans (indices into the lines: always the line order), their stamps in
    that order, the clock's name and how many times those stamps step back (see the module
    docstring for the rule)."""
    n = ipc.size
    line_order = np.arange(n)
    if n < 2 or np.all(np.diff(ipc) > 0):
        return line_order, ipc.astype(float), "ipc", 0
    repeated = n - np.unique(ipc).size
    if np.all(np.isfinite(ipc)) and repeated <= 0.05 * (n - 1):
        return line_order, ipc.astype(float), "ipc-unordered", int(np.sum(np.diff(ipc) < 0))
    if np.all(np.diff(logger) > 0):
        return line_order, logger.astype(float), "logger", 0
    return line_order, line_order.astype(float), "line-order", 0


def is_carmen(path: str | Path) -> bool:
    """Whether ``path`` looks like a CARMEN log (its first non-comment line is a known message)."""
    try:
        with open_text(path) as fh:
            for _, line in zip(range(200), fh, strict=False):
                fields = line.split()
                if fields and not fields[0].startswith("#"):
                    return fields[0] in KNOWN_MESSAGES
    except READ_ERRORS:
        return False
    return False


#: message names a CARMEN log may start with
KNOWN_MESSAGES = frozenset(
    {"PARAM", "SYNC", "ODOM", "FLASER", "RLASER", "ROBOTLASER1", "TRUEPOS", "NEFF", "RAWLASER1"}
)


def move_log(src: str | Path, dst: str | Path, T_new_old: Pose2) -> int:
    """Write the CARMEN log ``src`` (plain or compressed) to ``dst`` (plain text) with every
    pose moved into another world frame: ``p -> T_new_old * p`` for the laser and robot poses
    of ``FLASER`` and ``ROBOTLASER1`` lines and the poses of ``ODOM`` lines; every other
    field and line as it was. Returns the number of poses moved. (A log whose frame starts far
    from the origin, as a robot that ran all day or a site in UTM has it.)"""
    T = T_new_old

    def moved(fields: list[str], i: int) -> int:
        x, y, th = (float(v) for v in fields[i : i + 3])
        p = T.compose(Pose2(x, y, th))
        fields[i : i + 3] = [repr(float(v)) for v in (p.x, p.y, p.theta)]
        return 1

    count = 0
    try:
        with open_text(src) as fh, open(dst, "w", encoding="utf-8") as out:
            for line in fh:
                fields = line.split()
                kind = fields[0] if fields else ""
                try:
                    if kind == "FLASER":
                        n = int(fields[1])
                        count += moved(fields, 2 + n) + moved(fields, 5 + n)
                    elif kind == "ROBOTLASER1":
                        n = int(fields[8])
                        i = 10 + n + int(fields[9 + n])
                        count += moved(fields, i) + moved(fields, i + 3)
                    elif kind == "ODOM":
                        count += moved(fields, 1)
                    else:
                        out.write(line)
                        continue
                except (ValueError, IndexError):  # a malformed line stays as it was
                    out.write(line)
                    continue
                out.write(" ".join(fields) + "\n")
    except READ_ERRORS as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise CarmenError(f"cannot move CARMEN log {src}: {reason}") from None
    return count


def thin_log(src: str | Path, dst: str | Path, every: int) -> int:
    """Write the CARMEN log ``src`` (plain or compressed) to ``dst`` (plain text) with only
    every ``every``-th laser line (``FLASER``, ``ROBOTLASER1``; the first kept) and every other
    line as it was: the same run logged at a lower scan rate, as a log of one scan in 0.7 s
    has it. Returns the number of laser lines kept."""
    if not (isinstance(every, int) and every >= 1):
        raise CarmenError(f"thinning keeps every n-th scan, n >= 1; got {every!r}")
    seen = kept = 0
    try:
        with open_text(src) as fh, open(dst, "w", encoding="utf-8") as out:
            for line in fh:
                if line.split(maxsplit=1)[:1] in (["FLASER"], ["ROBOTLASER1"]):
                    seen += 1
                    if (seen - 1) % every:
                        continue
                    kept += 1
                out.write(line)
    except READ_ERRORS as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise CarmenError(f"cannot thin CARMEN log {src}: {reason}") from None
    return kept

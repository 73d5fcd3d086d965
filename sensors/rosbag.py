"""ROS bags (ROS 1 ``.bag``; ROS 2 folders of ``.db3`` or ``.mcap``) read as a :class:`CarmenLog`,
so everything that maps a CARMEN log maps a bag unchanged.

Read with `rosbags <https://gitlab.com/ternaris/rosbags>`_ (pure Python, no ROS install),
through its :class:`rosbags.highlevel.AnyReader`. Units: metres, radians, seconds.

What is read:

- Scans: ``sensor_msgs/msg/LaserScan`` (ROS 1 ``sensor_msgs/LaserScan``). Beam ``i`` is at
  ``angle_min + i·angle_increment``; a range that is not finite, not positive, or outside
  ``[range_min, range_max)`` is "no return" and becomes ``nan``. The beams are put in
  ascending bearing order within ``[-pi, pi)`` (a 360° scanner that reports ``0 .. 2 pi``, or
  one that turns clockwise with a negative increment, gives the same scan as any other). A
  scan whose bearings cannot be placed (an ``angle_increment`` of 0 or not finite, an
  ``angle_min`` not finite) is dropped and counted in :attr:`CarmenLog.ignored`. A bag with
  more than one LaserScan topic needs ``scan_topic`` (``--scan-topic``).
- Stamps: a message's ``header.stamp`` (``sec + nanosec·1e-9``); a zero header stamp (drivers
  that leave it unset) is replaced by the time the bag recorded the message. The readings are
  in stamp order; the log's clock is ``"bag"``.
- Odometry: ``nav_msgs/msg/Odometry`` (``pose.pose.position`` x, y and the yaw of
  ``pose.pose.orientation``; more than one topic needs ``odom_topic``, ``--odom-topic``).
  Without any, the dynamic transforms of ``tf2_msgs/msg/TFMessage`` topics other than
  ``/tf_static``: the first transform in the bag whose ``child_frame_id`` is a base frame
  (``base_footprint`` or ``base_link``) and whose parent is not one (e.g. ``odom ->
  base_footprint``) fixes the pair of frames, and every transform between that pair is an
  odometry pose.
- The robot pose at a scan (``T_world_robot``) is the odometry interpolated linearly between
  the two odometry poses around the scan's stamp (the heading on the shortest arc); a scan
  before the first or after the last odometry pose is dropped and counted in
  :attr:`CarmenLog.ignored` under ``"scan before the first odometry"`` / ``"scan after the
  last odometry"``. A bag with neither Odometry messages nor odometry transforms is read all
  the same, every scan kept: :attr:`CarmenLog.has_odometry` is False and each ``T_world_robot``
  is the origin (laser-only mapping, ``--odometry none``, places the scans).
- The laser's mount (``T_robot_laser``): the static transforms (``/tf_static``) from the robot's
  base frame (the odometry's ``child_frame_id``; when that is empty, ``base_footprint`` or
  else ``base_link``) down to the scan's ``header.frame_id``, composed (the first transform
  of each child frame counts); without such a chain, the robot's origin. ``T_world_laser =
  T_world_robot ∘ T_robot_laser``.

Every transform is projected to the plane: x, y of its translation and the yaw of its rotation
(the frames are taken as level, rotated about z only).

Each :class:`LaserReading`'s ``line_no`` is the scan's index among its topic's messages in the
bag, ``ipc_stamp`` and ``logger_stamp`` are its stamp; :attr:`CarmenLog.odometry` holds the
(M, 4) odometry poses ``(stamp, x, y, theta)``, :attr:`CarmenLog.lines` the bag's message count.

Paths: a ROS 1 bag is a file starting with ``#ROSBAG V2.0`` and named ``*.bag`` (rosbags tells
the versions apart by the name); a ROS 2 bag is its folder (with ``metadata.yaml``) or a
``.db3`` / ``.mcap`` file in it. ROS 2 bags recorded without message definitions are read with
the Humble message types.

A bag that cannot be used raises :class:`BagError` with one line: no LaserScan, a topic that is
not there, an Odometry topic without messages, several candidate topics without a choice, or an
unreadable bag — whatever rosbags raises for a corrupt or truncated file becomes a
:class:`BagError` naming it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from features import Pose2, Scan, wrap_angle
from sensors.carmen import CarmenError, CarmenLog, LaserReading

#: the first bytes of a ROS 1 bag
ROS1_MAGIC = b"#ROSBAG V2.0"
#: the storage files of a ROS 2 bag folder (beside its ``metadata.yaml``)
ROS2_SUFFIXES = (".db3", ".mcap")
#: robot base frames, in order of preference
BASE_FRAMES = ("base_footprint", "base_link")
LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"


class BagError(CarmenError):
    """A ROS bag that cannot be used (unreadable, no scans, no odometry, ambiguous topics)."""


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` is a ROS 1 bag (a file starting with ``#ROSBAG V2.0``) or a ROS 2 bag
    (a folder with ``metadata.yaml``, or a ``.db3`` / ``.mcap`` file in such a folder)."""
    return _bag_kind(Path(path)) is not None


def _bag_kind(path: Path) -> tuple[str, Path] | None:
    """``("ros1", file)`` or ``("ros2", folder)`` for a bag, else None."""
    try:
        if path.is_dir():
            return ("ros2", path) if (path / "metadata.yaml").is_file() else None
        if path.suffix in ROS2_SUFFIXES and (path.parent / "metadata.yaml").is_file():
            return "ros2", path.parent
        with open(path, "rb") as fh:
            head = fh.read(len(ROS1_MAGIC))
    except OSError:
        return None
    return ("ros1", path) if head == ROS1_MAGIC else None


@dataclass(frozen=True)
class _Transform:
    stamp: float
    parent: str
    child: str
    pose: Pose2


@dataclass(frozen=True)
class _Raw:
    """What the bag holds, read into plain values (no rosbags object survives the reader)."""

    scans: list[tuple[int, str, Scan]]  # (index on its topic, frame_id, scan)
    odometry: list[tuple[float, str, Pose2]]  # (stamp, child frame, pose)
    static: list[_Transform]
    messages: int
    #: scans whose bearings cannot be placed (an angle_increment of 0 or not finite, an
    #: angle_min not finite)
    unplaced: int = 0


def read_bag(
    path: str | Path, scan_topic: str | None = None, odom_topic: str | None = None
) -> CarmenLog:
    """Read a ROS 1 or ROS 2 bag as a :class:`CarmenLog` (the rules are in the module doc).

    Parameters
    ----------
    path : a ``.bag`` file, a ROS 2 bag folder, or a ``.db3`` / ``.mcap`` file in one.
    scan_topic, odom_topic : the LaserScan and Odometry topics to use; needed only when the bag
        has more than one of that type.

    Raises
    ------
    BagError : the bag cannot be read or holds no usable scans and odometry.
    """
    kind = _bag_kind(Path(path))
    if kind is None:
        if not Path(path).exists():
            raise BagError(f"cannot read ROS bag {path}: no such file or folder")
        head = _ros1_header(Path(path))
        if head.get("version") not in (None, "2.0"):
            raise BagError(
                f"{path} is a ROS 1 bag of format {head['version']}, which rosbags cannot read: "
                "migrate it to format 2.0 with ROS's `rosbag fix`"
            )
        raise BagError(
            f"{path} is not a ROS bag (a .bag file starting with {ROS1_MAGIC.decode()}, or a "
            "ROS 2 folder with metadata.yaml)"
        )
    version, location = kind
    if version == "ros1" and location.suffix != ".bag":
        raise BagError(f"{path} is a ROS 1 bag but rosbags reads one only when named *.bag")
    raw = _read(location, scan_topic, odom_topic)
    return _assemble(str(path), raw)


def _read(location: Path, scan_topic: str | None, odom_topic: str | None) -> _Raw:
    """The bag's scans, odometry and static transforms; any failure inside rosbags (a corrupt
    or truncated file, a message that does not deserialize) becomes one :class:`BagError`."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        # the default typestore serves ROS 2 bags recorded without message definitions
        with AnyReader([location], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            return _read_open(reader, scan_topic, odom_topic)
    except BagError:
        raise
    except Exception as exc:  # rosbags' errors share no base class
        reason = " ".join(str(exc).split())
        if not type(exc).__module__.startswith("rosbags") or not reason:
            reason = f"{type(exc).__name__}: {reason}" if reason else type(exc).__name__
            where = _where(exc)  # e.g. an assertion inside rosbags' index reader
            reason += f" in {where}" if where else ""
        raise BagError(f"cannot read ROS bag {location}{_described(location)}: {reason}") from None


def _where(exc: BaseException) -> str:
    """The innermost frame of ``exc`` as ``module.py:line (function)``."""
    import traceback

    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return ""
    f = frames[-1]
    return f"{Path(f.filename).parent.name}/{Path(f.filename).name}:{f.lineno} ({f.name})"


def _ros1_header(path: Path) -> dict:
    """What a ROS 1 bag's first bytes say: its format ``version``, and for format 2.0 the bag
    header's ``index_pos``, ``conn_count`` and ``chunk_count`` (what could be read)."""
    import struct

    out: dict = {}
    try:
        with open(path, "rb") as fh:
            magic = fh.readline(64)
            if not magic.startswith(b"#ROSBAG V"):
                return out
            out["version"] = magic[len(b"#ROSBAG V") :].strip().decode("ascii", "replace")
            if out["version"] != "2.0":
                return out
            (size,) = struct.unpack("<I", fh.read(4))
            header = fh.read(min(size, 4096))
        pos = 0
        while pos + 4 <= len(header):
            (n,) = struct.unpack("<I", header[pos : pos + 4])
            name, _, value = header[pos + 4 : pos + 4 + n].partition(b"=")
            fmt = {b"index_pos": "<Q", b"conn_count": "<I", b"chunk_count": "<I"}.get(name)
            if fmt is not None and len(value) == struct.calcsize(fmt):
                out[name.decode()] = struct.unpack(fmt, value)[0]
            pos += 4 + n
    except (OSError, struct.error, UnicodeError):
        pass
    return out


def _described(location: Path) -> str:
    """`` (ROS 1 bag format 2.0, 3 connections, 12 chunks)`` and a hint where the header shows
    the bag was never indexed (a recording that was not closed)."""
    head = _ros1_header(location) if location.is_file() else {}
    if "version" not in head:
        return ""
    parts = [f"ROS 1 bag format {head['version']}"]
    if "conn_count" in head:
        parts.append(f"{head['conn_count']} connections, {head.get('chunk_count', '?')} chunks")
    if head.get("index_pos") == 0:
        parts.append("no index: a recording that was not closed; run `rosbag reindex` on it")
    return " (" + "; ".join(parts) + ")"


def _topics(reader, msgtype: str) -> dict[str, list]:
    """Topic name -> its connections, for the topics of one message type."""
    topics: dict[str, list] = {}
    for c in reader.connections:
        if c.msgtype == msgtype:
            topics.setdefault(c.topic, []).append(c)
    return topics


def _choose(topics: dict[str, list], wanted: str | None, what: str, option: str) -> list:
    """The connections of the one topic to use (``wanted``, else the only one)."""
    if wanted is not None:
        if wanted not in topics:
            have = ", ".join(sorted(topics)) or "none"
            raise BagError(f"{option} {wanted}: the bag has no {what} topic of that name ({have})")
        return topics[wanted]
    if len(topics) > 1:
        raise BagError(
            f"the bag has {len(topics)} {what} topics ({', '.join(sorted(topics))}): "
            f"choose one with {option}"
        )
    return next(iter(topics.values()))


def _stamp(header, recorded_ns: int) -> float:
    stamp = header.stamp
    if stamp.sec == 0 and stamp.nanosec == 0:
        return recorded_ns * 1e-9
    return stamp.sec + stamp.nanosec * 1e-9


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _transform_pose(transform) -> Pose2:
    t = transform.translation
    return Pose2(float(t.x), float(t.y), _yaw(transform.rotation))


def _read_open(reader, scan_topic: str | None, odom_topic: str | None) -> _Raw:
    scan_topics = _topics(reader, LASER_SCAN)
    if not scan_topics:
        raise BagError(f"the bag holds no {LASER_SCAN} messages")
    scan_conns = _choose(scan_topics, scan_topic, "LaserScan", "--scan-topic")
    odom_topics = _topics(reader, ODOMETRY)
    tf_topics = _topics(reader, TF_MESSAGE)
    static_conns = [c for name, cs in tf_topics.items() if _is_static(name) for c in cs]
    dynamic_conns = [c for name, cs in tf_topics.items() if not _is_static(name) for c in cs]
    odom_conns = []
    if odom_topics or odom_topic is not None:
        odom_conns = _choose(odom_topics, odom_topic, "Odometry", "--odom-topic")
    scan_name, odom_name = scan_conns[0].topic, odom_conns[0].topic if odom_conns else None
    static_names = {c.topic for c in static_conns}
    wanted = [*scan_conns, *odom_conns, *static_conns, *([] if odom_conns else dynamic_conns)]
    scans, odometry, static, tf_odometry = [], [], [], []
    unplaced = 0
    pair: tuple[str, str] | None = None
    for connection, recorded_ns, rawdata in reader.messages(connections=wanted):
        msg = reader.deserialize(rawdata, connection.msgtype)
        if connection.topic == scan_name:
            stamp = _stamp(msg.header, recorded_ns)
            scan = _scan(msg, stamp)
            if scan is None:
                unplaced += 1
            else:
                scans.append((len(scans) + unplaced, msg.header.frame_id, scan))
        elif connection.topic == odom_name:
            p = msg.pose.pose
            pose = Pose2(float(p.position.x), float(p.position.y), _yaw(p.orientation))
            odometry.append((_stamp(msg.header, recorded_ns), msg.child_frame_id, pose))
        else:
            for t in msg.transforms:
                tf = _Transform(
                    _stamp(t.header, recorded_ns),
                    t.header.frame_id.lstrip("/"),
                    t.child_frame_id.lstrip("/"),
                    _transform_pose(t.transform),
                )
                if connection.topic in static_names:
                    static.append(tf)
                    continue
                if pair is None and tf.child in BASE_FRAMES and tf.parent not in BASE_FRAMES:
                    pair = (tf.parent, tf.child)
                if pair == (tf.parent, tf.child):
                    tf_odometry.append((tf.stamp, tf.child, tf.pose))
    if not odom_conns:
        odometry = tf_odometry  # none at all: a laser-only bag
    elif not odometry:
        raise BagError("the bag's Odometry topic holds no messages")
    return _Raw(scans, odometry, static, reader.message_count, unplaced)


def _is_static(topic: str) -> bool:
    return topic.rstrip("/").endswith("tf_static")


def _scan(msg, stamp: float) -> Scan | None:
    """A LaserScan as a :class:`Scan` (bearings, their order and the no-return rule of the
    module doc); None for one whose bearings cannot be placed (an ``angle_increment`` of 0 or
    not finite, an ``angle_min`` not finite)."""
    step, start = float(msg.angle_increment), float(msg.angle_min)
    if not (math.isfinite(step) and step != 0.0 and math.isfinite(start)):
        return None
    ranges = np.asarray(msg.ranges, dtype=float)
    bearings = msg.angle_min + np.arange(ranges.size) * msg.angle_increment
    with np.errstate(invalid="ignore"):
        valid = (
            np.isfinite(ranges)
            & (ranges > 0.0)
            & (ranges >= msg.range_min)
            & (ranges < msg.range_max)
        )
    return ascending_scan(bearings, np.where(valid, ranges, np.nan), stamp)


def ascending_scan(bearings: np.ndarray, ranges: np.ndarray, stamp: float) -> Scan:
    """The scan with its bearings wrapped to ``[-pi, pi)`` and its beams in ascending bearing
    order (a stable sort: beams at one bearing keep their order)."""
    wrapped = np.mod(np.asarray(bearings, dtype=float) + np.pi, 2.0 * np.pi) - np.pi
    order = np.argsort(wrapped, kind="stable")
    return Scan(wrapped[order], np.asarray(ranges, dtype=float)[order], stamp)


def _mount(static: list[_Transform], base: str, frame: str) -> np.ndarray | None:
    """``T_base_frame`` (x, y, theta) composed from the static transforms (child -> parent
    links walked up from ``frame``), or None when ``frame`` does not hang below ``base``."""
    frame = frame.lstrip("/")
    parents = {}
    for t in static:
        parents.setdefault(t.child, t)  # the first transform of a child wins
    T_base_frame = Pose2(0.0, 0.0, 0.0)
    current = frame
    for _ in range(len(parents) + 1):
        if current == base:
            return T_base_frame.as_array()
        link = parents.get(current)
        if link is None:
            return None
        T_base_frame = link.pose.compose(T_base_frame)
        current = link.parent
    return None  # a cycle


def interpolate_poses(
    stamps: np.ndarray, poses: np.ndarray, at: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 3) at the stamps ``at`` (N,), linear between the poses (M, 3) at the sorted
    ``stamps`` (M,) around each, the heading on the shortest arc; and the (N,) mask of the
    stamps inside ``[stamps[0], stamps[-1]]`` (the rows outside it are nan)."""
    stamps, poses, at = np.asarray(stamps, float), np.asarray(poses, float), np.asarray(at, float)
    out = np.full((at.size, 3), np.nan)
    inside = (at >= stamps[0]) & (at <= stamps[-1])
    for k in np.flatnonzero(inside):
        j = int(np.searchsorted(stamps, at[k], side="right"))
        if stamps[j - 1] == at[k]:
            out[k] = poses[j - 1]
            continue
        a, b = poses[j - 1], poses[j]
        f = (at[k] - stamps[j - 1]) / (stamps[j] - stamps[j - 1])
        out[k, :2] = a[:2] + f * (b[:2] - a[:2])
        out[k, 2] = wrap_angle(a[2] + f * wrap_angle(b[2] - a[2]))
    return out, inside


def _assemble(path: str, raw: _Raw) -> CarmenLog:
    if not raw.scans:
        what = "no scan whose bearings can be placed" if raw.unplaced else "no messages"
        raise BagError(f"{path}: the LaserScan topic holds {what}")
    scans = sorted(raw.scans, key=lambda s: s[2].stamp)
    stamps = np.array([s[2].stamp for s in scans])
    ignored: dict[str, int] = {}
    if raw.unplaced:
        ignored["scan whose bearings cannot be placed"] = raw.unplaced
    if raw.odometry:
        odom = sorted(raw.odometry, key=lambda o: o[0])
        odom_stamps = np.array([o[0] for o in odom])
        odom_poses = np.array([o[2].as_array() for o in odom])
        child = odom[0][1].lstrip("/")
        bases = (child,) if child else BASE_FRAMES
        robot, inside = interpolate_poses(odom_stamps, odom_poses, stamps)
        if n := int(np.sum(stamps < odom_stamps[0])):
            ignored["scan before the first odometry"] = n
        if n := int(np.sum(stamps > odom_stamps[-1])):
            ignored["scan after the last odometry"] = n
    else:  # laser only: every scan, at the origin until SLAM places it
        odom_stamps, odom_poses = np.empty(0), np.empty((0, 3))
        bases, robot, inside = BASE_FRAMES, np.zeros((stamps.size, 3)), np.ones(stamps.size, bool)
    mounts: dict[str, np.ndarray] = {}
    readings = []
    for k in np.flatnonzero(inside):
        index, frame, scan = scans[k]
        if frame not in mounts:
            found = (_mount(raw.static, base, frame) for base in bases)
            mounts[frame] = next((m for m in found if m is not None), np.zeros(3))
        T_robot_laser = mounts[frame]
        T_world_robot = robot[k]
        T_world_laser = Pose2(*T_world_robot).compose(Pose2(*T_robot_laser)).as_array()
        readings.append(
            LaserReading(
                index,
                "LaserScan",
                scan,
                T_world_robot,
                T_world_laser,
                scan.stamp,
                scan.stamp,
                T_robot_laser,
            )
        )
    if not readings:
        raise BagError(
            f"{path}: no scan lies within the odometry's time span "
            f"({odom_stamps[0]:.3f} s to {odom_stamps[-1]:.3f} s)"
        )
    odometry = np.column_stack((odom_stamps, odom_poses)).reshape(-1, 4)
    return CarmenLog(
        path=path,
        readings=readings,
        odometry=odometry,
        params={},
        malformed=[],
        clock="bag",
        lines=raw.messages,
        ignored=ignored,
        has_odometry=bool(raw.odometry),
        format="ros-bag",
    )

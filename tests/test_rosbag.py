"""The ROS bag reader: ROS 1 and ROS 2 bags written with rosbags' own writers from a simulated
run read back as the CARMEN reader's log (scans, stamps, poses, mount), map exactly like the same
data written as a CARMEN log, interpolate odometry, fall back to /tf, and fail in one line."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from features import Pose2, wrap_angle
from scenarios.library import build_scenario
from sensors.carmen import CarmenError, read_carmen
from sensors.rosbag import BagError, is_bag, read_bag
from slam.config import ExtractionSection
from slam.jobs.replay import replay_log
from slam.line_slam import SlamConfig
from slam.pipeline import dead_reckoning
from slam.sources import SimulatedSource

STEPS = 60
T0 = 1000.0  # the bags' clock starts here (s)
MOUNT = Pose2(0.2, -0.05, 0.1)
RANGE_MAX = 50.0  # the simulated PLS's maximum range (m)

ROS1 = get_typestore(Stores.ROS1_NOETIC)
# Noetic's store in rosbags lacks tf2_msgs; its definition is one line
ROS1.register(
    get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
)
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
FORMATS = ("ros1", "db3", "mcap")


class BagWriter:
    """A ROS 1 bag (``fmt="ros1"``, ``path`` a ``.bag``) or a ROS 2 bag folder (``"db3"``:
    rosbag2's default sqlite3 storage, ``"mcap"``), written with rosbags' writers."""

    def __init__(self, path: Path, fmt: str):
        self.fmt = fmt
        self.store = ROS1 if fmt == "ros1" else ROS2
        if fmt == "ros1":
            self.writer = Writer1(path)
        else:
            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer2(path, version=9, storage_plugin=plugin)
        self.connections: dict[str, object] = {}

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def write(self, topic: str, msgtype: str, stamp: float, msg) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(
                topic, msgtype, typestore=self.store
            )
        if self.fmt == "ros1":
            data = self.store.serialize_ros1(msg, msgtype)
        else:
            data = self.store.serialize_cdr(msg, msgtype)
        self.writer.write(self.connections[topic], round(stamp * 1e9), data)

    # message builders
    def header(self, stamp: float, frame: str):
        t = self.store.types
        sec, nanosec = divmod(round(stamp * 1e9), 10**9)
        extra = {"seq": 0} if self.fmt == "ros1" else {}
        return t["std_msgs/msg/Header"](
            **extra,
            stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
            frame_id=frame,
        )

    def quaternion(self, yaw: float):
        q = self.store.types["geometry_msgs/msg/Quaternion"]
        return q(x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2))

    def scan(self, topic, stamp, ranges, angle_min, angle_increment, frame="laser", rmin=0.1):
        ranges = np.asarray(ranges, dtype=np.float32)
        msg = self.store.types[LASER_SCAN](
            header=self.header(stamp, frame),
            angle_min=angle_min,
            angle_max=angle_min + (ranges.size - 1) * angle_increment,
            angle_increment=angle_increment,
            time_increment=0.0,
            scan_time=0.04,
            range_min=rmin,
            range_max=RANGE_MAX,
            ranges=ranges,
            intensities=np.zeros(0, dtype=np.float32),
        )
        self.write(topic, LASER_SCAN, stamp, msg)

    def odometry(self, topic, stamp, pose, child="base_link"):
        t = self.store.types
        msg = t[ODOMETRY](
            header=self.header(stamp, "odom"),
            child_frame_id=child,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=pose[0], y=pose[1], z=0.0),
                    orientation=self.quaternion(pose[2]),
                ),
                covariance=np.zeros(36),
            ),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](
                    linear=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                ),
                covariance=np.zeros(36),
            ),
        )
        self.write(topic, ODOMETRY, stamp, msg)

    def transform(self, topic, stamp, parent, child, pose):
        t = self.store.types
        stamped = t["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp, parent),
            child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=pose[0], y=pose[1], z=0.3),
                rotation=self.quaternion(pose[2]),
            ),
        )
        self.write(topic, TF, stamp, t[TF](transforms=[stamped]))


def bag_path(tmp_path: Path, fmt: str, name: str = "run") -> Path:
    return tmp_path / (f"{name}.bag" if fmt == "ros1" else f"{name}-{fmt}")


def bag_stamp(t: float) -> float:
    """What a bag gives back for the stamp ``t``: whole nanoseconds, as sec + nanosec·1e-9."""
    sec, nanosec = divmod(round(t * 1e9), 10**9)
    return sec + nanosec * 1e-9


def simulated_run():
    """The corridor-loop's first STEPS steps (seed 1): the scans, their stamps (from T0) and
    the dead-reckoned odometry pose at each."""
    source = SimulatedSource(build_scenario("corridor-loop"), seed=1, steps=STEPS)
    steps = list(source)
    odometry = dead_reckoning(source.pose0, source.odometry)
    stamps = T0 + np.array([s.stamp for s in steps])
    return [s.scan for s in steps], stamps, odometry


def write_run(path: Path, fmt: str, scans, stamps, poses, mount: Pose2 = MOUNT) -> None:
    """One LaserScan (no return written as +inf, REP 117) and one Odometry per step at the same
    stamp, and the laser's mount on /tf_static."""
    with BagWriter(path, fmt) as bag:
        bag.transform("/tf_static", stamps[0], "base_link", "laser", mount.as_array())
        for scan, t, pose in zip(scans, stamps, poses, strict=True):
            ranges = np.where(np.isnan(scan.ranges), np.inf, scan.ranges)
            step = (scan.angles[-1] - scan.angles[0]) / (scan.n_beams - 1)
            bag.scan("/scan", t, ranges, scan.angles[0], step)
            bag.odometry("/odom", t, pose)


@pytest.fixture(scope="module")
def run():
    return simulated_run()


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_bag_reads_back_as_the_carmen_readers_log(tmp_path, run, fmt):
    scans, stamps, poses = run
    path = bag_path(tmp_path, fmt)
    write_run(path, fmt, scans, stamps, poses)
    inner = list(path.glob(f"*.{fmt}")) if fmt != "ros1" else [path]
    assert len(inner) == 1 and is_bag(path) and is_bag(inner[0])
    for where in {path, inner[0]}:  # a ROS 2 bag by its folder and by its storage file
        log = read_bag(where)
        assert len(log) == STEPS and log.clock == "bag" and log.ignored == {}
        assert log.path == str(where) and log.params == {} and log.malformed == []
    np.testing.assert_allclose(log.stamps, [bag_stamp(t) for t in stamps], rtol=0, atol=1e-12)
    assert log.duration_s == pytest.approx(bag_stamp(stamps[-1]) - bag_stamp(stamps[0]))
    for reading, scan in zip(log.readings, scans, strict=True):
        assert reading.kind == "LaserScan" and reading.ipc_stamp == reading.scan.stamp
        # angle_min and angle_increment are float32 in a LaserScan: 1e-7 rad over 361 beams
        np.testing.assert_allclose(reading.scan.angles, scan.angles, rtol=0, atol=1e-6)
        assert np.array_equal(np.isnan(reading.scan.ranges), np.isnan(scan.ranges))
        # ranges are float32 in a LaserScan: they come back exactly as float32-rounded
        expected = scan.ranges.astype(np.float32).astype(float)
        np.testing.assert_array_equal(reading.scan.ranges, expected)
    # the poses are the written odometry (the quaternion round trip costs ~1e-16 rad)
    np.testing.assert_allclose(log.reference_poses(), poses, rtol=0, atol=1e-12)
    assert log.odometry.shape == (STEPS, 4)
    np.testing.assert_allclose(log.odometry[:, 1:], poses, rtol=0, atol=1e-12)
    np.testing.assert_allclose(log.T_robot_laser.as_array(), MOUNT.as_array(), atol=1e-12)
    last = log.readings[-1]
    expected = Pose2(*poses[-1]).compose(MOUNT).as_array()
    np.testing.assert_allclose(last.T_world_laser, expected, rtol=0, atol=1e-12)


def write_carmen(path: Path, log) -> None:
    """The readings of ``log`` as a CARMEN FLASER log: the same stamps, float32 ranges (no
    return as 81.91 m, above the 50 m maximum) and poses, the mount as PARAM."""
    mount = log.T_robot_laser
    assert mount.y == 0.0 and mount.theta == 0.0  # FLASER logs carry a forward offset only
    lines = [f"PARAM robot_frontlaser_offset {float(mount.x)!r} host 0\n"]
    for r in log.readings:
        ranges = np.where(np.isnan(r.scan.ranges), 81.91, r.scan.ranges)
        values = " ".join(repr(float(v)) for v in (*r.T_world_laser, *r.T_world_robot))
        t = repr(r.scan.stamp)
        lines.append(
            f"FLASER {ranges.size} {' '.join(repr(float(v)) for v in ranges)} {values} "
            f"{t} sim {t}\n"
        )
    path.write_text("".join(lines))


def test_a_bag_maps_like_the_same_data_as_a_carmen_log(tmp_path, run):
    """361 beams over 180° (the simulated PLS) is CARMEN's FLASER convention, so the only
    difference between the two logs is the bag's float32 angle_min and angle_increment: bearings
    off by at most 1e-7 rad, the rest equal. With CARMEN's bearings put on the bag's scans the
    two replays are identical (the bag's own bearings move the poses by about 1e-7 m, until a
    segmentation decision on a tie goes the other way)."""
    scans, stamps, poses = run
    path = bag_path(tmp_path, "ros1")
    write_run(path, "ros1", scans, stamps, poses, Pose2(0.2, 0.0, 0.0))
    bag = read_bag(path)
    carmen_path = tmp_path / "same.log"
    write_carmen(carmen_path, bag)
    carmen = read_carmen(carmen_path)
    assert carmen.clock == "ipc" and len(carmen) == len(bag) == STEPS
    assert carmen.T_robot_laser == bag.T_robot_laser == Pose2(0.2, 0.0, 0.0)
    for a, b in zip(bag.readings, carmen.readings, strict=True):
        assert a.scan.stamp == b.scan.stamp
        assert np.array_equal(a.scan.ranges, b.scan.ranges, equal_nan=True)
        np.testing.assert_allclose(a.scan.angles, b.scan.angles, rtol=0, atol=1e-7)
    bag.readings = [
        replace(a, scan=replace(a.scan, angles=b.scan.angles))
        for a, b in zip(bag.readings, carmen.readings, strict=True)
    ]
    # a bag does not name its scanner (the generic profile), a CARMEN log without a laser type
    # is an LMS: with the same profile named, the two map alike
    assert replay_log(bag, SlamConfig(backend="ekf"), steps=2)[1]["scanner"] == "generic"
    config = SlamConfig(backend="ekf", extraction=ExtractionSection("lms"))
    from_bag, bag_summary, _, _ = replay_log(bag, config)
    from_carmen, carmen_summary, _, _ = replay_log(carmen, config)
    assert bag_summary["scanner"] == carmen_summary["scanner"] == "lms"
    assert bag_summary["landmarks"] == carmen_summary["landmarks"] >= 4
    assert bag_summary["range_quantum_m"] == carmen_summary["range_quantum_m"] == 0.05
    np.testing.assert_array_equal(from_bag.stamps, from_carmen.stamps)
    np.testing.assert_array_equal(from_bag.estimate, from_carmen.estimate)
    np.testing.assert_array_equal(from_bag.landmarks, from_carmen.landmarks)
    assert bag_summary["log_duration_s"] == pytest.approx(carmen_summary["log_duration_s"])


#: a scan of the no-return rule (range_min 0.1 m, range_max 50 m): below the minimum, a
#: return, at the maximum, nan, inf, just below the maximum, negative
RULE_RANGES = [0.05, 1.0, 50.0, np.nan, np.inf, 49.5, -1.0]
RULE_NAN = [True, False, True, True, True, False, True]


def test_odometry_at_half_the_scan_rate_is_interpolated(tmp_path):
    """Scans every 0.5 s, odometry every 1 s: a scan between two odometry poses gets their
    midpoint (the heading on the shortest arc, across ±pi); scans outside the odometry are
    dropped and counted."""
    odometry = {101.0: (0.0, 0.0, 2.9), 102.0: (1.0, 2.0, -3.0), 103.0: (3.0, 2.0, -2.0)}
    path = bag_path(tmp_path, "db3")
    with BagWriter(path, "db3") as bag:
        for t in np.arange(100.5, 103.6, 0.5):  # 100.5 .. 103.5
            bag.scan("/scan", t, RULE_RANGES, -0.6, 0.2)
            if t in odometry:
                bag.odometry("/odom", t, odometry[t])
    log = read_bag(path)
    assert log.ignored == {"scan before the first odometry": 1, "scan after the last odometry": 1}
    np.testing.assert_allclose(log.stamps, [101.0, 101.5, 102.0, 102.5, 103.0])
    expected = np.array(
        [
            (0.0, 0.0, 2.9),
            # halfway from 2.9 to -3.0 the short way (0.38 rad through pi), not through 0
            (0.5, 1.0, 2.9 + 0.5 * (2 * np.pi - 5.9)),
            (1.0, 2.0, -3.0),
            (2.0, 2.0, -2.5),
            (3.0, 2.0, -2.0),
        ]
    )
    got = log.reference_poses()
    np.testing.assert_allclose(got[:, :2], expected[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(wrap_angle(got[:, 2] - expected[:, 2]), 0.0, atol=1e-12)
    # no mount on /tf_static: the laser sits at the robot's origin
    assert log.T_robot_laser == Pose2(0.0, 0.0, 0.0)
    scan = log.readings[0].scan
    assert np.isnan(scan.ranges).tolist() == RULE_NAN
    assert scan.ranges[1] == 1.0 and scan.ranges[5] == 49.5
    # float32 angle_min and angle_increment
    np.testing.assert_allclose(scan.angles, -0.6 + 0.2 * np.arange(7), rtol=0, atol=1e-6)


def test_without_odometry_messages_the_tf_base_transform_is_the_odometry(tmp_path):
    """No nav_msgs/Odometry: /tf odom -> base_footprint is the odometry (a base_footprint ->
    base_link transform on /tf is not), and the mount is the chain base_footprint -> base_link
    -> laser of /tf_static, composed."""
    path = bag_path(tmp_path, "ros1")
    lift, mount = np.array([0.1, 0.0, 0.0]), np.array([0.2, -0.05, 0.1])
    with BagWriter(path, "ros1") as bag:
        bag.transform("/tf_static", 10.0, "base_link", "laser", mount)
        bag.transform("/tf_static", 10.0, "base_footprint", "base_link", lift)
        for k in range(5):
            t = 10.0 + k
            bag.transform("/tf", t, "base_footprint", "base_link", (9.0, 9.0, 1.0))
            bag.transform("/tf", t, "odom", "base_footprint", (k, 0.5 * k, 0.1 * k))
            bag.scan("/scan", t + 0.5, RULE_RANGES, -0.6, 0.2)
    log = read_bag(path)
    assert len(log) == 4 and log.ignored == {"scan after the last odometry": 1}
    expected = np.array([(k + 0.5, 0.5 * k + 0.25, 0.1 * k + 0.05) for k in range(4)])
    np.testing.assert_allclose(log.reference_poses(), expected, rtol=0, atol=1e-12)
    composed = Pose2(*lift).compose(Pose2(*mount)).as_array()
    np.testing.assert_allclose(log.T_robot_laser.as_array(), composed, rtol=0, atol=1e-12)
    assert log.odometry.shape == (5, 4)


def two_scan_topics(path: Path, odometry_topics=("/odom",)) -> None:
    with BagWriter(path, "ros1") as bag:
        for k in range(3):
            t = 5.0 + k
            bag.scan("/scan", t, [1.0] * 5, -0.5, 0.25)
            bag.scan("/scan_front", t, [2.0] * 9, -1.0, 0.25)
            for topic in odometry_topics:
                bag.odometry(topic, t, (k, 0.0, 0.0))


def assert_one_line_error(path: Path, match: str, **kwargs) -> str:
    with pytest.raises(BagError, match=match) as info:
        read_bag(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message and isinstance(info.value, CarmenError)
    return message


def test_two_laser_scan_topics_need_a_choice(tmp_path):
    path = bag_path(tmp_path, "ros1")
    two_scan_topics(path)
    message = assert_one_line_error(path, "--scan-topic")
    assert "/scan," in message and "/scan_front" in message
    log = read_bag(path, scan_topic="/scan_front")
    assert len(log) == 3 and log.readings[0].scan.n_beams == 9
    assert read_bag(path, scan_topic="/scan").readings[0].scan.n_beams == 5
    message = assert_one_line_error(path, "--scan-topic /rear", scan_topic="/rear")
    assert "/scan_front" in message  # the topics there are
    assert_one_line_error(path, "--odom-topic /wheels", scan_topic="/scan", odom_topic="/wheels")


def test_two_odometry_topics_need_a_choice(tmp_path):
    path = bag_path(tmp_path, "ros1")
    two_scan_topics(path, odometry_topics=("/odom", "/odom_filtered"))
    message = assert_one_line_error(path, "--odom-topic", scan_topic="/scan")
    assert "/odom," in message and "/odom_filtered" in message
    log = read_bag(path, scan_topic="/scan", odom_topic="/odom_filtered")
    assert len(log) == 3


def test_a_bag_without_odometry_keeps_every_scan_and_one_without_scans_is_an_error(tmp_path):
    """A bag of LaserScans alone (no Odometry, no /tf of a base frame) is read whole, every
    scan at the origin and ``has_odometry`` False; only laser-only mapping may replay it. A bag
    without scans is still a one-line error."""
    no_odometry = bag_path(tmp_path, "db3", "no-odometry")
    with BagWriter(no_odometry, "db3") as bag:
        bag.transform("/tf_static", 1.0, "base_link", "laser", (0.2, 0.0, 0.0))
        for k in range(3):
            bag.scan("/scan", 1.0 + k, [1.0] * 5, -0.5, 0.25)
    no_base = bag_path(tmp_path, "ros1", "no-base")  # a /tf without a base frame's transform
    with BagWriter(no_base, "ros1") as bag:
        bag.scan("/scan", 1.0, [1.0] * 5, -0.5, 0.25)
        bag.transform("/tf", 1.0, "map", "odom", (0.0, 0.0, 0.0))
    for path, n in ((no_odometry, 3), (no_base, 1)):
        log = read_bag(path)
        assert not log.has_odometry and len(log) == n and log.ignored == {}
        assert log.report()["has_odometry"] is False and log.odometry.shape == (0, 4)
        np.testing.assert_array_equal(log.reference_poses(), np.zeros((n, 3)))
    assert read_bag(no_odometry).T_robot_laser == Pose2(0.2, 0.0, 0.0)
    from slam.sources import LogSource, SourceError

    with pytest.raises(SourceError, match="holds no odometry: map it laser-only"):
        LogSource(read_bag(no_odometry), "log")
    no_scans = bag_path(tmp_path, "ros1", "no-scans")
    with BagWriter(no_scans, "ros1") as bag:
        bag.odometry("/odom", 1.0, (0.0, 0.0, 0.0))
    assert_one_line_error(no_scans, "no sensor_msgs/msg/LaserScan")


def test_bearings_of_any_convention_come_in_ascending_order(tmp_path):
    """A 360° scanner reporting 0 .. 2 pi, and one turning clockwise (a negative increment),
    give the scan of the same beams in ascending bearing order within [-pi, pi)."""
    path = bag_path(tmp_path, "ros1", "conventions")
    ranges = np.arange(1.0, 9.0)  # eight beams 45° apart, each with its own range
    with BagWriter(path, "ros1") as bag:
        bag.scan("/scan", 1.0, ranges, np.pi / 8, np.pi / 4)
        bag.scan("/scan", 2.0, ranges[::-1], 15 * np.pi / 8, -np.pi / 4)
    first, second = (r.scan for r in read_bag(path).readings)
    expected = np.radians([-157.5, -112.5, -67.5, -22.5, 22.5, 67.5, 112.5, 157.5])
    for scan in (first, second):
        np.testing.assert_allclose(scan.angles, expected, atol=1e-6)  # float32 angles
        # the beam at each bearing keeps its range: 22.5° -> 1 m, ..., 337.5° -> 8 m
        np.testing.assert_array_equal(scan.ranges, [5.0, 6.0, 7.0, 8.0, 1.0, 2.0, 3.0, 4.0])


def test_a_360_degree_scanner_without_odometry_is_mapped_laser_only(tmp_path, capsys):
    """A low-cost 360° scanner (1° beams reported 0 .. 2 pi, 2 cm range noise, 12 m reach) on
    corridor-loop's first 150 steps, in a bag of LaserScans alone: ``replay`` notes the missing
    odometry in one line, maps it laser-only with the generic scanner profile, and its
    relations over 20 steps (about 2.5 m) are within 10 cm on average (2.2 cm measured: the
    scan matcher alone carries the motion) and 1°."""
    import json

    from scenarios.library import build_scenario
    from sensors.raycast import cast_rays
    from slam.cli import main
    from slam.evaluation.relations import relations_from_trajectory, write_relations

    scenario = build_scenario("corridor-loop")
    stamps, poses = scenario.timeline()
    steps = 150
    bearings = np.radians(np.arange(360.0))
    rng = np.random.default_rng(7)
    path = bag_path(tmp_path, "ros1", "lidar360")
    with BagWriter(path, "ros1") as bag:
        for t, pose in zip(stamps[:steps], poses[:steps], strict=True):
            ranges, _ = cast_rays(pose, bearings, scenario.world.walls, max_range=12.0)
            ranges = ranges + rng.normal(0.0, 0.02, ranges.size)
            bag.scan("/scan", T0 + t, np.where(np.isnan(ranges), np.inf, ranges), 0.0, bearings[1])
    truth = np.array([p.as_array() for p in poses[:steps]])
    relations = tmp_path / "truth.relations"
    pairs = [(k, k + 20) for k in range(0, steps - 20, 2)]
    write_relations(relations, relations_from_trajectory(T0 + stamps[:steps], truth, pairs))
    argv = ["replay", str(path), "--relations", str(relations), "--json", "--quiet"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    notes = [line for line in captured.err.splitlines() if "holds no odometry" in line]
    assert notes == [
        "lineslam replay: note: lidar360.bag holds no odometry: mapping it "
        "laser-only (--odometry none)"
    ]
    s = json.loads(captured.out)
    assert s["odometry"] == "none" and s["scanner"] == "generic" and s["steps"] == steps
    assert s["config"]["extraction"]["sigma_r"] == 0.03
    assert s["relations"]["matched"] == len(pairs)
    assert s["relations"]["trans_abs_mean_m"] < 0.10
    assert s["relations"]["rot_abs_mean_deg"] < 1.0
    # asked for the odometry the bag does not have: one line, exit 1
    assert main(["replay", str(path), "--odometry", "log", "--quiet"]) == 1
    assert "holds no odometry: map it laser-only" in capsys.readouterr().err


def test_truncated_and_foreign_files_are_one_line_errors(tmp_path, run):
    scans, stamps, poses = run
    whole = bag_path(tmp_path, "ros1", "whole")
    write_run(whole, "ros1", scans[:10], stamps[:10], poses[:10])
    data = whole.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    assert is_bag(cut)  # its magic bytes survive
    assert_one_line_error(cut, f"cannot read ROS bag {cut}")
    assert_one_line_error(cut, "index looks damaged")  # rosbags' reason, kept
    for fmt in ("db3", "mcap"):  # ROS 2 bags whose storage file lost its second half
        folder = bag_path(tmp_path, fmt, "cut")
        write_run(folder, fmt, scans[:10], stamps[:10], poses[:10])
        (storage,) = folder.glob(f"*.{fmt}")
        storage.write_bytes(storage.read_bytes()[: storage.stat().st_size // 2])
        assert_one_line_error(folder, f"cannot read ROS bag {folder}")
    text = tmp_path / "a.log"
    text.write_text("FLASER 2 1 1 0 0 0 0 0 0 1 h 1\n")
    assert not is_bag(text) and not is_bag(tmp_path) and not is_bag(tmp_path / "missing.bag")
    assert_one_line_error(text, "is not a ROS bag")
    assert_one_line_error(tmp_path / "missing.bag", "no such file")


def test_lineslam_replay_maps_a_bag_and_says_which_topic_it_needs(tmp_path, run, capsys):
    """The command maps a ROS 2 bag (by its folder) as it maps a CARMEN log: the same steps
    and landmarks as the library's replay; two scan topics without --scan-topic, and
    --scan-topic on a CARMEN log, are one-line errors (exit 1)."""
    import json

    from slam.cli import main
    from slam.jobs.replay import replay_log
    from slam.line_slam import SlamConfig

    scans, stamps, poses = run
    path = bag_path(tmp_path, "db3")
    write_run(path, "db3", scans, stamps, poses)
    argv = ["replay", str(path), "--backend", "ekf", "--json", "--quiet"]
    assert main(argv + ["--out", str(tmp_path / "out")]) == 0
    summary = json.loads(capsys.readouterr().out)
    config = SlamConfig(backend="ekf", front_end="icp", keyframes=(0.5, np.radians(20.0)))
    result, _, _, _ = replay_log(read_bag(path), config)
    assert summary["steps"] == STEPS == len(result.stamps)
    assert summary["landmarks"] == len(result.landmarks)
    assert summary["read"]["clock"] == "bag"
    assert (tmp_path / "out" / "map.yaml").is_file()
    two = bag_path(tmp_path, "ros1", "two")
    two_scan_topics(two)
    assert main(["replay", str(two), "--quiet"]) == 1
    error = capsys.readouterr().err.strip()
    assert "--scan-topic" in error and "\n" not in error
    log = tmp_path / "log.clf"
    log.write_text("FLASER 3 1 1 1 0 0 0 0 0 0 1 h 1\n" * 3)
    assert main(["replay", str(log), "--scan-topic", "/scan", "--quiet"]) == 1
    assert "apply to ROS bags" in capsys.readouterr().err


def test_a_bag_rosbags_cannot_read_gets_a_one_line_error_that_says_what_it_is(tmp_path):
    """A ROS 1 bag that was never indexed (its header's index_pos 0, as a recording killed
    before it closed leaves it) and a bag of the old format 1.2: one line each, naming the
    format and what to try, never rosbags' bare assertion."""
    import struct

    from sensors.rosbag import BagError, read_bag

    def field(name: bytes, value: bytes) -> bytes:
        body = name + b"=" + value
        return struct.pack("<I", len(body)) + body

    header = field(b"op", b"\x03") + field(b"index_pos", struct.pack("<Q", 0))
    header += field(b"conn_count", struct.pack("<I", 2)) + field(
        b"chunk_count", struct.pack("<I", 5)
    )
    unindexed = tmp_path / "killed.bag"
    unindexed.write_bytes(b"#ROSBAG V2.0\n" + struct.pack("<I", len(header)) + header + bytes(64))
    with pytest.raises(BagError) as info:
        read_bag(unindexed)
    text = str(info.value)
    assert "\n" not in text and "format 2.0" in text and "reindex" in text
    old = tmp_path / "old.bag"
    old.write_bytes(b"#ROSBAG V1.2\n" + bytes(64))
    with pytest.raises(BagError, match="format 1.2.*rosbag fix"):
        read_bag(old)


def test_a_scan_whose_bearings_cannot_be_placed_is_skipped_and_counted(tmp_path):
    """An angle_increment of 0 or an angle_min that is not finite places no beam: that scan
    is skipped and counted in ``ignored`` (and noted by replay), the others keep their index
    on the topic, and a bag of nothing else is refused."""
    from slam.io.report import read_notes

    mixed = bag_path(tmp_path, "ros1", "mixed")
    with BagWriter(mixed, "ros1") as bag:
        for k in range(4):
            bag.scan("/scan", 1.0 + k, [1.0] * 5, -0.5, 0.0 if k == 2 else 0.25)
        bag.scan("/scan", 5.0, [1.0] * 5, float("nan"), 0.25)  # nor can a NaN angle_min
    log = read_bag(mixed)
    assert len(log) == 3 and [r.scan.stamp for r in log.readings] == [1.0, 2.0, 4.0]
    assert [r.line_no for r in log.readings] == [0, 1, 3]  # each scan's index on its topic
    assert log.ignored == {"scan whose bearings cannot be placed": 2}
    assert read_notes(log) == ["2 scans dropped: scan whose bearings cannot be placed"]
    flat = bag_path(tmp_path, "ros1", "flat")
    with BagWriter(flat, "ros1") as bag:
        bag.scan("/scan", 1.0, [1.0] * 5, -0.5, 0.0)
    assert_one_line_error(flat, "no scan whose bearings can be placed")

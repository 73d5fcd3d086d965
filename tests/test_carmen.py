"""The CARMEN log reader: line formats, bearings, no-return masking, mounts, clocks, malformed
lines, and the shipped logs (skipped when ../shared/datasets is absent)."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from features import Pose2, wrap_angle
from sensors.carmen import (
    CarmenError,
    choose_clock,
    flaser_bearings,
    is_carmen,
    read_carmen,
    thin_log,
)

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
CARMEN = DATASETS / "carmen"
needs_datasets = pytest.mark.skipif(
    not CARMEN.is_dir(), reason="../shared/datasets/carmen is not beside the project"
)


def flaser(ranges, laser=(0, 0, 0), robot=(0, 0, 0), t=0.0) -> str:
    values = " ".join(f"{r:g}" for r in ranges)
    poses = " ".join(f"{v:g}" for v in (*laser, *robot))
    return f"FLASER {len(ranges)} {values} {poses} {t:.6f} host {t:.6f}\n"


def robotlaser(ranges, start, res, max_range, laser, robot, t) -> str:
    n = len(ranges)
    values = " ".join(f"{r:g}" for r in ranges)
    poses = " ".join(f"{v:.9g}" for v in (*laser, *robot))
    return (
        f"ROBOTLASER1 0 {start:.9g} {res * (n - 1):.9g} {res:.9g} {max_range} 0.01 0 {n} "
        f"{values} 2 7 8 {poses} 0.1 0.0 0.5 0.3 0.0 {t:.6f} host {t:.6f}\n"
    )


@pytest.mark.parametrize(
    ("n", "last_deg"), [(180, 89.0), (181, 90.0), (360, 89.5), (361, 90.0), (91, 90.0)]
)
def test_flaser_bearings_follow_the_carmen_convention(n, last_deg):
    b = np.degrees(flaser_bearings(n))
    assert b[0] == pytest.approx(-90.0) and b[-1] == pytest.approx(last_deg)
    assert np.allclose(np.diff(b), np.diff(b)[0])


def test_a_plain_and_a_gzip_log_read_the_same(tmp_path):
    text = (
        "# comment\nPARAM robot_frontlaser_offset 0.25 host 0\nPARAM robot_front_laser_max 30 h 0\n"
        "ODOM 1 2 0.5 0 0 0 0.5 host 0.5\n"
        + flaser([1.0, 2.0, 35.0, 0.0, 3.0], (1.25, 0, 0), (1, 0, 0), 1.0)
        + flaser([1.5] * 5, (2.25, 0, 0), (2, 0, 0), 2.0)
        + "NEFF 3\n"
    )
    plain = tmp_path / "a.log"
    plain.write_text(text)
    packed = tmp_path / "a.log.gz"
    packed.write_bytes(gzip.compress(text.encode()))
    for path in (plain, packed):
        log = read_carmen(path)
        assert len(log) == 2 and log.clock == "ipc" and not log.malformed
        scan = log.readings[0].scan
        # 35 m >= the PARAM maximum of 30 m and 0.0 are "no return"
        assert np.array_equal(np.isnan(scan.ranges), [False, False, True, True, False])
        assert np.degrees(scan.angles).tolist() == pytest.approx([-90, -45, 0, 45, 90])
        assert log.T_robot_laser == Pose2(0.25, 0.0, 0.0)
        assert log.reference_poses()[:, 0].tolist() == [1.0, 2.0]  # the robot pose, not the laser's
        assert log.odometry.tolist() == [[0.5, 1.0, 2.0, 0.5]]
        assert log.ignored == {"NEFF": 1} and log.duration_s == pytest.approx(1.0)
        assert is_carmen(path)


def test_robotlaser1_lines_carry_their_bearings_maximum_and_mount(tmp_path):
    robot = np.array([1.0, 2.0, 0.3])
    T_robot_laser = Pose2(0.2, -0.05, 0.01)
    laser = Pose2(*robot).compose(T_robot_laser).as_array()
    path = tmp_path / "r.log"
    path.write_text(
        robotlaser([1.0, 8.0, 2.0, 7.9], -1.0, 0.5, 8.0, laser, robot, 5.0)
        + robotlaser([1.0, 1.0, 2.0, 2.0], -1.0, 0.5, 8.0, laser, robot, 5.1)
    )
    log = read_carmen(path)
    assert len(log) == 2 and not log.malformed
    scan = log.readings[0].scan
    assert scan.angles.tolist() == pytest.approx([-1.0, -0.5, 0.0, 0.5])
    assert np.isnan(scan.ranges[1]) and scan.ranges[3] == pytest.approx(7.9)
    assert np.allclose(log.T_robot_laser.as_array(), T_robot_laser.as_array(), atol=1e-7)


def test_malformed_lines_are_reported_with_their_line_and_never_stop_the_reader(tmp_path):
    good = flaser([1.0] * 4, t=1.0)
    path = tmp_path / "bad.log"
    path.write_text(
        good
        + "FLASER 4 1.0 1.0\n"  # truncated (line 2)
        + "FLASER x 1 2\n"  # count is no integer (line 3)
        + flaser([1.0] * 4, t=2.0).replace(" 1 ", " one ", 1)  # a range that is no number
        + "ODOM 1 2\n"  # line 5
        + "FLASER 1 1.0 0 0 0 0 0 0 3.0 h 3.0\n"  # one beam is no scan (line 6)
        + flaser([2.0] * 4, t=4.0)
    )
    log = read_carmen(path)
    assert len(log) == 2  # the two good scans
    lines = [n for n, _ in log.malformed]
    assert lines == [2, 3, 4, 5, 6]
    reasons = dict(log.malformed)
    assert "expected at least" in reasons[2] and "not an integer" in reasons[3]
    assert log.report()["malformed_lines"] == 5


def test_a_log_without_usable_scans_is_a_clear_error(tmp_path):
    empty = tmp_path / "odom-only.log"
    empty.write_text("ODOM 1 2 0 0 0 0 0.1 h 0.1\n")
    with pytest.raises(CarmenError, match="no usable FLASER or ROBOTLASER1 scan"):
        read_carmen(empty)
    broken = tmp_path / "broken.log"
    broken.write_text("FLASER 3 1 2\n")
    with pytest.raises(CarmenError, match="line 1: FLASER ranges"):
        read_carmen(broken)
    binary = tmp_path / "noise.bin"
    binary.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(CarmenError):
        read_carmen(binary)
    with pytest.raises(CarmenError, match="cannot read"):
        read_carmen(tmp_path / "missing.log")
    bad_gzip = tmp_path / "cut.log.gz"  # cut inside its header: not one line can be read
    bad_gzip.write_bytes(gzip.compress(b"FLASER 2 1 1 0 0 0 0 0 0 1 h 1\n" * 50)[:12])
    with pytest.raises(CarmenError, match="cannot read CARMEN log"):
        read_carmen(bad_gzip)


def test_scans_stay_in_line_order_and_keep_their_ipc_stamps():
    t = np.arange(10.0)
    order, stamps, clock, back = choose_clock(t, t)
    assert clock == "ipc" and back == 0 and order.tolist() == list(range(10))
    # a clock that steps back (as raw Intel's): the lines keep their order, every stamp is kept
    ipc = np.r_[np.arange(0.0, 50.0), 48.9, np.arange(50.0, 100.0)]
    order, stamps, clock, back = choose_clock(ipc, ipc + 100)
    assert clock == "ipc-unordered" and back == 1
    assert order.tolist() == list(range(ipc.size))
    np.testing.assert_array_equal(stamps, ipc)
    # a repeated stamp is kept as it is
    ipc = np.r_[np.arange(0.0, 50.0), 20.0, np.arange(50.0, 60.0)]
    order, stamps, clock, back = choose_clock(ipc, ipc)
    assert clock == "ipc-unordered" and back == 1 and stamps[50] == 20.0
    # an unusable ipc clock (every stamp printed alike): the logger's if it increases ...
    broken = np.r_[-0.4, -0.9, np.full(30, 4.29497e9)]
    order, stamps, clock, _ = choose_clock(broken, np.arange(32.0) + 100)
    assert clock == "logger" and stamps[0] == 100 and order.tolist() == list(range(32))
    # ... else the line order, one second a scan
    order, stamps, clock, _ = choose_clock(broken, broken)
    assert clock == "line-order" and stamps.tolist() == list(range(32))


@pytest.mark.parametrize("compress", ["bz2", "xz", "gz"])
def test_compressed_logs_are_read_by_their_magic_bytes(tmp_path, compress):
    import bz2
    import lzma

    text = "".join(flaser([1.0 + 0.1 * k] * 5, t=float(k)) for k in range(40))
    pack = {"bz2": bz2.compress, "xz": lzma.compress, "gz": gzip.compress}[compress]
    packed = tmp_path / "log.dat"  # the name says nothing: the bytes decide
    packed.write_bytes(pack(text.encode()))
    plain = tmp_path / "log.txt"
    plain.write_text(text)
    a, b = read_carmen(packed), read_carmen(plain)
    assert len(a) == len(b) == 40 and a.lines == 40 and is_carmen(packed)
    for ra, rb in zip(a.readings, b.readings, strict=True):
        np.testing.assert_array_equal(ra.scan.ranges, rb.scan.ranges)
        assert ra.scan.stamp == rb.scan.stamp
    truncated = tmp_path / "cut.dat"  # cut short: what was read before is kept, and why it ended
    truncated.write_bytes(packed.read_bytes()[: len(packed.read_bytes()) // 2])
    try:
        cut = read_carmen(truncated)
    except CarmenError as exc:  # a compressed block that holds every line: nothing to keep
        assert compress == "bz2" and "\n" not in str(exc)
    else:
        assert cut.ended_early.startswith("after line") and "\n" not in cut.ended_early
        assert len(cut) < 40


@needs_datasets
@pytest.mark.parametrize(
    ("name", "scans", "beams", "clock", "offset"),
    [
        ("aces", 440, 180, "ipc", 0.0),
        ("fr079", 4791, 360, "ipc", -0.04),
        ("intel", 910, 180, "ipc-unordered", 0.0),
        ("infinite-corridor", 1941, 180, "line-order", 0.0),
    ],
)
def test_the_shipped_logs(name, scans, beams, clock, offset):
    log = read_carmen(CARMEN / f"{name}-corrected.log.gz")
    assert len(log) == scans and log.readings[0].scan.n_beams == beams
    assert log.clock == clock and not log.malformed
    assert log.T_robot_laser.x == pytest.approx(offset)
    # in order, except a clock that steps back, whose stamps are kept as logged
    assert np.all(np.diff(log.stamps) > 0) == (clock != "ipc-unordered")


@needs_datasets
def test_the_bearing_convention_makes_consecutive_aces_scans_coincide():
    """Carried into the world with the logged (GMapping) poses, the points of consecutive scans
    lie on each other (median nearest-neighbour distance 4.3 cm); mirrored bearings give ten
    times more. (A half-beam offset is too small for this test to see; mapping with the logged
    poses held fixed, it raises the mean NIS per dof from 1.6 to 1.8-2.0.)"""
    from scipy.spatial import cKDTree

    log = read_carmen(CARMEN / "aces-corrected.log.gz")

    def spread(bearing_offset_deg: float, mirror: bool) -> float:
        dists = []
        for k in range(100, 300, 5):
            pts = []
            for r in log.readings[k : k + 2]:
                angles = r.scan.angles + np.radians(bearing_offset_deg)
                angles = -angles if mirror else angles
                ok = np.isfinite(r.scan.ranges) & (r.scan.ranges < 8.0)
                local = np.column_stack(
                    (r.scan.ranges[ok] * np.cos(angles[ok]), r.scan.ranges[ok] * np.sin(angles[ok]))
                )
                pts.append(Pose2(*r.T_world_laser).transform_points(local))
            dists.append(np.median(cKDTree(pts[0]).query(pts[1])[0]))
        return float(np.median(dists))

    right = spread(0.0, False)
    assert right < 0.06  # measured 4.3 cm: 1° beams a few metres away are ~5 cm apart
    assert spread(0.0, True) > 5 * right  # measured 49 cm


RAW = DATASETS / "carmen-raw"


@pytest.mark.skipif(
    not RAW.is_dir(), reason="../shared/datasets/carmen-raw is not beside the project"
)
@pytest.mark.parametrize(
    ("name", "scans", "clock", "relations"),
    [
        ("aces", 7374, "ipc", 1279),
        ("fr079", 4934, "ipc", 1685),
        ("intel", 13631, "ipc-unordered", 2984),
    ],
)
def test_the_raw_logs_as_distributed_match_every_relation(name, scans, clock, relations):
    """The raw .clf.bz2 logs read as they are; every relation stamp is a scan's stamp (Intel
    too: its lines keep their order and their stamps, though its clock steps back), and in that
    order the robot never jumps (the logged odometry moves less than 0.4 m from scan to scan;
    Intel's lines sorted by stamp would jump by more 35 times, by up to 0.87 m)."""
    from slam.evaluation.relations import read_relations

    log = read_carmen(RAW / f"{name}.clf.bz2")
    assert len(log) == scans and log.clock == clock and not log.malformed
    stamps = log.stamps
    assert np.all(np.diff(stamps) > 0) or clock == "ipc-unordered"
    poses = np.array([r.T_world_robot for r in log.readings])
    assert np.hypot(*np.diff(poses[:, :2], axis=0).T).max() < 0.4
    rel = read_relations(DATASETS / "relations" / f"{name}.relations")
    wanted = np.unique(np.r_[rel.t1, rel.t2])
    assert len(rel) == relations
    assert np.all(np.isin(wanted, stamps))


def test_robotlaser1_lines_of_180_and_181_beams_are_both_placed(tmp_path):
    """CARMEN writes 180 beams of 1° over a 180° fov (the last beam dropped) as well as 181, its
    resolution rounded to 6 decimals; a log that mixes them is read whole, each line's beams at
    start + i · resolution."""
    lines = []
    for k, n in enumerate((180, 181, 180, 181)):
        text = robotlaser([2.0] * n, -np.pi / 2, np.radians(1.0), 81.9, (0, 0, 0), (0, 0, 0), k)
        fields = text.split()
        fields[3], fields[4] = "3.141593", "0.017453"  # fov pi, resolution as CARMEN prints it
        lines.append(" ".join(fields) + "\n")
    path = tmp_path / "mixed.log"
    path.write_text("".join(lines))
    log = read_carmen(path)
    assert len(log) == 4 and log.malformed == []
    assert [r.scan.angles.size for r in log.readings] == [180, 181, 180, 181]
    np.testing.assert_allclose(log.readings[1].scan.angles[-1], -np.pi / 2 + 180 * 0.017453)


@pytest.mark.parametrize("compress", ["bz2", "gzip", "xz", "plain"])
def test_a_log_cut_short_keeps_every_whole_line(tmp_path, compress):
    """A log cut short (a logger killed, a download stopped) is read up to where it ends: every
    whole line mapped, the torn last one refused, and where and why it ended said."""
    import bz2
    import lzma

    ranges = np.random.default_rng(0).uniform(1.0, 9.0, (400, 181)).round(3)  # incompressible
    text = "".join(flaser(ranges[k], (k, 0, 0), (k, 0, 0), float(k)) for k in range(400))
    data = text.encode()
    packed = {  # bzip2 in 100 kB blocks: the lines of the whole blocks before the cut are read
        "bz2": lambda b: bz2.compress(b, 1),
        "gzip": gzip.compress,
        "xz": lzma.compress,
    }.get(compress)
    blob = packed(data) if packed else data
    cut = blob[: int(0.6 * len(blob))]
    path = tmp_path / "cut.log"
    path.write_bytes(cut)
    log = read_carmen(path)
    assert 50 < len(log) < 400
    whole = [r.scan.stamp for r in log.readings]
    assert whole == [float(k) for k in range(len(log))]  # every scan before the cut, in order
    report = log.report()
    if compress == "plain":  # a torn last line: refused, and said to be cut short
        assert report["malformed_lines"] == 1
        assert report["ended_early"] == (
            f"after line {len(log)}: the last line is cut short (no end of line)"
        )
    else:
        assert report["ended_early"].startswith("after line")


def test_refusals_are_counted_by_reason(tmp_path):
    path = tmp_path / "bad.log"
    path.write_text(flaser([1.0] * 5) + "FLASER 1 1.0 0 0 0 0 0 0 0 h 0\n" * 3 + "FLASER x\n")
    counts = read_carmen(path).report()["refused_by_reason"]
    assert sum(counts.values()) == 4 and max(counts.values()) == 3


def test_a_thinned_log_keeps_every_nth_scan_and_every_other_line(tmp_path):
    """Seven scans (FLASER and ROBOTLASER1 mixed) with ODOM lines between them, thinned to
    every 3rd: scans 1, 4 and 7 are kept, in order with their own stamps, and every ODOM,
    PARAM and comment line stays."""
    lines = ["# c\n", "PARAM robot_frontlaser_offset 0.25 host 0\n"]
    for k in range(7):
        lines.append(f"ODOM {k} 0 0 0 0 0 {k + 0.5:.6f} host {k + 0.5:.6f}\n")
        if k % 2:
            lines.append(robotlaser([1.0] * 5, -1.5, 0.75, 30, (k, 0, 0), (k, 0, 0), float(k)))
        else:
            lines.append(flaser([1.0] * 5, (k, 0, 0), (k, 0, 0), float(k)))
    src, dst = tmp_path / "a.log", tmp_path / "thin.log"
    src.write_text("".join(lines))
    assert thin_log(src, dst, 3) == 3
    log = read_carmen(dst)
    assert [r.scan.stamp for r in log.readings] == [0.0, 3.0, 6.0]
    assert len(log.odometry) == 7 and log.params
    assert thin_log(src, dst, 1) == 7 and dst.read_text() == src.read_text()
    with pytest.raises(CarmenError):
        thin_log(src, dst, 0)


def test_lines_of_no_known_kind_and_dropped_scans_are_noted_but_other_messages_are_not(tmp_path):
    from types import SimpleNamespace

    from slam.io.report import read_notes

    wall = [2.0] * 181
    text = "".join(flaser(wall, t=0.1 * k) for k in range(5))
    text += "TRUEPOS 0 0 0 0 0 0 0.5 host 0.5\n"  # a CARMEN message lineslam does not read
    text += "\x07@x" + flaser(wall, t=0.6)  # a laser line glued to garbage
    path = tmp_path / "glued.clf"
    path.write_text(text)
    log = read_carmen(path)
    assert len(log.readings) == 5
    assert log.report()["ignored_lines"] == {"TRUEPOS": 1, "\x07@xFLASER": 1}
    notes = read_notes(log)
    assert notes == ["1 line of no known kind skipped (the first: '\\x07@xFLASER')"]
    # a reader's dropped scans (a bag's scans outside its odometry) are noted as such
    dropped = SimpleNamespace(
        report=lambda: {
            "scans": 3,
            "ended_early": None,
            "malformed_lines": 0,
            "ignored_lines": {"scan after the last odometry": 1490},
        }
    )
    assert read_notes(dropped) == ["1490 scans dropped: scan after the last odometry"]


def test_a_line_with_a_stamp_that_is_not_finite_is_refused_and_the_clock_kept(tmp_path):
    """One laser line stamped nan (or inf) among good ones is a malformed line; the others
    keep their ipc clock (they lost it to line order, one second a scan, before)."""
    lines = [flaser([1.0 + k] * 4, t=10.0 + 0.2 * k) for k in range(6)]
    lines[2] = lines[2].replace("10.400000 host", "nan host")
    lines[4] = lines[4].replace("host 10.800000", "host inf")
    path = tmp_path / "stamps.log"
    path.write_text("".join(lines) + "ODOM 0 0 0 0 0 0 inf h 1\n")
    log = read_carmen(path)
    assert log.clock == "ipc" and len(log) == 4
    np.testing.assert_allclose([r.scan.stamp for r in log.readings], [10.0, 10.2, 10.6, 11.0])
    reasons = dict(log.malformed)
    assert sorted(reasons) == [3, 5, 7]
    assert "a timestamp is not finite (ipc nan)" in reasons[3]
    assert "(logger inf)" in reasons[5] and "ODOM" in reasons[7]


def test_laser_lines_that_never_move_take_the_odom_lines_poses(tmp_path):
    """Laser lines whose six pose fields are all zero and ODOM lines that move: each scan's
    robot pose is the ODOM pose at its ipc stamp (interpolated, the heading across ±pi
    unwrapped) and the log says where its odometry came from; without moving ODOM lines the
    log has no odometry at all (its constant pose is no motion it measured)."""
    from slam.io.report import read_notes

    odom = [(10.0, 0.0, 0.0, 3.0), (11.0, 1.0, 0.5, -3.0), (12.0, 3.0, 1.5, -2.9)]
    lines = "".join(f"ODOM {x} {y} {th} 0 0 0 {t} h {t}\n" for t, x, y, th in odom)
    lines += "".join(flaser([1.0 + k] * 4, t=t) for k, t in enumerate((9.5, 10.5, 11.25, 12.5)))
    path = tmp_path / "zeros.log"
    path.write_text(lines)
    log = read_carmen(path)
    assert log.has_odometry and log.odometry_source == "ODOM lines"
    robot = np.array([r.T_world_robot for r in log.readings])
    np.testing.assert_allclose(robot[:, :2], [[0, 0], [0.5, 0.25], [1.5, 0.75], [3.0, 1.5]])
    # 3.0 to -3.0 rad is a turn of 2π - 6 through ±π: halfway is π
    turn = 2 * np.pi - 6.0
    expected = wrap_angle(np.array([3.0, 3.0 + turn / 2, 3.0 + turn + 0.025, -2.9]))
    np.testing.assert_allclose(np.cos(robot[:, 2]), np.cos(expected), atol=1e-12)
    np.testing.assert_allclose(np.sin(robot[:, 2]), np.sin(expected), atol=1e-12)
    assert any("interpolated from the log's 3 ODOM lines" in n for n in read_notes(log))
    still = tmp_path / "still.log"
    still.write_text("".join(flaser([1.0 + k] * 4, t=10.0 + k) for k in range(4)))
    log = read_carmen(still)
    assert not log.has_odometry and log.report()["odometry_source"] is None

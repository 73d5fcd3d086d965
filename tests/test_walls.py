"""The walls of the line map and the figures of its quality: known answers for the segments
an observation set covers, for the support of walls by returns, and for the map against true
walls."""

from __future__ import annotations

import math

import numpy as np
import pytest

from features import Pose2
from slam.core.walls import Walls, wall_segments
from slam.evaluation.map_quality import pieces, scan_returns, wall_support, walls_against_truth

ORIGIN = Pose2(0.0, 0.0, 0.0)


def seen_from(pose, a, b):
    """Sensor-frame end points of the world segment a-b seen from robot ``pose`` (no mount)."""
    T = Pose2(*pose).inverse()
    return T.transform_points(np.array([a, b], dtype=float))


def test_a_gap_no_scan_saw_splits_a_wall_and_overlaps_join():
    """The wall y = 2 (local form about (0, 2): alpha = pi/2, d = 0) seen as x in [0, 3] from
    one pose and [2.5, 4] from another (overlapping: one wall), and as [6, 8] (a 2 m gap: a
    second wall). The walls are exactly those spans."""
    walls = Walls()
    poses = np.array([[1.0, 0.0, 0.0], [3.0, 0.0, 0.3], [7.0, 0.5, -0.2]])
    spans = [((0.0, 2.0), (3.0, 2.0)), ((2.5, 2.0), (4.0, 2.0)), ((6.0, 2.0), (8.0, 2.0))]
    for k, (a, b) in enumerate(spans):
        walls.observe(0, k, seen_from(poses[k], a, b))
    lines, refs = np.array([[np.pi / 2, 0.0]]), np.array([[0.0, 2.0]])
    segs, owner, intervals = wall_segments(walls, lines, refs, poses, ORIGIN)
    assert owner.tolist() == [0, 0]
    # along (-sin, cos) of alpha = pi/2: t = -x, so the spans read reversed
    np.testing.assert_allclose(intervals, [[-8.0, -6.0], [-4.0, 0.0]], atol=1e-12)
    xs = np.sort(segs[:, :, 0], axis=1)
    np.testing.assert_allclose(xs, [[6.0, 8.0], [0.0, 4.0]], atol=1e-12)
    np.testing.assert_allclose(segs[:, :, 1], 2.0, atol=1e-12)


def test_walls_follow_the_poses_they_are_given():
    """The same observation carried with a pose moved 0.5 m along the wall moves its wall by
    0.5 m: the walls are re-projected with the poses as they stand (after a solve)."""
    walls = Walls()
    walls.observe(0, 0, seen_from([0.0, 0.0, 0.0], (1.0, 2.0), (2.0, 2.0)))
    lines, refs = np.array([[np.pi / 2, 0.0]]), np.array([[0.0, 2.0]])
    a, _, _ = wall_segments(walls, lines, refs, np.array([[0.0, 0.0, 0.0]]), ORIGIN)
    b, _, _ = wall_segments(walls, lines, refs, np.array([[0.5, 0.0, 0.0]]), ORIGIN)
    np.testing.assert_allclose(b[..., 0] - a[..., 0], 0.5, atol=1e-12)


def test_a_closer_gap_than_the_join_distance_is_one_wall():
    walls = Walls()
    walls.observe(0, 0, seen_from([0.0, 0.0, 0.0], (0.0, 2.0), (1.0, 2.0)))
    walls.observe(0, 0, seen_from([0.0, 0.0, 0.0], (1.2, 2.0), (2.0, 2.0)))  # 0.2 m apart
    lines, refs = np.array([[np.pi / 2, 0.0]]), np.array([[0.0, 2.0]])
    segs, _, _ = wall_segments(walls, lines, refs, np.zeros((1, 3)), ORIGIN, join=0.25)
    assert len(segs) == 1
    segs, _, _ = wall_segments(walls, lines, refs, np.zeros((1, 3)), ORIGIN, join=0.1)
    assert len(segs) == 2


def test_support_of_a_wall_half_backed_by_returns():
    """A 2 m wall with returns along its first metre (x = 0 to 0.98 every 2 cm, 3 cm off the
    wall): the pieces backed are those whose middle lies within 10 cm of a return, i.e. up to
    x = 0.98 + sqrt(0.1² - 0.03²) = 1.075, so the 5 cm pieces up to x = 1.1: 55 % backed and
    0.9 m unsupported."""
    wall = np.array([[[0.0, 0.0], [2.0, 0.0]]])
    returns = np.column_stack((np.arange(0.0, 1.0, 0.02), np.full(50, 0.03)))
    s = wall_support(wall, returns)
    assert s["drawn_m"] == pytest.approx(2.0)
    assert s["backed_fraction"] == pytest.approx(0.55, abs=1e-9)
    assert s["unsupported_m"] == pytest.approx(0.9, abs=1e-9)
    far = wall_support(wall, returns + [0.0, 0.2])  # 23 cm off: nothing backs it
    assert far["backed_fraction"] == 0.0
    assert wall_support(np.zeros((0, 2, 2)), returns)["backed_fraction"] is None


def test_the_map_against_the_true_walls_counts_missing_and_phantom_metres():
    """True: a 4 m wall. Drawn: its first 3 m (5 cm off it) and a 1.5 m wall across the room.
    Missing 1 m, phantom 1.5 m (to a piece)."""
    true = np.array([[[0.0, 0.0], [4.0, 0.0]]])
    drawn = np.array([[[0.0, 0.05], [3.0, 0.05]], [[1.0, 1.0], [1.0, 2.5]]])
    m = walls_against_truth(drawn, true)
    assert m["true_m"] == pytest.approx(4.0) and m["drawn_m"] == pytest.approx(4.5)
    assert m["missing_m"] == pytest.approx(1.0, abs=0.05 + 1e-9)
    assert m["phantom_m"] == pytest.approx(1.5, abs=0.05 + 1e-9)


def test_pieces_cover_each_segment_exactly():
    mids, lengths = pieces(np.array([[[0.0, 0.0], [0.12, 0.0]]]), step=0.05)
    assert len(mids) == 3 and lengths.sum() == pytest.approx(0.12)
    np.testing.assert_allclose(mids[:, 0], [0.02, 0.06, 0.10])


def test_scan_returns_go_through_the_mount():
    """A laser 0.2 m ahead of the robot, turned 90°, ranging 1 m straight ahead: the return is
    at (0.2, 1.0) for a robot at the origin facing +x; no-returns are left out."""
    mount = Pose2(0.2, 0.0, math.pi / 2)
    scans = [(0, np.array([0.0, 0.1]), np.array([1.0, np.nan]))]
    np.testing.assert_allclose(
        scan_returns(scans, np.zeros((1, 3)), mount), [[0.2, 1.0]], atol=1e-12
    )

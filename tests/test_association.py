"""Data association: the chi-square gate, the overlap and offset rules, NN and JCBB."""

from __future__ import annotations

import numpy as np

from features import Pose2
from features.extraction import LineFeature
from slam.association import NEW, SKIP, AssociationConfig, Extents, associate, endpoints_to_world
from slam.ekf import LineEKF
from slam.models import observe_line

MOUNT = Pose2(0.0, 0.0, 0.0)


SHARP = np.diag([1e-4, 4e-4])


def feature(pose, line_world, t0, t1, cov=SHARP):
    """A LineFeature for the world line seen from ``pose``, covering [t0, t1] along it."""
    z, _, _ = observe_line(pose, line_world, MOUNT)
    alpha_w, d_w = line_world
    n, u = (
        np.array([np.cos(alpha_w), np.sin(alpha_w)]),
        np.array([-np.sin(alpha_w), np.cos(alpha_w)]),
    )
    ends_world = np.array([d_w * n + t0 * u, d_w * n + t1 * u])
    ends_sensor = Pose2(*pose).inverse().transform_points(ends_world)
    return LineFeature(
        z[0], z[1], cov, None, cov, ends_sensor, np.arange(30), 30, 0.02, abs(t1 - t0), "naive"
    )


def map_with(lines_and_extents, pose):
    ekf = LineEKF(pose, np.diag([1e-4, 1e-4, 1e-6]), MOUNT)
    extents = Extents()
    for line, (t0, t1) in lines_and_extents:
        f = feature(pose, line, t0, t1)
        ekf.add_landmark([f.alpha, f.d], f.cov)
        extents.add((t0, t1))
    return ekf, extents


def run(ekf, extents, lines, method="nn"):
    ends = endpoints_to_world([ln.endpoints for ln in lines], ekf.x[:3], MOUNT)
    return associate(ekf, lines, ends, extents, AssociationConfig(method=method)).assignment


def test_overlap_rule_joins_across_a_doorway_and_separates_distant_walls():
    pose = np.array([0.0, 0.0, 0.0])
    wall = np.array([np.pi / 2, 1.0])  # y = 1, running along x (t = -x)
    ekf, extents = map_with([(wall, (-3.0, 0.0))], pose)
    across_door = feature(pose, wall, 1.0, 3.0)  # 1 m gap: the same wall beyond a door
    far_away = feature(pose, wall, 6.0, 8.0)  # 6 m further on: another wall on the same line
    for method in ("nn", "jcbb"):
        assignment = run(ekf, extents, [across_door, far_away], method)
        assert assignment[0] == 0
        assert assignment[1] == NEW


def test_a_parallel_wall_a_recess_behind_is_not_the_wall():
    pose = np.array([0.0, 0.0, 0.3])
    wall, recess = np.array([np.pi / 2, 1.0]), np.array([np.pi / 2, 1.3])
    ekf, extents = map_with([(wall, (-4.0, 4.0))], pose)
    # a short recess segment with a large (inflated) covariance passes the (alpha, d) gate ...
    line = feature(pose, recess, -0.5, 0.3, cov=np.diag([0.1, 0.15]) ** 2)
    ends = endpoints_to_world([line.endpoints], ekf.x[:3], MOUNT)
    loose = associate(ekf, [line], ends, extents, AssociationConfig(max_offset=1.0))
    assert loose.assignment[0] == 0
    # ... and the offset rule keeps it out
    assert run(ekf, extents, [line])[0] != 0


def test_ambiguous_lines_are_skipped_not_forced():
    pose = np.array([0.0, 0.0, 0.0])
    # two landmarks 4 cm apart (within each other's gate)
    ekf, extents = map_with(
        [(np.array([0.0, 3.0]), (-2, 2)), (np.array([0.0, 3.04]), (-2, 2))], pose
    )
    line = feature(pose, np.array([0.0, 3.02]), -1.0, 1.0, cov=np.diag([1e-3, 1e-3]))
    assert run(ekf, extents, [line], "nn")[0] == SKIP


def test_jcbb_rejects_a_set_that_is_only_individually_compatible():
    """The pose is uncertain by 0.2 m in x and y, with a 0.99 correlation. One line says the
    robot is 0.3 m further in +y, the other 0.3 m further in -x: each alone is a 1.5-sigma
    innovation, together they contradict the correlation. NN takes both, JCBB only one."""
    pose = np.array([0.0, 0.0, 0.0])
    walls = [np.array([np.pi / 2, 2.0]), np.array([0.0, 3.0])]
    # a map known beforehand: landmarks independent of the (uncertain) pose
    ekf = LineEKF(pose, np.eye(3), MOUNT)
    ekf.x = np.concatenate((pose, *walls))
    ekf.P = np.zeros((7, 7))
    ekf.P[:3, :3] = 0.04 * np.array([[1.0, 0.99, 0], [0.99, 1.0, 0], [0, 0, 1e-6]])
    ekf.P[3:, 3:] = 1e-6 * np.eye(4)
    extents = Extents()
    for _ in walls:
        extents.add((-3.0, 3.0))
    moved = [np.array([0.0, 0.3, 0.0]), np.array([-0.3, 0.0, 0.0])]
    lines = [feature(moved[k], walls[k], -2, 2, cov=np.diag([1e-5, 1e-4])) for k in range(2)]
    cfg = AssociationConfig(max_offset=1.0)  # the offset rule is not what is tested here
    ends = endpoints_to_world([ln.endpoints for ln in lines], ekf.x[:3], MOUNT)
    nn = associate(ekf, lines, ends, extents, AssociationConfig(method="nn", max_offset=1.0))
    jc = associate(ekf, lines, ends, extents, AssociationConfig(method="jcbb", max_offset=1.0))
    assert list(nn.assignment) == [0, 1]
    assert sum(a >= 0 for a in jc.assignment) == 1
    assert cfg.gate > 2.25  # each innovation alone (1.5 sigma) passes the gate


def test_association_scoring_counts_correct_made_and_possible():
    from slam.evaluation import score_association
    from slam.line_slam import StepRecord

    wall_ids = np.array([0] * 30 + [1] * 30 + [2] * 30)
    wall_line_ids = np.array([0, 1, 0])  # walls 0 and 2 lie on one infinite line

    def line(first, length=1.0):
        return LineFeature(
            0,
            1,
            SHARP,
            None,
            SHARP,
            np.zeros((2, 2)),
            np.arange(first, first + 30),
            30,
            0.02,
            length,
            "naive",
        )

    def record(lines, assignment, landmarks, created):
        return StepRecord(
            lines,
            np.array(assignment),
            np.array(landmarks),
            np.array(created, dtype=bool),
            np.zeros(3),
            np.eye(3),
            0.0,
            0,
        )

    labels = {}
    # step 1: wall 0 creates landmark 0, wall 1 creates landmark 1
    step1 = record([line(0), line(30)], [NEW, NEW], [0, 1], [True, True])
    assert step1.n_new == 2 and step1.n_matched == 0
    assert score_association(step1, wall_ids, wall_line_ids, labels, 0.6) == (0, 0, 0)
    assert labels == {0: 0, 1: 1}
    # step 2: wall 2 (same infinite line as wall 0) -> landmark 0: correct; wall 1 -> landmark 0:
    # wrong; a short line of wall 1, skipped: not possible (too short to be used)
    step2 = record(
        [line(60), line(30), line(30, 0.3)], [0, 0, SKIP], [0, 0, -1], [False, False, False]
    )
    assert step2.n_new == 0 and step2.n_matched == 2
    got = score_association(step2, wall_ids, wall_line_ids, labels, 0.6)
    assert got == (1, 2, 2)
    assert labels == {0: 0, 1: 1}  # matching creates no label

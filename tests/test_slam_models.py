"""Motion and measurement models: Jacobians against central differences, round trips."""

from __future__ import annotations

import numpy as np
import pytest

from features import Pose2, wrap_angle
from slam.models import line_residual, line_to_world, motion, observe_line, observe_lines

MOUNT = Pose2(0.2, -0.05, 0.1)


def numerical_jacobian(f, x, angle_index, h=1e-6):
    """Central differences of f at x; output ``angle_index`` is an angle and is wrapped."""
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = h
        diff = np.asarray(f(x + dx), dtype=float) - np.asarray(f(x - dx), dtype=float)
        diff[angle_index] = wrap_angle(diff[angle_index])
        cols.append(diff / (2 * h))
    return np.column_stack(cols)


CASES = [
    (np.array([1.0, 2.0, 0.3]), np.array([0.4, 5.0])),  # d_s > 0 directly
    (np.array([4.0, 6.0, -2.0]), np.array([0.4, 1.0])),  # the robot beyond the line: flip
    (np.array([-3.0, 0.5, 2.9]), np.array([-3.1, 2.0])),  # alpha near -pi
]


@pytest.mark.parametrize(("pose", "line"), CASES)
def test_observation_jacobians_match_central_differences(pose, line):
    z, H_pose, H_line = observe_line(pose, line, MOUNT)
    # central differences with h = 1e-6 are exact to ~1e-9 for these smooth functions
    np.testing.assert_allclose(
        H_pose, numerical_jacobian(lambda p: observe_line(p, line, MOUNT)[0], pose, 0), atol=1e-6
    )
    np.testing.assert_allclose(
        H_line, numerical_jacobian(lambda m: observe_line(pose, m, MOUNT)[0], line, 0), atol=1e-6
    )
    assert z[1] >= 0 and -np.pi < z[0] <= np.pi


@pytest.mark.parametrize(("pose", "line"), CASES)
def test_inverse_model_jacobians_and_round_trip(pose, line):
    z, _, _ = observe_line(pose, line, MOUNT)
    back, G_pose, G_z = line_to_world(pose, z, MOUNT)
    assert abs(wrap_angle(back[0] - line[0])) < 1e-12 and back[1] == pytest.approx(line[1])
    np.testing.assert_allclose(
        G_pose, numerical_jacobian(lambda p: line_to_world(p, z, MOUNT)[0], pose, 0), atol=1e-6
    )
    np.testing.assert_allclose(
        G_z, numerical_jacobian(lambda q: line_to_world(pose, q, MOUNT)[0], z, 0), atol=1e-6
    )


def test_motion_jacobians():
    pose, delta = np.array([1.0, -2.0, 2.5]), np.array([0.3, 0.05, 0.2])
    _, F_pose, F_delta = motion(pose, delta)
    np.testing.assert_allclose(
        F_pose, numerical_jacobian(lambda p: motion(p, delta)[0], pose, 2), atol=1e-6
    )
    np.testing.assert_allclose(
        F_delta, numerical_jacobian(lambda u: motion(pose, u)[0], delta, 2), atol=1e-6
    )
    np.testing.assert_allclose(
        motion(pose, delta)[0], Pose2(*pose).compose(Pose2(*delta)).as_array(), atol=1e-12
    )


def test_vectorised_observation_equals_the_scalar_one():
    pose = np.array([0.5, -1.0, 0.7])
    lines = np.array([line for _, line in CASES] + [[2.0, 0.3], [-0.2, 8.0]])
    z, H_pose, H_line = observe_lines(pose, lines, MOUNT)
    for k, line in enumerate(lines):
        zk, hp, hl = observe_line(pose, line, MOUNT)
        np.testing.assert_allclose(z[k], zk, atol=1e-12)
        np.testing.assert_allclose(H_pose[k], hp, atol=1e-12)
        np.testing.assert_allclose(H_line[k], hl, atol=1e-12)


def test_residual_wraps_the_angle():
    np.testing.assert_allclose(line_residual([3.1, 2.0], [-3.1, 1.5]), [6.2 - 2 * np.pi, 0.5])

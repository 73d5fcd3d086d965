"""Motion and measurement models: Jacobians against central differences, round trips."""

from __future__ import annotations

import numpy as np
import pytest

from features import FeatureError, Pose2, wrap_angle
from slam.core.models import (
    composed_with_covariance,
    line_residual,
    line_to_world,
    motion,
    observe_line,
    observe_lines,
    sensor_pose,
)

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


def test_the_graphs_error_faces_its_measurement_through_d_zero():
    """The sensor 2 cm beyond a wall's plane, its measurement (taken 3 cm before it) at
    d = 3 cm: the prediction, reported as (alpha + pi, 2 cm), is compared by the graph's error
    in the form that faces the measurement, (alpha, -2 cm); the error runs smoothly through
    d = 0 and its Jacobians are the central differences of that error. The EKF and the gate
    read the reported form: across the plane the pairing misses by pi and is refused."""
    from slam.backends.ekf import LineEKF
    from slam.backends.graph_factors import line_scan_error
    from slam.core.kernels import compatibility

    wall = np.array([np.pi / 2, 1.0])  # the plane y = 1, seen ahead (MOUNT's lever arm)
    z = np.array([[-0.1, 0.03]])  # measured: sensor heading 0.1 off the wall's normal

    def pose_at(d_s):  # robot pose whose sensor is d_s before the plane (negative: beyond)
        p = np.array([0.0, 0.0, np.pi / 2 - MOUNT.theta + 0.1])  # alpha_s = -0.1
        (_, ys, _), _ = sensor_pose(p, MOUNT)
        p[1] += 1.0 - d_s - ys
        return p

    beyond = pose_at(-0.02)
    reported, _, _ = observe_line(beyond, wall, MOUNT)
    assert reported[1] == pytest.approx(0.02) and abs(wrap_angle(reported[0] - z[0, 0])) > 3
    err, J_pose, J_line = line_scan_error(beyond, wall[None], z, MOUNT)
    np.testing.assert_allclose(err, [0.0, -0.05], atol=1e-12)  # h - z: -2 cm - 3 cm
    for shift in (-0.001, 0.0, 0.001):  # across d = 0: continuous
        e, _, _ = line_scan_error(pose_at(shift), wall[None], z, MOUNT)
        assert e[1] == pytest.approx(shift - 0.03, abs=1e-12) and abs(e[0]) < 1e-12

    def error_at_pose(p):
        return line_scan_error(p, wall[None], z, MOUNT)[0]

    from slam.backends.graph_factors import body_jacobian

    # the graph's pose Jacobian is on the body tangent: back to (x, y, theta) to compare
    J_xyt = J_pose @ np.linalg.inv(body_jacobian(beyond[2]))
    np.testing.assert_allclose(J_xyt, numerical_jacobian(error_at_pose, beyond, 0), atol=1e-6)
    np.testing.assert_allclose(
        J_line[0],
        numerical_jacobian(lambda w: line_scan_error(beyond, w[None], z, MOUNT)[0], wall, 0),
        atol=1e-6,
    )
    # the EKF's innovation and the gate: the reported form, an angle of pi off
    ekf = LineEKF(beyond, np.diag([1e-4, 1e-4, 1e-6]), MOUNT)
    ekf.add_landmark(observe_line(beyond, wall, MOUNT)[0], np.diag([1e-6, 1e-6]))
    R = np.diag([1e-4, 1e-4])
    nu, S = ekf.innovation([(0, z[0], R)])
    assert abs(nu[0]) == pytest.approx(np.pi, abs=1e-9) and nu[1] == pytest.approx(0.01)
    _, raw = compatibility(
        beyond,
        ekf.P,
        z,
        R[None],
        np.zeros((1, 2, 2)),
        ekf.landmarks(),
        np.array([-1e9]),
        np.array([1e9]),
        np.array([MOUNT.x, MOUNT.y, MOUNT.theta]),
        1e9,
        1e9,
        3.0,
        ekf.offset,
        ekf.refs,
    )
    assert raw[0, 0] == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-9)
    assert raw[0, 0] > 1e4  # far beyond any gate
    with pytest.raises(FeatureError, match="2 landmarks need as many measured lines, not 1"):
        line_scan_error(beyond, np.vstack((wall, wall)), z, MOUNT)


def test_an_increment_composed_with_its_covariance():
    """Known answers: a forward step of a robot facing +y turns the step's covariance by 90°
    (x and y variances swap); the heading's variance of the pose, carried one metre forward,
    becomes lateral variance correlated with the heading."""
    pose, cov = composed_with_covariance(
        [0.0, 0.0, np.pi / 2], np.zeros((3, 3)), [1.0, 0.0, 0.0], np.diag([1.0, 4.0, 9.0])
    )
    np.testing.assert_allclose(pose, [0.0, 1.0, np.pi / 2], atol=1e-15)
    np.testing.assert_allclose(cov, np.diag([4.0, 1.0, 9.0]), atol=1e-15)
    _, cov = composed_with_covariance(
        [0.0, 0.0, 0.0], np.diag([0.0, 0.0, 0.01]), [1.0, 0.0, 0.0], np.zeros((3, 3))
    )
    np.testing.assert_allclose(cov, [[0, 0, 0], [0, 0.01, 0.01], [0, 0.01, 0.01]], atol=1e-15)

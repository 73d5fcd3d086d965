"""Motion and measurement models of line-landmark SLAM, with their Jacobians.

State: the robot pose ``(x, y, theta)`` in the world and one ``(alpha, d)`` per line landmark in
the world frame (eq. 1 form, d >= 0). The laser sits at ``T_robot_laser`` on the robot, so the
sensor pose is ``T_world_laser = T_world_robot * T_robot_laser``.

Measurement model (world line -> sensor line)::

    alpha_s = alpha_w - theta_s,   d_s = d_w - (x_s cos alpha_w + y_s sin alpha_w)

and where ``d_s < 0`` the same line is reported as ``(alpha_s + pi, -d_s)``: the d-row of the
Jacobians changes sign. Its inverse initialises landmarks.
"""

from __future__ import annotations

import math

import numpy as np

from features import FeatureError, Pose2, wrap_angle
from sensors.odometry import Odometry


def sensor_pose(pose, T_robot_laser: Pose2) -> tuple[np.ndarray, np.ndarray]:
    """``(x_s, y_s, theta_s)`` of the laser for robot pose ``(x, y, theta)``, and the
    derivatives ``d(x_s, y_s)/d theta``."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    lx, ly = T_robot_laser.x, T_robot_laser.y
    xs = np.array([x + c * lx - s * ly, y + s * lx + c * ly, th + T_robot_laser.theta])
    dxy_dth = np.array([-s * lx - c * ly, c * lx - s * ly])
    return xs, dxy_dth


def mount_array(T_robot_laser: Pose2) -> np.ndarray:
    """The mounting pose as the compiled kernels take it: ``[x, y, theta]``."""
    return np.array([T_robot_laser.x, T_robot_laser.y, T_robot_laser.theta])


def observe_lines(pose, lines_world, T_robot_laser: Pose2):
    """Predicted sensor-frame lines of (m, 2) world landmarks: z (m, 2) with alpha wrapped to
    (-pi, pi] and d_s >= 0, H_pose (m, 2, 3), H_line (m, 2, 2) (compiled:
    :func:`slam.core.kernels.observe`)."""
    from slam.core import kernels as _kernels

    lines_world = np.ascontiguousarray(lines_world, dtype=float).reshape(-1, 2)
    pose = np.ascontiguousarray(pose, dtype=float)
    return _kernels.observe_many(pose, lines_world, mount_array(T_robot_laser))


def observe_facing(pose, lines_world, T_robot_laser: Pose2, z):
    """:func:`observe_lines`, each prediction in the normal form that faces its measured line
    ``z`` (m, 2) (:func:`slam.core.kernels.other_form_faces`): where the other form's angle is
    nearer the measurement's, the angle plus pi (wrapped) and d and its Jacobians' d-rows
    negated."""
    from slam.core import kernels as _kernels

    lines_world = np.ascontiguousarray(lines_world, dtype=float).reshape(-1, 2)
    pose = np.ascontiguousarray(pose, dtype=float)
    z = np.ascontiguousarray(z, dtype=float).reshape(-1, 2)
    if z.shape != lines_world.shape:
        n, k = len(lines_world), len(z)
        raise FeatureError(f"{n} landmarks need as many measured lines, not {k}")
    return _kernels.observe_facing(pose, lines_world, mount_array(T_robot_laser), z)


def observe_line(pose, line_world, T_robot_laser: Pose2):
    """Predicted sensor-frame line of one world landmark: ``(z, H_pose (2, 3), H_line (2, 2))``."""
    z, H_pose, H_line = observe_lines(pose, line_world, T_robot_laser)
    return z[0], H_pose[0], H_line[0]


def line_to_world(pose, z, T_robot_laser: Pose2):
    """Inverse model: a sensor-frame line ``z = (alpha_s, d_s)`` seen from ``pose`` as a world
    landmark. Returns ``(line_world, G_pose (2, 3), G_z (2, 2))`` with d_w >= 0."""
    alpha_s, d_s = z
    (xs, ys, ths), dxy = sensor_pose(pose, T_robot_laser)
    alpha_w = alpha_s + ths
    ca, sa = math.cos(alpha_w), math.sin(alpha_w)
    d_w = d_s + xs * ca + ys * sa
    lever = -xs * sa + ys * ca  # d(x_s cos a + y_s sin a)/d a
    G_pose = np.array([[0.0, 0.0, 1.0], [ca, sa, dxy[0] * ca + dxy[1] * sa + lever]])
    G_z = np.array([[1.0, 0.0], [lever, 1.0]])
    if d_w < 0.0:
        alpha_w += math.pi
        d_w = -d_w
        G_pose[1] *= -1.0
        G_z[1] *= -1.0
    return np.array([wrap_angle(alpha_w), d_w]), G_pose, G_z


def line_residual(z, z_hat) -> np.ndarray:
    """Innovation ``z - z_hat`` with the angle wrapped (works on (2,) or (m, 2))."""
    r = np.asarray(z, dtype=float) - np.asarray(z_hat, dtype=float)
    r[..., 0] = wrap_angle(r[..., 0])
    return r


def motion(pose, delta):
    """Compose an odometry increment: returns ``(pose', F_pose (3, 3), F_delta (3, 3))``."""
    x, y, th = pose
    dx, dy, dth = delta
    c, s = math.cos(th), math.sin(th)
    new = np.array([x + c * dx - s * dy, y + s * dx + c * dy, wrap_angle(th + dth)])
    F_pose = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0.0, 0.0, 1.0]])
    F_delta = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return new, F_pose, F_delta


def composed_with_covariance(pose, cov, delta, delta_cov) -> tuple[np.ndarray, np.ndarray]:
    """``pose ⊕ delta`` (:func:`motion`) and its first-order covariance
    ``F_pose cov F_poseᵀ + F_delta delta_cov F_deltaᵀ``."""
    new, F_pose, F_delta = motion(pose, delta)
    return new, F_pose @ cov @ F_pose.T + F_delta @ delta_cov @ F_delta.T


def dead_reckoning(pose0: np.ndarray, odometry: list[Odometry]) -> np.ndarray:
    """(K + 1, 3) odometry integrated from the start pose."""
    poses = [np.asarray(pose0, dtype=float)]
    for o in odometry:
        poses.append(motion(poses[-1], o.delta)[0])
    return np.array(poses)

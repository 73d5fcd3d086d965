"""Motion and measurement models of line-landmark SLAM, with their Jacobians.

State: the robot pose ``(x, y, theta)`` in the world and one ``(alpha, d)`` per line landmark, each
in its *local form* about a fixed reference point ``p`` (a point of the wall where it was first
seen): the line ``n . (x - p) = d`` with ``n = (cos alpha, sin alpha)``, any sign of d. The local
form is the world form (eq. 1) in the world moved by ``-p``, so its Jacobians hold only positions
relative to the wall: a line is as well conditioned 4 km from the world origin as at it, and its
alpha and d are nearly uncorrelated (the reference point lies on the wall). :func:`new_landmark`
makes one, :func:`lines_to_world` gives the world forms; the world form has d >= 0. The laser sits
at ``T_robot_laser`` on the robot, so the sensor pose is ``T_world_laser = T_world_robot *
T_robot_laser``.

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


def _refs(refs, n: int) -> np.ndarray:
    if refs is None:
        return np.zeros((n, 2))
    refs = np.ascontiguousarray(refs, dtype=float).reshape(-1, 2)
    if refs.shape[0] != n:
        raise FeatureError(f"{n} landmarks need as many reference points, not {refs.shape[0]}")
    return refs


def observe_lines(pose, lines_world, T_robot_laser: Pose2, refs=None):
    """Predicted sensor-frame lines of (m, 2) landmarks in their local form about ``refs`` (m,
    2; None: the world origin, the world form): z (m, 2) with alpha wrapped to (-pi, pi] and
    d_s >= 0, H_pose (m, 2, 3), H_line (m, 2, 2) (compiled: :func:`slam.core.kernels.observe`)."""
    from slam.core import kernels as _kernels

    lines_world = np.ascontiguousarray(lines_world, dtype=float).reshape(-1, 2)
    pose = np.ascontiguousarray(pose, dtype=float)
    refs = _refs(refs, lines_world.shape[0])
    return _kernels.observe_many(pose, lines_world, mount_array(T_robot_laser), refs)


def observe_facing(pose, lines_world, T_robot_laser: Pose2, z, refs=None):
    """:func:`observe_lines`, each prediction in the normal form that faces its measured line
    ``z`` (m, 2) (:func:`slam.core.kernels.other_form_faces`): where the other form's angle is
    nearer the measurement's, the angle plus pi (wrapped) and d and its Jacobians' d-rows
    negated; ``refs`` as there."""
    from slam.core import kernels as _kernels

    lines_world = np.ascontiguousarray(lines_world, dtype=float).reshape(-1, 2)
    pose = np.ascontiguousarray(pose, dtype=float)
    z = np.ascontiguousarray(z, dtype=float).reshape(-1, 2)
    if z.shape != lines_world.shape:
        n, k = len(lines_world), len(z)
        raise FeatureError(f"{n} landmarks need as many measured lines, not {k}")
    refs = _refs(refs, lines_world.shape[0])
    return _kernels.observe_facing(pose, lines_world, mount_array(T_robot_laser), z, refs)


def observe_line(pose, line_world, T_robot_laser: Pose2, ref=None):
    """Predicted sensor-frame line of one landmark (its world form, or its local form about
    ``ref``): ``(z, H_pose (2, 3), H_line (2, 2))``."""
    z, H_pose, H_line = observe_lines(pose, line_world, T_robot_laser, ref)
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


def line_as_seen_by(line_a, ref_a, line_b, ref_b) -> tuple[np.ndarray, np.ndarray]:
    """Line b (local form about ``ref_b``) in the local form about ``ref_a`` and in the normal
    form of line a (the one whose angle is the nearer to a's), and the Jacobian (2, 2) of that
    w.r.t. line b: so that two landmarks of one wall compare as ``line_a - result``."""
    alpha, d = float(line_b[0]), float(line_b[1])
    ca, sa = math.cos(alpha), math.sin(alpha)
    dx, dy = float(ref_b[0]) - float(ref_a[0]), float(ref_b[1]) - float(ref_a[1])
    carried = np.array([alpha, d + ca * dx + sa * dy])
    J = np.array([[1.0, 0.0], [-sa * dx + ca * dy, 1.0]])
    if abs(wrap_angle(float(line_a[0]) - alpha)) > 0.5 * math.pi:  # the other normal form
        carried = np.array([wrap_angle(alpha + math.pi), -carried[1]])
        J[1] = -J[1]
    return carried, J


def new_landmark(pose, z, T_robot_laser: Pose2, point=None, ref=None):
    """A landmark seen as sensor line ``z = (alpha_s, d_s)`` from ``pose``, in its local form:
    ``(line (2,), ref (2,), G_pose (2, 3), G_z (2, 2))``. Its normal is the sensor's (pointing
    from the sensor to the wall, whatever the world origin); its reference point ``ref`` when
    given, else the sensor-frame ``point`` of the segment (its middle; default the line's point
    nearest the sensor) carried into the world and onto the line, where ``d`` starts at 0. The
    Jacobians are those of the local line w.r.t. the robot pose and ``z``; every position in
    them is relative to the reference point."""
    alpha_s, d_s = float(z[0]), float(z[1])
    (xs, ys, ths), dxy = sensor_pose(pose, T_robot_laser)
    alpha = alpha_s + ths
    ca, sa = math.cos(alpha), math.sin(alpha)
    if ref is None:
        if point is None:
            point = (d_s * math.cos(alpha_s), d_s * math.sin(alpha_s))
        c, s_ = math.cos(ths), math.sin(ths)
        px, py = float(point[0]), float(point[1])
        ox, oy = c * px - s_ * py, s_ * px + c * py  # the point relative to the sensor
        off = ox * ca + oy * sa - d_s  # its distance from the line
        ref = np.array([xs + ox - off * ca, ys + oy - off * sa])
    ref = np.asarray(ref, dtype=float).reshape(2)
    rx, ry = xs - ref[0], ys - ref[1]  # the sensor relative to the reference point
    d = d_s + rx * ca + ry * sa
    lever = -rx * sa + ry * ca  # d(n . (s - ref))/d alpha
    G_pose = np.array([[0.0, 0.0, 1.0], [ca, sa, dxy[0] * ca + dxy[1] * sa + lever]])
    G_z = np.array([[1.0, 0.0], [lever, 1.0]])
    return np.array([wrap_angle(alpha), d]), ref, G_pose, G_z


def lines_to_world(lines_local, refs, covs=None):
    """(L, 2) world lines (d >= 0, alpha wrapped) of lines in their local form about ``refs``
    (L, 2); with ``covs`` (L, 2, 2) local covariances, also their (L, 2, 2) world ones (first
    order: ``d_w = d_l + n . ref``)."""
    lines_local = np.asarray(lines_local, dtype=float).reshape(-1, 2)
    refs = np.asarray(refs, dtype=float).reshape(-1, 2)
    alpha = lines_local[:, 0]
    ca, sa = np.cos(alpha), np.sin(alpha)
    d_w = lines_local[:, 1] + ca * refs[:, 0] + sa * refs[:, 1]
    sign = np.where(d_w < 0.0, -1.0, 1.0)
    world = np.column_stack((wrap_angle(alpha + np.where(sign < 0, np.pi, 0.0)), sign * d_w))
    if covs is None:
        return world
    T = np.zeros((len(alpha), 2, 2))
    T[:, 0, 0] = 1.0
    T[:, 1, 0] = sign * (-sa * refs[:, 0] + ca * refs[:, 1])
    T[:, 1, 1] = sign
    covs = np.asarray(covs, dtype=float).reshape(-1, 2, 2)
    return world, T @ covs @ np.swapaxes(T, 1, 2)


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

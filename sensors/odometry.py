"""Differential-drive odometry: noise growing with motion (alpha_1..alpha_4) and wheel errors.

An increment between two poses is decomposed into a rotation, a translation and a rotation
(``rot1, trans, rot2``; Thrun, Burgard & Fox, *Probabilistic Robotics*, sec. 5.4). The measured
increment has

- **systematic** errors from wrong wheel radii (left and right, relative errors ``e_l, e_r``)
  and a wrong wheel base (the assumed base ``wheel_base`` is ``1 + e_b`` times the true one):
  each of the three motions is driven by the two wheels on the true base, each wheel's travel
  is misread by its radius error, and the odometry turns the misread travels back into an arc
  with the assumed base. Driving straight with unequal wheels so turns *and* drifts sideways;
- **random** errors, zero-mean Gaussian with variances
  ``alpha1 rot^2 + alpha2 trans^2`` for each rotation and
  ``alpha3 trans^2 + alpha4 (rot1^2 + rot2^2)`` for the translation (the increment covariance
  gets a 1e-12 floor so that a standing robot's is still regular).

Increments are ``(dx, dy, dtheta)`` of ``T_prev_next`` in the robot frame of the earlier pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from features import FeatureError, Pose2, wrap_angle
from features.polar_fit import as_real


@dataclass(frozen=True, slots=True)
class Odometry:
    """One odometry increment: ``delta`` = (dx, dy, dtheta) of ``T_prev_next`` in the earlier
    robot frame (m, m, rad), its covariance ``cov`` (3, 3) from the noise model, at ``stamp``."""

    stamp: float
    delta: np.ndarray
    cov: np.ndarray


def delta_to_rtr(delta) -> tuple[float, float, float]:
    """(dx, dy, dtheta) -> (rot1, trans, rot2); a pure rotation has rot1 = 0.

    A motion whose direction points backwards (|rot1| > 90°) is a backward translation
    (``trans < 0``) after a turn of less than 90°: a robot turning on the spot while it slips
    a centimetre back is not "turn 150°, creep forward, turn back 120°", which would make the
    rotation noise (proportional to rot1² and rot2²) many times too large and discontinuous in
    the increment.
    """
    dx, dy, dth = (float(v) for v in delta)
    trans = math.hypot(dx, dy)
    rot1 = math.atan2(dy, dx) if trans > 1e-9 else 0.0
    if abs(rot1) > 0.5 * math.pi:
        rot1, trans = float(wrap_angle(rot1 - math.pi)), -trans
    return rot1, trans, float(wrap_angle(dth - rot1))


def rtr_to_delta(rot1: float, trans: float, rot2: float) -> np.ndarray:
    return np.array([trans * math.cos(rot1), trans * math.sin(rot1), wrap_angle(rot1 + rot2)])


@dataclass(frozen=True, slots=True)
class OdometryModel:
    """Odometry noise (alpha_1..alpha_4, dimensionless variance ratios) and wheel errors.

    Defaults: a few percent of motion, typical of a small indoor robot.
    """

    alpha1: float = 0.002  # rotation variance per rotation^2
    alpha2: float = 0.0005  # rotation variance (rad^2) per translation^2 (m^2)
    alpha3: float = 0.002  # translation variance per translation^2
    alpha4: float = 0.0001  # translation variance (m^2) per rotation^2 (rad^2)
    wheel_radius_error_left: float = 0.0
    wheel_radius_error_right: float = 0.0
    wheel_base_error: float = 0.0
    wheel_base: float = 0.5  # nominal wheel base, m

    def __post_init__(self) -> None:
        for name in ("alpha1", "alpha2", "alpha3", "alpha4"):
            if not as_real(getattr(self, name), name) >= 0.0:
                raise FeatureError(f"OdometryModel.{name} must be non-negative")
        if not as_real(self.wheel_base, "wheel_base") > 0.0:
            raise FeatureError("OdometryModel.wheel_base must be positive")
        if not as_real(self.wheel_base_error, "wheel_base_error") > -1.0:
            raise FeatureError("OdometryModel.wheel_base_error must be > -1")

    def describe(self) -> dict:
        """The model's parameters by name (for summaries)."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    def rtr_variances(self, rot1: float, trans: float, rot2: float) -> np.ndarray:
        """Variances of the noise on (rot1, trans, rot2)."""
        return np.array(
            [
                self.alpha1 * rot1**2 + self.alpha2 * trans**2,
                self.alpha3 * trans**2 + self.alpha4 * (rot1**2 + rot2**2),
                self.alpha1 * rot2**2 + self.alpha2 * trans**2,
            ]
        )

    def _misread_arc(self, left: float, right: float) -> np.ndarray:
        """Wheel travels (true) -> the increment the encoders report (an arc, robot frame)."""
        left *= 1.0 + self.wheel_radius_error_left
        right *= 1.0 + self.wheel_radius_error_right
        dth = (right - left) / self.wheel_base
        s = 0.5 * (right + left)
        chord = s if abs(dth) < 1e-12 else s * math.sin(0.5 * dth) / (0.5 * dth)
        return np.array([chord * math.cos(0.5 * dth), chord * math.sin(0.5 * dth), dth])

    def systematic(self, rot1: float, trans: float, rot2: float) -> np.ndarray:
        """The increment (dx, dy, dtheta) that wheel encoders with wrong radii and base report
        for the true motion rot1, trans, rot2."""
        if (self.wheel_radius_error_left, self.wheel_radius_error_right, self.wheel_base_error) == (
            0.0,
            0.0,
            0.0,
        ):
            return rtr_to_delta(rot1, trans, rot2)
        true_base = self.wheel_base / (1.0 + self.wheel_base_error)
        pose = Pose2(0.0, 0.0, 0.0)
        for left, right in (
            (-0.5 * true_base * rot1, 0.5 * true_base * rot1),
            (trans, trans),
            (-0.5 * true_base * rot2, 0.5 * true_base * rot2),
        ):
            pose = pose.compose(Pose2(*self._misread_arc(left, right)))
        return pose.as_array()

    def increment_covariance(self, delta) -> np.ndarray:
        """Covariance (3, 3) of a measured increment (dx, dy, dtheta): the (rot1, trans, rot2)
        variances pushed through the Jacobian of :func:`rtr_to_delta`."""
        rot1, trans, rot2 = delta_to_rtr(delta)
        J = np.array(
            [
                [-trans * math.sin(rot1), math.cos(rot1), 0.0],
                [trans * math.cos(rot1), math.sin(rot1), 0.0],
                [1.0, 0.0, 1.0],
            ]
        )
        # the floor keeps a standing robot's covariance regular (J loses rank at trans = 0)
        return J @ np.diag(self.rtr_variances(rot1, trans, rot2)) @ J.T + 1e-12 * np.eye(3)

    def sample(self, true_delta, rng: np.random.Generator) -> np.ndarray:
        """A measured increment for the true one: systematic errors, then random noise."""
        rot1, trans, rot2 = delta_to_rtr(self.systematic(*delta_to_rtr(true_delta)))
        noise = rng.normal(0.0, np.sqrt(self.rtr_variances(rot1, trans, rot2)))
        return rtr_to_delta(rot1 + noise[0], trans + noise[1], rot2 + noise[2])


def relative_pose(T_world_a: Pose2, T_world_b: Pose2) -> np.ndarray:
    """(dx, dy, dtheta) of ``T_a_b`` = inverse(T_world_a) * T_world_b."""
    return T_world_a.inverse().compose(T_world_b).as_array()


def simulate_odometry(
    poses_world: list[Pose2], stamps, model: OdometryModel, rng: np.random.Generator
) -> list[Odometry]:
    """Noisy odometry between consecutive true poses, with each increment's model covariance."""
    if len(poses_world) != len(stamps):
        raise FeatureError("simulate_odometry needs one stamp per pose")
    out = []
    for k in range(1, len(poses_world)):
        measured = model.sample(relative_pose(poses_world[k - 1], poses_world[k]), rng)
        out.append(Odometry(float(stamps[k]), measured, model.increment_covariance(measured)))
    return out

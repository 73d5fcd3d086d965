"""The gtsam factors of the line graph and the conversions around them: the stacked line
factor of one scan (:func:`scan_factor`), the Gauss-Markov transition of a landmark's
correlated bias (:func:`markov_factor`), the factor that holds two landmarks equal
(:func:`same_line_factor`), body- and world-frame pose covariances and errors. Each factor is a
small typed error function that fills its Jacobians only when asked; the Jacobians are checked
against numerical derivatives in the tests."""

from __future__ import annotations

import numpy as np

from features import Pose2, wrap_angle
from slam.backends.options import ROBUST_KERNELS
from slam.core.estimator import EstimatorError
from slam.core.models import line_as_seen_by, observe_facing
from slam.core.statistics import nees


class GraphError(EstimatorError):
    """The factor graph cannot be solved as posed (e.g. an unconstrained variable)."""


def body_jacobian(theta: float) -> np.ndarray:
    """d(x, y, theta) / d(body tangent) for ``pose.retract(xi)``: [[R, 0], [0, 1]]."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def line_scan_error(pose_xyt, lines_world, z, T_robot_laser: Pose2, refs=None):
    """Stacked error ``h(pose, line_j) - z_j`` (alpha wrapped) of k observations, with the
    Jacobians (2k, 3) w.r.t. the pose's body tangent and (k, 2, 2) w.r.t. each line; each
    prediction in the normal form that faces its measurement
    (:func:`slam.core.kernels.other_form_faces`), so that an iterate whose sensor crosses a wall's
    plane does not meet an error of pi."""
    z = np.ascontiguousarray(z, dtype=float).reshape(-1, 2)
    z_hat, H_pose, H_line = observe_facing(pose_xyt, lines_world, T_robot_laser, z, refs)
    err = z_hat - z
    err[:, 0] = wrap_angle(err[:, 0])
    J_body = H_pose @ body_jacobian(pose_xyt[2])  # (k, 2, 3)
    return err.ravel(), J_body.reshape(-1, 3), H_line


def scan_factor(
    pose_key,
    landmark_keys,
    slots,
    z,
    covs,
    T_robot_laser: Pose2,
    robust="none",
    bias_key=None,
    sensitivities=None,
    correlated_keys=None,
    roots=None,
    refs=None,
):
    """One CustomFactor over ``[pose_key, *landmark_keys(, bias_key)(, *correlated_keys)]``:
    observation i sees landmark ``landmark_keys[slots[i]]`` as ``z[i]`` with covariance
    ``covs[i]``; ``robust`` wraps the Gaussian in a Huber (k = 1.345) or Cauchy (k = 2.3849)
    kernel on the whitened error. With ``bias_key`` the scanner-parameter variable adds
    ``sensitivities[i] @ b`` to observation i's prediction (the bias-state policy); with
    ``correlated_keys`` observation i's bias variable adds ``roots[i] @ u_i`` (the correlated
    policy). ``refs`` (k, 2): the reference point of each observation's landmark (its line's
    local form, :mod:`slam.core.models`)."""
    import gtsam

    k = len(z)
    z = np.asarray(z, dtype=float)
    R = np.zeros((2 * k, 2 * k))
    for i, c in enumerate(covs):
        R[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = c
    noise = gtsam.noiseModel.Gaussian.Covariance(R)
    if robust == "huber":
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(1.345), noise
        )
    elif robust == "cauchy":
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Cauchy.Create(2.3849), noise
        )
    elif robust != "none":
        raise GraphError(f"unknown robust kernel {robust!r}; choose one of {ROBUST_KERNELS}")
    slots = np.asarray(slots)
    refs = None if refs is None else np.ascontiguousarray(refs, dtype=float).reshape(k, 2)
    J_bias = None if bias_key is None else np.asarray(sensitivities, dtype=float).reshape(2 * k, -1)
    roots = None if correlated_keys is None else np.asarray(roots, dtype=float).reshape(k, 2, -1)

    def error(this, values, jacobians):
        pose = values.atPose2(pose_key)
        xyt = np.array([pose.x(), pose.y(), pose.theta()])
        lines = np.array([values.atVector(landmark_keys[s]) for s in slots])
        err, J_pose, J_line = line_scan_error(xyt, lines, z, T_robot_laser, refs)
        if J_bias is not None:
            err = err + J_bias @ values.atVector(bias_key)
        if roots is not None:
            u = np.array([values.atVector(key) for key in correlated_keys])
            err = err + np.einsum("kij,kj->ki", roots, u).ravel()
        if J_bias is not None or roots is not None:
            err[0::2] = wrap_angle(err[0::2])
        if jacobians is not None:
            jacobians[0] = J_pose
            for m in range(len(landmark_keys)):
                J = np.zeros((2 * k, 2))
                for i in np.flatnonzero(slots == m):
                    J[2 * i : 2 * i + 2] = J_line[i]
                jacobians[m + 1] = J
            first = len(landmark_keys) + 1
            if J_bias is not None:
                jacobians[first] = J_bias
                first += 1
            if roots is not None:
                for i in range(k):
                    J = np.zeros((2 * k, roots.shape[2]))
                    J[2 * i : 2 * i + 2] = roots[i]
                    jacobians[first + i] = J
        return err

    keys = [pose_key, *landmark_keys] + ([] if bias_key is None else [bias_key])
    keys += [] if correlated_keys is None else list(correlated_keys)
    return gtsam.CustomFactor(noise, keys, error)


def markov_factor(key_new, key_old, rho):
    """The Gauss-Markov transition of a landmark's bias between two observations: the linear
    factor ``u_new - diag(rho) u_old ~ N(0, diag(1 - rho^2))`` (each variance floored at
    1e-9: a coefficient with ``rho = 1`` is the same in both)."""
    import gtsam

    rho = np.asarray(rho, dtype=float)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.maximum(1.0 - rho * rho, 1e-9)))
    J_new, J_old = np.eye(rho.size), -np.diag(rho)

    def error(this, values, jacobians):
        if jacobians is not None:
            jacobians[0], jacobians[1] = J_new, J_old
        return values.atVector(key_new) - rho * values.atVector(key_old)

    return gtsam.CustomFactor(noise, [key_new, key_old], error)


def same_line_factor(key_a, key_b, ref_a=(0.0, 0.0), ref_b=(0.0, 0.0), sigma: float = 1e-3):
    """A CustomFactor that holds two line landmarks equal: the error of line a against line b
    as a sees it (:func:`slam.core.models.line_as_seen_by`: about a's reference point, in a's
    normal form), alpha wrapped, with ``sigma`` (rad, m)."""
    import gtsam

    noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma)
    ref_a, ref_b = np.asarray(ref_a, dtype=float), np.asarray(ref_b, dtype=float)

    def error(this, values, jacobians):
        a, b = values.atVector(key_a), values.atVector(key_b)
        seen, J_b = line_as_seen_by(a, ref_a, b, ref_b)
        if jacobians is not None:
            jacobians[0], jacobians[1] = np.eye(2), -J_b
        return np.array([wrap_angle(a[0] - seen[0]), a[1] - seen[1]])

    return gtsam.CustomFactor(noise, [key_a, key_b], error)


def one_line(exc: Exception) -> str:
    """gtsam's multi-paragraph exception text as one line (its first sentence or two)."""
    text = " ".join(str(exc).split())
    return text if len(text) <= 200 else text[:197] + "..."


def world_cov(pose_theta: float, body_cov: np.ndarray) -> np.ndarray:
    """A Pose2 marginal (body frame) as the covariance of (x, y, theta) in the world."""
    J = body_jacobian(pose_theta)
    return J @ body_cov @ J.T


def Pose2_(xyt):
    """A gtsam.Pose2 from (x, y, theta)."""
    import gtsam

    x, y, t = (float(v) for v in xyt)
    return gtsam.Pose2(x, y, t)


def body_errors(estimate_xyt: np.ndarray, truth_xyt: np.ndarray) -> np.ndarray:
    """(K, 3) body-frame pose errors ``Logmap(estimate^-1 truth)``, the error a Pose2 marginal
    describes."""
    import gtsam

    return np.array(
        [
            gtsam.Pose2.Logmap(Pose2_(e).between(Pose2_(t)))
            for e, t in zip(estimate_xyt, truth_xyt, strict=True)
        ]
    ).reshape(-1, 3)


def body_nees(estimate_xyt: np.ndarray, cov_world: np.ndarray, truth_xyt: np.ndarray):
    """(K,) pose NEES of a graph's poses: the body-frame error (:func:`body_errors`) against
    the body-frame marginal, ``cov_world`` (K, 3, 3) carried into each pose's body frame."""
    body = np.array(
        [
            body_jacobian(p[2]).T @ c @ body_jacobian(p[2])
            for p, c in zip(estimate_xyt, cov_world, strict=True)
        ]
    )
    return nees(body_errors(estimate_xyt, truth_xyt), body)


def isam2_params(correlated, bias_prior):
    """The iSAM2 parameters of the line graph: QR factorisation, relinearisation checked at
    every update (gtsam's default is every 10th: with it a raw log's graph diverged at a
    keyframe whose only new factor was an odometry between), a threshold of 0.01 on poses,
    lines and the bias variable; under the ``correlated`` policy none on the correlated bias
    variables, which enter every factor linearly (their Jacobians are L, I and -rho I whatever
    their values), so that their moving never calls for a relinearisation."""
    import gtsam

    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    if correlated is not None:
        thresholds = gtsam.ISAM2ThresholdMap()
        thresholds.insert(("x", np.full(3, 0.01)))
        thresholds.insert(("l", np.full(2, 0.01)))
        thresholds.insert(("u", np.full(correlated.sources, np.inf)))
        if bias_prior is not None:
            thresholds.insert(("b", np.full(np.size(bias_prior[0]), 0.01)))
        params.setRelinearizeThreshold(thresholds)
    params.relinearizeSkip = 1
    params.setFactorization("QR")
    return params


def loop_factor(key_from, key_to, delta, cov, kernel: float = 1.0):
    """A loop constraint (the pose of ``key_to`` seen from ``key_from``: ``delta`` (3,) with
    its (x, y, theta) covariance ``cov``) as a between factor under a Cauchy kernel of width
    ``kernel`` on the whitened error."""
    import gtsam

    G = body_jacobian(float(delta[2]))  # (x, y, theta) -> the delta's own tangent
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Cauchy.Create(float(kernel)),
        gtsam.noiseModel.Gaussian.Covariance(G.T @ np.asarray(cov, dtype=float) @ G),
    )
    return gtsam.BetweenFactorPose2(key_from, key_to, Pose2_(delta), noise)


def chi2_per_dim(factors, values) -> float:
    """The whitened chi-square per dimension of ``factors`` (a gtsam.NonlinearFactorGraph) at
    ``values``: near 1 for factors that agree with their measurements (0 for no factor)."""
    dims = sum(factors.at(i).dim() for i in range(factors.size()))
    return 2.0 * factors.error(values) / dims if dims > 0 else 0.0


def bias_prior_factor(key, mean, cov):
    """The prior of the scanner-parameter variable: ``N(mean, cov)``, a variance floor of
    1e-14 keeping it regular where a bound is zero (a known parameter)."""
    import gtsam

    cov = np.asarray(cov, dtype=float) + 1e-14 * np.eye(np.size(mean))
    return gtsam.PriorFactorVector(key, mean, gtsam.noiseModel.Gaussian.Covariance(cov))


def relative_from_joint(a, b, joint) -> tuple[np.ndarray, np.ndarray]:
    """The pose b (a gtsam.Pose2) seen from a and its (x, y, theta) covariance, from the (6, 6)
    joint marginal of a and b in their body tangents (gtsam's)."""
    # body-frame tangents: between(a, b) moves by -Ad(b^-1 a) for a, by identity for b
    J = np.hstack((-b.between(a).AdjointMap(), np.eye(3)))
    rel = a.between(b)
    body = J @ joint @ J.T  # the relative pose's covariance in its own body frame
    G = body_jacobian(rel.theta())  # ... as (x, y, theta) of the relative pose
    return np.array([rel.x(), rel.y(), rel.theta()]), G @ body @ G.T

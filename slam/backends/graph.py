"""The gtsam factor-graph back end: iSAM2 online, and batch Levenberg-Marquardt.

Variables: ``X(k)`` a Pose2 per step that updates the map (every step, or the recipe's
keyframes), ``L(j)`` a line landmark (alpha, d) in the world frame, stored in a 2-vector (gtsam
has no 2-D line type; retraction is additive, so alpha is wrapped in the error and when read).
Factors: a prior on ``X(0)``, a ``BetweenFactorPose2`` from each such pose to the next with the
odometry increments between them composed (mean and first-order covariance), and one stacked
line factor per scan over the scan's pose and all the landmarks it observes (a
``CustomFactor`` costs ~12 µs a call, so one per scan instead of one per line), whitened by
the block-diagonal line covariances of the noise policy.

Under the ``correlated`` policy (:class:`slam.core.estimator.CorrelatedBias`) every observation of
landmark j has its own bias variable ``U(n)`` (S,): the line factor predicts ``h(pose, line_j)
+ L U(n)``, the first ``U`` of a landmark has the prior ``N(0, I)`` and each later one is
joined to the one before by the Gauss-Markov transition ``U(n) - diag(rho) U(n') ~ N(0,
diag(1 - rho^2))`` (:func:`markov_factor`), ``rho`` from the change of the observation
geometry.

:class:`GraphEstimator` is an :class:`~slam.core.estimator.Estimator`: the recipe's association
runs on its Gaussian view (:meth:`GraphEstimator.view`): the predicted pose with its marginal
(carried forward through the odometry like an EKF prediction) and each landmark's iSAM2
marginal (jointly for the landmarks near the robot). ``finish`` reports iSAM2's online
estimates, or with ``smooth`` the whole graph re-solved by Levenberg-Marquardt (a step between
keyframes as its keyframe's pose composed with the odometry since).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from features import Pose2, wrap_angle
from sensors.odometry import Odometry
from slam.frontend.association import Extents
from slam.core.estimator import (
    INITIAL_POSE_COV,
    Correction,
    CorrelatedBias,
    EstimatorError,
    GaussianMap,
    check_observations,
)
from slam.evaluation.metrics import nees
from slam.core.models import composed_with_covariance, line_to_world, motion, observe_facing
from slam.core.result import RunResult

#: robust kernels on the whitened line errors: none, Huber (k = 1.345), Cauchy (k = 2.3849)
ROBUST_KERNELS = ("none", "huber", "cauchy")


class GraphError(EstimatorError):
    """The factor graph cannot be solved as posed (e.g. an unconstrained variable)."""


def body_jacobian(theta: float) -> np.ndarray:
    """d(x, y, theta) / d(body tangent) for ``pose.retract(xi)``: [[R, 0], [0, 1]]."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def line_scan_error(pose_xyt, lines_world, z, T_robot_laser: Pose2):
    """Stacked error ``h(pose, line_j) - z_j`` (alpha wrapped) of k observations, with the
    Jacobians (2k, 3) w.r.t. the pose's body tangent and (k, 2, 2) w.r.t. each line; each
    prediction in the normal form that faces its measurement
    (:func:`slam.core.kernels.other_form_faces`), so that an iterate whose sensor crosses a wall's
    plane does not meet an error of pi."""
    z = np.ascontiguousarray(z, dtype=float).reshape(-1, 2)
    z_hat, H_pose, H_line = observe_facing(pose_xyt, lines_world, T_robot_laser, z)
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
):
    """One CustomFactor over ``[pose_key, *landmark_keys(, bias_key)(, *correlated_keys)]``:
    observation i sees landmark ``landmark_keys[slots[i]]`` as ``z[i]`` with covariance
    ``covs[i]``; ``robust`` wraps the Gaussian in a Huber (k = 1.345) or Cauchy (k = 2.3849)
    kernel on the whitened error. With ``bias_key`` the scanner-parameter variable adds
    ``sensitivities[i] @ b`` to observation i's prediction (the bias-state policy); with
    ``correlated_keys`` observation i's bias variable adds ``roots[i] @ u_i`` (the correlated
    policy)."""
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
    J_bias = None if bias_key is None else np.asarray(sensitivities, dtype=float).reshape(2 * k, -1)
    roots = None if correlated_keys is None else np.asarray(roots, dtype=float).reshape(k, 2, -1)

    def error(this, values, jacobians):
        pose = values.atPose2(pose_key)
        xyt = np.array([pose.x(), pose.y(), pose.theta()])
        lines = np.array([values.atVector(landmark_keys[s]) for s in slots])
        err, J_pose, J_line = line_scan_error(xyt, lines, z, T_robot_laser)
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


def same_line_factor(key_a, key_b, sigma: float = 1e-3):
    """A CustomFactor that holds two line landmarks equal: error (alpha_a - alpha_b wrapped,
    d_a - d_b) with ``sigma`` (rad, m)."""
    import gtsam

    noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma)

    def error(this, values, jacobians):
        a, b = values.atVector(key_a), values.atVector(key_b)
        if jacobians is not None:
            jacobians[0], jacobians[1] = np.eye(2), -np.eye(2)
        return np.array([wrap_angle(a[0] - b[0]), a[1] - b[1]])

    return gtsam.CustomFactor(noise, [key_a, key_b], error)


def one_line(exc: Exception) -> str:
    """gtsam's multi-paragraph exception text as one line (its first sentence or two)."""
    text = " ".join(str(exc).split())
    return text if len(text) <= 200 else text[:197] + "..."


def world_cov(pose_theta: float, body_cov: np.ndarray) -> np.ndarray:
    """A Pose2 marginal (body frame) as the covariance of (x, y, theta) in the world."""
    J = body_jacobian(pose_theta)
    return J @ body_cov @ J.T


class _GraphView(GaussianMap):
    """The graph's marginals, whose :meth:`joint` asks iSAM2 for the joint marginal."""

    def __init__(self, x, P, offset, T_robot_laser, estimator: GraphEstimator):
        super().__init__(x, P, offset, T_robot_laser)
        self.estimator = estimator

    def joint(self, landmarks) -> GaussianMap:
        landmarks = np.asarray(landmarks, dtype=int)
        if landmarks.size == 0:
            return self
        P = self.P.copy()
        self.estimator._joint_block(P, self.offset, landmarks)
        return GaussianMap(self.x, P, self.offset, self.T_robot_laser)


@dataclass
class GraphEstimator:
    """iSAM2 over the poses, the line landmarks and the optional bias variable ``B(0)``.

    ``extents`` is the map's :class:`~slam.frontend.association.Extents` (owned by the recipe): the
    marginal refresh reads it to find the landmarks near the robot.
    """

    pose0: np.ndarray
    T_robot_laser: Pose2
    P0: np.ndarray = field(default_factory=lambda: INITIAL_POSE_COV.copy())
    robust: str = "none"
    #: landmarks farther than this (m) from the robot keep their last marginal (see
    #: :meth:`_nearby_landmarks`); 50 m is the PLS's and the LMS's maximum range
    marginal_radius: float = 50.0
    #: ... and those nearby but not observed are refreshed every this many steps
    marginal_every: int = 20
    #: (mean, covariance) of the scanner-parameter variable B(0), or None for none
    bias_prior: tuple | None = None
    #: finish by re-solving the whole graph (batch Levenberg-Marquardt) instead of reporting
    #: iSAM2's online estimates
    smooth: bool = False
    extents: Extents = field(default_factory=Extents)
    #: the joint test of the gate reads the joint marginal of the pose and the candidate
    #: landmarks (their cross-covariances); without it, each block's own marginal
    joint_gate: bool = True
    #: a loop constraint that disagrees with the estimate by more than this (x, y in m, theta
    #: in rad) relinearises the graph at once
    relinearize_beyond: tuple = (0.05, 0.05, 0.02)
    #: after loop constraints, two landmarks are one wall when their difference is within this
    #: chi-square probability (2 dof) of their joint marginal and their mapped segments overlap
    #: or lie within ``merge_gap`` (m) of each other along the line
    merge_probability: float = 0.999
    merge_gap: float = 0.0
    #: ... and only landmarks known to this (d in m, alpha in rad): a young landmark's wide
    #: marginal passes the gate with any wall near it
    merge_sd: tuple = (0.05, np.radians(1.0))
    #: an update whose new factors end with a chi-square per dimension above this has diverged
    #: (10⁴ standard deviations; a sane update ends near 1, a diverged one near 10¹²) ...
    divergence: float = 1e8
    #: ... and is re-solved in batch at most this many times: a graph that keeps diverging
    #: ends the run with a one-line error instead of re-solving all of itself at every scan
    max_recoveries: int = 3
    #: the landmarks' correlated bias model (the correlated policy), or None
    correlated: CorrelatedBias | None = None

    def __post_init__(self) -> None:
        import gtsam
        from gtsam.symbol_shorthand import L, X

        if self.robust not in ROBUST_KERNELS:
            raise GraphError(
                f"unknown robust kernel {self.robust!r}; choose one of {', '.join(ROBUST_KERNELS)}"
            )
        self.gtsam, self.X, self.L = gtsam, X, L
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        if self.correlated is not None:
            # the bias variables enter every factor linearly (their Jacobians are L, I and
            # -rho I whatever their values): their moving never calls for a relinearisation,
            # and without this threshold iSAM2 relinearised most of the graph at every update
            # (three times the time, the same estimates to 1e-10)
            thresholds = gtsam.ISAM2ThresholdMap()
            thresholds.insert(("x", np.full(3, 0.01)))
            thresholds.insert(("l", np.full(2, 0.01)))
            thresholds.insert(("u", np.full(self.correlated.sources, np.inf)))
            if self.bias_prior is not None:
                thresholds.insert(("b", np.full(np.size(self.bias_prior[0]), 0.01)))
            params.setRelinearizeThreshold(thresholds)
        # check every update for variables to relinearise (gtsam's default is every 10th):
        # with the default, the ACES log's graph diverged (poses 30 km off) at a keyframe
        # whose only new factor was an odometry between; checked at every update it does not
        params.relinearizeSkip = 1
        params.setFactorization("QR")
        self._params = params
        self.isam = gtsam.ISAM2(params)
        self.graph = gtsam.NonlinearFactorGraph()  # every factor, for the batch solve
        self.initial = gtsam.Values()
        self.k = 0
        self._pose = np.asarray(self.pose0, dtype=float).copy()
        self._pose_cov = np.asarray(self.P0, dtype=float).copy()  # world frame
        self.lines: list[np.ndarray] = []
        self.line_covs: list[np.ndarray] = []
        self._refreshed: list[int] = []  # the step of each landmark's last marginal
        prior = gtsam.PriorFactorPose2(
            X(0), Pose2_(self._pose), gtsam.noiseModel.Gaussian.Covariance(self.P0)
        )
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._new_graph.add(prior)
        self._new_values.insert(X(0), Pose2_(self._pose))
        self._bias = np.zeros(0)
        self._bias_cov = np.zeros((0, 0))
        self.B = None
        if self.bias_prior is not None:
            from gtsam.symbol_shorthand import B

            self.B = B(0)
            mean, cov = (np.asarray(v, dtype=float) for v in self.bias_prior)
            self._bias, self._bias_cov = mean.copy(), cov.copy()
            # a zero bound is a known parameter: a variance floor keeps the prior regular
            cov = cov + 1e-14 * np.eye(mean.size)
            self._new_graph.add(
                gtsam.PriorFactorVector(self.B, mean, gtsam.noiseModel.Gaussian.Covariance(cov))
            )
            self._new_values.insert(self.B, mean)
        if self.correlated is not None and self.correlated.consider:
            raise GraphError("a factor graph estimates every variable: it cannot consider one")
        #: per landmark: the key and the geometry of its last observation's bias variable
        self._last_bias: dict[int, tuple[int, np.ndarray]] = {}
        self._n_bias_keys = 0
        self.timings: list[tuple[float, float]] = []  # per step: (iSAM2 update, marginals) s
        self.batch_seconds: dict = {}
        #: the last estimated pose's step and heading, and the Jacobian of the prediction
        #: made from it since (the identity when none is pending)
        self._anchor = (0, float(self._pose[2]))
        self._F_pending = np.eye(3)
        self._estimate = None
        self.closures = 0  # loop constraints added
        self.merged: dict[int, int] = {}  # landmark -> the landmark of the same wall it joined
        self.recoveries = 0  # diverged iSAM2 updates re-solved in batch
        #: the step of the newest pose variable, and the odometry composed since (mean,
        #: covariance), None when the newest step has its variable
        self._key = 0
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        #: per step: the step of its pose variable and the odometry composed from it to the
        #: step (mean, covariance; zero at a variable's own step)
        self._chain: list[tuple[int, np.ndarray, np.ndarray]] = [(0, np.zeros(3), np.zeros((3, 3)))]
        #: per pose variable: the next one along the odometry and the odometry composed between
        #: them (its between factor's mean and covariance, the earlier one's frame)
        self._next: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
        #: the finished solution (values, marginals, joint marginals asked so far) the steps'
        #: poses are read from
        self._solution = None

    n_landmarks = property(lambda self: len(self.lines))
    pose = property(lambda self: self._pose.copy())
    pose_cov = property(lambda self: self._pose_cov.copy())
    bias = property(lambda self: self._bias.copy())
    bias_cov = property(lambda self: self._bias_cov.copy())

    def landmark(self, j: int) -> np.ndarray:
        return self.lines[j].copy()

    def landmarks(self) -> np.ndarray:
        return np.array(self.lines).reshape(-1, 2)

    def landmark_covs(self) -> np.ndarray:
        return np.array(self.line_covs).reshape(-1, 2, 2)

    def pose_at(self, k: int) -> np.ndarray:
        """The current estimate (x, y, theta) of step k's pose (a step between keyframes: its
        keyframe's estimate composed with the odometry since; once the batch solution exists,
        the step's pose in it, :meth:`step_pose`)."""
        if self.solved:
            return self.step_pose(k)
        if k == self.k:
            return self._pose.copy()
        key, delta, _ = self._chain[k]
        p = self._estimate.atPose2(self.X(key))
        xyt = np.array([p.x(), p.y(), p.theta()])
        return xyt if key == k else motion(xyt, delta)[0]

    def relative_pose(self, k_from: int, k_to: int) -> tuple[np.ndarray, np.ndarray]:
        """The estimated pose of step ``k_to`` seen from step ``k_from`` (robot frame) and its
        covariance, from iSAM2's joint marginal of the two poses (both in the graph)."""
        X = self.X
        try:
            joint = self.isam.jointMarginalCovariance([X(k_from), X(k_to)]).fullMatrix()
        except (RuntimeError, IndexError) as exc:
            raise GraphError(f"iSAM2 joint marginal failed: {one_line(exc)}") from None
        a, b = self._estimate.atPose2(X(k_from)), self._estimate.atPose2(X(k_to))
        # body-frame tangents: between(a, b) moves by -Ad(b^-1 a) for a, by identity for b
        J = np.hstack((-b.between(a).AdjointMap(), np.eye(3)))
        rel = a.between(b)
        body = J @ joint @ J.T  # the relative pose's covariance in its own body frame
        G = body_jacobian(rel.theta())  # ... as (x, y, theta) of the relative pose
        return np.array([rel.x(), rel.y(), rel.theta()]), G @ body @ G.T

    def add_constraints(self, constraints) -> None:
        """Add loop constraints (:class:`slam.frontend.loop_closure.LoopConstraint`: the pose of step
        ``k_to`` seen from ``k_from``) as between factors under a Cauchy kernel (k = 1 on the
        whitened error), and update; where a constraint moves the graph by more than
        ``relinearize_beyond`` (m, rad) every variable that moved is relinearised at once."""
        gtsam, X = self.gtsam, self.X
        if self._pending is not None:  # the current step needs its variable, estimated
            self._materialise()
            self._update(observed=[])
        large = False
        for c in constraints:
            for k in (c.k_from, c.k_to):
                if not self._estimate.exists(X(k)):
                    raise GraphError(
                        f"a loop constraint names step {k}, which has no pose variable"
                    )
            a, b = self._estimate.atPose2(X(c.k_from)), self._estimate.atPose2(X(c.k_to))
            rel = a.between(b)
            error = np.abs(np.asarray(c.delta) - [rel.x(), rel.y(), rel.theta()])
            error[2] = abs(wrap_angle(error[2]))
            large |= bool(np.any(error > self.relinearize_beyond))
            G = body_jacobian(float(c.delta[2]))  # (x, y, theta) -> the delta's own tangent
            noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Cauchy.Create(1.0),
                gtsam.noiseModel.Gaussian.Covariance(G.T @ np.asarray(c.cov, dtype=float) @ G),
            )
            self._new_graph.add(
                gtsam.BetweenFactorPose2(X(c.k_from), X(c.k_to), Pose2_(c.delta), noise)
            )
        self.closures += len(constraints)
        self._update(observed=[], relinearize=large)
        self.merge_same_walls()

    def merge_same_walls(self) -> list[tuple[int, int]]:
        """Join the landmarks that are one wall (see ``merge_probability``): a revisited wall
        that became a new landmark while the drift was large is, once the loop has closed,
        where the old one is. Each pair is tied by a factor that holds the two lines equal
        (1 mm, 1 mrad); the later one is recorded in ``merged``. Returns the pairs (kept,
        joined)."""
        from scipy.stats import chi2

        n = len(self.extents)
        if n < 2:
            return []
        lines = np.array(self.lines[:n])
        sd = np.sqrt(np.array([np.diag(c) for c in self.line_covs[:n]]))  # (n, 2): alpha, d
        sure = (sd[:, 0] <= self.merge_sd[1]) & (sd[:, 1] <= self.merge_sd[0])
        live = np.array([j not in self.merged for j in range(n)]) & sure
        da = wrap_angle(lines[:, None, 0] - lines[None, :, 0])
        dd = lines[:, None, 1] - lines[None, :, 1]
        near = (np.abs(da) < 0.1) & (np.abs(dd) < 0.5) & live[:, None] & live[None, :]
        near &= np.triu(np.ones((n, n), dtype=bool), 1)
        gate = float(chi2.ppf(self.merge_probability, 2))
        pairs = []
        for i, j in zip(*np.nonzero(near), strict=True):
            i, j = int(i), int(j)
            if j in self.merged or i in self.merged or not self._overlap(i, j):
                continue
            try:
                joint = self.isam.jointMarginalCovariance([self.L(i), self.L(j)]).fullMatrix()
            except (RuntimeError, IndexError) as exc:
                raise GraphError(f"iSAM2 joint marginal failed: {one_line(exc)}") from None
            e = np.array([wrap_angle(lines[i, 0] - lines[j, 0]), lines[i, 1] - lines[j, 1]])
            S = joint[:2, :2] + joint[2:, 2:] - joint[:2, 2:] - joint[2:, :2]
            try:
                d2 = float(e @ np.linalg.solve(S, e))
            except np.linalg.LinAlgError:
                continue
            if d2 <= gate:
                self._new_graph.add(same_line_factor(self.L(i), self.L(j)))
                self.merged[j] = i
                pairs.append((i, j))
        if pairs:
            self._update(observed=[k for pair in pairs for k in pair], relinearize=True)
        return pairs

    def _overlap(self, i: int, j: int) -> bool:
        """Whether landmark j's mapped segment, projected on landmark i's line, overlaps i's or
        lies within ``merge_gap`` of it."""
        segment = self.extents.segment(j, self.lines[j])
        alpha = self.lines[i][0]
        u = np.array([-np.sin(alpha), np.cos(alpha)])
        t = segment @ u
        lo, hi = self.extents.lo[i], self.extents.hi[i]
        return bool(max(lo, t.min()) - min(hi, t.max()) <= self.merge_gap)

    def finish(self, result: RunResult) -> RunResult:
        """See :func:`finish_graph`."""
        return finish_graph(result, self)

    def view(self) -> GaussianMap:
        """Pose, bias and landmarks with their own marginals (block-diagonal); its
        :meth:`~slam.core.estimator.GaussianMap.joint` gives, for the gate's candidates, iSAM2's
        joint marginal of the pose, the bias and those landmarks at the last estimated pose,
        carried through the pending prediction (``P_xl <- F P_xl``), so that the joint test
        sees how the pose and the map it was built from are correlated."""
        nb = self._bias.size
        o = 3 + nb
        x = np.concatenate((self._pose, self._bias, np.ravel(self.lines)))
        P = np.zeros((x.size, x.size))
        P[:3, :3] = self._pose_cov
        P[3:o, 3:o] = self._bias_cov
        for j, c in enumerate(self.line_covs):
            P[o + 2 * j : o + 2 + 2 * j, o + 2 * j : o + 2 + 2 * j] = c
        if not self.joint_gate:
            return GaussianMap(x, P, o, self.T_robot_laser)
        return _GraphView(x, P, o, self.T_robot_laser, self)

    def _joint_block(self, P: np.ndarray, o: int, nearby: np.ndarray) -> None:
        """Write into ``P`` the joint covariance of the (predicted) pose, the bias and the
        ``nearby`` landmarks."""
        step, theta = self._anchor
        keys = (
            [self.X(step)]
            + ([self.B] if self.B is not None else [])
            + [self.L(int(j)) for j in nearby]
        )
        try:
            joint = self.isam.jointMarginalCovariance(keys).fullMatrix()
        except (RuntimeError, IndexError) as exc:
            raise GraphError(f"iSAM2 joint marginal failed: {one_line(exc)}") from None
        # the pose block is in the body frame: carry it into the world, then the prediction
        T = np.eye(joint.shape[0])
        T[:3, :3] = self._F_pending @ body_jacobian(theta)
        joint = T @ joint @ T.T
        idx = np.concatenate(
            (np.arange(3, o), (o + 2 * nearby[:, None] + np.arange(2)).ravel())
        ).astype(int)
        cross = joint[:3, 3:]
        P[np.ix_(idx, idx)] = joint[3:, 3:]
        P[:3, idx] = cross
        P[idx, :3] = cross.T

    def predict(self, odometry: Odometry) -> None:
        """Predict the pose and its marginal (for the gate) and compose the odometry into the
        pending between factor (see :meth:`_materialise`)."""
        self._pose, F, Fu = motion(self._pose, odometry.delta)
        self._pose_cov = F @ self._pose_cov @ F.T + Fu @ odometry.cov @ Fu.T
        self._F_pending = F @ self._F_pending
        self.k += 1
        delta, cov = np.asarray(odometry.delta, dtype=float), np.asarray(odometry.cov, dtype=float)
        if self._pending is None:
            self._pending = (delta.copy(), cov.copy())
        else:  # compose: (a ⊕ u) and its covariance to first order
            self._pending = composed_with_covariance(*self._pending, delta, cov)
        self._chain.append((self._key, *self._pending))

    def _materialise(self) -> None:
        """Give the current step its pose variable: a between factor from the newest pose
        variable carrying the odometry composed since."""
        if self._pending is None:
            return
        gtsam, X = self.gtsam, self.X
        delta, cov = self._pending
        # the composed covariance is of (x, y, theta) in the keyframe's frame; the factor's
        # noise is in the tangent at the measured relative pose (its own body frame)
        G = body_jacobian(delta[2])
        self._new_graph.add(
            gtsam.BetweenFactorPose2(
                X(self._key),
                X(self.k),
                Pose2_(delta),
                gtsam.noiseModel.Gaussian.Covariance(G.T @ cov @ G),
            )
        )
        self._new_values.insert(X(self.k), Pose2_(self._pose))
        self._next[self._key] = (self.k, delta.copy(), cov.copy())
        self._key, self._pending = self.k, None
        self._chain[self.k] = (self.k, np.zeros(3), np.zeros((3, 3)))

    def correct(self, observations) -> Correction:
        """One stacked line factor over this scan's pose and every landmark it sees; a new
        line's landmark starts from the line as a bias-free scanner would have seen it from
        the predicted pose. Then one iSAM2 update."""
        L = self.L
        sources = 0 if self.correlated is None else self.correlated.sources
        check_observations(observations, self.n_landmarks, self._bias.size, sources)
        self._materialise()
        k = len(observations)
        landmarks = np.full(k, -1)
        created = np.zeros(k, dtype=bool)
        initial = np.full((k, 2), np.nan)
        keys, slots, zs, covs, sens, u_keys = [], [], [], [], [], []
        for i, o in enumerate(observations):
            j = o.landmark
            if j is None:
                j = self.n_landmarks
                z = np.asarray(o.z, dtype=float)
                if o.sensitivity is not None:
                    z = z - o.sensitivity @ self._bias
                world, _, _ = line_to_world(self._pose, z, self.T_robot_laser)
                self.lines.append(world)
                self.line_covs.append(np.diag([1.0, 1.0]))  # replaced after the update
                self._new_values.insert(L(j), world)
                created[i], initial[i] = True, world
            landmarks[i] = j
            if L(int(j)) not in keys:
                keys.append(L(int(j)))
            slots.append(keys.index(L(int(j))))
            zs.append(o.z)
            covs.append(o.R)
            if o.sensitivity is not None:
                sens.append(o.sensitivity)
            if sources:
                u_keys.append(self._bias_variable(int(j), o.geometry))
        if zs:
            self._new_graph.add(
                scan_factor(
                    self.X(self.k),
                    keys,
                    slots,
                    zs,
                    covs,
                    self.T_robot_laser,
                    self.robust,
                    self.B,
                    sens if sens else None,
                    u_keys if sources else None,
                    [o.root for o in observations] if sources else None,
                )
            )
        self._update(observed=[int(j) for j in landmarks])
        return Correction(landmarks, created, initial, float("nan"), 0)

    def _bias_variable(self, j: int, geometry) -> int:
        """A new bias variable for an observation of landmark j with ``geometry``: a prior
        ``N(0, I)`` for its first, else the Gauss-Markov factor from its last one (and that
        one's estimate times ``rho`` to start from). Returns its key."""
        gtsam, S = self.gtsam, self.correlated.sources
        key = gtsam.symbol("u", self._n_bias_keys)
        self._n_bias_keys += 1
        last = self._last_bias.get(j)
        start = np.zeros(S)
        if last is None:
            self._new_graph.add(
                gtsam.PriorFactorVector(key, start, gtsam.noiseModel.Isotropic.Sigma(S, 1.0))
            )
        else:
            rho = self.correlated.rho(geometry, last[1])
            self._new_graph.add(markov_factor(key, last[0], rho))
            if self._estimate is not None and self._estimate.exists(last[0]):
                start = rho * np.asarray(self._estimate.atVector(last[0]), dtype=float)
        self._new_values.insert(key, start)
        self._last_bias[j] = (key, np.asarray(geometry, dtype=float))
        return key

    def _update(self, observed=(), relinearize: bool = False) -> None:
        try:
            self._update_estimates(observed, relinearize)
        except RuntimeError as exc:  # gtsam's errors (an ill-posed system) in one line
            raise GraphError(f"iSAM2 update failed: {one_line(exc)}") from None

    def _update_estimates(self, observed, relinearize: bool = False) -> None:
        gtsam, X, L = self.gtsam, self.X, self.L
        self.graph.push_back(self._new_graph)
        self.initial.insert(self._new_values)
        start = time.perf_counter()
        before = self._estimate
        self.isam.update(self._new_graph, self._new_values)
        if relinearize:  # a loop closure moves much of the graph: iterate to the new optimum
            for _ in range(3):
                self.isam.update(
                    gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None, None, None, True
                )
        estimate = self.isam.calculateEstimate()
        if self._diverged(self._new_graph, estimate):
            estimate = self._recover(before)
        updated = time.perf_counter()
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._estimate = estimate
        pose = estimate.atPose2(X(self.k))
        self._pose = np.array([pose.x(), pose.y(), pose.theta()])
        self._anchor, self._F_pending = (self.k, pose.theta()), np.eye(3)
        if self.B is not None:
            self._bias = np.asarray(estimate.atVector(self.B), dtype=float)
            self._bias_cov = self.isam.marginalCovariance(self.B)
        self._pose_cov = world_cov(pose.theta(), self.isam.marginalCovariance(X(self.k)))
        for j in range(self.n_landmarks):
            line = estimate.atVector(L(j))
            self.lines[j] = np.array([wrap_angle(line[0]), line[1]])
        # marginals: every landmark this scan observed, and the others nearby every
        # ``marginal_every`` steps (they change slowly; this is most of an iSAM2 step's cost)
        self._refreshed.extend([-(10**9)] * (self.n_landmarks - len(self._refreshed)))
        due = set(int(j) for j in observed)
        for j in self._nearby_landmarks():
            if self.k - self._refreshed[j] >= self.marginal_every:
                due.add(int(j))
        for j in due:
            self.line_covs[j] = self.isam.marginalCovariance(L(j))
            self._refreshed[j] = self.k
        self.timings.append((updated - start, time.perf_counter() - updated))

    def _diverged(self, factors, estimate) -> bool:
        """Whether the new ``factors`` are absurdly far from their measurements at the updated
        ``estimate`` (their whitened chi-square per dimension above ``divergence``)."""
        dims = sum(factors.at(i).dim() for i in range(factors.size()))
        return dims > 0 and 2.0 * factors.error(estimate) / dims > self.divergence

    def _recover(self, before):
        """After a diverged iSAM2 update: the whole graph re-solved by Levenberg-Marquardt from
        the estimate before it (the new variables at their initial values), and iSAM2 restarted
        from that solution; a :class:`GraphError` if the solution is no better, or if this is
        divergence number ``max_recoveries`` + 1."""
        gtsam = self.gtsam
        if self.recoveries >= self.max_recoveries:
            raise GraphError(
                f"iSAM2 diverged at step {self.k}, after {self.recoveries} re-solved divergences: "
                "the graph is ill-conditioned here (the EKF back end, or another noise policy, "
                "may map it)"
            )
        start = gtsam.Values(self.initial)
        if before is not None:
            start.update(before)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        try:
            solution = gtsam.LevenbergMarquardtOptimizer(self.graph, start, params).optimize()
        except RuntimeError as exc:
            raise GraphError(f"iSAM2 diverged at step {self.k}: {one_line(exc)}") from None
        dims = sum(self.graph.at(i).dim() for i in range(self.graph.size()))
        chi2_per_dim = 2.0 * self.graph.error(solution) / max(dims, 1)
        if chi2_per_dim > self.divergence:
            raise GraphError(
                f"iSAM2 diverged at step {self.k} and the whole graph re-solved is no better "
                f"(chi-square per dimension {chi2_per_dim:.3g}): its factors contradict each other"
            )
        self.isam = gtsam.ISAM2(self._params)
        self.isam.update(self.graph, solution)
        self.recoveries += 1
        return self.isam.calculateEstimate()

    def _nearby_landmarks(self) -> np.ndarray:
        """Landmarks whose mapped segment passes within ``marginal_radius`` of the robot: the
        only ones the next scans can see, so the only marginals the gate needs refreshed (the
        others keep their last; :meth:`refresh_marginals` renews all). Landmarks created by
        this scan have no extent yet; they were observed, so they are refreshed anyway."""
        n = len(self.extents)
        if n == 0:
            return np.zeros(0, dtype=int)
        lines = np.array(self.lines[:n])
        lo, hi = self.extents.arrays()
        n = np.column_stack((np.cos(lines[:, 0]), np.sin(lines[:, 0])))
        t = np.column_stack((-n[:, 1], n[:, 0]))
        foot = lines[:, 1:2] * n
        p = self._pose[:2]
        along = np.clip(np.einsum("ij,ij->i", p - foot, t), lo, hi)
        nearest = foot + along[:, None] * t
        return np.flatnonzero(np.hypot(*(nearest - p).T) <= self.marginal_radius)

    def refresh_marginals(self) -> None:
        """Renew every landmark's marginal (for the reported map)."""
        try:
            for j in range(self.n_landmarks):
                self.line_covs[j] = self.isam.marginalCovariance(self.L(j))
        except (RuntimeError, IndexError) as exc:  # e.g. a variable iSAM2 does not hold
            raise GraphError(f"iSAM2 marginals failed: {one_line(exc)}") from None

    def _key_pose(self, key: int) -> np.ndarray:
        values = self._solution[0]
        p = values.atPose2(self.X(key))
        return np.array([p.x(), p.y(), p.theta()])

    def _keys_cov(self, keys) -> dict[tuple[int, int], np.ndarray]:
        """The joint marginal of the pose variables ``keys`` as world (x, y, θ) blocks."""
        keys = tuple(sorted(set(keys)))
        cache = self._solution[2]
        if keys in cache:
            return cache[keys]
        try:
            joint = self._solution[1].jointMarginalCovariance([self.X(k) for k in keys])
            body = joint.fullMatrix()
        except (RuntimeError, IndexError) as exc:
            raise GraphError(f"joint marginal failed: {one_line(exc)}") from None
        G = [body_jacobian(self._key_pose(k)[2]) for k in keys]
        cache[keys] = {
            (k, m): G[a] @ body[3 * a : 3 * a + 3, 3 * b : 3 * b + 3] @ G[b].T
            for a, k in enumerate(keys)
            for b, m in enumerate(keys)
        }
        return cache[keys]

    def _bridged(self, k: int):
        """Step k as a :class:`slam.backends.keyframe_bridge.BridgedStep` of the finished solution."""
        from slam.backends.keyframe_bridge import bridge, keyframe_step

        key, delta, cov = self._chain[k]
        K_a = self._key_pose(key)
        if key == k:  # a pose variable's own step
            return keyframe_step(k, K_a)
        if key not in self._next:  # after the last keyframe
            return bridge(k, K_a, key, delta, cov)
        key_b, delta_ab, cov_ab = self._next[key]
        return bridge(k, K_a, key, delta, cov, self._key_pose(key_b), key_b, delta_ab, cov_ab)

    def step_pose(self, k: int, covariance: bool = False):
        """Step k's pose in the finished solution: a pose variable's estimate, or between two
        keyframes the bridge of the odometry given both (:mod:`slam.backends.keyframe_bridge`); with
        ``covariance`` also its world (x, y, θ) covariance."""
        step = self._bridged(k)
        if not covariance:
            return step.pose
        return step.pose, self._joint(step, step)[:3, :3]

    def relative_poses(self, pairs) -> tuple[np.ndarray, np.ndarray]:
        """For step pairs ``(i, j)``: the pose of j seen from i, (N, 3) as (x, y, θ) in i's
        frame, and its (N, 3, 3) covariance from the joint marginal of the keyframes around
        both and the bridges between (:func:`slam.backends.keyframe_bridge.joint_of_steps`). Needs the
        finished solution (``smooth``: after :meth:`batch`)."""
        from slam.backends.keyframe_bridge import relative_with_covariance

        if not self.solved:
            raise GraphError("relative poses need the finished batch solution")
        rels, covs = [], []
        for i, j in pairs:
            s, t = self._bridged(int(i)), self._bridged(int(j))
            rel, cov = relative_with_covariance(s.pose, t.pose, self._joint(s, t))
            rels.append(rel)
            covs.append(cov)
        return np.reshape(rels, (-1, 3)), np.reshape(covs, (-1, 3, 3))

    @property
    def solved(self) -> bool:
        """Whether the batch solution the steps' poses are read from exists."""
        return self._solution is not None

    def _joint(self, s, t) -> np.ndarray:
        """(6, 6) world covariance of two bridged steps (keyframes' joint marginal and
        bridges, :func:`slam.backends.keyframe_bridge.joint_of_steps`)."""
        from slam.backends.keyframe_bridge import joint_of_steps

        keys = [s.key_a, t.key_a] + [b for b in (s.key_b, t.key_b) if b is not None]
        return joint_of_steps(s, t, self._keys_cov(keys))

    def batch(self):
        """Levenberg-Marquardt over the whole graph from the iSAM2 estimate; returns
        (poses (K, 3), pose marginals (K, 3, 3) world frame, the same body frame, lines (L, 2),
        line marginals (L, 2, 2))."""
        gtsam, L = self.gtsam, self.L
        params = gtsam.LevenbergMarquardtParams()
        params.setRelativeErrorTol(1e-12)  # converge to the optimum, not to gtsam's 1e-5
        params.setAbsoluteErrorTol(1e-12)
        params.setMaxIterations(100)
        start = time.perf_counter()
        try:
            result = gtsam.LevenbergMarquardtOptimizer(
                self.graph, self.isam.calculateEstimate(), params
            ).optimize()
            solved = time.perf_counter()
            marginals = gtsam.Marginals(self.graph, result)
            self._solution = (result, marginals, {})  # values, marginals, joint blocks
            poses, world, body = [], [], []
            for k in range(len(self._chain)):
                xyt, P = self.step_pose(k, covariance=True)
                G = body_jacobian(xyt[2])
                poses.append(list(xyt))
                world.append(P)
                body.append(G.T @ P @ G)
            lines = np.array(
                [
                    [wrap_angle(result.atVector(L(j))[0]), result.atVector(L(j))[1]]
                    for j in range(self.n_landmarks)
                ]
            ).reshape(-1, 2)
            covs = np.array(
                [marginals.marginalCovariance(L(j)) for j in range(self.n_landmarks)]
            ).reshape(-1, 2, 2)
            bias_cov = marginals.marginalCovariance(self.B) if self.B is not None else None
        except (RuntimeError, IndexError, GraphError) as exc:  # ill-posed or unconstrained
            self._solution = None  # no half-read solution is left behind
            raise GraphError(f"batch solve failed: {one_line(exc)}") from None
        self.batch_seconds = {"lm": solved - start, "marginals": time.perf_counter() - solved}
        if self.B is not None:  # the smoothed scanner parameters
            self._bias = np.asarray(result.atVector(self.B), dtype=float)
            self._bias_cov = bias_cov
        return np.array(poses), np.array(world), np.array(body), lines, covs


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


def finish_graph(result: RunResult, estimator: GraphEstimator) -> RunResult:
    """Turn a run of the graph estimator into its reported result.

    Without ``smooth``: the online estimates (each pose as iSAM2 had it at its own step, like a
    filter), every landmark's marginal renewed. With it: the whole graph re-solved by
    Levenberg-Marquardt — the smoothed trajectory and map with their marginals. Either way the
    pose NEES is the body-frame error against the body-frame marginal, and ``graph`` says how
    many pose variables it held, which landmarks it merged (joined -> kept) and how many
    diverged updates it re-solved.
    """
    from dataclasses import replace

    result = replace(
        result,
        graph={
            "pose_variables": len({key for key, _, _ in estimator._chain}),
            "merged_landmarks": {str(j): i for j, i in sorted(estimator.merged.items())},
            "recovered_divergences": estimator.recoveries,
        },
    )
    if estimator.smooth:
        poses, world, body, lines, covs = estimator.batch()
        result = replace(
            result, estimate=poses, estimate_cov=world, landmarks=lines, landmark_covs=covs
        )
        if result.bias is not None:  # the last row becomes the smoothed estimate
            bias, bias_cov = result.bias.copy(), result.bias_cov.copy()
            bias[-1], bias_cov[-1] = estimator.bias, estimator.bias_cov
            result = replace(result, bias=bias, bias_cov=bias_cov)
        # the estimator now holds the smoothed map and last pose too
        estimator.lines, estimator.line_covs = list(lines), list(covs)
        estimator._pose, estimator._pose_cov = poses[-1].copy(), world[-1].copy()
    else:
        estimator.refresh_marginals()
        result = replace(result, landmark_covs=estimator.landmark_covs())
        body = np.array(
            [
                body_jacobian(p[2]).T @ c @ body_jacobian(p[2])
                for p, c in zip(result.estimate, result.estimate_cov, strict=True)
            ]
        )
    if result.truth is not None:
        errors = body_errors(result.estimate, result.truth)
        result = replace(result, nees_pose=nees(errors, body))
    return result

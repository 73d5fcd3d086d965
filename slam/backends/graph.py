"""The gtsam factor-graph back end: iSAM2 online, and batch Levenberg-Marquardt.

Variables: ``X(k)`` a Pose2 per step that updates the map (every step, or the recipe's
keyframes), ``L(j)`` a line landmark (alpha, d) in its local form about its reference point
(:mod:`slam.core.models`), stored in a 2-vector (gtsam has no 2-D line type; retraction is
additive, so alpha is wrapped in the error and when read).
Factors (:mod:`slam.backends.graph_factors`): a prior on ``X(0)``, a ``BetweenFactorPose2``
from each such pose to the next with the odometry between them composed (mean and first-order
covariance), and one stacked line factor per scan over its pose and every landmark it observes
(a Python ``CustomFactor`` call is costly: one per scan, not one per line), whitened by the
block-diagonal line covariances of the noise policy. Under the ``correlated`` policy
(:class:`~slam.core.estimator.CorrelatedBias`) every observation of landmark j has its own
bias variable ``U(n)`` (S,): the line factor predicts ``h(pose, line_j) + L U(n)``, the first
``U`` of a landmark has the prior ``N(0, I)``, each later one the Gauss-Markov transition from
the one before (``markov_factor``), ``rho`` from the change of the observation geometry.

:class:`GraphEstimator` is an :class:`~slam.core.estimator.Estimator`: the association runs on
its Gaussian view (:meth:`GraphEstimator.view`): the predicted pose with its marginal (carried
through the odometry like an EKF prediction) and each landmark's iSAM2 marginal (jointly for
the landmarks near the robot). ``finish`` reports iSAM2's online estimates, or with ``smooth``
the whole graph re-solved by Levenberg-Marquardt (:mod:`slam.backends.graph_solution`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from features import Pose2, wrap_angle
from sensors.odometry import Odometry
from slam.backends.graph_factors import (
    GraphError,
    Pose2_,
    bias_prior_factor,
    body_jacobian,
    body_nees,
    chi2_per_dim,
    isam2_params,
    loop_factor,
    markov_factor,
    one_line,
    relative_from_joint,
    same_line_factor,
    scan_factor,
    world_cov,
)
from slam.backends.graph_solution import GraphSolution
from slam.backends.options import GraphConfig
from slam.backends.wall_merging import same_walls
from slam.core.estimator import (
    INITIAL_POSE_COV,
    Correction,
    CorrelatedBias,
    GaussianMap,
    PoseGraph,
    check_observations,
)
from slam.core.extents import Extents
from slam.core.models import composed_with_covariance, motion, new_landmark
from slam.core.result import RunResult


@dataclass
class GraphEstimator(PoseGraph):
    """iSAM2 over the poses, the line landmarks and the optional bias variable ``B(0)``;
    ``extents`` is the map's (owned by the recipe), read to find the landmarks near the robot."""

    pose0: np.ndarray
    T_robot_laser: Pose2
    P0: np.ndarray = field(default_factory=lambda: INITIAL_POSE_COV.copy())
    #: the graph's options (:class:`~slam.backends.options.GraphConfig`)
    options: GraphConfig = field(default_factory=GraphConfig)
    #: (mean, covariance) of the scanner-parameter variable B(0), or None for none
    bias_prior: tuple | None = None
    #: finish by re-solving the whole graph (batch Levenberg-Marquardt) instead of reporting
    #: iSAM2's online estimates
    smooth: bool = False
    extents: Extents = field(default_factory=Extents)
    #: the landmarks' correlated bias model (the correlated policy), or None
    correlated: CorrelatedBias | None = None

    def __post_init__(self) -> None:
        import gtsam
        from gtsam.symbol_shorthand import L, X

        self.gtsam, self.X, self.L = gtsam, X, L
        self._params = isam2_params(self.correlated, self.bias_prior)
        self.isam = gtsam.ISAM2(self._params)
        self.graph = gtsam.NonlinearFactorGraph()  # every factor, for the batch solve
        self.initial = gtsam.Values()
        self.k = 0
        self._pose = np.asarray(self.pose0, dtype=float).copy()
        self._pose_cov = np.asarray(self.P0, dtype=float).copy()  # world frame
        self.lines: list[np.ndarray] = []  # local forms
        self.refs: list[np.ndarray] = []  # their reference points (world)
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
            self._new_graph.add(bias_prior_factor(self.B, mean, cov))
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
        #: the finished batch solution the steps' poses are read from (None before it)
        self._solution: GraphSolution | None = None

    n_landmarks = property(lambda self: len(self.lines))
    pose = property(lambda self: self._pose.copy())
    pose_cov = property(lambda self: self._pose_cov.copy())
    bias = property(lambda self: self._bias.copy())
    bias_cov = property(lambda self: self._bias_cov.copy())

    def landmark(self, j: int) -> np.ndarray:
        return self.lines[j].copy()

    def landmarks(self) -> np.ndarray:
        return np.array(self.lines).reshape(-1, 2)

    def landmark_refs(self) -> np.ndarray:
        return np.array(self.refs).reshape(-1, 2)

    def landmark_covs(self) -> np.ndarray:
        return np.array(self.line_covs).reshape(-1, 2, 2)

    def pose_at(self, k: int) -> np.ndarray:
        """The current estimate (x, y, theta) of step k's pose (a step between keyframes: its
        keyframe's estimate composed with the odometry since; once the batch solution exists,
        the step's pose in it, :meth:`step_pose`)."""
        if self._solution is not None:
            return self._solution.step_pose(k)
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
        return relative_from_joint(a, b, joint)

    def add_constraints(self, constraints) -> None:
        """Add loop constraints (:class:`~slam.frontend.loop_closure.LoopConstraint`: the pose
        of step ``k_to`` seen from ``k_from``) as between factors under a Cauchy kernel (each
        constraint's ``kernel`` on the whitened error, :func:`~slam.backends.graph_factors.
        loop_factor`), and update;
        where a constraint moves the graph by more than ``relinearize_beyond`` (m, rad) every
        variable that moved is relinearised at once."""
        X = self.X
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
            large |= bool(np.any(error > self.options.relinearize_beyond))
            self._new_graph.add(loop_factor(X(c.k_from), X(c.k_to), c.delta, c.cov, c.kernel))
        self.closures += len(constraints)
        self._update(observed=[], relinearize=large)
        self.merge_same_walls()

    def merge_same_walls(self) -> list[tuple[int, int]]:
        """Join the landmarks that are one wall (:func:`~slam.backends.wall_merging.same_walls`):
        a revisited wall that became a new landmark while the drift was large is, once the loop
        has closed, where the old one is. Each pair is tied by a factor that holds the two
        lines equal (1 mm, 1 mrad); the later one is recorded in ``merged``. Returns the pairs
        (kept, joined)."""

        def joint(i: int, j: int) -> np.ndarray:
            try:
                return self.isam.jointMarginalCovariance([self.L(i), self.L(j)]).fullMatrix()
            except (RuntimeError, IndexError) as exc:
                raise GraphError(f"iSAM2 joint marginal failed: {one_line(exc)}") from None

        pairs = same_walls(
            self.lines, self.line_covs, self.refs, self.extents, self.merged, self.options, joint
        )
        for i, j in pairs:
            self._new_graph.add(same_line_factor(self.L(i), self.L(j), self.refs[i], self.refs[j]))
            self.merged[j] = i
        if pairs:
            self._update(observed=[k for pair in pairs for k in pair], relinearize=True)
        return pairs

    def finish(self, result: RunResult) -> RunResult:
        """The reported result of a run of this estimator.

        Without ``smooth``: the online estimates (each pose as iSAM2 had it at its own step, like a
        filter), every landmark's marginal renewed. With it: the whole graph re-solved by
        Levenberg-Marquardt — the smoothed trajectory and map with their marginals. Either way the
        pose NEES is the body-frame error against the body-frame marginal, and ``graph`` says how
        many pose variables it held, which landmarks it merged (joined -> kept) and how many
        diverged updates it re-solved. A batch solve (or marginal) that fails does not lose the
        run: the incremental estimate is reported, and ``graph["fallback"]`` says why.
        """
        result = replace(
            result,
            graph={
                "pose_variables": self.pose_variables,
                "merged_landmarks": {str(j): i for j, i in sorted(self.merged.items())},
                "recovered_divergences": self.recoveries,
            },
        )
        failed = None
        if self.smooth:
            try:
                poses, world, _, lines, covs = self.batch()
            except GraphError as exc:  # keep the run: its incremental estimate is reported
                failed = str(exc)
        if self.smooth and failed is None:
            result = replace(
                result,
                estimate=poses,
                estimate_cov=world,
                landmarks_local=lines,
                landmark_covs_local=covs,
                estimate_as_it_was=result.estimate,
            )
            if result.bias is not None:  # the last row becomes the smoothed estimate
                bias, bias_cov = result.bias.copy(), result.bias_cov.copy()
                bias[-1], bias_cov[-1] = self.bias, self.bias_cov
                result = replace(result, bias=bias, bias_cov=bias_cov)
            # the estimator now holds the smoothed map and last pose too
            self.lines, self.line_covs = list(lines), list(covs)
            self._pose, self._pose_cov = poses[-1].copy(), world[-1].copy()
        else:
            try:
                self.refresh_marginals()
            except GraphError as exc:  # the landmarks keep their last marginals
                failed = failed or str(exc)
            result = replace(result, landmark_covs_local=self.landmark_covs())
        if failed is not None:
            result.graph["fallback"] = f"{failed}; reporting the incremental (iSAM2) estimate"
        if result.truth is not None:
            nees_pose = body_nees(result.estimate, result.estimate_cov, result.truth)
            result = replace(result, nees_pose=nees_pose)
        return result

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
        joint = self._joint_block if self.options.joint_gate else None
        return GaussianMap(x, P, o, self.T_robot_laser, refs=self.landmark_refs(), joint=joint)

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
                local, ref, _, _ = new_landmark(self._pose, z, self.T_robot_laser, o.point, o.ref)
                self.lines.append(local)
                self.refs.append(ref)
                self.line_covs.append(np.diag([1.0, 1.0]))  # replaced after the update
                self._new_values.insert(L(j), local)
                created[i], initial[i] = True, local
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
                    self.options.robust,
                    self.B,
                    sens if sens else None,
                    u_keys if sources else None,
                    [o.root for o in observations] if sources else None,
                    [self.refs[int(j)] for j in landmarks],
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
        if chi2_per_dim(self._new_graph, estimate) > self.options.divergence:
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
        radius = self.options.marginal_radius
        for j in self.extents.near(self.lines, self.refs, self._pose[:2], radius):
            if self.k - self._refreshed[j] >= self.options.marginal_every:
                due.add(int(j))
        for j in due:
            self.line_covs[j] = self.isam.marginalCovariance(L(j))
            self._refreshed[j] = self.k
        self.timings.append((updated - start, time.perf_counter() - updated))

    def _recover(self, before):
        """After a diverged iSAM2 update: the whole graph re-solved by Levenberg-Marquardt from
        the estimate before it (the new variables at their initial values), and iSAM2 restarted
        from that solution; a :class:`GraphError` if the solution is no better, or if this is
        divergence number ``max_recoveries`` + 1."""
        gtsam = self.gtsam
        if self.recoveries >= self.options.max_recoveries:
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
        per_dim = chi2_per_dim(self.graph, solution)
        if per_dim > self.options.divergence:
            raise GraphError(
                f"iSAM2 diverged at step {self.k} and the whole graph re-solved is no better "
                f"(chi-square per dimension {per_dim:.3g}): its factors contradict each other"
            )
        self.isam = gtsam.ISAM2(self._params)
        self.isam.update(self.graph, solution)
        self.recoveries += 1
        return self.isam.calculateEstimate()

    def refresh_marginals(self) -> None:
        """Renew every landmark's marginal (for the reported map)."""
        try:
            for j in range(self.n_landmarks):
                self.line_covs[j] = self.isam.marginalCovariance(self.L(j))
        except (RuntimeError, IndexError) as exc:  # e.g. a variable iSAM2 does not hold
            raise GraphError(f"iSAM2 marginals failed: {one_line(exc)}") from None

    def relative_poses(self, pairs) -> tuple[np.ndarray, np.ndarray]:
        """For step pairs ``(i, j)``: the pose of j seen from i (N, 3) and its (N, 3, 3)
        covariance in the finished solution (:meth:`GraphSolution.relative_poses`); needs
        :meth:`batch` (``smooth``)."""
        if self._solution is None:
            raise GraphError("relative poses need the finished batch solution")
        return self._solution.relative_poses(pairs)

    @property
    def solution(self) -> GraphSolution | None:
        """The finished batch solution the steps' poses are read from (None before it)."""
        return self._solution

    solved = property(lambda self: self._solution is not None)

    @property
    def pose_variables(self) -> int:
        """How many steps have a pose variable (every step, or the keyframes)."""
        return len({key for key, _, _ in self._chain})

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
            self._solution = GraphSolution(result, marginals, self._chain, self._next, self.X)
            poses, world, body = [], [], []
            for k in range(len(self._chain)):
                xyt, P = self._solution.step_pose(k, covariance=True)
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

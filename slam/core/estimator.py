"""The estimator interface of the per-scan recipe, and the values that cross it.

An estimator holds the robot pose, the line landmarks (world-frame ``(alpha, d)``), under the
``bias-state`` policy the scanner parameters and under the ``correlated`` policies each
landmark's correlated bias (:class:`CorrelatedBias`). :class:`slam.line_slam.LineSlam` calls it in
this order every scan::

    predict(odometry)        # move the pose (not at the first scan)
    view()                   # the Gaussian the gate and JCBB read
    correct(observations)    # matched lines update, new lines become landmarks
    landmark(j)              # the landmarks' current estimates (for their extents)

and once at the end ``finish(result)``. The EKF, the FEJ EKF (:mod:`slam.backends.ekf`), iSAM2
and batch Levenberg-Marquardt (:mod:`slam.backends.graph`) implement it;
:mod:`slam.backends.registry` names them. Capabilities beyond it are protocols an estimator
class derives from: :class:`PoseGraph` (past poses, loop constraints, relative poses) and
:class:`PoseCloning` (a filter's pose clones).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from features import LineslamError, Pose2
from sensors.odometry import Odometry
from slam.core import kernels as _kernels
from slam.core.models import mount_array
from slam.core.result import RunResult

#: The start pose's covariance (x, y in m², theta in rad²): the start defines the world frame,
#: so it is known to 1 mm and 0.006°.
INITIAL_POSE_COV = np.diag([1e-6, 1e-6, 1e-8])


class EstimatorError(LineslamError):
    """An estimator cannot do what it was asked. Refused observations (see
    :func:`check_observations`) leave every estimator as it was, and so does an EKF update that
    fails numerically; a graph whose iSAM2 update fails cannot go on."""


class FilterError(EstimatorError):
    """The filter could not perform an operation (the state is left unchanged)."""


@dataclass(frozen=True)
class Observation:
    """One extracted line handed to :meth:`Estimator.correct`.

    ``z`` (2,) is the sensor-frame line ``(alpha, d)``, ``R`` (2, 2) its covariance under the
    noise policy, ``sensitivity`` (2, B) its Jacobian w.r.t. the bias states (None without
    any), and ``landmark`` the index of the landmark it observes, or None for a new one.
    ``point`` (2,) is a sensor-frame point of the observed segment (its middle): a new
    landmark's reference point is where it lies on the line (None: the line's point nearest
    the sensor); ``ref`` (2,), when given, is the new landmark's reference point itself
    (world; the origin holds the line in its world form).
    Under the ``correlated`` policies ``root`` (2, S) is ``L``, the signed error of each
    systematic source at its bound (the root of the stationary covariance of the line's
    systematic error), and ``geometry`` (3,) the
    observation's geometry (:mod:`features.correlated_bias`); None otherwise.
    """

    z: np.ndarray
    R: np.ndarray
    sensitivity: np.ndarray | None = None
    landmark: int | None = None
    root: np.ndarray | None = None
    geometry: np.ndarray | None = None
    point: np.ndarray | None = None
    ref: np.ndarray | None = None


@dataclass(frozen=True)
class CorrelatedBias:
    """The ``correlated`` policies' model, as an estimator carries it: each landmark j has a
    unit Gauss-Markov state ``u_j`` (``sources``,: one coefficient per systematic source, in
    the order of :func:`features.correlated_bias.bias_roots`), an observation of it is
    ``h(pose, line_j) + L u_j`` (``L`` (2, sources) the observation's ``root``), and between
    two observations of j with geometries ``g_a`` and ``g_b`` every coefficient moves as
    ``u <- rho u + sqrt(1 - rho^2) xi`` with ``rho =``
    :func:`features.correlated_bias.bias_correlation` ``(g_a, g_b, band_width)``.

    One law for every source: holding the constant and incidence coefficients fixed per landmark
    (``rho = 1``, as if their columns of ``L`` described the error exactly) made the filter far more
    optimistic in simulation (docs/correlated.md), since it then fits those columns' change with the
    geometry as if it were exact. ``consider``: the states are tracked in the covariance but never
    estimated (Schmidt-Kalman; a filter's treatment)."""

    band_width: float = 1.0
    consider: bool = False
    sources: int = 3

    def rho(self, g_new, g_last) -> np.ndarray:
        """(..., sources) the correlation of each source's coefficient between two
        observations of one landmark, of geometries ``g_new`` and ``g_last`` (..., 3)."""
        from features.correlated_bias import bias_correlation

        rho = np.asarray(bias_correlation(g_new, g_last, self.band_width), dtype=float)
        return np.repeat(rho[..., None], self.sources, axis=-1)


@dataclass(frozen=True)
class Correction:
    """What :meth:`Estimator.correct` did with k observations.

    ``landmarks`` (k,) the landmark each observation updated or created; ``created`` (k,) which
    of them it created; ``initial_lines`` (k, 2) the world line each created landmark started
    from (nan rows for the others); ``nis`` and ``dof`` the normalised innovation squared of
    the update and its degrees of freedom (nan and 0 where the estimator has none).
    """

    landmarks: np.ndarray
    created: np.ndarray
    initial_lines: np.ndarray
    nis: float
    dof: int


def check_observations(
    observations: Sequence[Observation],
    n_landmarks: int,
    n_bias: int,
    correlated_sources: int = 0,
):
    """Refuse, before anything changes, a correction no estimator can make: a line or
    covariance of the wrong shape or not finite, a covariance that is not symmetric positive
    definite, a landmark index that does not exist, a sensitivity missing or of the wrong
    shape for ``n_bias`` bias states, and for an estimator with correlated bias states of
    ``correlated_sources`` sources a missing, non-finite or misshapen root or geometry. Raises
    :class:`EstimatorError`."""
    k = len(observations)
    if k == 0:
        return
    try:  # one stacked screen of every observation; the first that fails is named
        Z = np.array([o.z for o in observations], dtype=float)
        R = np.array([o.R for o in observations], dtype=float)
    except (ValueError, TypeError):
        Z = R = None
    if Z is None or Z.shape != (k, 2) or R.shape != (k, 2, 2):
        misshapen = (
            i
            for i, o in enumerate(observations)
            if np.shape(o.z) != (2,) or np.shape(o.R) != (2, 2)
        )
        i = next(misshapen, None)
        if i is None:  # the shapes are right: what they hold is not numbers
            raise EstimatorError("an observation's line or covariance is not numeric")
        raise EstimatorError(f"observation {i} needs a (2,) line and a (2, 2) covariance")
    landmarks = [o.landmark for o in observations]
    new = np.array([j is None for j in landmarks])
    ids = np.array([-1 if j is None else int(j) for j in landmarks])
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(np.concatenate((Z, R.reshape(k, 4)), axis=1)).all(axis=1)
        det = R[:, 0, 0] * R[:, 1, 1] - R[:, 0, 1] * R[:, 1, 0]
        spd = (R[:, 0, 1] == R[:, 1, 0]) & (R[:, 0, 0] > 0.0) & (det > 0.0)
    exists = new | ((ids >= 0) & (ids < n_landmarks))
    valid = finite & spd & exists
    sensitive = rooted = rooted_finite = True
    if n_bias:
        sensitive = np.array([np.shape(o.sensitivity) == (2, n_bias) for o in observations])
        valid &= sensitive
    if correlated_sources:
        rooted = np.array(
            [
                o.root is not None
                and o.geometry is not None
                and np.shape(o.root) == (2, correlated_sources)
                and np.shape(o.geometry) == (3,)
                for o in observations
            ]
        )
        rooted_finite = np.array(
            [
                not ok or bool(np.all(np.isfinite(o.root)) and np.all(np.isfinite(o.geometry)))
                for o, ok in zip(observations, rooted, strict=True)
            ]
        )
        valid &= rooted & rooted_finite
    if valid.all():
        return
    i = int(np.flatnonzero(~valid)[0])
    rules = (  # in the order they are named: the first that observation i fails
        (finite, "observation {i} has a non-finite line or covariance"),
        (finite & spd, "observation {i}'s covariance is not symmetric positive definite"),
        (
            exists,
            "observation {i} refers to landmark {landmark}, which does not exist "
            f"({n_landmarks} landmarks)",
        ),
        (sensitive, f"observation {{i}} needs a (2, {n_bias}) sensitivity to the bias states"),
        (
            rooted,
            f"observation {{i}} needs a (2, {correlated_sources}) bias root and a (3,) "
            "geometry (lines extracted with a correlated policy and the same sources)",
        ),
        (rooted_finite, "observation {i} has a non-finite bias root or geometry"),
    )
    message = next(text for ok, text in rules if not np.broadcast_to(ok, (k,))[i])
    raise EstimatorError(message.format(i=i, landmark=observations[i].landmark))


class GaussianMap:
    """A Gaussian over ``[x, y, theta, b_1..b_B, alpha_1, d_1, ..., alpha_L, d_L]`` (world
    frame), followed under the ``correlated`` policies by ``[u_1, ..., u_L]`` (2 each, the
    landmarks' correlated bias states, :class:`CorrelatedBias`): the state layout of the EKF
    and what the association's gate reads of any estimator.

    Parameters
    ----------
    x : (3 + B + 2L,) array
        Mean.
    P : (n, n) array
        Covariance (the EKF's full joint covariance; the graph's marginals, block-diagonal).
    offset : int
        Where the landmarks start in ``x`` (3 + B).
    T_robot_laser : Pose2
        The laser's mounting pose on the robot.
    correlated : CorrelatedBias, optional
        The landmarks' correlated bias model when the state carries ``u_1..u_L``.
    last_geometry : (L, 3) array, optional
        With ``correlated``: the geometry of each landmark's last observation.
    refs : (L, 2) array, optional
        Each landmark's reference point (world): its ``(alpha, d)`` are its local form about
        it (:mod:`slam.core.models`). None: the world origin for every landmark.
    joint : callable, optional
        ``joint(P, offset, landmarks)`` writes into ``P`` the joint covariance of the pose, the
        bias and those landmarks where ``P`` holds less (the graph's marginals): :meth:`joint`
        asks it. None: ``P`` already holds it all.
    """

    def __init__(
        self,
        x,
        P,
        offset: int,
        T_robot_laser: Pose2,
        correlated: CorrelatedBias | None = None,
        last_geometry=None,
        refs=None,
        joint=None,
    ):
        self.x, self.P, self.offset, self.T_robot_laser = x, P, int(offset), T_robot_laser
        #: each landmark's first estimate; the measurement Jacobians are taken there when set
        #: (first-estimates Jacobians), else at the current estimate
        self.first_landmarks: np.ndarray | None = None
        self.correlated = correlated
        self.last_geometry = (
            np.zeros((0, 3)) if last_geometry is None else np.asarray(last_geometry, dtype=float)
        )
        if refs is None:
            refs = np.zeros((self.n_landmarks, 2))
        self.refs = np.ascontiguousarray(refs, dtype=float).reshape(-1, 2)
        self._joint = joint

    @property
    def n_bias(self) -> int:
        return self.offset - 3

    @property
    def n_landmarks(self) -> int:
        per = 2 if self.correlated is None else 2 + self.correlated.sources
        return (self.x.size - self.offset) // per

    @property
    def lines_end(self) -> int:
        """Where the landmarks end in ``x`` (and the correlated bias states start)."""
        return self.offset + 2 * self.n_landmarks

    def correlated_index(self, j) -> np.ndarray:
        """The indices in ``x`` of landmark j's correlated bias state (S,), or of several."""
        j = np.asarray(j, dtype=int)
        S = self.correlated.sources
        return self.lines_end + S * j[..., None] + np.arange(S)

    @property
    def pose(self) -> np.ndarray:
        return self.x[:3].copy()

    @property
    def pose_cov(self) -> np.ndarray:
        return self.P[:3, :3].copy()

    @property
    def bias(self) -> np.ndarray:
        return self.x[3 : self.offset].copy()

    @property
    def bias_cov(self) -> np.ndarray:
        return self.P[3 : self.offset, 3 : self.offset].copy()

    def landmark(self, j: int) -> np.ndarray:
        k = self.offset + 2 * j
        return self.x[k : k + 2].copy()

    def landmarks(self) -> np.ndarray:
        """(L, 2) every landmark's line in its local form (about :attr:`refs`)."""
        return self.x[self.offset : self.lines_end].reshape(-1, 2).copy()

    def landmark_refs(self) -> np.ndarray:
        """(L, 2) every landmark's reference point (world)."""
        return self.refs.copy()

    def landmark_cov(self, j: int) -> np.ndarray:
        k = self.offset + 2 * j
        return self.P[k : k + 2, k : k + 2].copy()

    def landmark_covs(self) -> np.ndarray:
        o, L = self.offset, self.n_landmarks
        return np.array(
            [self.P[o + 2 * j : o + 2 + 2 * j, o + 2 * j : o + 2 + 2 * j] for j in range(L)]
        ).reshape(L, 2, 2)

    def joint(self, landmarks) -> GaussianMap:
        """The view with the joint covariance of the pose, the bias and ``landmarks`` where
        it holds less (the graph's marginals; see ``joint`` of the constructor)."""
        landmarks = np.asarray(landmarks, dtype=int)
        if self._joint is None or landmarks.size == 0:
            return self
        P = self.P.copy()
        self._joint(P, self.offset, landmarks)
        return GaussianMap(self.x, P, self.offset, self.T_robot_laser, refs=self.refs)

    def linearise(self, pairs, sensitivities=None, roots=None, geometries=None):
        """The stacked observation of ``pairs = [(landmark j, z (2,), R (2, 2)), ...]``:
        innovation (2k,), the non-zero columns of H, H restricted to them (2k, c), R (2k, 2k)
        and the prediction (2k,). ``sensitivities`` (k, 2, B): each observation's Jacobian
        w.r.t. the bias states (required when B > 0).

        ``roots`` (k, 2, S): each observation's correlated-bias root ``L``. With correlated
        states, observation i of landmark j sees ``L_i diag(rho_i) u_j`` plus the fresh part of
        the process, ``L_i diag(1 - rho_i^2) L_i^T`` added to its R, where ``rho_i`` (S,)
        correlates its ``geometries[i]`` with j's last observation (``rho = 1`` without
        ``geometries``: the states already carried to this observation). Without the states (a
        view that does not hold them) the bias is noise at its stationary covariance:
        ``R_i + L_i L_i^T``."""
        k = len(pairs)
        o, nb = self.offset, self.n_bias
        ids = np.array([int(j) for j, _, _ in pairs], dtype=np.int64)
        if np.any(ids < 0) or np.any(ids >= self.n_landmarks):
            raise EstimatorError("an observation refers to a landmark that does not exist")
        if self.refs.shape != (self.n_landmarks, 2):
            raise EstimatorError(
                f"{self.n_landmarks} landmarks need as many reference points, "
                f"not {self.refs.shape[0]}"
            )
        landmarks = np.array(sorted(set(ids.tolist())), dtype=np.int64)  # each once, ascending
        slot = np.searchsorted(landmarks, ids)
        cols = np.concatenate((np.arange(o), (o + 2 * landmarks[:, None] + np.arange(2)).ravel()))
        z = np.array([z for _, z, _ in pairs], dtype=float).reshape(k, 2)
        R_blocks = np.array([R_i for _, _, R_i in pairs], dtype=float).reshape(k, 2, 2)
        z_extra = np.zeros((k, 2))  # what the bias states add to the prediction
        H_corr = None  # the correlated states' Jacobian (2k, their columns at the end of cols)
        if nb:
            if sensitivities is None or np.shape(sensitivities) != (k, 2, nb):
                raise EstimatorError(
                    f"an update with {nb} bias states needs (k, 2, {nb}) sensitivities"
                )
            J_b = np.asarray(sensitivities, dtype=float)
            z_extra += J_b @ self.x[3:o]
        if roots is not None:
            roots = np.asarray(roots, dtype=float).reshape(k, 2, -1)
            if self.correlated is None:
                R_blocks = R_blocks + roots @ np.swapaxes(roots, 1, 2)
            else:
                rho = np.ones(roots.shape[::2])
                if geometries is not None:
                    geometries = np.asarray(geometries, dtype=float)
                    if geometries.shape != (k, 3):
                        raise EstimatorError(
                            f"{k} observations need (k, 3) geometries, got {geometries.shape}"
                        )
                    rho = self.correlated.rho(geometries, self.last_geometry[ids])
                fresh = roots * (1.0 - rho**2)[:, None, :]
                R_blocks = R_blocks + fresh @ np.swapaxes(roots, 1, 2)
                S = roots.shape[2]
                H_u = roots * rho[:, None, :]
                z_extra += np.einsum("kij,kj->ki", H_u, self.x[self.correlated_index(ids)])
                u_cols = self.correlated_index(landmarks).ravel()
                H_corr = np.zeros((k, 2, u_cols.size))
                for c in range(S):
                    H_corr[np.arange(k), :, S * slot + c] = H_u[:, :, c]
                cols = np.concatenate((cols, u_cols))
        first = np.zeros((0, 2)) if self.first_landmarks is None else self.first_landmarks[ids]
        z_hat, nu, H, R = _kernels.stacked_observation(
            self.x,
            o,
            ids,
            slot,
            cols.size,
            z,
            np.ascontiguousarray(R_blocks),
            z_extra,
            mount_array(self.T_robot_laser),
            np.ascontiguousarray(first, dtype=float),
            self.refs,
        )
        if nb:
            H[:, 3:o] = J_b.reshape(2 * k, nb)
        if H_corr is not None:
            H[:, cols.size - H_corr.shape[2] :] = H_corr.reshape(2 * k, -1)
        return nu, cols, H, R, z_hat.ravel()

    def innovation(self, pairs, sensitivities=None, roots=None, geometries=None):
        """``(nu, S)`` of a stacked observation, without changing anything (for gating)."""
        nu, cols, H, R, _ = self.linearise(pairs, sensitivities, roots, geometries)
        S = H @ self.P[np.ix_(cols, cols)] @ H.T + R
        return nu, S


class Estimator(Protocol):
    """What the per-scan recipe needs of a SLAM estimator (see the module docstring)."""

    T_robot_laser: Pose2

    @property
    def n_landmarks(self) -> int: ...

    @property
    def pose(self) -> np.ndarray: ...

    @property
    def pose_cov(self) -> np.ndarray: ...

    @property
    def bias(self) -> np.ndarray: ...

    @property
    def bias_cov(self) -> np.ndarray: ...

    def predict(self, odometry: Odometry) -> None:
        """Move the robot by one odometry increment."""

    def view(self) -> GaussianMap:
        """The Gaussian the gate reads: pose, bias states and landmarks with covariance."""

    def correct(self, observations: Sequence[Observation]) -> Correction:
        """Update with the matched observations and add the new ones as landmarks; raises
        :class:`EstimatorError` if that is not possible (see there for what is left)."""

    def landmark(self, j: int) -> np.ndarray:
        """Landmark j's current estimate (2,), in its local form about its reference point."""

    def landmarks(self) -> np.ndarray:
        """(L, 2) every landmark's current estimate (local forms)."""

    def landmark_refs(self) -> np.ndarray:
        """(L, 2) every landmark's reference point (world), fixed when it was created."""

    def landmark_covs(self) -> np.ndarray:
        """(L, 2, 2) every landmark's current marginal covariance (local forms)."""

    def finish(self, result: RunResult) -> RunResult:
        """The reported result of a finished run (a smoother's own trajectory and marginals)."""


@runtime_checkable
class PoseGraph(Protocol):
    """An estimator that holds past poses as variables, and so takes loop constraints and
    gives the relative pose of two steps with its covariance (the graph back ends). An
    estimator class declares it by deriving from it; :mod:`slam.backends.registry` reads that
    declaration."""

    def pose_at(self, k: int) -> np.ndarray:
        """The current estimate (3,) of step k's pose."""

    def relative_pose(self, k_from: int, k_to: int) -> tuple[np.ndarray, np.ndarray]:
        """Step ``k_to``'s pose seen from step ``k_from`` (3,) and its (3, 3) covariance, as the
        estimate stands now (both steps with a pose variable)."""

    def add_constraints(self, constraints) -> None:
        """Add loop constraints (:class:`slam.frontend.loop_closure.LoopConstraint`)."""

    @property
    def solved(self) -> bool:
        """Whether the finished solution that :meth:`relative_poses` reads exists."""

    def relative_poses(self, pairs) -> tuple[np.ndarray, np.ndarray]:
        """For (N, 2) step pairs ``(i, j)``: the pose of j seen from i (N, 3) and its (N, 3, 3)
        covariance, in the finished solution."""


@runtime_checkable
class PoseCloning(Protocol):
    """A filter that can freeze a copy of its current pose with its cross-covariance to the
    state, and give the joint covariance of such a clone and the current pose later (the
    relative poses of a filter: :class:`slam.evaluation.relations.FilterRelations`). An
    estimator class declares it by deriving from it."""

    def clone_pose(self) -> int:
        """Freeze the current pose; returns the clone's id."""

    def clone_joint(self, clone: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pose then (3,), pose now (3,), their (6, 6) joint covariance)."""

    def release_clone(self, clone: int) -> None:
        """Forget a clone."""

"""EKF-SLAM with line landmarks.

The state is ``[x, y, theta, b_1..b_B, alpha_1, d_1, ..., alpha_L, d_L]`` (world frame), where
the optional ``b`` are scanner parameters estimated as random constants (the ``bias-state``
noise policy: a line observation is ``h(pose, line) + J_b b`` with the line's sensitivity
``J_b``; ``B = 0`` otherwise). Under the ``correlated`` policies the state augmentation goes on
with ``[u_1, ..., u_L]``, each landmark's unit Gauss-Markov bias state
(:class:`slam.core.estimator.CorrelatedBias`): an observation of landmark j is ``h(pose, line_j) +
L u_j``; before it, ``u_j`` is carried from j's last observation, ``u_j <- diag(rho) u_j``,
``P``'s rows and columns of ``u_j`` times ``rho`` and ``diag(1 - rho^2)`` added to its block
(the process's transition, O(n)). With ``consider`` the update's gain rows of every ``u_j`` are set
to zero — the Schmidt-Kalman consider filter, whose covariance, by the Joseph form (valid for
any gain), is that of the estimate it makes while the ``u_j`` stay at their zero mean.
Prediction is
block-sparse (only the robot rows and columns change); an update touches only the robot and the
observed landmarks through a sparse H; landmark augmentation adds the full cross-covariances
``P_new = [[P, P Gx^T], [Gx P, Gx Pxx Gx^T + Gz R Gz^T]]`` in one place (:meth:`add_landmark`).

Why the default update is our own and not filterpy's ``ExtendedKalmanFilter.update``: filterpy forms
the dense n x n Joseph product ``(I - K H) P (I - K H)^T + K R K^T`` (O(n^3); the timings are in
docs/ekf.md) and keeps a private identity ``_I`` that must be resized by hand when the state grows
(if stale, ``update()`` raises after modifying ``x``). The sparse update here evaluates the same
Joseph form expanded, ``P - K H P - (K H P)^T + K S K^T`` with ``S = H P H^T + R``, in O(n^2).
``engine="filterpy"`` runs filterpy's ``ExtendedKalmanFilter`` end to end instead: its dense
``predict`` (F P F^T + Q over the whole state, the motion model as ``predict_x``) and its ``update``
on the same linearisation, the filter resized in one place when a landmark is added; both engines
give the same trajectory to round-off (tested to 1e-9).

Every update is computed into temporaries and validated (finite, S positive definite, the new
covariance symmetric positive semi-definite) before it is committed, so a failed update leaves
the filter exactly as it was.

First-estimates Jacobians (``fej=True``; Huang, Mourikis & Roumeliotis, "Analysis and
improvement of the consistency of extended Kalman filter based SLAM", ICRA 2008): the
standard EKF evaluates every Jacobian at the latest estimate, which gives the linearised
system a spurious observable direction (global heading) and the filter spurious confidence.
FEJ evaluates the measurement Jacobians of each landmark at its *first* estimate, and the
propagation Jacobian with the position difference ``p_{k+1|k} - p_{k|k-1}`` (both first
estimates of the robot's position) instead of ``p_{k+1|k} - p_{k|k}``; the robot pose is
linearised at its prediction, its first estimate. Innovations still use the latest estimate.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence

import numpy as np

from features import Pose2, wrap_angle
from sensors.odometry import Odometry
from slam.backends.filterpy_engine import FilterpyEngine
from slam.backends.options import EKF_ENGINES, UPDATE_MODES
from slam.backends.pose_clones import PoseClones
from slam.core.estimator import (
    Correction,
    CorrelatedBias,
    EstimatorError,
    FilterError,
    GaussianMap,
    Observation,
    PoseCloning,
    check_observations,
)
from slam.core.kernels import covariance_fault, joseph_update, state_fault
from slam.core.models import motion, new_landmark
from slam.core.result import RunResult


class LineEKF(GaussianMap):
    """EKF over the robot pose, the optional bias states and line landmarks.

    Parameters
    ----------
    pose0 : (3,) array_like
        Initial robot pose (x, y, theta), world frame.
    P0 : (3, 3) array_like
        Its covariance.
    T_robot_laser : Pose2
        The laser's mounting pose on the robot.
    engine : {"sparse", "filterpy"}
        Predict and update implementation (see the module docstring).
    psd_check : {"cheap", "full", "off"}
        After each update: "cheap" checks finite values and non-negative variances (the sparse
        update is exactly symmetric by construction); "full" also runs a Cholesky factorisation
        of P (O(n^3)); "off" checks nothing.
    bias0, bias_cov0 : (B,) and (B, B) array_like, optional
        Prior of the scanner parameters carried as states (none by default).
    fej : bool
        First-estimates Jacobians (see the module docstring).
    correlated : CorrelatedBias, optional
        Carry each landmark's correlated bias state (see the module docstring).
    """

    def __init__(
        self,
        pose0,
        P0,
        T_robot_laser: Pose2,
        engine="sparse",
        psd_check="cheap",
        bias0=None,
        bias_cov0=None,
        fej: bool = False,
        correlated: CorrelatedBias | None = None,
    ):
        pose0 = np.asarray(pose0, dtype=float)
        P0 = np.asarray(P0, dtype=float)
        if pose0.shape != (3,) or P0.shape != (3, 3):
            raise FilterError("LineEKF needs a (3,) start pose and a (3, 3) covariance")
        _check_covariance(P0, "P0")
        bias0 = np.zeros(0) if bias0 is None else np.asarray(bias0, dtype=float).ravel()
        nb = bias0.size
        bias_cov0 = np.zeros((0, 0)) if bias_cov0 is None else np.asarray(bias_cov0, float)
        if bias_cov0.shape != (nb, nb) or not np.all(np.isfinite(bias0)):
            raise FilterError("the bias prior needs a finite (B,) mean and a (B, B) covariance")
        if nb:
            _check_covariance(bias_cov0, "the bias prior")
        if engine not in EKF_ENGINES:
            raise FilterError(
                f"unknown EKF engine {engine!r}; choose one of {', '.join(EKF_ENGINES)}"
            )
        if psd_check not in ("cheap", "full", "off"):
            raise FilterError(f"unknown psd_check {psd_check!r}; choose cheap, full or off")
        P = np.zeros((3 + nb, 3 + nb))
        P[:3, :3] = P0
        P[3:, 3:] = bias_cov0
        if correlated is not None and correlated.consider and engine == "filterpy":
            raise FilterError(
                "the consider update needs the sparse engine (filterpy's gain is its own)"
            )
        super().__init__(np.concatenate((pose0, bias0)), P, 3 + nb, T_robot_laser, correlated)
        self.fej = bool(fej)
        if self.fej:
            self.first_landmarks = np.zeros((0, 2))
        self.first_position = pose0[:2].copy()  # FEJ: p_{k|k-1}, the last predicted position
        self.clones = PoseClones(self.x.size)
        self.engine = engine
        self.psd_check = psd_check
        self._spare: np.ndarray | None = None  # the covariance the last update replaced
        self.last_nis: float = float("nan")
        self.last_dof: int = 0
        self._kf = FilterpyEngine(self.x.size) if engine == "filterpy" else None

    # --- prediction ----------------------------------------------------------------------------

    def predict(self, delta, cov_delta) -> None:
        """Move the robot by an odometry increment ``delta`` (robot frame) with covariance
        ``cov_delta``: P_rr <- F P_rr F^T + F_u Q F_u^T, P_rm <- F P_rm (block-sparse with the
        sparse engine, filterpy's dense F P F^T + Q with the filterpy engine)."""
        delta, cov_delta = _checked(delta, cov_delta, 3, "predict: the odometry increment")
        new_pose, F, Fu = motion(self.x[:3], delta)
        if self.fej:  # the position difference of first estimates: p_{k+1|k} - p_{k|k-1}
            step = new_pose[:2] - self.first_position
            F = F.copy()
            F[0, 2], F[1, 2] = -step[1], step[0]
            self.first_position = new_pose[:2].copy()
        self.last_F = F  # the propagation Jacobian used (for analyses such as observability)
        Q = Fu @ cov_delta @ Fu.T
        self.clones.propagate(F)
        if self._kf is not None:
            self.x, self.P = self._kf.predict(self.x, self.P, new_pose, F, Q)
            return
        P_rr = F @ self.P[:3, :3] @ F.T + Q
        P_rm = F @ self.P[:3, 3:]
        self.x[:3] = new_pose
        self.P[:3, :3] = 0.5 * (P_rr + P_rr.T)
        self.P[:3, 3:] = P_rm
        self.P[3:, :3] = P_rm.T

    # --- update --------------------------------------------------------------------------------

    def update(self, pairs, sensitivities=None, roots=None, geometries=None) -> float:
        """One stacked EKF update with ``pairs = [(landmark j, z (2,), R (2, 2)), ...]`` (and,
        with bias states, each line's sensitivity (2, B) in ``sensitivities``; with correlated
        bias states, each line's root (2, S) and geometry (3,) in ``roots`` and
        ``geometries``).

        Returns the normalised innovation squared (NIS, with ``2 len(pairs)`` dof). Raises
        :class:`FilterError` and leaves the state untouched if the update is not possible.
        """
        if not pairs:
            return 0.0
        for j, z, R_i in pairs:
            if not isinstance(j, int | np.integer):
                raise FilterError(f"landmark ids must be integers, got {j!r}")
            if np.shape(z) != (2,) or np.shape(R_i) != (2, 2):
                raise FilterError("each update pair needs a (2,) line and a (2, 2) covariance")
        if not all(math.isfinite(v) for _, z, R_i in pairs for v in (*z, *np.ravel(R_i))):
            raise FilterError("update got a non-finite measurement or covariance")
        if self.correlated is not None and (roots is None or geometries is None):
            raise FilterError("an update with correlated bias states needs roots and geometries")
        return self._update(pairs, sensitivities, roots, geometries)

    def _update(self, pairs, sensitivities, roots, geometries) -> float:
        """:meth:`update` of pairs already checked (as :func:`check_observations` does)."""
        committed = (self.x, self.P)
        cross = self.clones.cross
        if self.correlated is not None:  # the update reads the states carried to this scan
            self.x, self.P, idx, f = self._carried(pairs, geometries)
            cross = self.clones.scaled(idx, f)
        try:
            x_new, P_new, nis, dof, gain = self._updated(pairs, sensitivities, roots)
        finally:
            self.x, self.P = committed
        self.x, self.P = x_new, P_new
        if self._kf is None:  # the next update's output, if nothing else holds it then
            self._spare = committed[1]
        self.clones.cross = self.clones.updated(cross, *gain) if gain is not None else cross
        if self.correlated is not None:
            for (j, _, _), g in zip(pairs, geometries, strict=True):
                self.last_geometry[int(j)] = g
        self.last_nis, self.last_dof = nis, dof
        return nis

    def _carried(self, pairs, geometries):
        """``(x, P, idx, f)``: the state with each observed landmark's correlated bias state
        carried to this observation (from the geometry of its last one to that of its first
        line in ``pairs``), as new arrays, and the transition ``u[idx] <- f u[idx]`` itself."""
        ids = np.array([int(j) for j, _, _ in pairs], dtype=np.int64)
        geometries = np.asarray(geometries, dtype=float).reshape(ids.size, 3)
        _, first = np.unique(ids, return_index=True)
        first.sort()  # each landmark at its first line, in the order of the pairs
        f = self.correlated.rho(geometries[first], self.last_geometry[ids[first]]).ravel()
        idx = self.correlated_index(ids[first]).ravel()
        x, P = self.x.copy(), self.P.copy()
        x[idx] *= f
        P[idx, :] *= f[:, None]
        P[:, idx] *= f[None, :]
        block = np.ix_(idx, idx)  # scaled twice, in either order: symmetrised to the last bit
        P[block] = 0.5 * (P[block] + P[block].T)
        P[idx, idx] += 1.0 - f**2
        return x, P, idx, f

    def _updated(self, pairs, sensitivities, roots):
        """The updated ``(x, P)``, NIS and dof from the current state (which it leaves as it
        is), and with pose clones the update's ``(cols, H, K)`` (else None);
        :class:`FilterError` where the update is not possible."""
        try:
            nu, cols, H, R, z_hat = self.linearise(pairs, sensitivities, roots)
        except EstimatorError as exc:
            raise FilterError(str(exc)) from None
        if self._kf is not None:
            S = H @ self.P[np.ix_(cols, cols)] @ H.T + R
            try:  # the innovation covariance must be positive definite (as the sparse one's)
                np.linalg.cholesky(0.5 * (S + S.T))
            except np.linalg.LinAlgError:
                raise FilterError("innovation covariance is not positive definite") from None
            H_full = np.zeros((H.shape[0], self.x.size))
            H_full[:, cols] = H
            x_new, P_new, S = self._kf.update(self.x, self.P, z_hat + nu, H_full, z_hat, R)
            nis = float(nu @ np.linalg.solve(S, nu))
            K = self._kf.kf.K.copy()
        else:
            x_new, P_new, nis, K = self._sparse_update(nu, cols, H, R)
        x_new[2] = wrap_angle(x_new[2])
        alphas = slice(self.offset, self.lines_end, 2)
        x_new[alphas] = wrap_angle(x_new[alphas])
        self._check(x_new, P_new)
        gain = (cols, H, K) if len(self.clones) else None  # for the clones' cross-covariance
        return x_new, P_new, nis, nu.size, gain

    def _sparse_update(self, nu, cols, H, R):
        """The update touching only the observed columns (:func:`slam.core.kernels.joseph_update`);
        a consider filter's bias states keep their estimate (their gain rows are zero)."""
        consider = self.correlated is not None and self.correlated.consider
        x_new, P_new, K, nis, ok = joseph_update(
            self.x,
            self.P,
            np.asarray(cols, dtype=np.int64),
            np.ascontiguousarray(H),
            np.ascontiguousarray(R),
            nu,
            self.lines_end if consider else self.x.size,
            self._covariance_buffer(),
        )
        if not ok:
            raise FilterError("innovation covariance is not positive definite")
        return x_new, P_new, nis, K

    def _covariance_buffer(self) -> np.ndarray:
        """An array shaped as P to write the updated covariance into: the one the last update
        replaced, when nothing but the filter holds it, else a new one. Once P runs to
        megabytes, a new array's pages can cost more to touch than the update's arithmetic
        (docs/monte-carlo.md gives the measurement)."""
        spare, self._spare = self._spare, None
        alone = object()  # held by one local name, as `spare` is when nothing else holds it
        if (
            spare is not None
            and spare.shape == self.P.shape
            and sys.getrefcount(spare) == sys.getrefcount(alone)
        ):
            return spare
        return np.empty_like(self.P)

    def _check(self, x_new, P_new) -> None:
        if self.psd_check == "off":
            return
        fault = state_fault(x_new, P_new)
        if fault == 1:
            raise FilterError("update produced non-finite values; state left unchanged")
        if fault == 2:
            raise FilterError(
                "covariance lost positive semi-definiteness (negative variance); "
                "state left unchanged"
            )
        if self.psd_check == "full":
            diag = np.diag(P_new)
            try:
                np.linalg.cholesky(P_new + 1e-12 * np.eye(P_new.shape[0]) * max(1.0, diag.max()))
            except np.linalg.LinAlgError:
                raise FilterError(
                    "covariance lost positive semi-definiteness; state left unchanged"
                ) from None

    # --- pose clones -------------------------------------------------------------------------

    def clone_pose(self) -> int:
        """Keep the current pose estimate and covariance as they are now, and from now on the
        cross-covariance of their error with the state's (:class:`PoseClones`); returns the
        clone's id."""
        return self.clones.add(self.x[:3], self.P[:3, :3], self.P[:3, :])

    def clone_joint(self, clone: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(pose then, pose now, (6, 6) joint covariance of their errors)`` of a clone."""
        pose, cov, cross = self.clones.get(clone)
        joint = np.empty((6, 6))
        joint[:3, :3] = cov
        joint[:3, 3:] = cross[:, :3]
        joint[3:, :3] = cross[:, :3].T
        joint[3:, 3:] = self.P[:3, :3]
        return pose, self.x[:3].copy(), joint

    def release_clone(self, clone: int) -> None:
        self.clones.remove(clone)

    # --- augmentation --------------------------------------------------------------------------

    def add_landmark(
        self, z, R, sensitivity=None, root=None, geometry=None, point=None, ref=None
    ) -> int:
        """Add the landmark seen as sensor line ``z`` with covariance ``R`` (and, with bias
        states, the line's sensitivity (2, B); with correlated bias states, its root ``L``
        (2, S) and geometry (3,)); returns its index. It is held in its local form about its
        reference point, the sensor-frame ``point`` of the observed segment carried onto the
        line, or ``ref`` (world) when given (:func:`slam.core.models.new_landmark`).

        The new line is ``g(pose, z - J_b b)``, so ``P_new = [[P, P Gx^T], [Gx P, Gx P_xx Gx^T +
        Gz R Gz^T]]`` where Gx = [G_pose, -G_z J_b] touches only the robot pose and the bias
        states (the new line depends on them and the measurement only). With correlated bias
        states the line was seen with the error ``L u`` of a new state ``u ~ N(0, I_S)``: the line
        gets ``Gz L L^T Gz^T`` more and the cross-covariance ``-Gz L`` with ``u``, which joins
        the state after the other landmarks' ``u``.
        """
        z, R = _checked(z, R, 2, "add_landmark: the line")
        o, nb = self.offset, self.n_bias
        J_b = np.zeros((2, nb))
        if nb:
            if sensitivity is None or np.shape(sensitivity) != (2, nb):
                raise FilterError(
                    f"a landmark seen with {nb} bias states needs a (2, {nb}) sensitivity"
                )
            J_b = np.asarray(sensitivity, dtype=float)
            z = z - J_b @ self.x[3:o]
        if self.correlated is not None:
            if root is None or geometry is None:
                raise FilterError(
                    "a landmark with a correlated bias state needs a root and a geometry"
                )
            root, geometry = np.asarray(root, dtype=float), np.asarray(geometry, dtype=float)
            S = self.correlated.sources
            if root.shape != (2, S) or geometry.shape != (3,):
                raise FilterError(f"add_landmark needs a (2, {S}) bias root and a (3,) geometry")
            if not (np.all(np.isfinite(root)) and np.all(np.isfinite(geometry))):
                raise FilterError("add_landmark: the bias root or geometry is not finite")
        line_w, ref, G_pose, G_z = new_landmark(self.x[:3], z, self.T_robot_laser, point, ref)
        G = np.hstack((G_pose, -G_z @ J_b))  # w.r.t. [pose, bias]
        n = self.x.size
        cross = G @ self.P[:o, :]  # Gx P, (2, n)
        P_ll = G @ self.P[:o, :o] @ G.T + G_z @ R @ G_z.T
        lines_end, sources = self.lines_end, 0 if self.correlated is None else S
        if self.correlated is None:
            P_new = np.empty((n + 2, n + 2))
            P_new[:n, :n] = self.P
            P_new[n:, :n] = cross
            P_new[:n, n:] = cross.T
            P_new[n:, n:] = 0.5 * (P_ll + P_ll.T)
            self.x = np.concatenate((self.x, line_w))
        else:
            G_u = -G_z @ root  # d line / d u
            P_ll = P_ll + G_u @ G_u.T
            self.x, P_new = _with_landmark(self.x, self.P, self.lines_end, line_w, cross, P_ll, G_u)
            self.last_geometry = np.vstack((self.last_geometry, geometry))
        self.P = P_new
        self.refs = np.vstack((self.refs, ref))
        self.clones.add_landmark(G, o, lines_end, sources)
        if self.first_landmarks is not None:
            self.first_landmarks = np.vstack((self.first_landmarks, line_w))
        if self._kf is not None:
            self._kf.resize(self.x.size)
        return self.n_landmarks - 1


def _with_landmark(x, P, a: int, line_w, cross, P_ll, G_u):
    """The state ``[head and lines (a), u's]`` grown to ``[head and lines, new line, u's,
    new u]``: the new line's covariance ``P_ll``, its cross-covariance ``cross`` (2, n) with
    the old state and ``G_u`` (2, S) with the new ``u ~ N(0, I_S)``, independent of everything
    else."""
    n, S = x.size, G_u.shape[1]
    m = n + 2 + S
    P_new = np.zeros((m, m))
    old = np.r_[0:a, a + 2 : n + 2]  # where the old state goes
    P_new[:a, :a] = P[:a, :a]
    P_new[:a, a + 2 : n + 2] = P[:a, a:]
    P_new[a + 2 : n + 2, :a] = P[a:, :a]
    P_new[a + 2 : n + 2, a + 2 : n + 2] = P[a:, a:]
    P_new[a : a + 2, old] = cross
    P_new[old, a : a + 2] = cross.T
    P_new[a : a + 2, a : a + 2] = 0.5 * (P_ll + P_ll.T)
    P_new[n + 2 :, n + 2 :] = np.eye(S)
    P_new[a : a + 2, n + 2 :] = G_u
    P_new[n + 2 :, a : a + 2] = G_u.T
    x_new = np.concatenate((x[:a], line_w, x[a:], np.zeros(S)))
    return x_new, P_new


class EKFEstimator(PoseCloning):
    """The EKF as an :class:`~slam.core.estimator.Estimator`: a :class:`LineEKF`, updated once per
    scan with every matched line stacked (``update_mode="stacked"``) or line by line
    (``"sequential"``); new lines are added after the update, from the updated pose."""

    def __init__(
        self,
        pose0,
        P0,
        T_robot_laser: Pose2,
        bias_prior: tuple | None = None,
        fej: bool = False,
        engine: str = "sparse",
        update_mode: str = "stacked",
        correlated: CorrelatedBias | None = None,
    ):
        if update_mode not in UPDATE_MODES:
            raise FilterError(
                f"unknown update mode {update_mode!r}; choose one of {', '.join(UPDATE_MODES)}"
            )
        b0, B0 = (None, None) if bias_prior is None else bias_prior
        self.filter = LineEKF(
            pose0,
            P0,
            T_robot_laser,
            engine=engine,
            bias0=b0,
            bias_cov0=B0,
            fej=fej,
            correlated=correlated,
        )
        self.T_robot_laser = T_robot_laser
        self.update_mode = update_mode

    n_landmarks = property(lambda self: self.filter.n_landmarks)
    pose = property(lambda self: self.filter.pose)
    pose_cov = property(lambda self: self.filter.pose_cov)
    bias = property(lambda self: self.filter.bias)
    bias_cov = property(lambda self: self.filter.bias_cov)

    def predict(self, odometry: Odometry) -> None:
        self.filter.predict(odometry.delta, odometry.cov)

    def clone_pose(self) -> int:
        """:meth:`LineEKF.clone_pose` (for the relative poses of a filter)."""
        return self.filter.clone_pose()

    def clone_joint(self, clone: int):
        return self.filter.clone_joint(clone)

    def release_clone(self, clone: int) -> None:
        self.filter.release_clone(clone)

    def view(self) -> GaussianMap:
        return self.filter  # the filter's own joint Gaussian: exact

    def correct(self, observations: Sequence[Observation]) -> Correction:
        ekf = self.filter
        correlated = ekf.correlated is not None
        sources = ekf.correlated.sources if correlated else 0
        check_observations(observations, ekf.n_landmarks, ekf.n_bias, sources)
        k = len(observations)
        landmarks = np.full(k, -1)
        created = np.zeros(k, dtype=bool)
        initial = np.full((k, 2), np.nan)
        used = [i for i, o in enumerate(observations) if o.landmark is not None]
        pairs = [
            (int(observations[i].landmark), observations[i].z, observations[i].R) for i in used
        ]
        sens = None
        if ekf.n_bias:
            sens = np.array([observations[i].sensitivity for i in used]).reshape(-1, 2, ekf.n_bias)
        roots = geometries = None
        if correlated:
            roots = np.array([observations[i].root for i in used]).reshape(-1, 2, sources)
            geometries = np.array([observations[i].geometry for i in used]).reshape(-1, 3)
        nis, dof = 0.0, 0
        if pairs:
            if self.update_mode == "stacked":  # checked above: check_observations
                nis, dof = ekf._update(pairs, sens, roots, geometries), 2 * len(pairs)
            else:  # line by line, all or nothing: a failed line undoes the ones before it
                x0, P0 = ekf.x.copy(), ekf.P.copy()
                geometry0 = ekf.last_geometry.copy()
                cross0 = ekf.clones.cross
                try:
                    for m, pair in enumerate(pairs):
                        one = slice(m, m + 1)
                        nis += ekf.update(
                            [pair],
                            None if sens is None else sens[one],
                            None if roots is None else roots[one],
                            None if geometries is None else geometries[one],
                        )
                        dof += 2
                except FilterError:
                    ekf.x, ekf.P, ekf.last_geometry = x0, P0, geometry0
                    ekf.clones.cross = cross0
                    raise
        for i in used:
            landmarks[i] = observations[i].landmark
        for i, o in enumerate(observations):
            if o.landmark is None:
                landmarks[i] = ekf.add_landmark(
                    o.z, o.R, o.sensitivity, o.root, o.geometry, o.point, o.ref
                )
                created[i] = True
                initial[i] = ekf.landmark(landmarks[i])
        return Correction(landmarks, created, initial, nis, dof)

    def landmark(self, j: int) -> np.ndarray:
        return self.filter.landmark(j)

    def landmarks(self) -> np.ndarray:
        return self.filter.landmarks()

    def landmark_refs(self) -> np.ndarray:
        return self.filter.landmark_refs()

    def landmark_covs(self) -> np.ndarray:
        return self.filter.landmark_covs()

    def finish(self, result: RunResult) -> RunResult:
        return result  # a filter's estimates are final at each step


def _check_covariance(C: np.ndarray, what: str) -> None:
    """A small covariance must be finite, symmetric and positive semi-definite
    (:func:`slam.core.kernels.covariance_fault` states the tolerances)."""
    fault = covariance_fault(np.ascontiguousarray(C, dtype=float))
    if fault:
        raise FilterError(f"{what} is {_COVARIANCE_FAULTS[fault]}")


_COVARIANCE_FAULTS = {1: "not finite", 2: "not symmetric", 3: "not positive semi-definite"}


def _checked(v, C, n: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``v`` (n,) finite and ``C`` (n, n) a covariance, as float arrays; else FilterError."""
    v = np.asarray(v, dtype=float)
    C = np.asarray(C, dtype=float)
    if v.shape != (n,) or C.shape != (n, n):
        raise FilterError(f"{what} needs a ({n},) vector and a ({n}, {n}) covariance")
    if not np.all(np.isfinite(v)):
        raise FilterError(f"{what} is not finite")
    _check_covariance(C, f"{what}'s covariance")
    return v, C

"""EKF-SLAM with line landmarks.

The state is ``[x, y, theta, b_1..b_B, alpha_1, d_1, ..., alpha_L, d_L]`` (world frame), where
the optional ``b`` are scanner parameters estimated as random constants (the ``bias-state``
noise policy: a line observation is ``h(pose, line) + J_b b`` with the line's sensitivity
``J_b``; ``B = 0`` otherwise). Prediction is
block-sparse (only the robot rows and columns change); an update touches only the robot and the
observed landmarks through a sparse H; landmark augmentation adds the full cross-covariances
``P_new = [[P, P Gx^T], [Gx P, Gx Pxx Gx^T + Gz R Gz^T]]`` in one place (:meth:`add_landmark`).

Why the default update is our own and not filterpy's ``ExtendedKalmanFilter.update``: filterpy
forms the dense n x n Joseph product ``(I - K H) P (I - K H)^T + K R K^T`` (O(n^3), ~3 ms at
100 landmarks) and keeps a private identity ``_I`` that must be resized by hand when the state
grows (if stale, ``update()`` raises after modifying ``x``). The sparse update here evaluates
the same Joseph form expanded, ``P - K H P - (K H P)^T + K S K^T`` with ``S = H P H^T + R``, in
O(n^2). ``engine="filterpy"`` runs filterpy's class on the same linearisation instead; the tests
check that both agree to round-off.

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

import numpy as np

from features import LineslamError, Pose2, wrap_angle
from slam.models import line_residual, line_to_world, motion, observe_lines


class FilterError(LineslamError):
    """The filter could not perform an operation (the state is left unchanged)."""


class LineEKF:
    """EKF over the robot pose and line landmarks.

    Parameters
    ----------
    pose0 : (3,) array_like
        Initial robot pose (x, y, theta), world frame.
    P0 : (3, 3) array_like
        Its covariance.
    T_robot_laser : Pose2
        The laser's mounting pose on the robot.
    engine : {"sparse", "filterpy"}
        Update implementation (see the module docstring).
    psd_check : {"cheap", "full", "off"}
        After each update: "cheap" checks finite values and non-negative variances (the sparse
        update is exactly symmetric by construction); "full" also runs a Cholesky factorisation
        of P (O(n^3)); "off" checks nothing.
    bias0, bias_cov0 : (B,) and (B, B) array_like, optional
        Prior of the scanner parameters carried as states (none by default).
    fej : bool
        First-estimates Jacobians (see the module docstring).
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
        #: number of scanner-parameter states, and where the landmarks start in x
        self.n_bias = nb
        self.offset = 3 + nb
        self.x = np.concatenate((pose0, bias0))
        self.P = np.zeros((3 + nb, 3 + nb))
        self.P[:3, :3] = P0
        self.P[3:, 3:] = bias_cov0
        self.fej = bool(fej)
        self.first_landmarks = np.zeros((0, 2))  # FEJ: each landmark's first estimate
        self.first_position = pose0[:2].copy()  # FEJ: p_{k|k-1}, the last predicted position
        self.T_robot_laser = T_robot_laser
        if engine not in ("sparse", "filterpy"):
            raise FilterError(f"unknown EKF engine {engine!r}; choose sparse or filterpy")
        if psd_check not in ("cheap", "full", "off"):
            raise FilterError(f"unknown psd_check {psd_check!r}; choose cheap, full or off")
        self.engine = engine
        self.psd_check = psd_check
        self.last_nis: float = float("nan")
        self.last_dof: int = 0

    # --- state access --------------------------------------------------------------------------

    @property
    def n_landmarks(self) -> int:
        return (self.x.size - self.offset) // 2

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
        return self.x[self.offset :].reshape(-1, 2).copy()

    def landmark_cov(self, j: int) -> np.ndarray:
        k = self.offset + 2 * j
        return self.P[k : k + 2, k : k + 2].copy()

    # --- prediction ----------------------------------------------------------------------------

    def predict(self, delta, cov_delta) -> None:
        """Move the robot by an odometry increment ``delta`` (robot frame) with covariance
        ``cov_delta``; block-sparse: P_rr <- F P_rr F^T + F_u Q F_u^T, P_rm <- F P_rm."""
        delta, cov_delta = _checked(delta, cov_delta, 3, "predict: the odometry increment")
        new_pose, F, Fu = motion(self.x[:3], delta)
        if self.fej:  # the position difference of first estimates: p_{k+1|k} - p_{k|k-1}
            step = new_pose[:2] - self.first_position
            F = F.copy()
            F[0, 2], F[1, 2] = -step[1], step[0]
            self.first_position = new_pose[:2].copy()
        self.last_F = F  # the propagation Jacobian used (for analyses such as observability)
        P_rr = F @ self.P[:3, :3] @ F.T + Fu @ cov_delta @ Fu.T
        P_rm = F @ self.P[:3, 3:]
        self.x[:3] = new_pose
        self.P[:3, :3] = 0.5 * (P_rr + P_rr.T)
        self.P[:3, 3:] = P_rm
        self.P[3:, :3] = P_rm.T

    # --- update --------------------------------------------------------------------------------

    def _linearise(self, pairs, sensitivities=None):
        """Stacked innovation, the non-zero columns of H and H restricted to them.
        ``sensitivities`` (k, 2, B): each observation's Jacobian w.r.t. the bias states."""
        k = len(pairs)
        o, nb = self.offset, self.n_bias
        ids = np.array([int(j) for j, _, _ in pairs])
        if np.any(ids < 0) or np.any(ids >= self.n_landmarks):
            raise FilterError("update refers to a landmark that does not exist")
        landmarks, slot = np.unique(ids, return_inverse=True)
        cols = np.concatenate((np.arange(o), (o + 2 * landmarks[:, None] + np.arange(2)).ravel()))
        lines = self.landmarks()[ids]
        z_hat, H_pose, H_line = observe_lines(self.x[:3], lines, self.T_robot_laser)
        if self.fej:  # Jacobians at each landmark's first estimate
            _, H_pose, H_line = observe_lines(
                self.x[:3], self.first_landmarks[ids], self.T_robot_laser
            )
        H = np.zeros((k, 2, cols.size))
        H[:, :, :3] = H_pose
        if nb:
            if sensitivities is None or np.shape(sensitivities) != (k, 2, nb):
                raise FilterError(
                    f"an update with {nb} bias states needs (k, 2, {nb}) sensitivities"
                )
            J_b = np.asarray(sensitivities, dtype=float)
            H[:, :, 3:o] = J_b
            z_hat = z_hat + J_b @ self.x[3:o]
        rows = np.arange(k)
        H[rows, :, o + 2 * slot] = H_line[:, :, 0]
        H[rows, :, o + 1 + 2 * slot] = H_line[:, :, 1]
        z = np.array([z for _, z, _ in pairs], dtype=float)
        nu = line_residual(z, z_hat).ravel()
        R = np.zeros((2 * k, 2 * k))
        for i, (_, _, R_i) in enumerate(pairs):
            R[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = R_i
        return nu, cols, H.reshape(2 * k, cols.size), R, z_hat.ravel()

    def innovation(self, pairs, sensitivities=None):
        """``(nu, S)`` of a stacked update, without changing anything (used for gating)."""
        nu, cols, H, R, _ = self._linearise(pairs, sensitivities)
        S = H @ self.P[np.ix_(cols, cols)] @ H.T + R
        return nu, S

    def update(self, pairs, sensitivities=None) -> float:
        """One stacked EKF update with ``pairs = [(landmark j, z (2,), R (2, 2)), ...]`` (and,
        with bias states, each line's sensitivity (2, B) in ``sensitivities``).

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
            if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R_i))):
                raise FilterError("update got a non-finite measurement or covariance")
        nu, cols, H, R, z_hat = self._linearise(pairs, sensitivities)
        S = H @ self.P[np.ix_(cols, cols)] @ H.T + R
        try:  # both engines: the innovation covariance must be positive definite
            np.linalg.cholesky(0.5 * (S + S.T))
        except np.linalg.LinAlgError:
            raise FilterError("innovation covariance is not positive definite") from None
        if self.engine == "filterpy":
            x_new, P_new, S = self._filterpy_update(nu, cols, H, R, z_hat)
        else:
            x_new, P_new, S = self._sparse_update(nu, cols, H, R)
        x_new[2] = wrap_angle(x_new[2])
        x_new[self.offset :: 2] = wrap_angle(x_new[self.offset :: 2])
        self._check(x_new, P_new)
        nis = float(nu @ np.linalg.solve(S, nu))
        self.x, self.P = x_new, P_new
        self.last_nis, self.last_dof = nis, nu.size
        return nis

    def _sparse_update(self, nu, cols, H, R):
        PHt = self.P[:, cols] @ H.T  # (n, 2k)
        S = H @ PHt[cols] + R
        S = 0.5 * (S + S.T)
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise FilterError("innovation covariance is not positive definite") from None
        del L  # S is positive definite: its (small) inverse is well defined
        K = PHt @ np.linalg.inv(S)
        x_new = self.x + K @ nu
        # Joseph form, expanded: P - K H P - (K H P)^T + K S K^T. With A = K (H P - S K^T / 2)
        # this is P - A - A^T: one n x 2k x n product, and exactly symmetric.
        A = K @ (PHt.T - 0.5 * (S @ K.T))
        P_new = self.P - A
        P_new -= A.T
        return x_new, P_new, S

    def _filterpy_update(self, nu, cols, H_small, R, z_hat):
        from filterpy.kalman import ExtendedKalmanFilter

        n = self.x.size
        H = np.zeros((H_small.shape[0], n))
        H[:, cols] = H_small
        ekf = ExtendedKalmanFilter(dim_x=n, dim_z=H.shape[0])
        ekf.x = self.x.copy()
        ekf.P = self.P.copy()
        z = z_hat + nu  # the measurement as filterpy sees it; residual() wraps the angles

        def residual(a, b):
            r = a - b
            r[0::2] = wrap_angle(r[0::2])
            return r

        try:
            ekf.update(z, lambda _x: H, lambda _x: z_hat, R=R, residual=residual)
        except np.linalg.LinAlgError:
            raise FilterError("innovation covariance is singular") from None
        P_new = 0.5 * (ekf.P + ekf.P.T)
        return ekf.x.copy(), P_new, ekf.S.copy()

    def _check(self, x_new, P_new) -> None:
        if self.psd_check == "off":
            return
        if not (np.all(np.isfinite(x_new)) and np.all(np.isfinite(P_new))):
            raise FilterError("update produced non-finite values; state left unchanged")
        diag = np.diag(P_new)
        if np.any(diag < -1e-12 * max(1.0, float(np.max(np.abs(diag))))):
            raise FilterError(
                "covariance lost positive semi-definiteness (negative variance); "
                "state left unchanged"
            )
        if self.psd_check == "full":
            try:
                np.linalg.cholesky(P_new + 1e-12 * np.eye(P_new.shape[0]) * max(1.0, diag.max()))
            except np.linalg.LinAlgError:
                raise FilterError(
                    "covariance lost positive semi-definiteness; state left unchanged"
                ) from None

    # --- augmentation --------------------------------------------------------------------------

    def add_landmark(self, z, R, sensitivity=None) -> int:
        """Add the landmark seen as sensor line ``z`` with covariance ``R`` (and, with bias
        states, the line's sensitivity (2, B)); returns its index.

        The new line is ``g(pose, z - J_b b)``, so ``P_new = [[P, P Gx^T], [Gx P, Gx P_xx Gx^T +
        Gz R Gz^T]]`` where Gx = [G_pose, -G_z J_b] touches only the robot pose and the bias
        states (the new line depends on them and the measurement only).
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
        line_w, G_pose, G_z = line_to_world(self.x[:3], z, self.T_robot_laser)
        G = np.hstack((G_pose, -G_z @ J_b))  # w.r.t. [pose, bias]
        n = self.x.size
        cross = G @ self.P[:o, :]  # Gx P, (2, n)
        P_ll = G @ self.P[:o, :o] @ G.T + G_z @ R @ G_z.T
        P_new = np.empty((n + 2, n + 2))
        P_new[:n, :n] = self.P
        P_new[n:, :n] = cross
        P_new[:n, n:] = cross.T
        P_new[n:, n:] = 0.5 * (P_ll + P_ll.T)
        self.x = np.concatenate((self.x, line_w))
        self.P = P_new
        self.first_landmarks = np.vstack((self.first_landmarks, line_w))
        return self.n_landmarks - 1

    # --- metrics -------------------------------------------------------------------------------

    def pose_nees(self, true_pose) -> float:
        """World-frame pose NEES with the heading error wrapped, against the filter's P_rr."""
        e = np.asarray(self.x[:3] - np.asarray(true_pose, dtype=float))
        e[2] = wrap_angle(e[2])
        return float(e @ np.linalg.solve(self.P[:3, :3], e))


def _check_covariance(C: np.ndarray, what: str) -> None:
    """A small covariance must be finite, symmetric and positive semi-definite."""
    if not np.all(np.isfinite(C)):
        raise FilterError(f"{what} is not finite")
    if not np.allclose(C, C.T, rtol=1e-9, atol=1e-15):
        raise FilterError(f"{what} is not symmetric")
    if np.min(np.linalg.eigvalsh(0.5 * (C + C.T))) < -1e-12 * max(1.0, float(np.max(np.abs(C)))):
        raise FilterError(f"{what} is not positive semi-definite")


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

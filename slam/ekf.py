"""EKF-SLAM with line landmarks.

The state is ``[x, y, theta, alpha_1, d_1, ..., alpha_L, d_L]`` (world frame). Prediction is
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
    """

    def __init__(self, pose0, P0, T_robot_laser: Pose2, engine="sparse", psd_check="cheap"):
        pose0 = np.asarray(pose0, dtype=float)
        P0 = np.asarray(P0, dtype=float)
        if pose0.shape != (3,) or P0.shape != (3, 3):
            raise FilterError("LineEKF needs a (3,) start pose and a (3, 3) covariance")
        _check_covariance(P0, "P0")
        self.x = pose0.copy()
        self.P = P0.copy()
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
        return (self.x.size - 3) // 2

    @property
    def pose(self) -> np.ndarray:
        return self.x[:3].copy()

    @property
    def pose_cov(self) -> np.ndarray:
        return self.P[:3, :3].copy()

    def landmark(self, j: int) -> np.ndarray:
        return self.x[3 + 2 * j : 5 + 2 * j].copy()

    def landmarks(self) -> np.ndarray:
        return self.x[3:].reshape(-1, 2).copy()

    def landmark_cov(self, j: int) -> np.ndarray:
        k = 3 + 2 * j
        return self.P[k : k + 2, k : k + 2].copy()

    # --- prediction ----------------------------------------------------------------------------

    def predict(self, delta, cov_delta) -> None:
        """Move the robot by an odometry increment ``delta`` (robot frame) with covariance
        ``cov_delta``; block-sparse: P_rr <- F P_rr F^T + F_u Q F_u^T, P_rm <- F P_rm."""
        delta, cov_delta = _checked(delta, cov_delta, 3, "predict: the odometry increment")
        new_pose, F, Fu = motion(self.x[:3], delta)
        P_rr = F @ self.P[:3, :3] @ F.T + Fu @ cov_delta @ Fu.T
        P_rm = F @ self.P[:3, 3:]
        self.x[:3] = new_pose
        self.P[:3, :3] = 0.5 * (P_rr + P_rr.T)
        self.P[:3, 3:] = P_rm
        self.P[3:, :3] = P_rm.T

    # --- update --------------------------------------------------------------------------------

    def _linearise(self, pairs):
        """Stacked innovation, the non-zero columns of H and H restricted to them."""
        k = len(pairs)
        ids = np.array([int(j) for j, _, _ in pairs])
        if np.any(ids < 0) or np.any(ids >= self.n_landmarks):
            raise FilterError("update refers to a landmark that does not exist")
        landmarks, slot = np.unique(ids, return_inverse=True)
        cols = np.concatenate(([0, 1, 2], (3 + 2 * landmarks[:, None] + np.arange(2)).ravel()))
        z_hat, H_pose, H_line = observe_lines(self.x[:3], self.landmarks()[ids], self.T_robot_laser)
        H = np.zeros((k, 2, cols.size))
        H[:, :, :3] = H_pose
        rows = np.arange(k)
        H[rows, :, 3 + 2 * slot] = H_line[:, :, 0]
        H[rows, :, 4 + 2 * slot] = H_line[:, :, 1]
        z = np.array([z for _, z, _ in pairs], dtype=float)
        nu = line_residual(z, z_hat).ravel()
        R = np.zeros((2 * k, 2 * k))
        for i, (_, _, R_i) in enumerate(pairs):
            R[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = R_i
        return nu, cols, H.reshape(2 * k, cols.size), R, z_hat.ravel()

    def innovation(self, pairs):
        """``(nu, S)`` of a stacked update, without changing anything (used for gating)."""
        nu, cols, H, R, _ = self._linearise(pairs)
        S = H @ self.P[np.ix_(cols, cols)] @ H.T + R
        return nu, S

    def update(self, pairs) -> float:
        """One stacked EKF update with ``pairs = [(landmark j, z (2,), R (2, 2)), ...]``.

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
        nu, cols, H, R, z_hat = self._linearise(pairs)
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
        x_new[3::2] = wrap_angle(x_new[3::2])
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

    def add_landmark(self, z, R) -> int:
        """Add the landmark seen as sensor line ``z`` with covariance ``R``; returns its index.

        ``P_new = [[P, P Gx^T], [Gx P, Gx Pxx Gx^T + Gz R Gz^T]]`` where Gx touches only the
        robot pose (the new line depends on the pose and the measurement only).
        """
        z, R = _checked(z, R, 2, "add_landmark: the line")
        line_w, G_pose, G_z = line_to_world(self.x[:3], z, self.T_robot_laser)
        n = self.x.size
        cross = G_pose @ self.P[:3, :]  # Gx P, (2, n)
        P_ll = G_pose @ self.P[:3, :3] @ G_pose.T + G_z @ R @ G_z.T
        P_new = np.empty((n + 2, n + 2))
        P_new[:n, :n] = self.P
        P_new[n:, :n] = cross
        P_new[:n, n:] = cross.T
        P_new[n:, n:] = 0.5 * (P_ll + P_ll.T)
        self.x = np.concatenate((self.x, line_w))
        self.P = P_new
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

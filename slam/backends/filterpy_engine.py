"""The EKF's ``filterpy`` engine: filterpy's ``ExtendedKalmanFilter`` end to end over the whole
state (its dense predict and its update on the filter's linearisation)."""

from __future__ import annotations

import numpy as np

from features import wrap_angle
from slam.core.estimator import FilterError


class FilterpyEngine:
    """filterpy's ``ExtendedKalmanFilter`` over the whole state, kept across steps and resized
    here, in one place, when the state grows (its identity ``_I``, ``F`` and ``Q`` must follow
    ``dim_x``). The caller's ``x`` and ``P`` are copied in before each call, so a failed call
    leaves the caller's state untouched."""

    def __init__(self, n: int):
        from filterpy.kalman import ExtendedKalmanFilter

        class MotionEKF(ExtendedKalmanFilter):
            """``predict_x`` applies the motion model's prediction of the pose."""

            new_pose = None

            def predict_x(self, u=0):
                self.x = self.x.copy()
                self.x[:3] = self.new_pose

        self.kf = MotionEKF(dim_x=n, dim_z=2)
        self.resize(n)

    def resize(self, n: int) -> None:
        kf = self.kf
        kf.dim_x = n
        kf._I = np.eye(n)
        kf.F = np.eye(n)
        kf.Q = np.zeros((n, n))

    def predict(self, x, P, new_pose, F_pose, Q_pose):
        kf = self.kf
        kf.x, kf.P = x.copy(), P.copy()
        kf.F[:3, :3] = F_pose
        kf.Q[:3, :3] = Q_pose
        kf.new_pose = new_pose
        kf.predict()
        return kf.x, kf.P

    def update(self, x, P, z, H, z_hat, R):
        kf = self.kf
        kf.x, kf.P = x.copy(), P.copy()

        def residual(a, b):  # the angle innovations wrapped
            r = a - b
            r[0::2] = wrap_angle(r[0::2])
            return r

        try:
            kf.update(z, lambda _x: H, lambda _x: z_hat, R=R, residual=residual)
        except np.linalg.LinAlgError:
            raise FilterError("innovation covariance is singular") from None
        return kf.x.copy(), 0.5 * (kf.P + kf.P.T), kf.S.copy()

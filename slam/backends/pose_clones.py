"""Past pose estimates of a filter with their cross-covariance to its state: what gives an
EKF the joint covariance of two of its poses (the relative-pose NEES of a filter)."""

from __future__ import annotations

import numpy as np

from slam.core.estimator import FilterError


class PoseClones:
    """Past pose estimates of a filter, frozen as the filter reported them, with the
    cross-covariance ``C = Cov(e_clone, e_state)`` of their errors with the state's error.

    A frozen clone is a state the filter never corrects (its gain rows are zero), so its own
    covariance stays as it was and only ``C`` (3 rows per clone) moves with the filter: a
    prediction ``e_pose <- F e_pose + w`` gives ``C[:, pose] <- C[:, pose] Fᵀ``; an update
    ``e <- (I - K H) e - K v``, for any gain K, gives ``C <- C - (C Hᵀ) Kᵀ`` (H on the
    observed columns); a new landmark ``e_line = G e_head + (noise)`` gets the columns ``C_head
    Gᵀ``, a new correlated bias state zero columns (independent of the past); the correlated
    states' transition ``u <- f u + noise`` scales their columns by f. The joint covariance of
    a clone and the current pose, ``[[P_clone, C_pose], [C_poseᵀ, P_pose]]``, is then that of
    the two poses as reported (the relative-pose NEES of a filter)."""

    def __init__(self, n: int):
        self.ids: list[int] = []
        self.poses = np.zeros((0, 3))
        self.covs = np.zeros((0, 3, 3))
        self.cross = np.zeros((0, n))
        self._next = 0

    def __len__(self) -> int:
        return len(self.ids)

    def add(self, pose, cov, cross) -> int:
        self.ids.append(self._next)
        self.poses = np.vstack((self.poses, pose))
        self.covs = np.concatenate((self.covs, np.asarray(cov)[None]))
        self.cross = np.vstack((self.cross, cross))
        self._next += 1
        return self.ids[-1]

    def _slot(self, clone: int) -> int:
        try:
            return self.ids.index(int(clone))
        except ValueError:
            raise FilterError(f"no pose clone {clone}") from None

    def get(self, clone: int):
        k = self._slot(clone)
        return self.poses[k].copy(), self.covs[k].copy(), self.cross[3 * k : 3 * k + 3].copy()

    def remove(self, clone: int) -> None:
        k = self._slot(clone)
        del self.ids[k]
        self.poses = np.delete(self.poses, k, axis=0)
        self.covs = np.delete(self.covs, k, axis=0)
        self.cross = np.delete(self.cross, np.s_[3 * k : 3 * k + 3], axis=0)

    def propagate(self, F) -> None:
        if self.ids:
            self.cross[:, :3] = self.cross[:, :3] @ F.T

    def scaled(self, idx, f) -> np.ndarray:
        """The cross-covariance with the states ``idx`` scaled by ``f`` (a new array)."""
        cross = self.cross.copy()
        if self.ids:
            cross[:, idx] *= f
        return cross

    def updated(self, cross, cols, H, K) -> np.ndarray:
        return cross - (cross[:, cols] @ H.T) @ K.T

    def add_landmark(self, G, head: int, lines_end: int, sources: int) -> None:
        """The columns of a new landmark (``G`` its Jacobian w.r.t. the state's first
        ``head`` entries) inserted at ``lines_end``, and ``sources`` zero columns of its
        correlated bias state at the end."""
        C = self.cross
        line = C[:, :head] @ G.T
        tail = np.zeros((C.shape[0], sources))
        self.cross = np.hstack((C[:, :lines_end], line, C[:, lines_end:], tail))

"""The trace observer: keeps, step by step, the finished values a rerun recording shows.

It is handed each step after the recipe has run (``on_step(k, step, record, slam)``), reads
the record and the map it is shown, and computes no estimate.
"""

from __future__ import annotations

import time

import numpy as np

from features import Pose2

#: line classes of the recording: matched, new landmark, not used
MATCHED, NEW_LANDMARK, UNUSED = 0, 1, 2


class TraceObserver:
    """Keeps, per step, the scan points and the extracted segments carried into the world with
    the *estimated* pose, their class (matched, new, unused), the observations as world lines
    with covariances — and every ``map_every`` steps (and at the end) a snapshot of the
    landmarks, their marginal covariances and extents. ``seconds`` is the time it took."""

    def __init__(self, map_every: int = 10):
        self.map_every = map_every
        self.seconds = 0.0
        self.data: dict[str, list] = {
            k: []
            for k in (
                "step",
                "scan_points",
                "line_segments",
                "line_classes",
                "obs_world",
                "obs_covs",
                "map_step",
                "map_lines",
                "map_covs",
                "map_extents",
            )
        }

    def on_step(self, k, step, record, slam) -> None:
        start = time.perf_counter()
        T_world_laser = Pose2(*record.pose).compose(slam.T_robot_laser)
        points = step.scan.points()
        points = points[np.all(np.isfinite(points), axis=1)]
        d = self.data
        d["step"].append(k)
        d["scan_points"].append(T_world_laser.transform_points(points))
        d["line_segments"].append(
            [T_world_laser.transform_points(ln.endpoints) for ln in record.lines]
        )
        classes = np.where(
            record.created, NEW_LANDMARK, np.where(record.landmarks >= 0, MATCHED, UNUSED)
        )
        d["line_classes"].append(classes.astype(int))
        obs, covs = slam.lines_in_world(record.lines, record.pose)
        d["obs_world"].append(obs)
        d["obs_covs"].append(covs)
        if k % self.map_every == 0:
            self._snapshot(k, slam)
        self.seconds += time.perf_counter() - start

    def _snapshot(self, k, slam) -> None:
        estimator = slam.estimator
        lo, hi = slam.extents.arrays()
        self.data["map_step"].append(k)
        self.data["map_lines"].append(estimator.landmarks())
        self.data["map_covs"].append(list(estimator.landmark_covs()))
        self.data["map_extents"].append(np.column_stack((lo, hi)) if len(lo) else np.zeros((0, 2)))

    def finish(self, slam) -> None:
        last = self.data["step"][-1] if self.data["step"] else 0
        if not self.data["map_step"] or self.data["map_step"][-1] != last:
            self._snapshot(last, slam)

"""What a rerun recording shows of a run, read from each finished step.

:func:`step_values` and :func:`map_values` read a step's record and the map it is shown (they
compute no estimate); the trace observer keeps them for a recording written after the run,
the live observer (:mod:`viz.live`) sends them as the run goes.
"""

from __future__ import annotations

import time

import numpy as np

from features import Pose2

#: line classes of the recording: matched, new landmark, not used
MATCHED, NEW_LANDMARK, UNUSED = 0, 1, 2

STEP_KEYS = ("scan_points", "line_segments", "line_classes", "obs_world", "obs_covs")
MAP_KEYS = ("map_lines", "map_covs", "map_extents", "map_closures")


def step_values(step, record, slam) -> dict:
    """One step's scan points and extracted segments carried into the world with the
    *estimated* pose, their class (matched, new, unused) and the observations as world lines
    with covariances (the keys :data:`STEP_KEYS`)."""
    T_world_laser = Pose2(*record.pose).compose(slam.T_robot_laser)
    points = step.scan.points()
    points = points[np.all(np.isfinite(points), axis=1)]
    classes = np.where(
        record.created, NEW_LANDMARK, np.where(record.landmarks >= 0, MATCHED, UNUSED)
    )
    obs, covs = slam.lines_in_world(record.lines, record.pose)
    return {
        "scan_points": T_world_laser.transform_points(points),
        "line_segments": [T_world_laser.transform_points(ln.endpoints) for ln in record.lines],
        "line_classes": classes.astype(int),
        "obs_world": obs,
        "obs_covs": covs,
    }


def map_values(slam) -> dict:
    """The map as it stands (the keys :data:`MAP_KEYS`), as the recipe gives it in the world
    (``slam.map_snapshot()``: one row per wall — its landmark's line and covariance and its
    extent — and the loop closures found so far as (C, 2, 2) segments)."""
    return slam.map_snapshot()


class TraceObserver:
    """Keeps, per step, :func:`step_values` — and every ``map_every`` steps (and at the end)
    :func:`map_values` — for a recording written after the run. ``seconds`` is the time it
    took."""

    def __init__(self, map_every: int = 10):
        self.map_every = map_every
        self.seconds = 0.0
        self.data: dict[str, list] = {k: [] for k in ("step", *STEP_KEYS, "map_step", *MAP_KEYS)}

    def on_step(self, k, step, record, slam) -> None:
        start = time.perf_counter()
        self.data["step"].append(k)
        for key, value in step_values(step, record, slam).items():
            self.data[key].append(value)
        if k % self.map_every == 0:
            self._snapshot(k, slam)
        self.seconds += time.perf_counter() - start

    def _snapshot(self, k, slam) -> None:
        self.data["map_step"].append(k)
        for key, value in map_values(slam).items():
            self.data[key].append(value)

    def finish(self, slam) -> None:
        last = self.data["step"][-1] if self.data["step"] else 0
        if not self.data["map_step"] or self.data["map_step"][-1] != last:
            self._snapshot(last, slam)

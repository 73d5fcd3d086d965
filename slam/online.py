"""Mapping a stream of scans as they come: live from a scanner, or again from a recording.

Without odometry the motion model is a random walk: each scan predicts a zero increment with
a large process noise (line-only SLAM). The same loop serves ``lineslam online`` and the replay
of its recordings, so a replay reproduces the online map bit for bit.
"""

from __future__ import annotations

import time

import numpy as np

from features import ExtractionConfig, Pose2, Scan, extract_lines
from sensors.odometry import Odometry, OdometryModel, relative_pose

#: Random-walk process noise per scan (x, y in m^2, theta in rad^2): 10 cm and 3° per scan.
RANDOM_WALK = np.diag([0.1**2, 0.1**2, np.radians(3.0) ** 2])


class LiveMapper:
    """One mapping session: feeds scans to a back end and keeps its history and timings."""

    def __init__(
        self,
        backend,
        extraction: ExtractionConfig,
        odometry_source=None,
        odometry_model: OdometryModel | None = None,
        observer=None,
        arrival=None,
    ):
        self.backend, self.extraction = backend, extraction
        self.odometry_source, self.observer, self.arrival = odometry_source, observer, arrival
        self.model = OdometryModel() if odometry_model is None else odometry_model
        self.previous_pose = None
        self.processing: list[float] = []
        self.latency: list[float] = []
        self.history = {k: [] for k in ("pose", "cov", "nis", "dof", "stamp")}
        # load the compiled kernels now, not inside the first scan's processing time
        angles = np.linspace(-np.pi / 2, np.pi / 2, 361)
        extract_lines(Scan(angles, 2.0 / np.maximum(np.cos(angles), 0.2)), extraction)

    @property
    def received(self) -> int:
        return len(self.history["pose"])

    def _odometry(self, scan: Scan):
        pose = None if self.odometry_source is None else self.odometry_source.pose_at(scan.stamp)
        if self.received == 0:
            odometry = None
        elif pose is not None and self.previous_pose is not None:
            delta = relative_pose(Pose2(*self.previous_pose), Pose2(*pose))
            odometry = Odometry(scan.stamp, delta, self.model.increment_covariance(delta))
        else:
            odometry = Odometry(scan.stamp, np.zeros(3), RANDOM_WALK)
        if pose is not None:
            self.previous_pose = pose
        return odometry

    def step(self, scan: Scan) -> None:
        t0 = time.perf_counter()
        lines = extract_lines(scan, self.extraction)  # extract
        record = self.backend.step(self._odometry(scan), lines)  # predict, associate, update
        self.processing.append(time.perf_counter() - t0)
        if self.arrival is not None:
            self.latency.append(time.time() - self.arrival())
        if self.observer is not None:
            self.observer.on_step(self.received, _Step(scan), lines, record, self.backend)
        for key, value in (
            ("pose", record.pose),
            ("cov", record.pose_cov),
            ("nis", record.nis),
            ("dof", record.nis_dof),
            ("stamp", scan.stamp),
        ):
            self.history[key].append(value)

    def statistics(self, runtime_s: float, interrupted: bool) -> dict:
        if self.observer is not None and self.received:
            self.observer.finish(self.backend)
        ekf = self.backend.ekf
        return {
            "result": self._result() if self.received else None,
            "scans_received": self.received,
            "interrupted": interrupted,
            "landmarks": ekf.n_landmarks,
            "runtime_s": runtime_s,
            "mean_processing_ms": 1e3 * float(np.mean(self.processing))
            if self.processing
            else None,
            # the mean includes the first scan's one-off loading of the EKF's compiled kernels
            "median_processing_ms": 1e3 * float(np.median(self.processing))
            if self.processing
            else None,
            "latency_ms_median": 1e3 * float(np.median(self.latency)) if self.latency else None,
            "pose": ekf.pose.tolist(),
            "map": ekf.landmarks().tolist(),
        }

    def _result(self):
        from slam.run import RunResult

        ekf = self.backend.ekf
        L = ekf.n_landmarks
        lo, hi = self.backend.extents.arrays()
        estimate = np.array(self.history["pose"])
        return RunResult(
            stamps=np.array(self.history["stamp"]),
            estimate=estimate,
            estimate_cov=np.array(self.history["cov"]),
            truth=None,
            odometry_poses=estimate,
            nis=np.array(self.history["nis"], dtype=float),
            nis_dof=np.array(self.history["dof"]),
            landmarks=ekf.landmarks(),
            landmark_covs=np.array([ekf.landmark_cov(j) for j in range(L)]).reshape(L, 2, 2),
            extents=np.column_stack((lo, hi)) if L else np.zeros((0, 2)),
            landmark_labels=np.full(L, -1),
            association_correct=0,
            association_total=0,
            association_possible=0,
            runtime_s=0.0,
            lines_per_step=0.0,
        )


def map_scans(scans, backend, extraction: ExtractionConfig, status=None, **options) -> dict:
    """Feed every scan of ``scans`` to ``backend`` (``options``: see :class:`LiveMapper`);
    returns the session's statistics, with ``result`` (a RunResult without truth). Ctrl-C ends
    the session and keeps what was mapped."""
    mapper = LiveMapper(backend, extraction, **options)
    start = time.perf_counter()
    interrupted = False
    try:
        for scan in scans:
            mapper.step(scan)
            if status is not None:
                status(mapper.received, backend)
    except KeyboardInterrupt:
        interrupted = True
    return mapper.statistics(time.perf_counter() - start, interrupted)


class _Step:
    """What an observer reads of a live step: its scan (there is no truth)."""

    def __init__(self, scan):
        self.scan = scan
        self.truth_pose = None
        self.wall_ids = None

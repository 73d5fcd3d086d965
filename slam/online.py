"""Mapping a stream of scans as they come: live from a scanner, or again from a recording.

Without odometry the motion model is a random walk: each scan predicts a zero increment with
a large process noise (line-only SLAM). The same loop serves ``lineslam online`` and the replay
of its recordings, so a replay reproduces the online map bit for bit.
"""

from __future__ import annotations

import time

import numpy as np

from features import ExtractionConfig, extract_lines
from sensors.odometry import Odometry

#: Random-walk process noise per scan (x, y in m^2, theta in rad^2): 10 cm and 3° per scan.
RANDOM_WALK = np.diag([0.1**2, 0.1**2, np.radians(3.0) ** 2])


def map_scans(
    scans,
    backend,
    extraction: ExtractionConfig,
    status=None,
    arrival=None,
    odometry_source=None,
    odometry_model=None,
    observer=None,
) -> dict:
    """Feed every scan of ``scans`` to ``backend``; returns the run's statistics.
    ``arrival()`` (live only) gives the host time at which the current scan's last byte was
    read, for the latency from the last byte to the updated map. ``odometry_source`` (an
    :class:`sensors.recording.OdometryFollower`) gives the robot's pose at each scan's stamp:
    the increments between consecutive scans, with ``odometry_model``'s covariance, replace the
    random walk. ``observer`` (a :class:`slam.run.TraceObserver`) sees every step; the
    returned ``result`` (a :class:`slam.run.RunResult` without truth) lets it finish a trace."""
    from features import Pose2
    from sensors.odometry import OdometryModel, relative_pose

    model = OdometryModel() if odometry_model is None else odometry_model
    previous_pose = None
    from features import Scan

    # load the compiled kernels now, not inside the first scan's processing time
    angles = np.linspace(-np.pi / 2, np.pi / 2, 361)
    extract_lines(Scan(angles, 2.0 / np.maximum(np.cos(angles), 0.2)), extraction)
    processing = []
    latency = []
    poses, covs, nis, dofs, stamps = [], [], [], [], []
    received = 0
    start = time.perf_counter()
    for scan in scans:
        t0 = time.perf_counter()
        lines = extract_lines(scan, extraction)
        pose = None if odometry_source is None else odometry_source.pose_at(scan.stamp)
        if received == 0:
            odometry = None
        elif pose is not None and previous_pose is not None:
            delta = relative_pose(Pose2(*previous_pose), Pose2(*pose))
            odometry = Odometry(scan.stamp, delta, model.increment_covariance(delta))
        else:
            odometry = Odometry(scan.stamp, np.zeros(3), RANDOM_WALK)
        if pose is not None:
            previous_pose = pose
        record = backend.step(odometry, lines)
        processing.append(time.perf_counter() - t0)
        poses.append(record.pose)
        covs.append(record.pose_cov)
        nis.append(record.nis)
        dofs.append(record.nis_dof)
        stamps.append(scan.stamp)
        if observer is not None:
            observer.on_step(received, _Step(scan), lines, record, backend)
        if arrival is not None:
            latency.append(time.time() - arrival())
        received += 1
        if status is not None:
            status(received, backend)
    if observer is not None and received:
        observer.finish(backend)
    result = _result(stamps, poses, covs, nis, dofs, backend) if received else None
    return {
        "result": result,
        "scans_received": received,
        "landmarks": backend.ekf.n_landmarks,
        "runtime_s": time.perf_counter() - start,
        "mean_processing_ms": 1e3 * float(np.mean(processing)) if processing else None,
        # the mean includes the first scan's one-off loading of the EKF's compiled kernels
        "median_processing_ms": 1e3 * float(np.median(processing)) if processing else None,
        "latency_ms_median": 1e3 * float(np.median(latency)) if latency else None,
        "pose": backend.ekf.pose.tolist(),
        "map": backend.ekf.landmarks().tolist(),
    }


class _Step:
    """What an observer reads of a live step: its scan (there is no truth)."""

    def __init__(self, scan):
        self.scan = scan
        self.truth_pose = None
        self.wall_ids = None


def _result(stamps, poses, covs, nis, dofs, backend):
    from slam.run import RunResult

    ekf = backend.ekf
    L = ekf.n_landmarks
    lo, hi = backend.extents.arrays()
    estimate = np.array(poses)
    return RunResult(
        stamps=np.array(stamps),
        estimate=estimate,
        estimate_cov=np.array(covs),
        truth=None,
        odometry_poses=estimate,
        nis=np.array(nis, dtype=float),
        nis_dof=np.array(dofs),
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

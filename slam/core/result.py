"""What a finished run holds: :class:`RunResult`, the product of :func:`slam.pipeline.run`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RunResult:
    """A finished run. Shapes: K steps, L landmarks, B bias states; world frame, SI units.

    ``estimate`` (K, 3) and ``estimate_cov`` (K, 3, 3) are each step's pose and covariance
    (a smoother's after :meth:`~slam.core.estimator.Estimator.finish`); ``truth`` (K, 3) exists in
    simulation and for logs with a reference; ``odometry_poses`` (K, 3) is dead reckoning from
    the first estimate; ``nis``/``nis_dof`` (K,) per step; ``landmarks`` (L, 2) in the world
    form (d >= 0), their ``landmark_covs`` (L, 2, 2), ``extents`` (L, 2) the span each was seen
    over, along its line from the foot of the world origin, and ``landmark_labels`` (L,) the true
    line each was created from (-1 unknown); association counts are scored against the truth
    where the source knows each beam's wall; ``step_seconds`` (K,) each step's processing time.

    The estimator holds each landmark in its local form about a reference point
    (:mod:`slam.core.models`): ``landmarks_local``, ``landmark_covs_local`` and
    ``landmark_refs`` are those, the well-conditioned ones wherever the world origin lies. The
    map's walls are ``walls`` (S, 2, 2): the segments the landmarks' observations covered
    (:func:`slam.core.walls.wall_segments`, with the poses of ``estimate``), ``wall_owner`` (S,)
    the landmark of each and ``wall_intervals`` (S, 2) each one's span in the coordinate of
    ``extents``.
    """

    stamps: np.ndarray
    estimate: np.ndarray
    estimate_cov: np.ndarray
    truth: np.ndarray | None
    odometry_poses: np.ndarray
    nis: np.ndarray
    nis_dof: np.ndarray
    landmarks: np.ndarray
    landmark_covs: np.ndarray
    extents: np.ndarray
    landmark_labels: np.ndarray
    association_correct: int
    association_total: int
    association_possible: int
    runtime_s: float
    lines_per_step: float
    #: the back end's own pose NEES per step (gtsam: body-frame error against its marginal)
    nees_pose: np.ndarray | None = None
    #: (K, B) and (K, B, B): the bias states' estimate and covariance after each step
    bias: np.ndarray | None = None
    bias_cov: np.ndarray | None = None
    #: the true values of the bias parameters (simulation), by name
    bias_truth: dict | None = None
    step_seconds: np.ndarray | None = None
    #: what the scan-matching front end did (None without one)
    front_end: dict | None = None
    #: what the loop closer did (None without one)
    loop_closure: dict | None = None
    #: what the factor graph did (None for a filter): its pose variables, the landmarks it
    #: merged into another of the same wall, and the diverged updates it re-solved
    graph: dict | None = None
    #: the run was ended by Ctrl-C (a live session) and holds what was mapped until then
    interrupted: bool = False
    #: (K, 3) each step's pose as the estimator had it at that step, where ``estimate`` is a
    #: smoother's re-solved trajectory (None where the two are the same)
    estimate_as_it_was: np.ndarray | None = None
    landmarks_local: np.ndarray | None = None
    landmark_covs_local: np.ndarray | None = None
    landmark_refs: np.ndarray | None = None
    walls: np.ndarray | None = None
    wall_owner: np.ndarray | None = None
    wall_intervals: np.ndarray | None = None

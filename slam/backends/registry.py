"""The estimators by name: the one list that the CLI, the sweep and the tests read.

Each :class:`EstimatorSpec` names an :class:`~slam.core.estimator.Estimator`, says what it is, and
builds it from plain arguments. Nothing outside this module dispatches on an estimator's name.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from features import LineslamError, Pose2
from slam.frontend.association import Extents
from slam.backends.ekf import EKFEstimator
from slam.core.estimator import INITIAL_POSE_COV, CorrelatedBias, Estimator
from slam.backends.graph import GraphEstimator


@dataclass(frozen=True)
class EstimatorOptions:
    """The options an estimator may read: the EKF's engine and update mode, the graph's
    robust kernel (each estimator ignores the others)."""

    ekf_engine: str = "sparse"
    update_mode: str = "stacked"
    robust: str = "none"


@dataclass(frozen=True)
class EstimatorSpec:
    """A named estimator: what it is, which :class:`EstimatorOptions` it reads, whether
    ``lineslam online`` offers it (``live``), whether it holds past poses and so takes loop
    constraints (``pose_constraints``), whether it can *consider* the correlated bias states
    (``consider``: a filter's Schmidt-Kalman gain; a graph estimates every variable it holds),
    and how it is built."""

    name: str
    description: str
    reads: frozenset[str]
    live: bool
    pose_constraints: bool
    consider: bool
    build: Callable[..., Estimator]


def _ekf(fej: bool):
    def build(
        pose0, T_robot_laser, bias_prior, options: EstimatorOptions, extents, correlated
    ) -> Estimator:
        return EKFEstimator(
            pose0,
            INITIAL_POSE_COV,
            T_robot_laser,
            bias_prior=bias_prior,
            fej=fej,
            engine=options.ekf_engine,
            update_mode=options.update_mode,
            correlated=correlated,
        )

    return build


def _graph(smooth: bool):
    def build(
        pose0, T_robot_laser, bias_prior, options: EstimatorOptions, extents, correlated
    ) -> Estimator:
        if correlated is not None and correlated.consider:
            raise LineslamError(
                "the consider treatment of the correlated bias is a filter's (Schmidt-Kalman): "
                "use the ekf or ekf-fej back end, or --noise correlated"
            )
        return GraphEstimator(
            pose0,
            T_robot_laser,
            robust=options.robust,
            bias_prior=bias_prior,
            smooth=smooth,
            extents=extents,
            correlated=correlated,
        )

    return build


_EKF_OPTIONS = frozenset({"ekf_engine", "update_mode"})
_GRAPH_OPTIONS = frozenset({"robust"})
ESTIMATORS: dict[str, EstimatorSpec] = {
    spec.name: spec
    for spec in (
        EstimatorSpec("ekf", "the EKF", _EKF_OPTIONS, True, False, True, _ekf(False)),
        EstimatorSpec(
            "ekf-fej",
            "the EKF with first-estimates Jacobians",
            _EKF_OPTIONS,
            True,
            False,
            True,
            _ekf(True),
        ),
        EstimatorSpec(
            "isam2", "gtsam iSAM2 (online)", _GRAPH_OPTIONS, True, True, False, _graph(False)
        ),
        EstimatorSpec(
            "batch",
            "gtsam iSAM2, then the whole graph by batch Levenberg-Marquardt",
            _GRAPH_OPTIONS,
            False,
            True,
            False,
            _graph(True),
        ),
    )
}
#: every estimator's name, in the order of :data:`ESTIMATORS`
ESTIMATOR_NAMES = tuple(ESTIMATORS)
#: the estimators that can map live
LIVE_ESTIMATORS = tuple(name for name, spec in ESTIMATORS.items() if spec.live)


def estimator_spec(name: str) -> EstimatorSpec:
    """The spec named ``name``; a :class:`~features.LineslamError` for an unknown name."""
    try:
        return ESTIMATORS[name]
    except KeyError:
        raise LineslamError(
            f"unknown back end {name!r}; choose one of {', '.join(ESTIMATOR_NAMES)}"
        ) from None


def build_estimator(
    name: str,
    pose0,
    T_robot_laser: Pose2,
    bias_prior: tuple | None = None,
    options: EstimatorOptions | None = None,
    extents: Extents | None = None,
    correlated: CorrelatedBias | None = None,
) -> Estimator:
    """The estimator ``name`` starting at ``pose0`` (its covariance
    :data:`~slam.core.estimator.INITIAL_POSE_COV`); ``extents`` is the map's, which the graph
    reads to choose the marginals it refreshes; ``correlated`` the landmarks' correlated bias
    model (the ``correlated`` policies)."""
    spec = estimator_spec(name)
    return spec.build(
        np.asarray(pose0, dtype=float),
        T_robot_laser,
        bias_prior,
        EstimatorOptions() if options is None else options,
        Extents() if extents is None else extents,
        correlated,
    )

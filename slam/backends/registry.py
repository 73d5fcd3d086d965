"""The estimators by name: the one list that the CLI, the sweep and the tests read.

Each :class:`EstimatorSpec` names an :class:`~slam.core.estimator.Estimator` class, says what it
is, and builds it from plain arguments; what else it can do (hold loop constraints, clone
poses) is read from the capability protocols its class derives from
(:class:`~slam.core.estimator.PoseGraph`, :class:`~slam.core.estimator.PoseCloning`). Nothing
outside this module dispatches on an estimator's name.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from features import LineslamError, Pose2
from slam.backends.ekf import EKFEstimator
from slam.backends.graph import GraphEstimator
from slam.backends.options import EKFConfig, GraphConfig
from slam.core.estimator import (
    INITIAL_POSE_COV,
    CorrelatedBias,
    Estimator,
    PoseCloning,
    PoseGraph,
)
from slam.core.extents import Extents


@dataclass(frozen=True)
class EstimatorOptions:
    """The options an estimator may read: the EKF's section and the graph's (each estimator
    reads its own, :attr:`EstimatorSpec.reads`)."""

    ekf: EKFConfig = field(default_factory=EKFConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)


@dataclass(frozen=True)
class EstimatorSpec:
    """A named estimator: what it is, its class, which section of :class:`EstimatorOptions`
    it reads (``reads``), whether ``lineslam online`` offers it (``live``), whether it can
    *consider* the correlated bias states (``consider``: a filter's Schmidt-Kalman gain; a
    graph estimates every variable it holds), and how it is built."""

    name: str
    description: str
    cls: type
    reads: str
    live: bool
    consider: bool
    build: Callable[..., Estimator]

    @property
    def pose_constraints(self) -> bool:
        """Whether it holds past poses and so takes loop constraints (:class:`PoseGraph`)."""
        return PoseGraph in self.cls.__mro__  # declared by deriving from it

    @property
    def pose_cloning(self) -> bool:
        """Whether it can clone poses for a filter's relative poses (:class:`PoseCloning`)."""
        return PoseCloning in self.cls.__mro__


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
            engine=options.ekf.engine,
            update_mode=options.ekf.update,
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
            options=options.graph,
            bias_prior=bias_prior,
            smooth=smooth,
            extents=extents,
            correlated=correlated,
        )

    return build


ESTIMATORS: dict[str, EstimatorSpec] = {
    spec.name: spec
    for spec in (
        EstimatorSpec("ekf", "the EKF", EKFEstimator, "ekf", True, True, _ekf(False)),
        EstimatorSpec(
            "ekf-fej",
            "the EKF with first-estimates Jacobians",
            EKFEstimator,
            "ekf",
            True,
            True,
            _ekf(True),
        ),
        EstimatorSpec(
            "isam2", "gtsam iSAM2 (online)", GraphEstimator, "graph", True, False, _graph(False)
        ),
        EstimatorSpec(
            "batch",
            "gtsam iSAM2, then the whole graph by batch Levenberg-Marquardt",
            GraphEstimator,
            "graph",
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

"""The options of the back ends, one frozen section each (SI units, radians): what the EKF
(:class:`EKFConfig`) and the factor graph (:class:`GraphConfig`) read. They are the ``[ekf]``
and ``[graph]`` sections of :class:`slam.config.SlamConfig`."""

from __future__ import annotations

import math
from dataclasses import dataclass

from features import LineslamError

#: the EKF's implementations: our block-sparse one, or filterpy's ExtendedKalmanFilter
EKF_ENGINES = ("sparse", "filterpy")
#: one stacked update per scan, or one update per line
UPDATE_MODES = ("stacked", "sequential")
#: robust kernels on the whitened line errors: none, Huber (k = 1.345), Cauchy (k = 2.3849)
ROBUST_KERNELS = ("none", "huber", "cauchy")


@dataclass(frozen=True)
class EKFConfig:
    """The EKF's ``engine`` (:data:`EKF_ENGINES`) and ``update`` mode (:data:`UPDATE_MODES`)."""

    engine: str = "sparse"
    update: str = "stacked"

    def __post_init__(self) -> None:
        if self.engine not in EKF_ENGINES:
            raise LineslamError(
                f"unknown EKF engine {self.engine!r}; choose one of {', '.join(EKF_ENGINES)}"
            )
        if self.update not in UPDATE_MODES:
            raise LineslamError(
                f"unknown update mode {self.update!r}; choose one of {', '.join(UPDATE_MODES)}"
            )


@dataclass(frozen=True)
class GraphConfig:
    """What the factor graph (iSAM2 and batch) reads.

    ``robust``: the kernel on the line factors (:data:`ROBUST_KERNELS`).
    ``marginal_radius`` (m): landmarks farther than this from the robot keep their last
    marginal (50 m is the PLS's and the LMS's maximum range); ``marginal_every``: those nearby
    but not observed are refreshed every this many steps.
    ``joint_gate``: the joint test of the gate reads the joint marginal of the pose and the
    candidate landmarks (their cross-covariances); without it, each block's own marginal.
    ``relinearize_beyond`` (m, m, rad): a loop constraint that disagrees with the estimate by
    more than this relinearises the graph at once.
    ``merge_probability``, ``merge_gap`` (m), ``merge_sd`` (m, rad): after loop constraints,
    two landmarks are one wall when their difference is within this chi-square probability
    (2 dof) of their joint marginal, their mapped segments overlap or lie within
    ``merge_gap`` of each other along the line, and both are known to ``merge_sd`` (d, alpha):
    a young landmark's wide marginal passes the gate with any wall near it.
    ``divergence``: an update whose new factors end with a chi-square per dimension above
    this has diverged (10⁴ standard deviations; a sane update ends near 1); it is re-solved in
    batch at most ``max_recoveries`` times, after which the run ends with a one-line error
    instead of re-solving all of itself at every scan.
    """

    robust: str = "none"
    marginal_radius: float = 50.0
    marginal_every: int = 20
    joint_gate: bool = True
    relinearize_beyond: tuple[float, float, float] = (0.05, 0.05, 0.02)
    merge_probability: float = 0.999
    merge_gap: float = 0.0
    merge_sd: tuple[float, float] = (0.05, math.radians(1.0))
    divergence: float = 1e8
    max_recoveries: int = 3

    def __post_init__(self) -> None:
        if self.robust not in ROBUST_KERNELS:
            raise LineslamError(
                f"unknown robust kernel {self.robust!r}; choose one of {', '.join(ROBUST_KERNELS)}"
            )
        if not (self.marginal_radius > 0 and self.marginal_every >= 1):
            raise LineslamError("the graph needs marginal_radius > 0 and marginal_every >= 1")
        if not 0.0 < self.merge_probability < 1.0:
            raise LineslamError("the graph's merge_probability must be in (0, 1)")
        if not (self.divergence > 0 and self.max_recoveries >= 0 and self.merge_gap >= 0):
            raise LineslamError(
                "the graph needs divergence > 0, max_recoveries >= 0 and merge_gap >= 0"
            )

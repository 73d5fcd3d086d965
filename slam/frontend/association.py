"""Data association of extracted lines with line landmarks.

Individual compatibility of a line i and a landmark j needs both

1. the chi-square gate: ``nu^T S^-1 nu <= chi2_2(gate_probability)`` for the (alpha, d)
   innovation ``nu`` with ``S = H P H^T + R``;
2. the overlap rule: projected on the landmark's line, the observed segment (its end points
   carried into the world with the current pose estimate) must overlap the landmark's extent or
   lie within ``max_gap`` of it. Two collinear walls across a doorway (gap <= max_gap, 1.5 m by
   default) are one landmark; walls far apart along the same infinite line are not;
3. the offset rule: both end points must lie within ``max_offset + 1.5 sigma`` of the landmark's
   line, sigma combining the pose's position and heading uncertainty (at the end point's range)
   and the landmark's d and alpha variances (alpha at the point's distance along the line).
   The (alpha, d) gate alone lets a short segment of a parallel wall a door recess (30 cm)
   behind pass, because a short segment's angle is uncertain; in Cartesian terms its end points
   are plainly off the line.

``nn`` picks, for each line, the compatible landmark with the smallest distance, and skips a line
whose best two candidates are both compatible and within ``ambiguity_margin`` of each other.
``jcbb`` (Neira & Tardós 2001) finds the largest jointly compatible set of pairings for the whole
scan (joint chi-square test on the stacked innovation, which accounts for the shared pose),
smallest joint distance among equals. A set is compatible when its own joint distance passes
its gate; unlike the textbook search it is not also held to the smaller gates of its prefixes
in line order, so which sets count does not depend on the order of the lines.

Lines shorter than ``min_match_length`` (0.6 m) are not used at all: their angle is too
uncertain to tell a wall from the parallel back of a door recess 30 cm behind it.

A line that matches nothing becomes a new landmark only if it is long and dense enough and no
landmark is even loosely compatible with it (``novelty_probability`` gate); otherwise it is
skipped, not forced.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from features import FeatureError
from slam.core.extents import Extents
from slam.core.models import mount_array
from slam.core.statistics import chi2_quantile

NEW = -1  # a new landmark
SKIP = -2  # ambiguous or too weak: not used
#: nearest neighbour with an ambiguity test, or joint compatibility branch and bound
ASSOCIATION_METHODS = ("nn", "jcbb")

#: How many joint tests JCBB's search of sets tested whole may make for one scan before the
#: scan is searched as the textbook JCBB does (every prefix held to its own gate, a far
#: smaller tree). On the shared raw logs (ACES, FR079, Intel) a scan needed at most 1,000, 99 %
#: of them at most 100; the search of sets tested whole grows exponentially with the lines
#: that have two candidates each (26 such lines: seconds), the budget's 20,000 take some 30 ms.
JCBB_BUDGET = 20000


@dataclass(frozen=True)
class AssociationConfig:
    """The association's rules (module docstring; SI units): ``method``
    (:data:`ASSOCIATION_METHODS`), the chi-square ``gate_probability`` (2 dof) and the looser
    ``novelty_probability`` a new landmark must not pass with any, the overlap rule's ``max_gap``,
    the offset rule's ``max_offset`` plus ``offset_sigmas`` standard deviations, ``nn``'s
    ``ambiguity_margin``, the length and beams a line needs to become a landmark
    (``min_new_length``, ``min_new_points``) and to be used at all (``min_match_length``)."""

    method: str = "jcbb"
    gate_probability: float = 0.999
    novelty_probability: float = 0.999999
    max_gap: float = 1.5
    max_offset: float = 0.1
    offset_sigmas: float = 1.5
    ambiguity_margin: float = 2.0
    min_new_length: float = 0.8
    min_new_points: int = 12
    min_match_length: float = 0.6

    def __post_init__(self) -> None:
        if self.method not in ASSOCIATION_METHODS:
            raise FeatureError(
                f"unknown association method {self.method!r}; "
                f"choose one of {', '.join(ASSOCIATION_METHODS)}"
            )
        for p in (self.gate_probability, self.novelty_probability):
            if not 0.0 < p < 1.0:
                raise FeatureError("association probabilities must be in (0, 1)")
        if not (self.max_offset > 0 and self.offset_sigmas > 0 and self.max_gap >= 0):
            raise FeatureError(
                "association needs max_offset > 0, offset_sigmas > 0 and max_gap >= 0"
            )

    @property
    def gate(self) -> float:
        return chi2_quantile(self.gate_probability, 2)

    @property
    def novelty_gate(self) -> float:
        return chi2_quantile(self.novelty_probability, 2)


@dataclass
class Association:
    """Per line: the landmark index, NEW or SKIP; and the individual distances used."""

    assignment: np.ndarray
    d2: np.ndarray  # (m, L) individual Mahalanobis distances (inf where not compatible)
    #: (m, 2, B) the lines' sensitivities to the filter's bias states (None without any)
    sensitivities: np.ndarray | None = None


def individual_compatibility(view, z, R, endpoints_world, extents: Extents, config):
    """(m, L) Mahalanobis distances, inf where the overlap or offset rule fails; and the raw
    distances (compiled: :func:`slam.core.kernels.compatibility`)."""
    from slam.core import kernels as _kernels

    m, L = z.shape[0], view.n_landmarks
    if L == 0:
        return np.full((m, 0), np.inf), np.full((m, 0), np.inf)
    lo, hi = extents.arrays()
    return _kernels.compatibility(
        np.ascontiguousarray(view.x[:3]),
        view.P,
        np.ascontiguousarray(z, dtype=float),
        np.ascontiguousarray(R, dtype=float),
        np.ascontiguousarray(endpoints_world, dtype=float),
        view.landmarks(),
        lo,
        hi,
        mount_array(view.T_robot_laser),
        float(config.max_gap),
        float(config.max_offset),
        float(config.offset_sigmas),
        int(view.offset),
        view.refs,
    )


def associate(view, lines, endpoints_world, extents: Extents, config: AssociationConfig):
    """Assign each extracted line (``LineFeature``) to a landmark, NEW or SKIP, against an
    estimator's Gaussian ``view`` (a :class:`slam.core.estimator.GaussianMap`)."""
    m = len(lines)
    if m == 0:
        return Association(np.zeros(0, dtype=int), np.zeros((0, view.n_landmarks)))
    z = np.array([[ln.alpha, ln.d] for ln in lines])
    R = np.array([ln.cov for ln in lines])
    J_b = bias_sensitivities(view, lines)
    if J_b is not None:
        # the individual gate sees the bias states as extra measurement noise about their
        # estimate (their cross-covariances with pose and map are left out: a gate, not an
        # update); the joint test of JCBB uses the exact innovation covariance
        z_gate = z - J_b @ view.bias
        R_gate = R + J_b @ view.bias_cov @ np.swapaxes(J_b, 1, 2)
    else:
        z_gate, R_gate = z, R
    roots = geometries = None
    if lines[0].bias_root is not None:
        # the correlated bias: the individual gate sees it at its stationary covariance
        # (conservative: it leaves out how the bias and the landmark it built are correlated);
        # the joint test reads the view's states where it holds them
        roots = np.array([ln.bias_root for ln in lines])
        geometries = np.array([ln.geometry for ln in lines])
        R_gate = R_gate + roots @ np.swapaxes(roots, 1, 2)
    d2, _ = individual_compatibility(view, z_gate, R_gate, endpoints_world, extents, config)
    compatible = d2.copy()  # for the novelty test, short lines included
    short = np.array([ln.length < config.min_match_length for ln in lines])
    d2[short] = np.inf  # too short to tell a wall from a parallel one a recess behind it
    gate = config.gate
    if config.method == "jcbb" and view.n_landmarks:
        # the joint test needs the cross-covariances of the pose and the candidates
        candidates = np.flatnonzero(np.any(d2 <= gate, axis=0))
        assignment = _jcbb(view.joint(candidates), z, R, d2, gate, config, J_b, roots, geometries)
    else:
        assignment = np.full(m, SKIP)
        for i in range(m):
            row = d2[i]
            if row.size == 0 or not np.any(row <= gate):
                continue
            order = np.argsort(row)
            best = order[0]
            if (
                row.size > 1
                and row[order[1]] <= gate
                and row[order[1]] - row[best] < config.ambiguity_margin
            ):
                continue  # two landmarks fit about equally well: ambiguous, skip
            assignment[i] = best
    for i in range(m):
        if assignment[i] != SKIP:
            continue
        matched_loosely = bool(np.any(compatible[i] <= config.novelty_gate))
        strong = (
            lines[i].length >= config.min_new_length and lines[i].n_points >= config.min_new_points
        )
        if strong and not matched_loosely:
            assignment[i] = NEW
    return Association(assignment, d2, J_b)


def bias_sensitivities(view, lines):
    """(m, 2, B) the lines' sensitivities to the view's bias states (None without any)."""
    if not view.n_bias:
        return None
    if any(ln.sensitivity is None for ln in lines):
        raise FeatureError(
            "a filter with bias states needs lines extracted with the bias-state policy"
        )
    return np.array([ln.sensitivity for ln in lines])


def _jcbb(view, z, R, d2, gate, config, J_b=None, roots=None, geometries=None) -> np.ndarray:
    """Joint compatibility branch and bound over the individually compatible candidates.

    Every candidate pairing is linearised once per scan: the stacked innovation of all of
    them and its covariance ``S = H P H^T + R`` (R block-diagonal per pairing), so that the
    joint test of any set of pairings is a slice of both. The search is compiled
    (:func:`slam.core.kernels.jcbb_search`): each line's candidates in the order of their
    individual distance, then the line unpaired; a set's Cholesky factor grows by the rows of
    its newest pairing. Two pairings of one line never meet in a set, so the cross-block
    between them (which would lack the line's own noise) is never read."""
    from slam.core import kernels as _kernels

    m = z.shape[0]
    order = np.argsort(d2, axis=1)
    counts = np.count_nonzero(d2 <= gate, axis=1)
    if not counts.any():
        return np.full(m, SKIP)
    flat_lines = np.repeat(np.arange(m), counts)
    flat_landmarks = np.concatenate([order[i, : counts[i]] for i in range(m)])
    cand_rows = np.full((m, max(1, int(counts.max()))), -1, dtype=np.int64)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    for i in range(m):  # each pairing's first row in the stacked innovation
        cand_rows[i, : counts[i]] = 2 * (starts[i] + np.arange(counts[i]))
    nu_all, S_all = view.innovation(
        [(int(j), z[i], R[i]) for i, j in zip(flat_lines, flat_landmarks, strict=True)],
        None if J_b is None else J_b[flat_lines],
        None if roots is None else roots[flat_lines],
        None if geometries is None else geometries[flat_lines],
    )
    thresholds = np.array(
        [0.0] + [chi2_quantile(config.gate_probability, 2 * p) for p in range(1, m + 1)]
    )
    search = (
        np.ascontiguousarray(S_all, dtype=float),
        np.ascontiguousarray(nu_all, dtype=float),
        cand_rows,
        counts.astype(np.int64),
        thresholds,
    )
    chosen, complete = _kernels.jcbb_search(*search, True, JCBB_BUDGET)
    if not complete:  # too many sets to test whole: the textbook search, prefixes held too
        chosen, _ = _kernels.jcbb_search(*search, False, -1)
    assignment = np.full(m, SKIP)
    paired = chosen >= 0
    assignment[paired] = order[np.flatnonzero(paired), chosen[paired]]
    return assignment

"""Scans to lines with honest uncertainty: :func:`extract_lines`.

The recipe, one step a call:
valid beams -> runs (adaptive breakpoints) -> pieces (iterative end-point split) -> merged
collinear neighbours, each fitted in polar coordinates (eqs. 7-11) -> filtered by size ->
boundary points moved to the closer neighbour -> end beams that are not the line's cut ->
lines seen only beyond the incidence the model covers dropped -> systematic bounds (sec. 2.2)
-> covariance chosen by the noise policy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from statistics import NormalDist

import numpy as np

from features.correlated_bias import bias_roots, observation_geometry
from features.errors import FeatureError
from features.noise import NoisePolicy, line_covariances
from features.polar_fit import MAX_RANGE, as_real
from features.scan import Scan
from features.segmentation import seam_start, segment_scan
from features.systematic import (
    CALIBRATED_INCIDENCE,
    SystematicBound,
    SystematicParams,
    bias_sensitivities,
    bounds_from_arrays,
    systematic_sources_batch,
)

#: Range noise of the PLS quantizer output used by the paper for eq. 11 (metres).
PLS_SIGMA_R = 0.024
#: The incidence within which a line of a real scanner needs a beam: any
#: (``ExtractionConfig.max_incidence``). The default, the ±70° the paper calibrated the PLS's
#: incidence error to, is the simulated PLS's, whose incidence error follows eqs. 23-24 beyond
#: that calibration while its bounds hold it at 70°. On real data dropping the lines seen only
#: beyond 70° gained nothing on FR079 (0.0327 m against 0.0328 m) or Intel (0.0201 against
#: 0.0191 m), cost ACES its long loops (0.050-0.052 m in three world frames against
#: 0.045-0.054 m), and took a cut, moved ACES read as a PLS's from 0.037 to 0.071 m
#: (docs/raw-logs.md)
UNCALIBRATED_INCIDENCE = 0.5 * math.pi


@dataclass(frozen=True, slots=True)
class ExtractionConfig:
    """Parameters of :func:`extract_lines`; defaults suit a SICK PLS (5 cm quanta, 0.5° beams).

    Attributes
    ----------
    min_range, max_range : float
        Returns outside ``(min_range, max_range)`` metres are "no return" (PLS: 50 m maximum).
    sigma_r : float or None
        Range noise (m) for eq. 11 and the breakpoint detector; 2.4 cm is the paper's value for
        the PLS (quantizer output). ``None`` estimates it per segment from the fit residuals
        (the breakpoint detector then uses 2.4 cm).
    breakpoint_lambda : float
        Adaptive breakpoint angle lambda (rad): the shallowest wall incidence (measured from the
        wall) that still counts as continuous; 10° (Borges & Aldon).
    split_threshold : float
        Iterative end-point split distance (m). 8 cm is about three times the PLS's combined
        noise and quantization spread; splits that noise causes are undone by the merge.
    merge_probability : float
        Two neighbouring pieces merge while the chi-square statistic (2 dof) of the difference of
        their (alpha, d) is below this quantile (0.999 -> 13.8).
    min_points : int
        Minimum number of beams of a line (at least 3).
    min_length : float
        Minimum length (m) between the projected end points.
    boundary_window : int
        How many points on each side of a boundary between touching segments may move to the
        other segment during boundary refinement, and how many end beams a segment may lose to
        ``own_beams``.
    max_incidence : float
        A line none of whose beams meets it within this incidence (rad, from its normal) is
        dropped: the paper calibrated its incidence error (eqs. 23-24, Fig. 6) to ±70°, the
        default, and beyond it a simulated line's error is not what its bounds say (the lines
        seen only at 75-80° fell outside their naive 3σ ellipse 37 % of the time, those with a
        beam within 50° 0.9 %; docs/architecture.md, step 6). ``pi / 2``: none is, as for a
        real scanner (:func:`pls_profile`, :data:`UNCALIBRATED_INCIDENCE`).
    own_beams : bool
        Cut a segment's end beams that are not its own: whose range misses the line of the
        other beams by more than their range noise (chi-square(1) at ``merge_probability``)
        plus their own systematic range error that the line does not carry allows (see
        :mod:`features.segmentation`). False: the segments as split, merged and refined.
    systematic : SystematicParams
        Parameters of the systematic error model (the paper's by default).
    policy : NoisePolicy
        Which covariance ``LineFeature.cov`` carries (see :mod:`features.noise`).
    """

    min_range: float = 0.05
    max_range: float = 50.0
    sigma_r: float | None = PLS_SIGMA_R
    breakpoint_lambda: float = math.radians(10.0)
    split_threshold: float = 0.08
    merge_probability: float = 0.999
    min_points: int = 8
    min_length: float = 0.3
    boundary_window: int = 4
    max_incidence: float = CALIBRATED_INCIDENCE
    own_beams: bool = True
    systematic: SystematicParams = field(default_factory=SystematicParams)
    policy: NoisePolicy = NoisePolicy.INFLATED

    def __post_init__(self) -> None:
        object.__setattr__(self, "policy", NoisePolicy.parse(self.policy))
        if not isinstance(self.systematic, SystematicParams):
            raise FeatureError(
                f"systematic must be a SystematicParams, got {type(self.systematic).__name__}"
            )
        for name in (
            "min_range",
            "max_range",
            "breakpoint_lambda",
            "split_threshold",
            "merge_probability",
            "min_length",
            "max_incidence",
        ):
            object.__setattr__(self, name, as_real(getattr(self, name), name))
        if self.sigma_r is not None:
            object.__setattr__(self, "sigma_r", as_real(self.sigma_r, "sigma_r"))
        if not (0.0 <= self.min_range < self.max_range <= MAX_RANGE):
            raise FeatureError(
                f"need 0 <= min_range < max_range <= {MAX_RANGE:g} m, got {self.min_range} "
                f"and {self.max_range}"
            )
        if self.sigma_r is not None and not (math.isfinite(self.sigma_r) and self.sigma_r > 0.0):
            raise FeatureError(f"sigma_r must be positive or None, got {self.sigma_r}")
        if not (0.0 < self.breakpoint_lambda < 0.5 * math.pi):
            raise FeatureError(
                f"breakpoint_lambda must be in (0, pi/2), got {self.breakpoint_lambda}"
            )
        if not self.split_threshold > 0.0:
            raise FeatureError(f"split_threshold must be positive, got {self.split_threshold}")
        if not (0.0 < self.merge_probability < 1.0):
            raise FeatureError(f"merge_probability must be in (0, 1), got {self.merge_probability}")
        if not (isinstance(self.min_points, int | np.integer) and 3 <= self.min_points <= 100000):
            raise FeatureError(f"min_points must be an integer >= 3, got {self.min_points!r}")
        if not (
            isinstance(self.boundary_window, int | np.integer) and 0 <= self.boundary_window <= 1000
        ):
            raise FeatureError(
                f"boundary_window must be a non-negative integer, got {self.boundary_window}"
            )
        if not self.min_length >= 0.0:
            raise FeatureError(f"min_length must be non-negative, got {self.min_length}")
        if not (0.0 < self.max_incidence <= 0.5 * math.pi):
            raise FeatureError(f"max_incidence must be in (0, pi/2], got {self.max_incidence}")

    @property
    def merge_chi2(self) -> float:
        """The chi-square(2) quantile: -2 ln(1 - p)."""
        return -2.0 * math.log1p(-self.merge_probability)

    @property
    def own_chi2(self) -> float:
        """The chi-square(1) quantile at ``merge_probability`` that an end beam's deleted
        residual is held to (10.83 at 0.999); 0 without ``own_beams``."""
        if not self.own_beams:
            return 0.0
        return NormalDist().inv_cdf(0.5 * (1.0 + self.merge_probability)) ** 2


@dataclass(frozen=True, slots=True)
class LineFeature:
    """One extracted line, in the sensor frame.

    Attributes
    ----------
    alpha, d : float
        Normal form (eq. 1): alpha in (-pi, pi] rad, d >= 0 m.
    cov_random : (2, 2) ndarray
        eq. 11 covariance of (alpha, d).
    bound : SystematicBound
        Worst-case systematic error (sec. 2.2) with its per-source parts.
    cov : (2, 2) ndarray
        The covariance the back end uses, chosen by ``policy``.
    endpoints : (2, 2) ndarray
        First and last beam's points projected on the line, rows (x, y), metres.
    indices : (n,) int ndarray
        Beam indices into the scan used by the fit, in scan order (ascending, except for a line
        that crosses the seam of a full-circle scan, e.g. ``[718, 719, 0, 1]``).
    n_points : int
        ``len(indices)``.
    sigma_r : float
        Range noise used in eq. 11.
    length : float
        Distance between the end points, metres.
    policy : NoisePolicy
        The policy that produced ``cov``.
    sensitivity : (2, 2) ndarray or None
        For the ``bias-state`` policy: d(alpha, d) / d(k, w), the line's Jacobian with respect to
        the scanner parameters the estimator carries (:func:`features.bias_sensitivities`);
        None for the other policies.
    bias_root : (2, S) ndarray or None
        For the ``correlated`` policies: ``L``, the signed error of each systematic source at
        its bound (constant, range, incidence, and tilt when the profile has one), the root of
        the stationary covariance of the line's systematic error
        (:func:`features.correlated_bias.bias_roots`); None for the other policies.
    geometry : (3,) ndarray or None
        For the ``correlated`` policies: the observation's geometry ``(d, r_1 / sqrt(cos
        beta_1), r_n / sqrt(cos beta_n))`` that sets the correlation of its systematic error
        with another observation (:func:`features.correlated_bias.observation_geometry`).
    """

    alpha: float
    d: float
    cov_random: np.ndarray
    bound: SystematicBound
    cov: np.ndarray
    endpoints: np.ndarray
    indices: np.ndarray
    n_points: int
    sigma_r: float
    length: float
    policy: NoisePolicy
    sensitivity: np.ndarray | None = None
    bias_root: np.ndarray | None = None
    geometry: np.ndarray | None = None


def pls_profile(
    policy: str | NoisePolicy = NoisePolicy.INFLATED, real: bool = False
) -> ExtractionConfig:
    """The PLS extraction profile (the defaults of :class:`ExtractionConfig`) with the noise
    policy ``policy``; a ``real`` scanner's (a live one, a recorded log) keeps lines at any
    incidence (:data:`UNCALIBRATED_INCIDENCE`)."""
    config = ExtractionConfig(policy=NoisePolicy.parse(policy))
    return replace(config, max_incidence=UNCALIBRATED_INCIDENCE) if real else config


def extract_lines(
    scan: Scan, config: ExtractionConfig | None = None, *, policy: NoisePolicy | str | None = None
) -> list[LineFeature]:
    """Extract straight lines with random and systematic uncertainty from one scan.

    Parameters
    ----------
    scan : Scan
        The scan (bearings in rad, ranges in m; non-finite or out-of-window ranges are ignored).
    config : ExtractionConfig, optional
        Segmentation and uncertainty parameters; defaults suit a PLS.
    policy : NoisePolicy or str, optional
        Overrides ``config.policy``: which covariance ``LineFeature.cov`` carries.

    Returns
    -------
    list of LineFeature
        In scan order. An empty list when the scan has no usable returns or no line passes the
        filters.

    Raises
    ------
    FeatureError (a ValueError)
        If ``scan`` is not a :class:`Scan` (e.g. mismatched arrays are rejected when the Scan is
        built) or the policy is unknown.
    """
    if not isinstance(scan, Scan):
        raise FeatureError(f"extract_lines expects a features.Scan, got {type(scan).__name__}")
    config = ExtractionConfig() if config is None else config
    chosen = config.policy if policy is None else NoisePolicy.parse(policy)
    return lines_with_policy(extract_geometry(scan, config), chosen)


@dataclass(frozen=True)
class LineGeometry:
    """What the extraction of one scan finds whatever the noise policy: the valid beams, the
    segments (``seg_s``/``seg_e`` into them), their fits with random covariances, end points,
    lengths and systematic sources and bounds. :func:`lines_with_policy` turns it into the
    lines of a policy."""

    beam_index: np.ndarray
    phi: np.ndarray
    seg_s: np.ndarray
    seg_e: np.ndarray
    alpha: np.ndarray
    d: np.ndarray
    cov_random: np.ndarray
    sigma: np.ndarray
    endpoints: np.ndarray
    length: np.ndarray
    sources: np.ndarray
    quant: np.ndarray
    bounds: list
    worst: np.ndarray


def extract_geometry(scan: Scan, config: ExtractionConfig) -> LineGeometry | None:
    """Steps 1–3 of :func:`extract_lines` that do not depend on the policy; None when the
    scan has no line."""
    # 1. the valid beams, in scan order
    beam_index = np.flatnonzero(scan.valid_mask(config.min_range, config.max_range))
    if beam_index.size < config.min_points:
        return None
    phi = scan.angles[beam_index]
    r = scan.ranges[beam_index]
    sigma_r = -1.0 if config.sigma_r is None else config.sigma_r
    sigma_break = PLS_SIGMA_R if config.sigma_r is None else config.sigma_r
    start = seam_start(phi, r, config.breakpoint_lambda, sigma_break)
    if start:  # a full-circle scan: start it at a breakpoint so no wall is cut at the seam
        beam_index = np.roll(beam_index, -start)
        phi, r = np.roll(phi, -start), np.roll(r, -start)
    phi, r = np.ascontiguousarray(phi), np.ascontiguousarray(r)

    # 2. runs -> pieces -> merged, refined segments -> Gauss-Newton fits, end points, filters
    seg_s, seg_e, alpha, d, cov_random, sigma, endpoints, length = segment_scan(
        phi, r, config, sigma_r, sigma_break
    )
    if alpha.size == 0:
        return None

    # 3. systematic bounds
    sources, quant = systematic_sources_batch(phi, alpha, d, seg_s, seg_e, config.systematic)
    bounds, worst = bounds_from_arrays(sources, quant, config.systematic.tilt != 0.0)
    return LineGeometry(
        beam_index,
        phi,
        seg_s,
        seg_e,
        alpha,
        d,
        cov_random,
        sigma,
        endpoints,
        length,
        sources,
        quant,
        bounds,
        worst,
    )


def lines_with_policy(geometry: LineGeometry | None, chosen: NoisePolicy) -> list[LineFeature]:
    """The lines of :func:`extract_geometry`'s result with the covariance of the policy
    ``chosen`` (and, for ``bias-state``, the sensitivities; for the ``correlated`` policies
    the roots and geometries)."""
    if geometry is None:
        return []
    g = geometry
    deterministic = g.sources[:, [0, 1, 2, 4], :]
    cov = line_covariances(g.cov_random, g.worst, deterministic, g.quant, chosen)
    sensitivity = (
        bias_sensitivities(g.phi, g.alpha, g.d, g.seg_s, g.seg_e)
        if chosen is NoisePolicy.BIAS_STATE
        else [None] * g.alpha.size
    )
    roots = geometry_of = [None] * g.alpha.size
    if chosen.correlated:
        with_tilt = "tilt" in g.bounds[0].names  # the profile's sources, in every scan
        roots = bias_roots(deterministic if with_tilt else deterministic[:, :3])
        geometry_of = observation_geometry(g.d, g.endpoints)
    features = []
    for j in range(g.alpha.size):
        indices = g.beam_index[g.seg_s[j] : g.seg_e[j]]
        features.append(
            LineFeature(
                alpha=float(g.alpha[j]),
                d=float(g.d[j]),
                cov_random=g.cov_random[j],
                bound=g.bounds[j],
                cov=cov[j],
                endpoints=g.endpoints[j],
                indices=indices,
                n_points=int(indices.size),
                sigma_r=float(g.sigma[j]),
                length=float(g.length[j]),
                policy=chosen,
                sensitivity=sensitivity[j],
                bias_root=roots[j],
                geometry=geometry_of[j],
            )
        )
    return features


@lru_cache(maxsize=64)
def _profile(config: ExtractionConfig) -> ExtractionConfig:
    """Everything of ``config`` but the policy (what the lines' geometry depends on)."""
    return replace(config, policy=NoisePolicy.NAIVE)


class SharedExtraction:
    """The same scans extracted under several noise policies (the pairs of one Monte Carlo
    draw): :func:`extract_geometry` once per scan and profile, :func:`lines_with_policy` per
    call — the lines are those of :func:`extract_lines`. It holds every scan it has seen (so
    that a scan's ``id`` cannot be reused while it is kept): one per run of scans."""

    def __init__(self) -> None:
        self._kept: dict[int, tuple[Scan, ExtractionConfig, LineGeometry | None]] = {}
        self.computed = 0  # geometries computed (the rest were shared)

    def __call__(self, scan: Scan, config: ExtractionConfig) -> list[LineFeature]:
        if not isinstance(scan, Scan):
            raise FeatureError(f"extract_lines expects a features.Scan, got {type(scan).__name__}")
        profile = _profile(config)
        entry = self._kept.get(id(scan))
        if entry is None or entry[0] is not scan or entry[1] != profile:
            entry = (scan, profile, extract_geometry(scan, config))
            self._kept[id(scan)] = entry
            self.computed += 1
        return lines_with_policy(entry[2], config.policy)

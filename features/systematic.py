"""Worst-case systematic line errors from systematic range errors (Diosi & Kleeman 2003, sec. 2.2).

Each source of systematic range error is treated separately, assuming the fitted line is the true
one: the bearings are normalised (``phi' = phi - alpha + pi/2``, the line becomes horizontal),
the source's range error ``dr_i`` is evaluated on the fitted line's ranges ``d / sin(phi'_i)`` at
the segment's bearings, and one Gauss-Newton step of the polar fit (eqs. 15-16) turns it into a
line error ``(d alpha, d d)``. The worst case is the sum of the absolute values over the sources.

Sources (range error model of eq. 32):

- ``constant``: ``dr_i = r_b``;
- ``range``: ``dr_i = k (r_i - r_min)``, eq. 20, ``r_min`` the closest fitted range;
- ``incidence``: ``dr_i = w |tan beta_i|``, eqs. 23-24;
- ``quantization``: ``dr_i = b sin(delta_i + eps)``, eqs. 29-30, extremised over the phase eps
  with eq. 31 (separately for d alpha and d d);
- ``tilt`` (optional, ``tilt != 0``): the laser plane pitched by ``tilt`` about the sensor's
  lateral axis with vertical walls; the exact range change, then eqs. 15-16.

The approximate closed forms eqs. 18-19 (constant), 21-22 (range) and 25-28 (incidence) are
implemented in :func:`closed_form_bound` and its per-source functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from features.errors import FeatureError
from features.fit_status import MIN_COS_INCIDENCE
from features.geometry import wrap_angle
from features.polar_fit import as_real, check_polar_arrays, kernels

SOURCES = ("constant", "range", "incidence", "quantization", "tilt")
#: The incidence range over which the paper calibrated its incidence term (sec. 4.1: the
#: target plane turned from -70° to +70°); beyond it ``w |tan beta|`` is extrapolated.
CALIBRATED_INCIDENCE = math.radians(70.0)
#: The scanner parameters the ``bias-state`` policy estimates, in state order: the range slope
#: ``k`` of ``dr = k r`` and the incidence coefficient ``w`` of ``dr = w |tan beta|``.
BIAS_PARAMETERS = ("k", "w")


@dataclass(frozen=True, slots=True)
class SystematicParams:
    """Parameters of the systematic range error model (eq. 32), SI units.

    Defaults are the paper's values (sec. 4.2): ``r_b = 5 cm`` constant bias, ``k = 0.03`` bias
    slope with range, ``w = 2 cm`` incidence coefficient, ``b = 0.17 cm`` quantization bias
    amplitude, ``q_r = 5 cm`` quantization step, no laser-plane tilt (radians). ``band_width``
    is the width of the PLS's signal bands in equivalent range (sec. 3.1; 1 m as
    :class:`sensors.pls_model.ScannerErrorModel` has it, ``inf`` for a scanner with one band):
    not part of the bounds, it sets how far the ``correlated`` noise policy carries a line's
    systematic error (:mod:`features.correlated_bias`).
    """

    r_b: float = 0.05
    k: float = 0.03
    w: float = 0.02
    b: float = 0.0017
    q_r: float = 0.05
    tilt: float = 0.0
    band_width: float = 1.0

    def __post_init__(self) -> None:
        for name in ("r_b", "k", "w", "b", "q_r", "tilt"):
            value = as_real(getattr(self, name), f"SystematicParams.{name}")
            if not math.isfinite(value):
                raise FeatureError(f"SystematicParams.{name} must be a finite number, got {value}")
            object.__setattr__(self, name, value)
        if self.q_r <= 0.0:
            raise FeatureError(f"SystematicParams.q_r must be positive, got {self.q_r}")
        band_width = as_real(self.band_width, "SystematicParams.band_width")
        if not band_width > 0.0:  # inf (one band) is allowed, nan and <= 0 are not
            raise FeatureError(
                f"SystematicParams.band_width must be positive (inf: one band), got {band_width}"
            )
        object.__setattr__(self, "band_width", band_width)
        if abs(self.tilt) >= 0.5 * math.pi:
            raise FeatureError(
                f"SystematicParams.tilt must be within (-pi/2, pi/2), got {self.tilt}"
            )


@dataclass(frozen=True, slots=True)
class SystematicBound:
    """Systematic error of one line.

    Attributes
    ----------
    names : tuple of str
        The sources, in order: constant, range, incidence, quantization (and tilt when the tilt
        is non-zero).
    vectors : (S, 2) ndarray
        Signed ``(d alpha, d d)`` per source (rad, m). For quantization the extreme of each
        component over the phase eps (eq. 31).
    alpha, d : float
        The worst case, the sum over sources of ``|d alpha|`` and of ``|d d|``.
    quantization_matrix : (2, 2) ndarray
        ``Q`` with ``(d alpha, d d)(eps) = Q @ (cos eps, sin eps)`` for the quantization source.
    """

    names: tuple
    vectors: np.ndarray = field(repr=False)
    alpha: float
    d: float
    quantization_matrix: np.ndarray = field(repr=False)

    @property
    def sources(self) -> dict:
        """``{source: (d alpha, d d)}``, signed, as design.md specifies."""
        return dict(zip(self.names, map(tuple, self.vectors.tolist()), strict=True))

    def source_vectors(self) -> np.ndarray:
        """(S, 2) signed per-source errors in the order of ``names``."""
        return self.vectors


def bounds_from_arrays(sources: np.ndarray, quant: np.ndarray, with_tilt: bool):
    """Kernel output ((m, 5, 2), (m, 2, 2)) -> list of :class:`SystematicBound` and the
    (m, 2) worst cases."""
    names = SOURCES if with_tilt else SOURCES[:4]
    used = sources[:, : len(names), :]
    worst = np.abs(used).sum(axis=1)
    bounds = [
        SystematicBound(names, used[j], a, d, quant[j]) for j, (a, d) in enumerate(worst.tolist())
    ]
    return bounds, worst


def bias_sensitivities(phi, alpha, d, starts, ends) -> np.ndarray:
    """(m, 2, 2) Jacobians of each segment's fitted line ``(alpha, d)`` (rows) with respect to the
    scanner parameters :data:`BIAS_PARAMETERS` (columns), by the one Gauss-Newton step of eqs.
    15-16 that sec. 2.2 uses for the bounds, evaluated for unit parameters.

    ``k`` is the slope of a range error ``k r`` over the whole range (as a scanner without
    signal bands has it): its column is the range source of eq. 20 (``k (r - r_min)``) plus
    ``r_min`` times the constant source, both for unit parameters. ``w``'s column is the
    incidence source of eqs. 23-24 for ``w = 1``. Both are exact derivatives of the one-step
    line error, which is linear in the range errors.
    """
    unit = SystematicParams(r_b=1.0, k=1.0, w=1.0, b=0.0, q_r=1.0)
    sources, _ = systematic_sources_batch(phi, alpha, d, starts, ends, unit)
    out = np.empty((len(starts), 2, 2))
    for j, (s, e) in enumerate(zip(starts, ends, strict=True)):
        cos_beta = np.cos(wrap_angle(phi[s:e] - alpha[j]))
        r_min = d[j] / np.max(cos_beta)  # the closest fitted range, as in the kernel
        out[j, :, 0] = sources[j, 1] + r_min * sources[j, 0]
        out[j, :, 1] = sources[j, 2]
    return out


def systematic_sources_batch(phi, alpha, d, starts, ends, params: SystematicParams):
    """Per-source errors for many segments of one bearing array (kernel call, no validation)."""
    return kernels().systematic_sources(
        phi,
        np.ascontiguousarray(alpha, dtype=float),
        np.ascontiguousarray(d, dtype=float),
        starts,
        ends,
        params.r_b,
        params.k,
        params.w,
        params.b,
        params.q_r,
        params.tilt,
    )


def systematic_bound(phi, r, alpha: float, d: float, params: SystematicParams | None = None):
    """Worst-case systematic error of the line (alpha, d) fitted to one segment (sec. 2.2).

    Parameters
    ----------
    phi, r : (n,) array_like
        The segment's bearings (rad) and measured ranges (m). The error model is evaluated on
        the *fitted* line's ranges at these bearings, as the paper prescribes; ``r`` is checked
        for consistency (same length, finite, positive).
    alpha, d : float
        The fitted line (normally from :func:`features.fit_line`).
    params : SystematicParams, optional
        Error-model parameters; the paper's by default.

    Returns
    -------
    SystematicBound
        Signed per-source errors (eqs. 15-16, 31) and the worst case (sum of absolute values).
    """
    phi, _ = check_polar_arrays(phi, r)
    params = _check_params(params)
    alpha, d = as_real(alpha, "alpha"), as_real(d, "d")
    if not (math.isfinite(alpha) and math.isfinite(d) and d > 0.0):
        raise FeatureError(f"the line must have finite alpha and d > 0, got ({alpha}, {d})")
    if np.any(np.cos(alpha - phi) <= MIN_COS_INCIDENCE):
        raise FeatureError(
            "the line is not in front of every beam of the segment (or is met at grazing incidence)"
        )
    starts = np.zeros(1, dtype=np.int64)
    ends = np.full(1, phi.size, dtype=np.int64)
    sources, quant = systematic_sources_batch(phi, [alpha], [d], starts, ends, params)
    if not (np.all(np.isfinite(sources)) and np.all(np.isfinite(quant))):
        raise FeatureError(
            "no systematic bound for this segment: its bearings do not determine a line "
            "(duplicate bearings) or the values overflow"
        )
    return bounds_from_arrays(sources, quant, params.tilt != 0.0)[0][0]


def _check_params(params) -> SystematicParams:
    if params is None:
        return SystematicParams()
    if not isinstance(params, SystematicParams):
        raise FeatureError(f"params must be a SystematicParams, got {type(params).__name__}")
    return params


# --- closed forms (sums replaced by integrals, eq. 17) -------------------------------------------


def _normalised_limits(phi_first: float, phi_last: float, alpha: float) -> tuple[float, float]:
    p1, pn = sorted(
        (
            wrap_angle(phi_first - alpha) + 0.5 * math.pi,
            wrap_angle(phi_last - alpha) + 0.5 * math.pi,
        )
    )
    if not (0.0 < p1 < pn < math.pi):
        raise FeatureError(
            "closed forms need a visible segment: normalised bearings within (0, pi) and "
            f"phi_1 < phi_n, got ({p1:.4f}, {pn:.4f})"
        )
    if pn - p1 < 1e-6:
        raise FeatureError("closed forms need a segment spanning more than 1e-6 rad")
    return p1, pn


def _abcd(p1: float, pn: float) -> tuple[float, float, float, float]:
    """A, B, C, D of eqs. 21-22 (integrals of the normal-equation sums over [phi_1, phi_n])."""
    s1, sn = math.sin(p1), math.sin(pn)
    cot1, cotn = 1.0 / math.tan(p1), 1.0 / math.tan(pn)
    A = 1.0 / (2.0 * s1 * s1) - 1.0 / (2.0 * sn * sn)
    B = 1.0 / s1 - 1.0 / sn
    C = (cot1**3 - cotn**3) / 3.0
    D = cot1 - cotn
    return A, B, C, D


def constant_bias_closed_form(p1: float, pn: float, d: float, r_b: float) -> tuple[float, float]:
    """Eqs. 18-19: line error from a constant range bias ``r_b`` (Cartesian regression route).

    ``p1 < pn`` are normalised bearings (line horizontal, alpha = pi/2), d in metres.
    """
    dphi = pn - p1
    G = math.sin(pn) - math.sin(p1)
    L = math.log(abs(math.sin(pn) / math.sin(p1)))
    cot1, cotn = 1.0 / math.tan(p1), 1.0 / math.tan(pn)
    dalpha = (
        -(r_b / d)
        * (dphi * G + L * (math.cos(pn) - math.cos(p1)))
        / (dphi**2 + dphi * (cotn - cot1) + L**2)
    )
    dd = (r_b * (math.cos(p1) - math.cos(pn) - dalpha * G) - d * dalpha * L) / dphi
    return dalpha, dd


def range_bias_closed_form(
    p1: float, pn: float, d: float, k: float, p_min: float
) -> tuple[float, float]:
    """Eqs. 21-22: line error from a bias ``k (r - r_min)`` growing with range (polar route).

    ``p_min`` is the normalised bearing of the closest range (the one nearest pi/2 in range).
    """
    A, B, C, D = _abcd(p1, pn)
    L = math.log(abs(math.tan(0.5 * pn) / math.tan(0.5 * p1)))
    sm = math.sin(p_min)
    den = A * A - C * D
    dalpha = k / sm * (B * D - A * L) / den
    dd = d * k * (A * (A - B / sm) - (D - L / sm) * C) / den
    return dalpha, dd


def incidence_bias_closed_form(p1: float, pn: float, d: float, w: float) -> tuple[float, float]:
    """Eqs. 25-28: line error from an incidence-angle bias ``w |tan beta|``.

    s = 1, t = 1 when the segment straddles the normal (p1 <= pi/2 <= pn); s = 1, t = -1 when
    both ends are below pi/2; s = -1, t = -1 when both are above.
    """
    half = 0.5 * math.pi
    if p1 <= half <= pn:
        s, t = 1.0, 1.0
    elif pn <= half:
        s, t = 1.0, -1.0
    else:
        s, t = -1.0, -1.0
    A, _, C, D = _abcd(p1, pn)
    s1, sn = math.sin(p1), math.sin(pn)
    E = -(t + 1.0) + 1.0 / s1 + t / sn  # eq. 27
    F = (  # eq. 28
        math.cos(p1) / (2.0 * s1 * s1)
        + t * math.cos(pn) / (2.0 * sn * sn)
        + 0.5 * math.log(abs(math.tan(0.5 * p1) / math.tan(0.5 * pn) ** (-t)))
    )
    den = A * A - C * D
    dalpha = w * s / d * (E * A - F * D) / den
    dd = w * s * (F * A - E * C) / den
    return dalpha, dd


def closed_form_bound(
    phi_first: float,
    phi_last: float,
    alpha: float,
    d: float,
    params: SystematicParams | None = None,
) -> dict:
    """Closed-form per-source errors (eqs. 18-19, 21-22, 25-28) of a segment's line.

    Parameters are the bearings of the segment's first and last beams (rad, sensor frame) and the
    fitted line. Returns ``{"constant": (dα, dd), "range": ..., "incidence": ...}``; there is no
    closed form for quantization (the paper notes Q makes the integral intractable).
    """
    params = _check_params(params)
    d = as_real(d, "d")
    if not (math.isfinite(d) and d > 0.0):
        raise FeatureError(f"closed forms need a line with d > 0, got d = {d}")
    p1, pn = _normalised_limits(
        as_real(phi_first, "phi_first"), as_real(phi_last, "phi_last"), as_real(alpha, "alpha")
    )
    p_min = min(max(0.5 * math.pi, p1), pn)  # closest range: bearing nearest the normal
    return {
        "constant": constant_bias_closed_form(p1, pn, d, params.r_b),
        "range": range_bias_closed_form(p1, pn, d, params.k, p_min),
        "incidence": incidence_bias_closed_form(p1, pn, d, params.w),
    }

"""The PLS range error model (Diosi & Kleeman 2003, sec. 3, eq. 32), built from its causes.

``Δr = r_b + k (r' - r_band) + w |tan β| + jump·[weaker band] + drift(t) + quantization`` where

- ``r_b`` — constant bias (temperature, electronics);
- ``k (r' - r_band)`` — the rise time of the photo-detector signal grows as the returned light
  weakens with range. The PLS measures the signal level with a peak detector of a few levels
  ("bands") and compensates the rise time per band (sec. 3.1), so what is left is linear in range
  *within* a band and resets where the signal crosses into the next band: linear locally, as in
  Fig. 5 (slope ≈ 0.03), not a 3 %-per-metre scale error. ``r_band`` is the range at which this
  beam's return entered its band;
- ``w |tan β|`` — incidence-angle bias (eq. 23, Fig. 6, ≈ 2|tan β| cm);
- ``jump`` — where a return is weaker *because of its incidence* than a normal-incidence return at
  the same range would be, it lands in a weaker band and gets that band's compensation: a jump of
  about -2.5 cm near ±50° (Fig. 7), at angles that depend on the range, as the paper observed;
- ``drift(t) = warmup_drift · exp(-t / warmup_tau)`` — warm-up (Fig. 4: about 3 cm);
- quantization — the true range plus ``N(0, σ_n²)`` noise into a truncating quantizer of step
  ``q_r``, with the ``q_r / 2`` offset compensated (eqs. 33-35, Fig. 2).

The received signal is modelled as ``s = ρ cos β / r²`` (a Lambertian surface of reflectivity ρ).
Band j (j = 0 strongest) holds ``s_j+1 < s <= s_j`` with ``s_j = 1 / r_j²`` for the band-edge
ranges ``band_edges`` (normal incidence, ρ = 1); beyond the last edge the last band continues.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from features import FeatureError, SystematicParams
from features.polar_fit import as_real
from sensors.quantizer import quantize_ranges


#: Normal-incidence ranges (m) of the signal-band edges for a surface of reflectivity 1.
DEFAULT_BAND_EDGES = (0.8, 1.6, 3.2, 6.4, 12.8)


@dataclass(frozen=True, slots=True)
class ScannerErrorModel:
    """One scanner's range errors; every term can be switched off by setting it to zero.

    Attributes (SI units)
    ----------
    r_b : constant bias, m.
    k : bias slope with range inside a signal band (dimensionless).
    w : incidence coefficient, m (bias ``w |tan β|``).
    band_jump : range change when incidence pushes a return into a weaker band, m.
    band_edges : normal-incidence ranges (m, ascending) where the signal crosses into the next
        band for a surface of reflectivity 1. Empty: one band, so ``k`` acts as a global slope
        from range 0.
    warmup_drift : drift at power-on, m; decays with ``warmup_tau`` seconds.
    sigma_n : standard deviation of the noise entering the quantizer, m (1.7 cm, Fig. 2).
    q_r : quantization step, m (5 cm for the PLS); 0 disables quantization.
    compensate_quantizer : add ``q_r / 2`` (the manufacturer's compensation, sec. 3.2).
    max_range : no return beyond this range, m.
    """

    r_b: float = 0.02
    k: float = 0.03
    w: float = 0.02
    band_jump: float = -0.025
    band_edges: tuple = DEFAULT_BAND_EDGES
    warmup_drift: float = 0.03
    warmup_tau: float = 900.0
    sigma_n: float = 0.017
    q_r: float = 0.05
    compensate_quantizer: bool = True
    max_range: float = 50.0

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("band_edges", "compensate_quantizer"):
                continue
            value = as_real(getattr(self, f.name), f"ScannerErrorModel.{f.name}")
            if not math.isfinite(value):
                raise FeatureError(f"ScannerErrorModel.{f.name} must be finite, got {value}")
            object.__setattr__(self, f.name, value)
        edges = tuple(as_real(e, "ScannerErrorModel.band_edges") for e in self.band_edges)
        if any(e <= 0 for e in edges) or list(edges) != sorted(set(edges)):
            raise FeatureError(f"band_edges must be positive and increasing, got {edges}")
        object.__setattr__(self, "band_edges", edges)
        if self.sigma_n < 0 or self.q_r < 0 or self.warmup_tau <= 0 or self.max_range <= 0:
            raise FeatureError(
                "ScannerErrorModel needs sigma_n >= 0, q_r >= 0, warmup_tau > 0, max_range > 0"
            )

    def ideal(self) -> ScannerErrorModel:
        """The same scanner with no systematic errors (noise and quantization stay)."""
        return replace(self, r_b=0.0, k=0.0, w=0.0, band_jump=0.0, warmup_drift=0.0)

    def noiseless(self) -> ScannerErrorModel:
        """The same systematic errors without noise or quantization."""
        return replace(self, sigma_n=0.0, q_r=0.0)

    @classmethod
    def draw(
        cls, rng: np.random.Generator, bounds: SystematicParams | None = None, **overrides
    ) -> ScannerErrorModel:
        """A random scanner whose systematic parameters lie within ``bounds``.

        ``r_b`` uniform in [-r_b, r_b]; ``k`` in [0, k] and ``w`` in [0, w] (the PLS's range grows
        with range and incidence, Figs. 5-6); the band jump in [-2 b_jump, 0] with the default
        -2.5 cm as the middle; the band edges scaled by a common factor in [0.7, 1.4] (a surface
        of another reflectivity); warm-up drift in [0, 3 cm]. ``overrides`` set fields directly.
        """
        b = SystematicParams() if bounds is None else bounds
        scale = rng.uniform(0.7, 1.4)
        values = {
            "r_b": rng.uniform(-b.r_b, b.r_b),
            "k": rng.uniform(0.0, b.k),
            "w": rng.uniform(0.0, b.w),
            "band_jump": rng.uniform(-0.05, 0.0),
            "band_edges": tuple(e * scale for e in DEFAULT_BAND_EDGES),
            "warmup_drift": rng.uniform(0.0, 0.03),
        }
        values.update(overrides)
        return cls(**values)

    # --- the terms of eq. 32 ------------------------------------------------------------------

    def band_index(self, r, cos_beta, reflectivity=1.0) -> np.ndarray:
        """Signal band of each return (0 = strongest) for ``s = ρ cos β / r²``."""
        edges = np.asarray(self.band_edges)
        if edges.size == 0:
            return np.zeros(np.shape(r), dtype=int)
        # s <= 1 / e_j^2  <=>  r / sqrt(ρ cos β) >= e_j : the normal-incidence equivalent range
        equivalent = np.asarray(r) / np.sqrt(np.maximum(reflectivity * cos_beta, 1e-12))
        return np.searchsorted(edges, equivalent, side="right")

    def systematic_error(self, r, beta, reflectivity=1.0, t: float = np.inf) -> np.ndarray:
        """The deterministic part of Δr (everything but noise and quantization), metres.

        ``r`` true ranges (m), ``beta`` incidence angles (rad), ``t`` seconds since power-on.
        """
        r = np.asarray(r, dtype=float)
        cos_beta = np.abs(np.cos(beta))
        band = self.band_index(r, cos_beta, reflectivity)
        edges = np.concatenate(([0.0], np.asarray(self.band_edges)))
        # the range at which this beam's return entered its band (same ρ and β)
        r_band = edges[band] * np.sqrt(np.maximum(reflectivity * cos_beta, 1e-12))
        error = self.r_b + self.k * (r - r_band) + self.w * np.abs(np.tan(beta))
        if self.band_jump != 0.0:
            weaker = band > self.band_index(r, np.ones_like(r), reflectivity)
            error = error + self.band_jump * weaker
        if self.warmup_drift != 0.0 and np.isfinite(t):
            error = error + self.warmup_drift * math.exp(-t / self.warmup_tau)
        return error

    def measure(
        self, r_true, beta, rng: np.random.Generator, reflectivity=1.0, t: float = np.inf
    ) -> np.ndarray:
        """Ranges as the PLS reports them: systematic error, noise, quantization, no-return.

        ``nan`` in ``r_true`` (no hit) and results beyond ``max_range`` are ``nan``.
        """
        r_true = np.asarray(r_true, dtype=float)
        biased = r_true + self.systematic_error(r_true, beta, reflectivity, t)
        measured = quantize_ranges(
            biased, rng, self.sigma_n, self.q_r, compensate=self.compensate_quantizer
        )
        with np.errstate(invalid="ignore"):
            return np.where(measured < self.max_range, measured, np.nan)

"""The PLS range error model (Diosi & Kleeman 2003, sec. 3, eq. 32), built from its causes.

``Δr = r_b + k (r' - r_band) + w |tan β| + drift(t) + quantization`` where

- ``r_b`` — constant bias (temperature, electronics);
- ``k (r' - r_band)`` — the rise time of the photo-detector signal grows as the returned light
  weakens. The PLS measures the signal level with a peak detector of a few levels ("bands") and
  compensates the rise time per band (sec. 3.1), so what is left grows linearly with range
  *within* a band (slope ≈ 0.03, Fig. 5) and resets where the signal crosses into the next band:
  linear locally, not a 3 %-per-metre scale error. ``r_band`` is the range at which this beam's
  return entered its band. The signal is modelled as ``s = ρ cos β / r²`` (a Lambertian surface
  of reflectivity ρ), so a return belongs to band ``floor(r_eq / band_width)`` of its
  *equivalent* range ``r_eq = r / sqrt(ρ cos β)`` and ``r_band = band_width ·
  floor(r_eq / band_width) · sqrt(ρ cos β)``;
- the **band jump** follows: turning a target at a fixed range lowers its signal, and where it
  crosses into the next band the bias drops by ``k sqrt(ρ cos β) band_width`` — about 2.5 cm
  near ±50° at 1.6 m with the defaults (Fig. 7), at angles that depend on the range, as the paper
  observed;
- ``w |tan β|`` — incidence-angle bias (eq. 23, Fig. 6, ≈ 2|tan β| cm);
- ``drift(t) = warmup_drift · exp(-t / warmup_tau)`` — warm-up (Fig. 4: about 3 cm);
- quantization — the true range plus ``N(0, σ_n²)`` noise into a truncating quantizer of step
  ``q_r``, with the ``q_r / 2`` offset compensated (eqs. 33-35, Fig. 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from features import FeatureError, SystematicParams
from features.polar_fit import as_real
from sensors.quantizer import quantize_ranges

#: the kinds of simulated scanner a Monte Carlo run may have: ``drawn`` — its own systematic
#: errors within the bounds (:meth:`ScannerErrorModel.draw`); ``ideal`` — that scanner
#: without them (:meth:`ScannerErrorModel.ideal`); ``white`` — without quanta too
#: (:meth:`ScannerErrorModel.white`)
SCANNER_KINDS = ("drawn", "ideal", "white")


@dataclass(frozen=True, slots=True)
class ScannerErrorModel:
    """One scanner's range errors; every term can be switched off by setting it to zero.

    Attributes (SI units)
    ----------
    r_b : constant bias, m.
    k : bias slope with range inside a signal band (dimensionless).
    w : incidence coefficient, m (bias ``w |tan β|``).
    band_width : width of a signal band in equivalent range, m; ``inf`` gives one band, i.e. a
        global slope ``k r`` (what the PLS's compensation avoids).
    warmup_drift : drift at power-on, m; decays with ``warmup_tau`` seconds.
    sigma_n : standard deviation of the noise entering the quantizer, m (1.7 cm, Fig. 2).
    q_r : quantization step, m (5 cm for the PLS); 0 disables quantization.
    compensate_quantizer : add ``q_r / 2`` (the manufacturer's compensation, sec. 3.2).
    max_range : no return beyond this range, m.
    max_incidence : no return where a beam meets the surface beyond this incidence angle (rad;
        80°): too little light comes back (and ``w |tan β|`` would grow without limit).
    """

    r_b: float = 0.02
    k: float = 0.03
    w: float = 0.02
    band_width: float = 1.0
    warmup_drift: float = 0.03
    warmup_tau: float = 900.0
    sigma_n: float = 0.017
    q_r: float = 0.05
    compensate_quantizer: bool = True
    max_range: float = 50.0
    max_incidence: float = math.radians(80.0)

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "compensate_quantizer":
                continue
            value = as_real(getattr(self, f.name), f"ScannerErrorModel.{f.name}")
            if math.isnan(value) or (math.isinf(value) and f.name != "band_width"):
                raise FeatureError(f"ScannerErrorModel.{f.name} must be finite, got {value}")
            object.__setattr__(self, f.name, value)
        if self.sigma_n < 0 or self.q_r < 0 or self.warmup_tau <= 0 or self.max_range <= 0:
            raise FeatureError(
                "ScannerErrorModel needs sigma_n >= 0, q_r >= 0, warmup_tau > 0, max_range > 0"
            )
        if not 0.0 < self.max_incidence <= 0.5 * math.pi:
            raise FeatureError("max_incidence must be in (0, pi/2]")
        if not self.band_width > 0:
            raise FeatureError(
                f"band_width must be positive (inf: one band), got {self.band_width}"
            )

    def ideal(self) -> ScannerErrorModel:
        """The same scanner with no systematic errors (noise and quantization stay)."""
        return replace(self, r_b=0.0, k=0.0, w=0.0, warmup_drift=0.0)

    def white(self) -> ScannerErrorModel:
        """The same scanner with no systematic errors and no quantization: white Gaussian
        range noise of ``sigma_n`` alone."""
        return replace(self.ideal(), q_r=0.0)

    def noiseless(self) -> ScannerErrorModel:
        """The same systematic errors without noise or quantization."""
        return replace(self, sigma_n=0.0, q_r=0.0)

    @classmethod
    def draw(
        cls, rng: np.random.Generator, bounds: SystematicParams | None = None, **overrides
    ) -> ScannerErrorModel:
        """A random scanner whose systematic parameters lie within ``bounds``.

        ``r_b`` uniform in [-r_b, r_b]; ``k`` in [0, k] and ``w`` in [0, w] (the PLS's range grows
        with range and incidence, Figs. 5-6); the band width in [0.7, 1.4] m (how far apart the
        compensation levels lie differs between units); warm-up drift in [0, 3 cm].
        ``overrides`` set fields directly.
        """
        b = SystematicParams() if bounds is None else bounds
        values = {
            "r_b": rng.uniform(-b.r_b, b.r_b),
            "k": rng.uniform(0.0, b.k),
            "w": rng.uniform(0.0, b.w),
            "band_width": rng.uniform(0.7, 1.4),
            "warmup_drift": rng.uniform(0.0, 0.03),
        }
        values.update(overrides)
        return cls(**values)

    # --- the terms of eq. 32 ------------------------------------------------------------------

    def band_start(self, r, cos_beta, reflectivity=1.0) -> np.ndarray:
        """``r_band``: the range at which each return entered its signal band (0 for one band)."""
        if math.isinf(self.band_width):
            return np.zeros(np.shape(r))
        scale = np.sqrt(np.maximum(reflectivity * cos_beta, 1e-12))
        return self.band_width * np.floor(np.asarray(r) / scale / self.band_width) * scale

    def systematic_error(self, r, beta, reflectivity=1.0, t: float = np.inf) -> np.ndarray:
        """The deterministic part of Δr (everything but noise and quantization), metres.

        ``r`` true ranges (m), ``beta`` incidence angles (rad), ``t`` seconds since power-on.
        """
        r = np.asarray(r, dtype=float)
        r_band = self.band_start(r, np.abs(np.cos(beta)), reflectivity)
        error = self.r_b + self.k * (r - r_band) + self.w * np.abs(np.tan(beta))
        if self.warmup_drift != 0.0 and np.isfinite(t):
            error = error + self.warmup_drift * math.exp(-t / self.warmup_tau)
        return error

    def measure(
        self, r_true, beta, rng: np.random.Generator, reflectivity=1.0, t: float = np.inf
    ) -> np.ndarray:
        """Ranges as the PLS reports them: systematic error, noise, quantization, no-return.

        ``nan`` in ``r_true`` (no hit), beams beyond ``max_incidence`` and results outside
        ``(0, max_range)`` are ``nan``.
        """
        r_true = np.asarray(r_true, dtype=float)
        biased = r_true + self.systematic_error(r_true, beta, reflectivity, t)
        measured = quantize_ranges(
            biased, rng, self.sigma_n, self.q_r, compensate=self.compensate_quantizer
        )
        with np.errstate(invalid="ignore"):
            valid = (measured > 0.0) & (measured < self.max_range)
            valid &= np.abs(np.asarray(beta, dtype=float)) <= self.max_incidence
            return np.where(valid, measured, np.nan)

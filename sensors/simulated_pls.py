"""The simulated SICK PLS: ray casting plus the range error model of eq. 32.

A :class:`SimulatedPLS` turns a world of wall segments and a sensor pose into the
:class:`features.Scan` a PLS 101-112 would report: 361 beams over 180° at 0.5°, 50 m maximum
range (no return -> ``nan``), one scan every 40 ms, ranges with the systematic errors, noise and
quantization of :class:`sensors.pls_model.ScannerErrorModel`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from features import FeatureError, Pose2, Scan
from sensors.pls_model import ScannerErrorModel
from sensors.raycast import cast_rays, incidence_angles, pls_bearings


@dataclass(frozen=True, slots=True)
class SimulatedScan:
    """A simulated scan with its ground truth.

    ``scan`` is what the scanner reports; ``true_ranges`` (m, ``nan`` = no hit), ``wall_ids``
    (-1 = no hit) and ``incidence`` (rad) describe what the beams really hit.
    """

    scan: Scan
    true_ranges: np.ndarray
    wall_ids: np.ndarray
    incidence: np.ndarray


@dataclass(frozen=True, slots=True)
class SimulatedPLS:
    """A PLS 101-112 in simulation.

    Attributes
    ----------
    errors : ScannerErrorModel
        This scanner's range errors.
    n_beams, fov : int, float
        361 beams over pi rad (0.5° steps), centred on the sensor's x axis.
    period : float
        Seconds per scan (40 ms).
    power_on_stamp : float
        Stamp (s) at which the scanner was switched on; the warm-up drift decays from there.
    """

    errors: ScannerErrorModel = field(default_factory=ScannerErrorModel)
    n_beams: int = 361
    fov: float = np.pi
    period: float = 0.04
    power_on_stamp: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.n_beams, int) and self.n_beams >= 2):
            raise FeatureError(f"n_beams must be an integer >= 2, got {self.n_beams!r}")
        if not (0.0 < self.fov <= 2.0 * np.pi) or not self.period > 0.0:
            raise FeatureError("fov must be in (0, 2 pi] and period positive")

    @property
    def bearings(self) -> np.ndarray:
        return pls_bearings(self.n_beams, self.fov)

    def true_scan(self, walls_world: np.ndarray, T_world_sensor: Pose2):
        """Exact ranges, wall ids and incidence angles from ``T_world_sensor`` (no errors)."""
        bearings = self.bearings
        ranges, ids = cast_rays(T_world_sensor, bearings, walls_world, self.errors.max_range)
        return ranges, ids, incidence_angles(T_world_sensor, bearings, walls_world, ids)

    def measure(
        self,
        walls_world: np.ndarray,
        T_world_sensor: Pose2,
        rng: np.random.Generator,
        stamp: float = 0.0,
        reflectivity: np.ndarray | None = None,
    ) -> SimulatedScan:
        """One scan as the PLS reports it, with its ground truth.

        ``reflectivity`` (W,) gives each wall's relative reflectivity (default 1), which moves
        the signal-band edges (see :mod:`sensors.pls_model`).
        """
        true_ranges, ids, beta = self.true_scan(walls_world, T_world_sensor)
        if reflectivity is None:
            rho = 1.0
        else:
            reflectivity = np.asarray(reflectivity, dtype=float)
            if reflectivity.shape != (np.asarray(walls_world).reshape(-1, 2, 2).shape[0],):
                raise FeatureError("reflectivity needs one value per wall")
            rho = reflectivity[np.maximum(ids, 0)]
        measured = self.errors.measure(
            true_ranges, np.nan_to_num(beta), rng, rho, t=stamp - self.power_on_stamp
        )
        return SimulatedScan(Scan(self.bearings, measured, stamp), true_ranges, ids, beta)

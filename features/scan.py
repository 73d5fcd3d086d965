"""The :class:`Scan` type: one planar laser scan in the sensor's polar coordinates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from features.errors import FeatureError


@dataclass(frozen=True, slots=True)
class Scan:
    """One laser scan.

    Attributes
    ----------
    angles : (N,) float array
        Beam bearings in radians in the sensor frame (x forward, counter-clockwise positive),
        in scan order.
    ranges : (N,) float array
        Measured ranges in metres. ``nan``, ``inf``, non-positive values and values outside the
        extractor's configured range window mean "no return".
    stamp : float
        Acquisition time in seconds.
    """

    angles: np.ndarray
    ranges: np.ndarray
    stamp: float = 0.0

    def __post_init__(self) -> None:
        try:
            angles = np.asarray(self.angles, dtype=float)
            ranges = np.asarray(self.ranges, dtype=float)
            stamp = float(self.stamp)
        except (TypeError, ValueError) as exc:
            raise FeatureError(f"Scan needs numeric angles, ranges and stamp: {exc}") from None
        if angles.ndim != 1 or ranges.ndim != 1:
            raise FeatureError(
                f"Scan angles and ranges must be 1-D, got shapes {angles.shape} and {ranges.shape}"
            )
        if angles.shape != ranges.shape:
            raise FeatureError(
                f"Scan angles and ranges differ in length: {angles.size} vs {ranges.size}"
            )
        if not np.all(np.isfinite(angles)):
            raise FeatureError("Scan angles must all be finite")
        object.__setattr__(self, "angles", angles)
        object.__setattr__(self, "ranges", ranges)
        object.__setattr__(self, "stamp", stamp)

    @property
    def n_beams(self) -> int:
        return int(self.angles.size)

    def valid_mask(self, min_range: float = 0.0, max_range: float = np.inf) -> np.ndarray:
        """Boolean mask of beams with a usable return in ``(min_range, max_range)``."""
        with np.errstate(invalid="ignore"):
            return np.isfinite(self.ranges) & (self.ranges > min_range) & (self.ranges < max_range)

    def points(self) -> np.ndarray:
        """(N, 2) Cartesian points in the sensor frame (``nan`` where there is no return)."""
        return np.column_stack(
            (self.ranges * np.cos(self.angles), self.ranges * np.sin(self.angles))
        )

"""The keyframe rule: a pose is a keyframe when it lies at least a distance or a turn from the
last keyframe (the first pose always is). The recipe's map updates and the loop closer's
places each keep one, with their own thresholds."""

from __future__ import annotations

import math

import numpy as np


class MotionFilter:
    """Keyframes every ``distance`` (m) of travel or ``turn`` (rad) of heading from the last
    one; :meth:`due` asks, :meth:`accept` records a keyframe."""

    def __init__(self, distance: float, turn: float):
        self.distance, self.turn = float(distance), float(turn)
        self.last: np.ndarray | None = None

    def due(self, pose) -> bool:
        """Whether ``pose`` (x, y, theta) is a keyframe."""
        if self.last is None:
            return True
        step = np.asarray(pose, dtype=float) - self.last
        turn = abs(math.remainder(float(step[2]), 2.0 * math.pi))
        return bool(np.hypot(step[0], step[1]) >= self.distance or turn >= self.turn)

    def accept(self, pose) -> None:
        """Record ``pose`` as the last keyframe."""
        self.last = np.array(pose, dtype=float)

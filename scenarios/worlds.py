"""Wall geometry of simple built-in worlds (the full scenario library arrives with issue 3)."""

from __future__ import annotations

import numpy as np


def polygon_walls(vertices) -> np.ndarray:
    """Closed polygon -> (W, 2, 2) wall segments, vertex i to vertex i + 1."""
    v = np.asarray(vertices, dtype=float)
    return np.stack((v, np.roll(v, -1, axis=0)), axis=1)


def corridor_walls(
    length: float = 40.0,
    width: float = 2.0,
    recess_depth: float = 0.3,
    recess_width: float = 1.0,
    recess_spacing: float = 5.0,
) -> np.ndarray:
    """A straight corridor along +x from x = 0 to ``length`` with door recesses (W, 2, 2).

    Both side walls (y = -width/2 and y = +width/2) have recesses ``recess_depth`` deep and
    ``recess_width`` wide every ``recess_spacing`` metres, staggered between the sides; both ends
    are closed.
    """
    half = 0.5 * width
    walls = []
    for side, phase in ((-1.0, 2.0), (1.0, 2.0 + 0.5 * recess_spacing)):
        y0 = side * half
        y1 = side * (half + recess_depth)
        x = 0.0
        for start in np.arange(phase, length - recess_width, recess_spacing):
            walls += [
                [[x, y0], [start, y0]],
                [[start, y0], [start, y1]],
                [[start, y1], [start + recess_width, y1]],
                [[start + recess_width, y1], [start + recess_width, y0]],
            ]
            x = start + recess_width
        walls.append([[x, y0], [length, y0]])
    walls.append([[0.0, -half], [0.0, half]])
    walls.append([[length, -half], [length, half]])
    return np.array(walls, dtype=float)

"""Worlds (wall segments with ground-truth lines) and robot paths."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from features import LineslamError, Pose2, line_through_points, wrap_angle


class ScenarioError(LineslamError, ValueError):
    """Bad scenario input: an unknown name, an impossible path or world."""


@dataclass(frozen=True)
class World:
    """A planar world of wall segments.

    Attributes
    ----------
    walls : (W, 2, 2) ndarray
        Segments ``[[x0, y0], [x1, y1]]`` in the world frame, metres.
    reflectivity : (W,) ndarray
        Relative reflectivity of each wall's surface (1 = the PLS's reference white surface);
        it moves the scanner's signal bands.
    """

    walls: np.ndarray
    reflectivity: np.ndarray = field(default=None)

    def __post_init__(self) -> None:
        walls = np.asarray(self.walls, dtype=float).reshape(-1, 2, 2)
        if walls.shape[0] == 0:
            raise ScenarioError("a world needs at least one wall")
        if np.any(np.linalg.norm(walls[:, 1] - walls[:, 0], axis=1) < 1e-9):
            raise ScenarioError("a wall has zero length")
        rho = np.ones(walls.shape[0]) if self.reflectivity is None else self.reflectivity
        rho = np.asarray(rho, dtype=float)
        if rho.shape != (walls.shape[0],) or np.any(rho <= 0):
            raise ScenarioError("reflectivity needs one positive value per wall")
        object.__setattr__(self, "walls", walls)
        object.__setattr__(self, "reflectivity", rho)

    @property
    def n_walls(self) -> int:
        return int(self.walls.shape[0])

    def lines_world(self) -> np.ndarray:
        """(W, 2): each wall's infinite line (alpha, d >= 0) in the world frame."""
        return np.array([line_through_points(*w) for w in self.walls])

    def wall_directions(self) -> np.ndarray:
        """(W,) direction angle of each wall, radians modulo pi."""
        e = self.walls[:, 1] - self.walls[:, 0]
        return np.mod(np.arctan2(e[:, 1], e[:, 0]), np.pi)

    def distance_to_walls(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance from each point to the nearest wall segment."""
        p = np.asarray(points, dtype=float).reshape(-1, 1, 2)
        a, b = self.walls[None, :, 0], self.walls[None, :, 1]
        ab = b - a
        t = np.clip(np.sum((p - a) * ab, axis=2) / np.sum(ab * ab, axis=2), 0.0, 1.0)
        closest = a + t[..., None] * ab
        return np.min(np.linalg.norm(p - closest, axis=2), axis=1)

    @staticmethod
    def combine(*parts: World) -> World:
        return World(
            np.concatenate([p.walls for p in parts]),
            np.concatenate([p.reflectivity for p in parts]),
        )


def true_line_ids(lines_world: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Label walls that lie on the same infinite line with the same id."""
    ids = np.full(lines_world.shape[0], -1)
    reps: list[np.ndarray] = []
    for w, line in enumerate(lines_world):
        for k, rep in enumerate(reps):
            if abs(wrap_angle(line[0] - rep[0])) < tol and abs(line[1] - rep[1]) < tol:
                ids[w] = k
                break
        else:
            ids[w] = len(reps)
            reps.append(line)
    return ids


def polyline(points, closed: bool = False) -> np.ndarray:
    """Points -> (W, 2, 2) segments between consecutive points (and back to the first)."""
    v = np.asarray(points, dtype=float)
    ends = np.roll(v, -1, axis=0) if closed else v[1:]
    starts = v if closed else v[:-1]
    return np.stack((starts, ends), axis=1)


def box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """An axis-aligned rectangular obstacle (a cabinet, a pillar) as 4 walls."""
    return polyline([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], closed=True)


def wall_with_recesses(start, end, depth, width, spacing, phase, side=1.0) -> list:
    """A straight wall from ``start`` to ``end`` with door recesses, as a list of points.

    Recesses (``width`` wide, ``depth`` deep) start every ``spacing`` metres from ``phase``;
    ``side`` = +1 puts them to the left of the direction of travel, -1 to the right.
    """
    p0, p1 = np.asarray(start, float), np.asarray(end, float)
    length = float(np.linalg.norm(p1 - p0))
    u = (p1 - p0) / length
    n = side * np.array([-u[1], u[0]])
    points = [p0]
    for s in np.arange(phase, length - width - 1e-9, spacing):
        a, b = p0 + s * u, p0 + (s + width) * u
        points += [a, a + depth * n, b + depth * n, b]
    points.append(p1)
    return points


# --- paths -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WaypointPath:
    """Waypoints followed at constant ``speed`` (m/s) with circular turns of ``turn_radius``.

    Each interior waypoint is rounded by an arc tangent to both legs (its radius shrinks where
    the legs are too short: an arc may use the whole of a first or last leg, half of a leg it
    shares with another turn). Turns sharper than 170° are made on the spot at the waypoint.
    The robot faces along the path.
    """

    waypoints: np.ndarray
    speed: float = 0.5
    turn_radius: float = 0.6

    def __post_init__(self) -> None:
        w = np.asarray(self.waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 2:
            raise ScenarioError("a path needs at least two (x, y) waypoints")
        if np.any(np.linalg.norm(np.diff(w, axis=0), axis=1) < 1e-9):
            raise ScenarioError("consecutive waypoints must differ")
        if not (self.speed > 0 and self.turn_radius >= 0):
            raise ScenarioError("speed must be positive and turn_radius non-negative")
        object.__setattr__(self, "waypoints", w)

    def _pieces(self) -> list:
        """('line', p0, p1) and ('arc', centre, radius, angle0, sweep) primitives in order."""
        w = self.waypoints
        pieces = []
        cursor = w[0]
        for i in range(1, len(w) - 1):
            u1 = (w[i] - w[i - 1]) / np.linalg.norm(w[i] - w[i - 1])
            u2 = (w[i + 1] - w[i]) / np.linalg.norm(w[i + 1] - w[i])
            turn = wrap_angle(math.atan2(u2[1], u2[0]) - math.atan2(u1[1], u1[0]))
            if abs(turn) < 1e-9 or abs(turn) > math.radians(170.0) or self.turn_radius == 0:
                pieces.append(("line", cursor, w[i]))  # straight on, or a turn on the spot
                cursor = w[i]
                continue
            before = np.linalg.norm(w[i] - cursor)
            after = np.linalg.norm(w[i + 1] - w[i]) * (1.0 if i + 1 == len(w) - 1 else 0.5)
            room = min(before, after)
            radius = min(self.turn_radius, room / math.tan(0.5 * abs(turn)))
            cut = radius * math.tan(0.5 * abs(turn))
            a, b = w[i] - cut * u1, w[i] + cut * u2
            left = np.sign(turn) * np.array([-u1[1], u1[0]])
            centre = a + radius * left
            angle0 = math.atan2(a[1] - centre[1], a[0] - centre[0])
            pieces.append(("line", cursor, a))
            pieces.append(("arc", centre, radius, angle0, turn))
            cursor = b
        pieces.append(("line", cursor, w[-1]))
        return pieces

    @property
    def length(self) -> float:
        total = 0.0
        for p in self._pieces():
            total += np.linalg.norm(p[2] - p[1]) if p[0] == "line" else p[2] * abs(p[4])
        return float(total)

    @property
    def duration(self) -> float:
        return self.length / self.speed

    def sample(self, period: float) -> tuple[np.ndarray, list[Pose2]]:
        """Stamps (s) and poses every ``period`` seconds from start to end (end included)."""
        if not period > 0:
            raise ScenarioError("the sampling period must be positive")
        pieces = self._pieces()
        lengths = [
            np.linalg.norm(p[2] - p[1]) if p[0] == "line" else p[2] * abs(p[4]) for p in pieces
        ]
        bounds = np.concatenate(([0.0], np.cumsum(lengths)))
        stamps = np.arange(0.0, self.duration + 1e-9, period)
        if stamps[-1] < self.duration - 1e-9:
            stamps = np.append(stamps, self.duration)
        poses = []
        for s in np.minimum(stamps * self.speed, bounds[-1]):
            k = min(int(np.searchsorted(bounds, s, side="right")) - 1, len(pieces) - 1)
            piece, along = pieces[k], s - bounds[k]
            if piece[0] == "line":
                p0, p1 = piece[1], piece[2]
                u = (p1 - p0) / max(np.linalg.norm(p1 - p0), 1e-12)
                pos, heading = p0 + along * u, math.atan2(u[1], u[0])
            else:
                centre, radius, angle0, sweep = piece[1:]
                ang = angle0 + math.copysign(along / radius, sweep)
                pos = centre + radius * np.array([math.cos(ang), math.sin(ang)])
                heading = ang + math.copysign(0.5 * math.pi, sweep)
            poses.append(Pose2(float(pos[0]), float(pos[1]), float(wrap_angle(heading))))
        return stamps, poses


@dataclass(frozen=True)
class StopsPath:
    """A robot that stands at each of ``poses`` and takes ``scans_per_stop`` scans there
    (the paper's corner experiments), one scan every ``scan_period`` seconds."""

    poses: tuple
    scans_per_stop: int = 3000
    scan_period: float = 0.04

    def __post_init__(self) -> None:
        if len(self.poses) == 0 or not all(isinstance(p, Pose2) for p in self.poses):
            raise ScenarioError("a StopsPath needs at least one Pose2")
        if not (int(self.scans_per_stop) == self.scans_per_stop >= 1 and self.scan_period > 0):
            raise ScenarioError("scans_per_stop must be a positive integer, scan_period > 0")

    @property
    def length(self) -> float:
        p = np.array([[q.x, q.y] for q in self.poses])
        return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))

    @property
    def duration(self) -> float:
        return len(self.poses) * self.scans_per_stop * self.scan_period

    def sample(self, period: float | None = None) -> tuple[np.ndarray, list[Pose2]]:
        """One pose per scan: every stop's pose repeated ``scans_per_stop`` times, stamps every
        ``scan_period`` (``period`` is accepted for the common interface and ignored: a robot
        at a stop records every scan)."""
        poses = [p for p in self.poses for _ in range(self.scans_per_stop)]
        return np.arange(len(poses)) * self.scan_period, poses

"""The built map in the formats robots and GIS tools read: a ROS ``map_server`` occupancy grid
(``map.pgm`` + ``map.yaml``) and GeoJSON wall segments (``map.geojson``).

**Occupancy grid.** Cells of ``resolution`` metres over the map's walls, the trajectory and the
kept scans. *Free*: a cell a beam of a keyframe's scan passed through on its way to its
return, seen from the pose reported for the scan — the trajectory of ``trajectory.tum``: for
iSAM2 each pose as it stood at its own step, for batch the smoothed one (beams without a return
say nothing). *Occupied*: a cell where returns ended more often than beams passed through it,
or a cell on a wall of the line map where returns back it (:mod:`slam.evaluation.map_quality`:
a return of any scan within 10 cm) — never a wall drawn across space that beams passed
through. *Unknown*: the rest. The PGM follows ``map_saver``'s trinary convention (occupied
0, free 254, unknown 205; first row at the top, i.e. the largest y) and the YAML gives
``resolution``, ``origin`` (the lower-left corner of the lower-left cell, yaw 0),
``negate: 0``, ``occupied_thresh: 0.65`` and ``free_thresh: 0.196`` (``map_server``'s
defaults), under which those pixel values read back as occupied, free and unknown.

**GeoJSON.** A FeatureCollection with one LineString per wall (a landmark has as many walls
as stretches of it were seen): its two end points in the map's world frame, in metres (not
longitude and latitude: the map has no geodetic anchor), with ``id``, ``landmark``, the
landmark's ``alpha`` (rad), ``d`` (m) and ``cov`` (2 x 2, rad and m), and ``extent`` (the
wall's interval along the line, m) as properties.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from features import LineslamError, Pose2, wrap_angle

#: pixel values of map_saver's trinary images
OCCUPIED_PIXEL, FREE_PIXEL, UNKNOWN_PIXEL = 0, 254, 205
#: the cell values of :class:`OccupancyGrid` (as ROS's nav_msgs/OccupancyGrid)
UNKNOWN, FREE, OCCUPIED = -1, 0, 100


class MapExportError(LineslamError):
    """A map that cannot be written or read as asked."""


@dataclass(frozen=True)
class OccupancyGrid:
    """``cells`` (rows = y, columns = x, row 0 at the smallest y) of UNKNOWN / FREE / OCCUPIED;
    ``origin`` the world (x, y) of the lower-left corner of cell (0, 0)."""

    cells: np.ndarray
    resolution: float
    origin: tuple[float, float]

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """(row, column) of the cell holding world point (x, y)."""
        return (
            int(math.floor((y - self.origin[1]) / self.resolution)),
            int(math.floor((x - self.origin[0]) / self.resolution)),
        )


class ScanKeeper:
    """An observer of a run that keeps every scan (its step, bearings and ranges): ``every``
    for the returns that back the map's walls, ``scans`` the keyframes' for the occupancy
    grid's free space."""

    def __init__(self):
        self.every: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._keyframes: list[int] = []
        self._returns: tuple[bytes, tuple, np.ndarray] | None = None

    def returns(self, poses, T_robot_laser: Pose2) -> np.ndarray:
        """(N, 2) the world points of every kept scan's returns, seen from ``poses`` (K, 3)
        through the mount (:func:`slam.evaluation.map_quality.scan_returns`); computed once for
        the same poses and mount (the map's figure and its grid both read them)."""
        from slam.evaluation.map_quality import scan_returns

        poses = np.ascontiguousarray(poses, dtype=float)
        key = (poses.tobytes(), tuple(T_robot_laser.as_array().tolist()))
        if self._returns is None or self._returns[:2] != key:
            self._returns = (*key, scan_returns(self.every, poses, T_robot_laser))
        return self._returns[2]

    @property
    def scans(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        return [self.every[i] for i in self._keyframes]

    def on_step(self, k, step, record, slam) -> None:
        if record.keyframe:
            self._keyframes.append(len(self.every))
        self.every.append((k, step.scan.angles.copy(), step.scan.ranges.copy()))

    def finish(self, slam) -> None:
        pass


@njit(cache=True)
def _trace(passes, hits, x0, y0, resolution, ox, oy, ends):
    """Count, per cell, the beams from (ox, oy) to their returns ``ends`` that passed through
    it and those that ended in it."""
    rows, cols = passes.shape
    for b in range(ends.shape[0]):
        ex, ey = ends[b, 0], ends[b, 1]
        length = math.hypot(ex - ox, ey - oy)
        n = int(length / (0.5 * resolution))
        last_i, last_j = -1, -1
        for s in range(n):  # the samples short of the return: the beam passed there
            f = s / max(n, 1)
            j = int(math.floor((ox + f * (ex - ox) - x0) / resolution))
            i = int(math.floor((oy + f * (ey - oy) - y0) / resolution))
            if (i != last_i or j != last_j) and 0 <= i < rows and 0 <= j < cols:
                passes[i, j] += 1
            last_i, last_j = i, j
        j = int(math.floor((ex - x0) / resolution))
        i = int(math.floor((ey - y0) / resolution))
        if 0 <= i < rows and 0 <= j < cols:
            hits[i, j] += 1
            if i == last_i and j == last_j:
                passes[i, j] -= 1  # the return's own cell was not passed through


def occupancy_grid(
    walls: np.ndarray,
    poses: np.ndarray,
    scans: list[tuple[int, np.ndarray, np.ndarray]],
    T_robot_laser: Pose2,
    resolution: float = 0.05,
    max_range: float = 30.0,
    margin: float = 1.0,
    returns: np.ndarray | None = None,
) -> OccupancyGrid:
    """The grid of the module docstring from the map's ``walls`` (S, 2, 2), the robot ``poses``
    (N, 3) and the kept ``scans`` (step, bearings, ranges; returns beyond ``max_range`` are
    left out); a wall's cells are occupied where ``returns`` (M, 2; default those of
    ``scans``) back it."""
    from slam.evaluation.map_quality import backed_mask, scan_returns

    if not resolution > 0:
        raise MapExportError(f"the grid's resolution must be positive, got {resolution}")
    segs = np.asarray(walls, dtype=float).reshape(-1, 2, 2)
    if returns is None:
        returns = scan_returns(scans, poses, T_robot_laser)
    points = [np.asarray(poses, dtype=float)[:, :2], segs.reshape(-1, 2)]
    rays = []
    for k, bearings, ranges in scans:
        T = Pose2(*poses[k]).compose(T_robot_laser)
        ok = np.isfinite(ranges) & (ranges > 0) & (ranges <= max_range)
        r = np.where(ok, ranges, 0.0)
        a = T.theta + bearings
        ends = np.column_stack((T.x + r * np.cos(a), T.y + r * np.sin(a)))[ok]
        rays.append((T.x, T.y, np.ascontiguousarray(ends)))
        points.append(ends)
    every = np.vstack([p for p in points if p.size]) if any(p.size for p in points) else None
    if every is not None:
        every = every[np.all(np.isfinite(every), axis=1)]
    if every is None or not every.size:
        raise MapExportError("an occupancy grid needs finite poses, walls or scans")
    lo = np.floor((every.min(axis=0) - margin) / resolution) * resolution
    hi = every.max(axis=0) + margin
    cols, rows = (np.ceil((hi - lo) / resolution).astype(int) + 1).tolist()
    if rows * cols > 50_000_000:
        raise MapExportError(
            f"an occupancy grid of {cols} x {rows} cells at {resolution} m is too large; "
            "give a coarser resolution"
        )
    passes = np.zeros((rows, cols), dtype=np.int32)
    hits = np.zeros((rows, cols), dtype=np.int32)
    for ox, oy, ends in rays:
        _trace(passes, hits, lo[0], lo[1], resolution, ox, oy, ends)
    cells = np.full((rows, cols), UNKNOWN, dtype=np.int8)
    cells[passes > 0] = FREE
    cells[(hits > 0) & (hits >= passes)] = OCCUPIED
    # the walls where returns back them: sampled at a quarter of a cell
    middles, backed = backed_mask(segs, returns, step=0.25 * resolution)
    j = np.floor((middles[backed, 0] - lo[0]) / resolution).astype(int)
    i = np.floor((middles[backed, 1] - lo[1]) / resolution).astype(int)
    inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
    cells[i[inside], j[inside]] = OCCUPIED
    return OccupancyGrid(cells, float(resolution), (float(lo[0]), float(lo[1])))


def write_occupancy(out: Path, grid: OccupancyGrid, name: str = "map") -> list[str]:
    """``name.pgm`` and ``name.yaml`` under ``out`` (see the module docstring); returns the
    file names."""
    out = Path(out)
    pixels = np.full(grid.cells.shape, UNKNOWN_PIXEL, dtype=np.uint8)
    pixels[grid.cells == FREE] = FREE_PIXEL
    pixels[grid.cells == OCCUPIED] = OCCUPIED_PIXEL
    rows, cols = pixels.shape
    header = f"P5\n# lineslam occupancy grid, {grid.resolution} m/cell\n{cols} {rows}\n255\n"
    (out / f"{name}.pgm").write_bytes(header.encode("ascii") + pixels[::-1].tobytes())
    (out / f"{name}.yaml").write_text(
        f"image: {name}.pgm\n"
        f"mode: trinary\n"
        f"resolution: {grid.resolution!r}\n"
        f"origin: [{grid.origin[0]!r}, {grid.origin[1]!r}, 0.0]\n"
        "negate: 0\n"
        "occupied_thresh: 0.65\n"
        "free_thresh: 0.196\n"
    )
    return [f"{name}.pgm", f"{name}.yaml"]


def read_pgm(path: Path) -> np.ndarray:
    """The pixels of a binary (P5, 8-bit) PGM, first row at the top."""
    data = Path(path).read_bytes()
    tokens, pos = [], 0
    while len(tokens) < 4:  # magic, width, height, maxval; comments start with #
        while data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while not data[end : end + 1].isspace():
            end += 1
        tokens.append(data[pos:end].decode("ascii"))
        pos = end
    if tokens[0] != "P5" or tokens[3] != "255":
        raise MapExportError(f"{path} is not an 8-bit binary PGM")
    cols, rows = int(tokens[1]), int(tokens[2])
    pixels = np.frombuffer(data[pos + 1 : pos + 1 + rows * cols], dtype=np.uint8)
    if pixels.size != rows * cols:
        raise MapExportError(f"{path} is truncated: {pixels.size} of {rows * cols} pixels")
    return pixels.reshape(rows, cols)


def map_geojson(landmarks, landmark_covs, walls, owner, intervals) -> dict:
    """The GeoJSON FeatureCollection of the module docstring: ``walls`` (S, 2, 2) of the
    landmarks ``owner`` (S,), ``intervals`` (S, 2) their spans along the landmarks' world
    lines ``landmarks`` (L, 2) with covariances ``landmark_covs`` (L, 2, 2)."""
    features = []
    for s, seg in enumerate(np.asarray(walls, dtype=float).reshape(-1, 2, 2)):
        j = int(owner[s])
        features.append(
            {
                "type": "Feature",
                "id": s,
                "geometry": {"type": "LineString", "coordinates": seg.tolist()},
                "properties": {
                    "id": s,
                    "landmark": j,
                    "alpha": float(landmarks[j][0]),
                    "d": float(landmarks[j][1]),
                    "cov": np.asarray(landmark_covs[j]).tolist(),
                    "extent": np.asarray(intervals[s]).tolist(),
                },
            }
        )
    return {"type": "FeatureCollection", "features": features}


def read_geojson(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lines (S, 2), covariances (S, 2, 2), extents (S, 2)) of the walls of a ``map.geojson``
    (each wall's landmark's line and covariance, and the wall's interval along it)."""
    try:
        doc = json.loads(Path(path).read_text())
        props = [f["properties"] for f in doc["features"]]
        lines = np.array([[wrap_angle(p["alpha"]), p["d"]] for p in props], dtype=float)
        covs = np.array([p["cov"] for p in props], dtype=float)
        extents = np.array([p["extent"] for p in props], dtype=float)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MapExportError(f"{path} is not a lineslam map.geojson: {exc}") from None
    return lines.reshape(-1, 2), covs.reshape(-1, 2, 2), extents.reshape(-1, 2)

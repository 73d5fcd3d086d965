"""Submaps for loop closure: the laser points of a few neighbouring keyframes fused in one
keyframe's frame, and a point-to-line ICP of a scan against such a cloud.

A revisit seen from another place shares with a single old scan only part of its walls (a
180° scan of a large hall from the other side of it shares about half); the keyframes taken
just before and after the old one, fused, hold far more of the place. Cartographer closes loops
against submaps in the same spirit (many scans fused; there into a probability grid searched
by branch and bound, here as points with their normals refined by ICP from the seeds of
:class:`~slam.frontend.loop_closure.LoopCloser`).

- :func:`point_normals` gives each point of a scan (in beam order) the unit normal of the line
  through its two neighbours in that scan, where both lie within ``max_gap`` of it (NaN
  elsewhere): a normal belongs to the surface its own scan saw, so points of different scans
  never form a line across each other.
- :func:`fuse` carries the keyframes' points and normals into the anchor keyframe's laser frame
  by their estimated poses.
- :func:`match_cloud` is the point-to-line ICP of :func:`slam.frontend.scan_matching.pl_icp`
  with the pairing by nearest cloud point (a k-d tree) and that point's own normal; it returns
  the same ``(x, H, sigma2, pairs, score)``, so a closing match is judged by the same rules.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from features import Pose2


def point_normals(points: np.ndarray, max_gap: float) -> np.ndarray:
    """(N, 2) the unit normal at each point of ``points`` (N, 2, one scan in beam order): the
    perpendicular of the chord from its previous to its next point, where both neighbours lie
    within ``max_gap`` of it; NaN rows elsewhere (an end, a gap, an isolated return)."""
    points = np.asarray(points, dtype=float)
    normals = np.full(points.shape, np.nan)
    if len(points) < 3:
        return normals
    before, here, after = points[:-2], points[1:-1], points[2:]
    chord = after - before
    length = np.hypot(chord[:, 0], chord[:, 1])
    near = (np.hypot(*(here - before).T) <= max_gap) & (np.hypot(*(after - here).T) <= max_gap)
    ok = near & (length > 1e-6)
    inner = np.full((len(points) - 2, 2), np.nan)
    inner[ok] = np.column_stack((-chord[ok, 1], chord[ok, 0])) / length[ok, None]
    normals[1:-1] = inner
    return normals


def fuse(parts, T_laser_robot: Pose2, anchor_pose: np.ndarray):
    """The points and normals of ``parts`` — ``(robot pose in the world, points, normals)``
    each, points and normals in that keyframe's laser frame — in the laser frame of the
    keyframe whose robot pose is ``anchor_pose``; returns ``(points (M, 2), normals (M, 2))``
    with the points that have no normal left out."""
    T_robot_laser = T_laser_robot.inverse()
    T_anchor_world = Pose2(*anchor_pose).compose(T_robot_laser).inverse()
    points, normals = [], []
    for pose, p, n in parts:
        T = T_anchor_world.compose(Pose2(*pose)).compose(T_robot_laser)
        c, s = math.cos(T.theta), math.sin(T.theta)
        R = np.array([[c, -s], [s, c]])
        keep = np.isfinite(n[:, 0])
        points.append(p[keep] @ R.T + (T.x, T.y))
        normals.append(n[keep] @ R.T)
    return np.concatenate(points), np.concatenate(normals)


class Cloud:
    """A fused submap: its points, their normals and a k-d tree over the points."""

    def __init__(self, points: np.ndarray, normals: np.ndarray):
        self.points, self.normals = points, normals
        self.tree = cKDTree(points)

    def __len__(self) -> int:
        return len(self.points)


def match_cloud(src, cloud: Cloud, x0, max_distance, trim, max_iterations, score_clip):
    """Point-to-line ICP of ``src`` (N, 2) against ``cloud`` from the guess ``x0`` (the pose of
    src's frame in the cloud's): each moved point is paired with its nearest cloud point within
    ``max_distance`` and that point's normal, the worst ``1 - trim`` of the pairs left out, and
    the signed distances minimised by Gauss-Newton. Returns ``(x, H, sigma2, pairs, score)`` as
    :func:`slam.frontend.scan_matching.pl_icp` does (score: the mean of min(residual²,
    score_clip²) over all of src, unpaired points counting score_clip²)."""
    src = np.asarray(src, dtype=float)
    x = np.array(x0, dtype=float)
    H = np.zeros((3, 3))
    sigma2, pairs = 0.0, 0
    if len(cloud) == 0:  # keyframes without a normal anywhere: nothing to pair with
        return x, H, sigma2, 0, score_clip**2
    for _ in range(max_iterations):
        residual, normal, paired = _pair(src, cloud, x, max_distance)
        a = np.abs(residual[paired])
        if a.size < 10:
            pairs = 0
            break
        rank = min(a.size - 1, int(trim * a.size))
        used = np.flatnonzero(paired)[a <= np.partition(a, rank)[rank]]
        c, s = math.cos(x[2]), math.sin(x[2])
        p = src[used]
        dpx, dpy = -s * p[:, 0] - c * p[:, 1], c * p[:, 0] - s * p[:, 1]
        n = normal[used]
        J = np.column_stack((n[:, 0], n[:, 1], n[:, 0] * dpx + n[:, 1] * dpy))
        r = residual[used]
        H = J.T @ J
        pairs = len(used)
        if pairs < 10 or abs(np.linalg.det(H)) < 1e-12:
            pairs = 0
            break
        dx = -np.linalg.solve(H, J.T @ r)
        x += dx
        x[2] = math.remainder(x[2], 2.0 * math.pi)
        sigma2 = float(r @ r) / max(pairs - 3, 1)
        if abs(dx[0]) + abs(dx[1]) < 1e-5 and abs(dx[2]) < 1e-6:
            break
    residual, _, paired = _pair(src, cloud, x, max_distance)
    r2 = np.where(paired, residual**2, np.inf)
    score = float(np.sum(np.minimum(r2, score_clip**2))) / max(len(src), 1)
    return x, H, sigma2, pairs, score


def _pair(src, cloud: Cloud, x, max_distance):
    """The signed point-to-line residual of each moved point of ``src`` against its nearest
    cloud point's line, that line's normal, and which points were paired."""
    c, s = math.cos(x[2]), math.sin(x[2])
    q = src @ np.array([[c, s], [-s, c]]) + x[:2]
    distance, j = cloud.tree.query(q, distance_upper_bound=max_distance)
    paired = np.isfinite(distance)
    j = np.where(paired, j, 0)
    normal = cloud.normals[j]
    residual = np.sum(normal * (q - cloud.points[j]), axis=1)
    return residual, normal, paired

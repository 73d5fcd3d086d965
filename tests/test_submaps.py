"""Submaps for loop closure: each point's normal from its own scan, keyframes fused in one
frame, the cloud ICP's known answers, and a revisit that the old keyframe alone cannot place
but its submap can."""

from __future__ import annotations

import math

import numpy as np

from features import Pose2, Scan
from scenarios.world import polyline
from sensors.odometry import relative_pose
from sensors.pls_model import ScannerErrorModel
from sensors.simulated_pls import SimulatedPLS
from slam.frontend.loop_closure import LoopCloser, LoopClosureConfig
from slam.frontend.scan_matching import laser_points
from slam.frontend.submaps import Cloud, fuse, match_cloud, point_normals

#: a 14 m x 10 m hall with two pillars and a recess, for matches constrained every way
HALL = np.concatenate(
    (
        polyline([(-7, -5), (7, -5), (7, 1), (8, 1), (8, 3), (7, 3), (7, 5), (-7, 5)], closed=True),
        polyline([(2, 1), (3, 1), (3, 1.6), (2, 1.6)], closed=True),
        polyline([(-3, -2.5), (-2.2, -2.5), (-2.2, -1.5), (-3, -1.5)], closed=True),
    )
)
MOUNT = Pose2(0.2, 0.0, 0.0)
#: a scanner without noise or systematic error
EXACT = ScannerErrorModel(
    r_b=0.0, k=0.0, w=0.0, warmup_drift=0.0, sigma_n=0.0, q_r=0.0, compensate_quantizer=False
)


def laser_scan(pose: Pose2, rng=None) -> Scan:
    """A PLS scan of the hall from the robot at ``pose`` (noise-free without ``rng``)."""
    model = ScannerErrorModel() if rng is not None else EXACT
    return (
        SimulatedPLS(model).measure(HALL, pose.compose(MOUNT), rng or np.random.default_rng(0)).scan
    )


def test_each_point_has_the_normal_of_its_own_surface_and_none_across_a_gap():
    points = np.array([[1.0, -0.2], [1.0, -0.1], [1.0, 0.0], [1.0, 0.1], [3.0, 0.4], [3.0, 0.5]])
    normals = point_normals(points, max_gap=0.5)
    np.testing.assert_allclose(np.abs(normals[1:3]), [[1.0, 0.0], [1.0, 0.0]], atol=1e-12)
    # the ends of the scan, and the points beside the 2 m jump, have no normal
    assert np.all(np.isnan(normals[[0, 3, 4, 5]]))


def test_keyframes_fuse_onto_the_walls_they_saw():
    """Two noise-free scans of the hall from two poses, fused in the first's laser frame by
    their true poses: every point lies on a wall of the hall (seen from that frame) to 1e-6."""
    poses = [Pose2(0.0, 0.0, 0.3), Pose2(1.5, -0.5, 1.2)]
    parts = []
    for pose in poses:
        points = laser_points(laser_scan(pose), 0.05)
        parts.append((pose.as_array(), points, point_normals(points, 0.5)))
    points, normals = fuse(parts, MOUNT.inverse(), poses[0].as_array())
    assert len(points) > 500 and np.allclose(np.hypot(*normals.T), 1.0)
    world = poses[0].compose(MOUNT).transform_points(points)
    a, b = HALL[:, 0], HALL[:, 1]
    ab = b - a
    t = np.clip(np.einsum("wk,nwk->nw", ab, world[:, None] - a) / np.sum(ab**2, 1), 0, 1)
    nearest = np.min(np.hypot(*(world[:, None] - (a + t[..., None] * ab)).transpose(2, 0, 1)), 1)
    assert np.max(nearest) < 1e-6


def test_the_cloud_icp_finds_a_known_relative_pose():
    """Noise-free: the scan from pose B matched against the fused cloud of A from a seed 20 cm
    and 4° off converges to the true pose of B's laser in A's laser frame (1e-6)."""
    A, B = Pose2(0.0, 0.0, 0.3), Pose2(0.8, 0.6, 0.7)
    ref = laser_points(laser_scan(A), 0.05)
    cloud = Cloud(
        *fuse([(A.as_array(), ref, point_normals(ref, 0.5))], MOUNT.inverse(), A.as_array())
    )
    src = laser_points(laser_scan(B), 0.05)
    truth = A.compose(MOUNT).inverse().compose(B.compose(MOUNT)).as_array()
    seed = truth + (0.2, -0.1, math.radians(4.0))
    x, H, sigma2, pairs, score = match_cloud(src, cloud, seed, 0.6, 0.9, 60, 0.1)
    np.testing.assert_allclose(x, truth, atol=1e-6)
    # the score counts the points A never saw at the clip (0.1 m)²: under a tenth of them
    assert pairs > 200 and sigma2 < 1e-10 and score < 0.1 * 0.1**2
    assert np.all(np.linalg.eigvalsh(H) > 0)


class Poses:
    """The estimator a loop closer reads: the poses of earlier steps, as estimated."""

    def __init__(self, poses):
        self.poses = poses

    def pose_at(self, k):
        return self.poses[k].as_array()


def test_a_revisit_the_old_keyframe_cannot_place_is_placed_against_its_submap():
    """The robot turned on the spot at the old place: keyframes facing east, north and west
    (steps 0-2). Back there facing south-west, its 180° scan shares a quarter of its view with
    the north-facing keyframe: matched against that keyframe alone there is no good match (too
    few pairs or too poorly placed); against the submap of it and its two neighbours the
    revisit is placed within 3 cm and 0.5° of the truth, from a guess 30 cm and 5° off."""
    rng = np.random.default_rng(2)
    place = (0.5, 0.0)
    kept = [Pose2(*place, theta) for theta in (0.0, math.pi / 2, math.pi)]
    now = Pose2(place[0] + 0.3, place[1] - 0.2, math.radians(225.0))
    guess = Pose2(now.x + 0.25, now.y - 0.15, now.theta + math.radians(5.0))
    results = {}
    for neighbours in (0, 1):
        closer = LoopCloser(MOUNT, LoopClosureConfig(enabled=True, submap_neighbours=neighbours))
        for k, pose in enumerate(kept):
            points = laser_points(laser_scan(pose, rng), 0.05)
            closer.keyframes.append((k, 0.0, points, point_normals(points, 0.5)))
        estimator = Poses([*kept, guess])
        ref = closer._reference(1, 3, kept[1].as_array(), estimator)
        src = laser_points(laser_scan(now, np.random.default_rng(9)), 0.05)
        results[neighbours] = closer._verify(1, 3, kept[1].as_array(), guess.as_array(), ref, src)
    assert results[0] is None
    c = results[1]
    truth = relative_pose(kept[1], now)
    assert math.hypot(*(c.delta[:2] - truth[:2])) < 0.03
    assert abs(math.degrees(math.remainder(c.delta[2] - truth[2], 2 * math.pi))) < 0.5


def test_a_submap_without_a_point_that_has_a_normal_matches_nothing():
    # two returns far apart: no point has a normal, so the fused cloud is empty; the match
    # reports no pairs (it is refused) instead of failing inside the k-d tree
    points = np.array([[1.0, 0.0], [0.0, 3.0]])
    normals = point_normals(points, max_gap=0.3)
    assert np.isnan(normals).all()
    cloud = Cloud(*fuse([(np.zeros(3), points, normals)], Pose2(0.2, 0.0, 0.0), np.zeros(3)))
    assert len(cloud) == 0
    src = np.column_stack((np.linspace(1.0, 2.0, 50), np.ones(50)))
    _, _, _, pairs, score = match_cloud(src, cloud, np.zeros(3), 0.6, 0.9, 20, 0.2)
    assert pairs == 0 and score == 0.2**2

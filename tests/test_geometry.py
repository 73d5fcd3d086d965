"""Geometry basics: wrapping, poses, line transforms; and the exact ray caster."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from features import (
    FeatureError,
    Pose2,
    line_through_points,
    line_to_child,
    line_to_parent,
    normalize_line,
    wrap_angle,
)
from sensors.raycast import cast_rays, pls_bearings

angles = st.floats(-20.0, 20.0)
poses = st.builds(Pose2, st.floats(-10, 10), st.floats(-10, 10), st.floats(-np.pi, np.pi))


@given(angles)
def test_wrap_angle_is_in_half_open_interval_and_equivalent(a):
    w = wrap_angle(a)
    assert -np.pi < w <= np.pi
    assert np.cos(w) == pytest.approx(np.cos(a), abs=1e-9)
    assert np.sin(w) == pytest.approx(np.sin(a), abs=1e-9)


def test_wrap_angle_edges_and_arrays():
    assert wrap_angle(np.pi) == np.pi
    assert wrap_angle(-np.pi) == np.pi
    # found by hypothesis: just above pi, rounding used to give -pi
    assert wrap_angle(np.pi + 4.440892098500626e-16) == np.pi
    assert wrap_angle(np.array([np.pi + 4.440892098500626e-16]))[0] == np.pi
    np.testing.assert_allclose(wrap_angle(np.array([0.0, 3 * np.pi, -0.5])), [0.0, np.pi, -0.5])


def test_normalize_line_flips_negative_distance():
    alpha, d = normalize_line(0.5, -2.0)
    assert d == 2.0 and alpha == pytest.approx(0.5 - np.pi)


@given(poses, poses)
def test_pose_compose_inverse_round_trip(a, b):
    ab = a.compose(b)
    back = ab.compose(b.inverse())
    np.testing.assert_allclose(back.as_array()[:2], a.as_array()[:2], atol=1e-9)
    assert wrap_angle(back.theta - a.theta) == pytest.approx(0.0, abs=1e-9)
    pts = np.array([[1.0, 2.0], [-3.0, 0.5]])
    np.testing.assert_allclose(
        ab.transform_points(pts), a.transform_points(b.transform_points(pts))
    )


@given(poses, st.floats(-np.pi, np.pi), st.floats(0.1, 20.0))
def test_line_transforms_keep_points_on_the_line(T_parent_child, alpha_child, d_child):
    """A point on the child-frame line maps onto the parent-frame line, and back."""
    alpha_parent, d_parent = line_to_parent(alpha_child, d_child, T_parent_child)
    assert d_parent >= 0.0 and -np.pi < alpha_parent <= np.pi
    normal = np.array([np.cos(alpha_child), np.sin(alpha_child)])
    points_child = d_child * normal + np.outer([-3.0, 0.0, 4.0], [-normal[1], normal[0]])
    points_parent = T_parent_child.transform_points(points_child)
    n_parent = np.array([np.cos(alpha_parent), np.sin(alpha_parent)])
    np.testing.assert_allclose(points_parent @ n_parent, d_parent, atol=1e-9)
    alpha_back, d_back = line_to_child(alpha_parent, d_parent, T_parent_child)
    if d_child > 1e-6:
        assert wrap_angle(alpha_back - alpha_child) == pytest.approx(0.0, abs=1e-9)
        assert d_back == pytest.approx(d_child, abs=1e-9)


def test_line_through_points():
    alpha, d = line_through_points((2.0, -5.0), (2.0, 5.0))
    assert alpha == pytest.approx(0.0) and d == pytest.approx(2.0)
    alpha, d = line_through_points((-5.0, -1.0), (5.0, -1.0))
    assert alpha == pytest.approx(-np.pi / 2) and d == pytest.approx(1.0)
    with pytest.raises(FeatureError, match="distinct"):
        line_through_points((1.0, 1.0), (1.0, 1.0))


def test_ray_caster_is_exact_on_known_geometry():
    """A wall at x = 4 seen from the origin: r = 4 / cos(phi); a nearer wall occludes it; beams
    that miss every wall have no return."""
    walls = np.array([[[4.0, -10.0], [4.0, 10.0]], [[2.0, 0.5], [2.0, 1.5]]])
    bearings = pls_bearings()
    ranges, ids = cast_rays(Pose2(0.0, 0.0, 0.0), bearings, walls)
    front = np.abs(bearings) < np.arctan2(10.0, 4.0)
    occluded = (bearings > np.arctan2(0.5, 2.0)) & (bearings < np.arctan2(1.5, 2.0))
    wall0 = front & ~occluded
    np.testing.assert_allclose(ranges[wall0], 4.0 / np.cos(bearings[wall0]), rtol=1e-12)
    np.testing.assert_allclose(ranges[occluded], 2.0 / np.cos(bearings[occluded]), rtol=1e-12)
    assert np.all(ids[occluded] == 1) and np.all(ids[wall0] == 0)
    assert np.all(np.isnan(ranges[~front])) and np.all(ids[~front] == -1)
    # a pose turns the beams: the same wall straight ahead from a rotated, shifted sensor
    ranges, _ = cast_rays(Pose2(1.0, 0.0, np.pi / 2), np.array([-np.pi / 2]), walls)
    assert ranges[0] == pytest.approx(3.0)


def test_ray_caster_respects_max_range():
    walls = np.array([[[60.0, -1.0], [60.0, 1.0]]])
    ranges, ids = cast_rays(Pose2(0.0, 0.0, 0.0), np.array([0.0]), walls, max_range=50.0)
    assert np.isnan(ranges[0]) and ids[0] == -1

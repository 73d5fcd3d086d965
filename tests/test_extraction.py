"""Segmentation and extract_lines on synthetic scans of known polygons."""

from __future__ import annotations

import numpy as np
import pytest

from features import (
    ExtractionConfig,
    FeatureError,
    NoisePolicy,
    Pose2,
    Scan,
    extract_lines,
    wrap_angle,
)
from features.segmentation import merge_pieces, run_ids
from scenarios.worlds import corridor_walls, polygon_walls
from tests.helpers import segment, simulated_scan

WORLDS = {
    "rectangle": polygon_walls([(0, 0), (8, 0), (8, 5), (0, 5)]),
    "l-room": polygon_walls([(0, 0), (10, 0), (10, 3), (4, 3), (4, 8), (0, 8)]),
    "irregular": polygon_walls([(0, 0), (7, -1), (9, 3), (5, 6), (1, 5)]),
    "corridor": corridor_walls(length=20.0),
}
POSES = {
    "rectangle": [Pose2(2, 1.5, 0.3), Pose2(4, 2.5, 2.0), Pose2(6.5, 4, -2.5)],
    "l-room": [Pose2(2, 1.5, 0.2), Pose2(2, 6, -1.2), Pose2(7, 1.5, 2.9)],
    "irregular": [Pose2(4, 2, 0.5), Pose2(3, 3, -2.0), Pose2(6, 1, 1.8)],
    "corridor": [Pose2(3, 0.1, 0.1), Pose2(9.2, -0.3, 0.6), Pose2(15, 0.4, -2.8)],
}
CASES = [(world, i) for world in WORLDS for i in range(3)]


def visible_walls(phi, true_ranges, wall_ids, lines_sensor, max_incidence_deg=75.0):
    """Walls a line extractor must find: >= 10 beams and >= 0.5 m seen at incidence <= 75°.

    The breakpoint detector (lambda = 10°) treats beams beyond 80° incidence as discontinuous
    by design, so grazing parts of a wall do not count towards its visibility.
    """
    out = []
    for w in np.unique(wall_ids[wall_ids >= 0]):
        alpha, _ = lines_sensor[w]
        beams = np.flatnonzero(wall_ids == w)
        beams = beams[np.abs(wrap_angle(phi[beams] - alpha)) <= np.deg2rad(max_incidence_deg)]
        if beams.size < 10:
            continue
        pts = true_ranges[beams, None] * np.column_stack((np.cos(phi[beams]), np.sin(phi[beams])))
        if np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)) >= 0.5:
            out.append(int(w))
    return out


def majority_wall(line, wall_ids):
    hit, counts = np.unique(wall_ids[line.indices], return_counts=True)
    return int(hit[np.argmax(counts)])


@pytest.mark.parametrize(("world", "pose_index"), CASES)
def test_every_visible_wall_is_found_with_the_right_line(world, pose_index):
    walls, pose = WORLDS[world], POSES[world][pose_index]
    for seed in range(5):
        rng = np.random.default_rng(1000 * pose_index + seed)
        scan, wall_ids, true_ranges, truth = simulated_scan(walls, pose, rng)
        lines = extract_lines(scan)
        found = {}
        for line in lines:
            w = majority_wall(line, wall_ids)
            alpha, d = truth[w]
            err = np.array([wrap_angle(line.alpha - alpha), line.d - d])
            # no systematic errors are simulated here: the random covariance plus the
            # quantization bias (its systematic part, sec. 2.2) explains the error; 5 sigma
            sigma = np.sqrt(np.diag(line.cov_random))
            quant = np.abs(line.bound.sources["quantization"])
            assert np.all(np.abs(err) <= 5.0 * sigma + quant), (world, seed, w, err, sigma)
            found.setdefault(w, []).append(line)
        expected = visible_walls(scan.angles, true_ranges, wall_ids, truth)
        missing = sorted(set(expected) - set(found))
        assert not missing, (world, pose_index, seed, missing)


@pytest.mark.parametrize(("world", "pose_index"), CASES)
def test_no_segment_spans_a_corner_and_indices_partition_the_used_beams(world, pose_index):
    walls, pose = WORLDS[world], POSES[world][pose_index]
    for seed in range(5):
        rng = np.random.default_rng(77 + seed)
        scan, wall_ids, true_ranges, truth = simulated_scan(walls, pose, rng)
        lines = extract_lines(scan)
        used = np.concatenate([line.indices for line in lines])
        # a partition: no beam in two lines, every index a valid beam, indices ascending
        assert np.unique(used).size == used.size
        assert np.all(np.isfinite(scan.ranges[used]))
        for line in lines:
            assert line.n_points == line.indices.size
            assert np.all(np.diff(line.indices) > 0)
            w = majority_wall(line, wall_ids)
            alpha, d = truth[w]
            # Beams of another wall are allowed only where they are indistinguishable from
            # this one: the true point lies within 3 sigma of the quantizer output noise,
            # 3 sqrt(1.7^2 + 5^2 / 12) cm = 6.7 cm (eqs. 33-35), of this wall's line. That
            # happens next to obtuse corners, where the other wall leaves this line slowly.
            foreign = line.indices[wall_ids[line.indices] != w]
            pts = true_ranges[foreign, None] * np.column_stack(
                (np.cos(scan.angles[foreign]), np.sin(scan.angles[foreign]))
            )
            off_line = np.abs(pts @ np.array([np.cos(alpha), np.sin(alpha)]) - d)
            assert np.all(off_line <= 0.067), (world, seed, w, foreign, off_line)


def test_no_beam_is_lost_at_a_split_point():
    """A noise-free square room seen over a full circle: the four lines together use every
    beam, the first and the last included; no split point is dropped. (The heading is off the
    diagonal by 0.1° so that no beam hits a corner exactly.)"""
    walls = polygon_walls([(-3, -3), (3, -3), (3, 3), (-3, 3)])
    bearings = np.linspace(-np.pi, np.pi, 721)[:-1]  # full circle, 0.5°
    scan, wall_ids, true_ranges, _ = simulated_scan(
        walls,
        Pose2(0.0, 0.0, np.pi / 4 + np.deg2rad(0.1)),
        np.random.default_rng(0),
        sigma_n=0.0,
        q_r=0.0,
        bearings=bearings,
    )
    lines = extract_lines(scan)
    assert len(lines) == 4
    used = np.sort(np.concatenate([line.indices for line in lines]))
    np.testing.assert_array_equal(used, np.arange(scan.n_beams))
    for line in lines:  # noise-free: every line exact and from one wall only
        assert np.unique(wall_ids[line.indices]).size == 1


def test_merge_across_the_pi_cut():
    """Two pieces of one wall whose fits straddle alpha = ±pi merge into one line."""
    rng = np.random.default_rng(4)
    phi, r = segment(np.pi, 3.0, -30.0, 30.0)  # the wall x = -3, seen around bearing pi
    phi = wrap_angle(phi)  # bearings given across the cut: ..., 179.5°, 180°, -179.5°, ...
    r = r + rng.normal(0.0, 0.01, r.size)
    half = phi.size // 2
    starts, ends = np.array([0, half]), np.array([half, phi.size])
    _, _, alpha_pieces, _, _, _, _ = merge_pieces(phi, r, starts, ends, np.array([0, 1]), 0.01, 0.0)
    merged = merge_pieces(phi, r, starts, ends, run_ids(np.array([0]), starts), 0.01, 13.8)
    assert merged[0].size == 1 and merged[1][0] == phi.size
    assert abs(wrap_angle(merged[2][0] - np.pi)) < 0.01
    # and the whole pipeline finds one line there
    lines = extract_lines(Scan(phi, r))
    assert len(lines) == 1 and lines[0].n_points == phi.size
    assert abs(wrap_angle(lines[0].alpha - np.pi)) < 0.01 and lines[0].d == pytest.approx(
        3, abs=0.01
    )
    assert alpha_pieces.size == 2  # threshold 0 keeps the pieces apart


def test_policies_choose_the_covariance():
    rng = np.random.default_rng(8)
    scan, *_ = simulated_scan(WORLDS["rectangle"], POSES["rectangle"][0], rng)
    naive = extract_lines(scan, policy="naive")
    inflated = extract_lines(scan, policy=NoisePolicy.INFLATED)
    sources = extract_lines(scan, ExtractionConfig(policy="inflated-sources"))
    assert len(naive) == len(inflated) == len(sources) >= 3
    for a, b, c in zip(naive, inflated, sources, strict=True):
        np.testing.assert_array_equal(a.cov, a.cov_random)
        expected = a.cov_random + np.diag([a.bound.alpha**2, a.bound.d**2])
        np.testing.assert_allclose(b.cov, expected, rtol=1e-12)
        v = np.array([a.bound.sources[n] for n in ("constant", "range", "incidence")])
        q = a.bound.quantization_matrix
        np.testing.assert_allclose(c.cov, a.cov_random + v.T @ v + q @ q.T, rtol=1e-12)
        for cov in (a.cov, b.cov, c.cov):
            assert np.all(np.linalg.eigvalsh(cov) > 0.0)


def test_quantization_covariance_has_the_error_ellipse_as_its_one_sigma_contour():
    phi, r = segment(0.3, 2.0, -20.0, 40.0)
    from features import systematic_bound

    q = systematic_bound(phi, r, 0.3, 2.0).quantization_matrix
    eps = np.linspace(0, 2 * np.pi, 50)
    v = q @ np.vstack((np.cos(eps), np.sin(eps)))
    m = np.einsum("in,ij,jn->n", v, np.linalg.inv(q @ q.T), v)
    np.testing.assert_allclose(m, 1.0, rtol=1e-9)


def test_endpoints_lie_on_the_line_and_bound_the_segment():
    rng = np.random.default_rng(9)
    scan, *_ = simulated_scan(WORLDS["l-room"], POSES["l-room"][0], rng)
    for line in extract_lines(scan):
        n = np.array([np.cos(line.alpha), np.sin(line.alpha)])
        np.testing.assert_allclose(line.endpoints @ n, line.d, atol=1e-9)
        assert line.length == pytest.approx(np.linalg.norm(np.diff(line.endpoints, axis=0)))
        assert line.length >= 0.3 and line.n_points >= 8


@pytest.mark.parametrize(
    "ranges",
    [np.array([]), np.full(361, np.nan), np.full(361, np.inf), np.full(361, 60.0), np.zeros(361)],
    ids=["empty", "all-nan", "all-inf", "beyond-max-range", "zeros"],
)
def test_scans_without_usable_returns_give_no_lines(ranges):
    angles = np.linspace(-np.pi / 2, np.pi / 2, ranges.size)
    assert extract_lines(Scan(angles, ranges)) == []


def test_bad_input_gives_clear_errors():
    with pytest.raises(FeatureError, match="differ in length"):
        Scan(np.zeros(3), np.zeros(4))
    with pytest.raises(FeatureError, match="1-D"):
        Scan(np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(FeatureError, match="features.Scan"):
        extract_lines((np.zeros(3), np.zeros(3)))
    with pytest.raises(FeatureError, match="unknown noise policy"):
        extract_lines(Scan(np.zeros(3), np.ones(3)), policy="optimistic")
    with pytest.raises(FeatureError, match="min_points"):
        ExtractionConfig(min_points=2)
    with pytest.raises(FeatureError, match="max_range"):
        ExtractionConfig(min_range=5.0, max_range=1.0)
    with pytest.raises(FeatureError, match="merge_probability"):
        ExtractionConfig(merge_probability=1.0)


def test_sigma_r_estimated_per_line_when_not_given():
    rng = np.random.default_rng(12)
    scan, *_ = simulated_scan(WORLDS["rectangle"], POSES["rectangle"][1], rng)
    lines = extract_lines(scan, ExtractionConfig(sigma_r=None))
    assert lines
    # quantizer output noise: sqrt(1.7^2 + 5^2/12) cm ~ 2.1 cm (eqs. 33-35); generous range
    sig = np.array([line.sigma_r for line in lines if line.n_points > 30])
    assert np.all((sig > 0.012) & (sig < 0.035)), sig

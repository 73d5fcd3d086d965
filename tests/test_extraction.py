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
from features.polar_fit import kernels
from features.segmentation import find_runs, merge_pieces
from scenarios.library import corridor_world
from scenarios.world import polyline
from tests.helpers import segment, simulated_scan


def polygon(vertices):
    return polyline(vertices, closed=True)


WORLDS = {
    "rectangle": polygon([(0, 0), (8, 0), (8, 5), (0, 5)]),
    "l-room": polygon([(0, 0), (10, 0), (10, 3), (4, 3), (4, 8), (0, 8)]),
    "irregular": polygon([(0, 0), (7, -1), (9, 3), (5, 6), (1, 5)]),
    "corridor": corridor_world(length=20.0).walls,
}
POSES = {
    "rectangle": [Pose2(2, 1.5, 0.3), Pose2(4, 2.5, 2.0), Pose2(6.5, 4, -2.5)],
    "l-room": [Pose2(2, 1.5, 0.2), Pose2(2, 6, -1.2), Pose2(7, 1.5, 2.9)],
    "irregular": [Pose2(4, 2, 0.5), Pose2(3, 3, -2.0), Pose2(6, 1, 1.8)],
    "corridor": [Pose2(3, 0.1, 0.1), Pose2(9.2, -0.3, 0.6), Pose2(15, 0.4, -2.8)],
}
CASES = [(world, i) for world in WORLDS for i in range(3)]


def visible_walls(phi, true_ranges, wall_ids, lines_sensor, max_incidence_deg=70.0):
    """Walls a line extractor must find: >= 10 beams and >= 0.5 m seen at incidence <= 70°.

    The extractor drops a line seen only beyond the 70° its incidence error was calibrated to
    (``ExtractionConfig.max_incidence``), and its breakpoint detector (lambda = 10°) treats
    beams beyond 80° incidence as discontinuous, both by design, so grazing parts of a wall do
    not count towards its visibility.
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
            assert np.all(np.diff(line.indices) > 0)  # a 180° scan has no seam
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
    walls = polygon([(-3, -3), (3, -3), (3, 3), (-3, 3)])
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


def test_a_wall_across_the_seam_of_a_full_circle_scan_is_one_line():
    """Heading 0 in a square room: the wall behind the sensor spans the seam between the last
    beam (+179.5°) and the first (-180°); it must come out as one line, not two."""
    walls = polygon([(-3, -2), (3, -2), (3, 2), (-3, 2)])
    bearings = np.linspace(-np.pi, np.pi, 721)[:-1] + np.deg2rad(0.1)
    scan, wall_ids, _, truth = simulated_scan(
        walls, Pose2(0.5, 0.3, 0.0), np.random.default_rng(1), bearings=bearings
    )
    lines = extract_lines(scan)
    assert len(lines) == 4
    assert sorted(majority_wall(line, wall_ids) for line in lines) == [0, 1, 2, 3]
    behind = [line for line in lines if abs(wrap_angle(line.alpha - np.pi)) < 0.1]
    assert len(behind) == 1 and 0 in behind[0].indices and scan.n_beams - 1 in behind[0].indices
    used = np.concatenate([line.indices for line in lines])
    assert np.unique(used).size == used.size


def test_merge_across_the_pi_cut():
    """Two pieces of one wall whose fits lie on either side of alpha = ±pi merge into one line.

    The pieces are two slightly different lines, alpha = pi - 1e-3 and -pi + 1e-3: 2 mrad
    apart, but 2 pi apart without wrapping.
    """
    phi_a, r_a = segment(np.pi - 1e-3, 3.0, -30.0, -0.5)
    phi_b, r_b = segment(-np.pi + 1e-3, 3.0, 0.0, 30.0)
    phi = wrap_angle(np.concatenate((phi_a, phi_b)))  # bearings given across the cut
    r = np.concatenate((r_a, r_b))
    starts, ends = np.array([0, phi_a.size]), np.array([phi_a.size, phi.size])
    apart = merge_pieces(phi, r, starts, ends, np.array([0, 1]), 0.024, 13.8)  # two runs
    assert apart[2][0] > 3.1 and apart[2][1] < -3.1  # the fits straddle the cut
    merged = merge_pieces(phi, r, starts, ends, np.zeros(2, dtype=int), 0.024, 13.8)
    assert merged[0].size == 1 and merged[1][0] == phi.size
    assert abs(wrap_angle(merged[2][0] - np.pi)) < 2e-3
    # and the whole pipeline finds one line there
    lines = extract_lines(Scan(phi, r))
    assert len(lines) == 1 and lines[0].n_points == phi.size
    assert abs(wrap_angle(lines[0].alpha - np.pi)) < 2e-3
    assert lines[0].d == pytest.approx(3.0, abs=0.01)


def test_merge_statistic_handles_the_d_sign_flip():
    """Near d = 0 one line can be fitted as (alpha, d) and as (alpha + pi, d'); the statistic
    compares (alpha1, d1) with (alpha2 - pi, -d2) and flips the covariance's off-diagonal."""
    merge_statistic = kernels()._merge_statistic
    c1 = np.array([[1e-4, 2e-5], [2e-5, 4e-4]])
    c2 = np.array([[2e-4, -1e-5], [-1e-5, 3e-4]])
    got = merge_statistic(0.1, 0.01, c1, 0.1 + np.pi + 0.002, 0.005, c2)
    diff = np.array([-0.002, 0.01 + 0.005])  # (alpha1 - (alpha2 - pi), d1 - (-d2))
    flip = np.diag([1.0, -1.0])
    expected = diff @ np.linalg.solve(c1 + flip @ c2 @ flip, diff)
    assert got == pytest.approx(expected, rel=1e-12)
    # without a flip the plain difference is used
    same = merge_statistic(0.1, 1.0, c1, 0.12, 1.01, c2)
    diff = np.array([-0.02, -0.01])
    assert same == pytest.approx(diff @ np.linalg.solve(c1 + c2, diff), rel=1e-12)


def test_merge_recomputes_the_statistics_next_to_a_merged_pair():
    """Pieces A | B | C: B and C are one line, A is tilted by 15 mrad. Against the short B alone
    A looks compatible (chi2 3.9 < 13.8), against the merged BC it does not (27.8): once B and C
    merge, the A-BC statistic must be recomputed and A stays apart."""
    phi_a, r_a = segment(0.2 + 0.015, 3.0, -40.0, -30.0)
    phi_b, r_b = segment(0.2, 3.0, -29.5, -20.0)
    phi_c, r_c = segment(0.2, 3.0, -19.5, 40.0)
    phi = np.concatenate((phi_a, phi_b, phi_c))
    r = np.concatenate((r_a, r_b, r_c))
    na, nb = phi_a.size, phi_b.size
    starts, ends = np.array([0, na, na + nb]), np.array([na, na + nb, phi.size])
    merged = merge_pieces(phi, r, starts, ends, np.zeros(3, dtype=int), 0.024, 13.8)
    np.testing.assert_array_equal(merged[0], [0, na])
    np.testing.assert_array_equal(merged[1], [na, phi.size])


def test_small_pieces_join_the_neighbour_they_fit():
    """A 1-point piece between two pieces of one wall is judged by its range residual against
    the neighbouring line (variance sigma^2 + h C h^T): on the wall it joins and lets the whole
    wall merge; 30 cm off the wall it stays apart."""
    phi, r = segment(0.3, 2.0, -30.0, 30.0)
    mid = phi.size // 2
    starts, ends = np.array([0, mid, mid + 1]), np.array([mid, mid + 1, phi.size])
    merged = merge_pieces(phi, r, starts, ends, np.zeros(3, dtype=int), 0.024, 13.8)
    assert merged[0].size == 1
    r_out = r.copy()
    r_out[mid] += 0.3
    apart = merge_pieces(phi, r_out, starts, ends, np.zeros(3, dtype=int), 0.024, 13.8)
    assert apart[0].size == 3


def test_residual_statistic_matches_its_formula():
    rng = np.random.default_rng(21)
    phi, r = segment(-0.4, 2.5, -20.0, 25.0)
    r = r + rng.normal(0.0, 0.02, r.size)
    cov = np.array([[3e-4, -5e-5], [-5e-5, 2e-4]])
    alpha, d, sigma = -0.41, 2.49, 0.02
    got = kernels()._residual_statistic(phi, r, 3, 7, alpha, d, cov, sigma)
    c = np.cos(alpha - phi[3:7])
    h = np.column_stack((d * np.sin(alpha - phi[3:7]) / c**2, 1.0 / c))
    var = sigma**2 + np.einsum("ij,jk,ik->i", h, cov, h)
    assert got == pytest.approx(np.sum((r[3:7] - d / c) ** 2 / var), rel=1e-12)


def test_breakpoint_threshold_includes_the_noise_term():
    """Two beams 0.5° apart at 4 m: the adaptive limit is r sin(dphi) / sin(lambda - dphi)
    (0.211 m at lambda = 10°) plus 3 sigma. A jump of 0.25 m breaks without noise allowance
    (sigma = 0) and does not with sigma = 2.4 cm (limit 0.283 m)."""
    dphi = np.deg2rad(0.5)
    limit = 4.0 * np.sin(dphi) / np.sin(np.deg2rad(10.0) - dphi)
    assert 0.21 < limit < 0.212
    phi = np.array([0.0, dphi])
    # choose r2 so that the Cartesian jump is 0.25 m
    r2 = np.cos(dphi) * 4.0 + np.sqrt(0.25**2 - (4.0 * np.sin(dphi)) ** 2)
    r = np.array([4.0, r2])
    assert find_runs(phi, r, np.deg2rad(10.0), 0.0)[0].size == 2
    assert find_runs(phi, r, np.deg2rad(10.0), 0.024)[0].size == 1
    # a bearing gap of lambda or more always breaks
    assert find_runs(np.array([0.0, 0.2]), np.array([4.0, 4.0]), np.deg2rad(10.0), 1.0)[0].size == 2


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
    with pytest.raises(FeatureError, match="systematic"):
        ExtractionConfig(systematic=None)
    with pytest.raises(FeatureError, match="boundary_window"):
        ExtractionConfig(boundary_window=2**70)
    with pytest.raises(FeatureError, match="sigma_r"):
        ExtractionConfig(sigma_r="x")
    with pytest.raises(FeatureError, match="numeric"):
        Scan(np.zeros(3), np.zeros(3), stamp="noon")
    with pytest.raises(FeatureError, match="numeric"):
        Scan(["a", "b"], [1.0, 2.0])


def test_sigma_r_estimated_per_line_when_not_given():
    rng = np.random.default_rng(12)
    scan, *_ = simulated_scan(WORLDS["rectangle"], POSES["rectangle"][1], rng)
    lines = extract_lines(scan, ExtractionConfig(sigma_r=None))
    assert lines
    # quantizer output noise: sqrt(1.7^2 + 5^2/12) cm ~ 2.1 cm (eqs. 33-35); generous range
    sig = np.array([line.sigma_r for line in lines if line.n_points > 30])
    assert np.all((sig > 0.012) & (sig < 0.035)), sig


def assert_same(a, b):
    """Equal to the last bit: arrays, dataclasses (field by field), dicts, tuples, scalars."""
    from dataclasses import fields, is_dataclass

    if is_dataclass(a):
        assert type(a) is type(b)
        for f in fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name))
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b or (a != a and b != b)  # nan equals nan here


def test_a_shared_extraction_gives_every_policy_the_lines_extract_lines_gives():
    """One scan, every policy: the shared extraction segments and fits it once and returns,
    field by field, what extract_lines returns for that policy; another scan (or profile) is
    computed anew."""
    from dataclasses import replace

    from features import ExtractionConfig, NoisePolicy, extract_lines
    from features.extraction import SharedExtraction

    rng = np.random.default_rng(11)
    angles = np.radians(np.arange(-90.0, 90.5, 0.5))
    ranges = 3.0 / np.maximum(np.cos(angles - 0.3), 0.35) + rng.normal(0, 0.01, angles.size)
    scan = Scan(angles, ranges)
    shared = SharedExtraction()
    for policy in NoisePolicy:
        config = ExtractionConfig(policy=policy)
        got, want = shared(scan, config), extract_lines(scan, config)
        assert len(got) == len(want) > 0
        for a, b in zip(got, want, strict=True):
            assert_same(a, b)
    assert shared.computed == 1  # one geometry for every policy
    other = Scan(angles, ranges + 0.5)
    shared(other, ExtractionConfig())
    shared(scan, replace(ExtractionConfig(), min_length=1.5))  # another profile
    assert shared.computed == 3

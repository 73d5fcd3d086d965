"""A segment owns only its beams: constructed corners, depth jumps and clean walls.

Each scan is built beam by beam from a known wall, ``r = d / cos(phi - alpha)``, with seeded
Gaussian range noise of 1 cm and the extractor told that noise (``sigma_r = 0.01``), so the
end-beam rule's random allowance is known: sqrt(10.83) sd of the deleted residual, plus the
beam's own systematic error that the line does not carry.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from features import ExtractionConfig, LineslamError, Scan, extract_lines, wrap_angle
from slam.evaluation.line_honesty import THREE_SIGMA_CHI2

SIGMA = 0.01
ALPHA, D = math.radians(90.0), 1.0  # the wall y = 1 m, seen from the origin
BEARINGS = np.radians(np.arange(10.0, 160.01, 0.5))


def wall_ranges(phi):
    return D / np.cos(phi - ALPHA)


def config(own: bool) -> ExtractionConfig:
    return ExtractionConfig(sigma_r=SIGMA, own_beams=own)


def the_wall(lines):
    """The line of the wall y = 1 m among ``lines``."""
    near = [ln for ln in lines if abs(wrap_angle(ln.alpha - ALPHA)) < 0.2 and abs(ln.d - D) < 0.2]
    assert len(near) == 1, f"one line of the wall expected, got {len(near)}"
    return near[0]


def error_nees(line):
    e = np.array([wrap_angle(line.alpha - ALPHA), line.d - D])
    return float(e @ np.linalg.solve(line.cov_random, e))


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_a_beam_of_the_next_wall_at_a_corner_seen_end_on_is_not_the_walls(seed):
    # the wall's first beam (bearing 10°, incidence 80°, 5.8 m) hits the edge of the next
    # wall 25 cm short of this one (a door frame standing proud, seen end-on): one beam, 4 cm
    # from the line, so neither the breakpoint detector nor the end-point split parts it
    rng = np.random.default_rng(seed)
    r = wall_ranges(BEARINGS) + rng.normal(0.0, SIGMA, BEARINGS.size)
    r[0] -= 0.25
    scan = Scan(BEARINGS, r)
    plain = the_wall(extract_lines(scan, config(False)))
    owned = the_wall(extract_lines(scan, config(True)))
    assert 0 in plain.indices  # as split and merged, the stray beam is the wall's
    assert 0 not in owned.indices
    assert owned.indices[0] == 1  # and nothing else was cut
    # the stray beam moves the plain fit outside its own random 3-sigma ellipse; the owned fit
    # is inside it (the truth is known exactly; only 1 cm noise remains)
    assert error_nees(plain) > THREE_SIGMA_CHI2
    assert error_nees(owned) < THREE_SIGMA_CHI2


def test_a_mixed_pixel_at_a_depth_jump_belongs_to_no_line():
    # the wall stops at bearing 100°; behind it, 2 m further away, another wall y = 3 m; the
    # beam at the edge returns a range between the two (a mixed pixel)
    rng = np.random.default_rng(11)
    far = BEARINGS >= math.radians(100.25)
    r = np.where(far, 3.0 / np.sin(BEARINGS), wall_ranges(BEARINGS))
    r = r + rng.normal(0.0, SIGMA, BEARINGS.size)
    edge = int(np.flatnonzero(far)[0])
    r[edge] = 0.5 * (wall_ranges(BEARINGS[edge]) + 3.0 / np.sin(BEARINGS[edge]))
    lines = extract_lines(Scan(BEARINGS, r), config(True))
    assert not any(edge in ln.indices for ln in lines)
    owned = the_wall(lines)
    assert error_nees(owned) < THREE_SIGMA_CHI2


def test_a_clean_wall_keeps_exactly_the_papers_fit():
    # over 200 noisy scans of one clean wall, a line with all its beams is the plain fit bit
    # for bit, and the rule cuts an end beam of a clean wall rarely: each end is tested at
    # chi2(1) 0.999 plus the beam's own bounds, so fewer than 1 % of the scans may lose one
    rng = np.random.default_rng(2026)
    cut = 0
    for _ in range(200):
        r = wall_ranges(BEARINGS) + rng.normal(0.0, SIGMA, BEARINGS.size)
        scan = Scan(BEARINGS, r)
        plain = the_wall(extract_lines(scan, config(False)))
        owned = the_wall(extract_lines(scan, config(True)))
        if owned.n_points == plain.n_points:
            assert np.array_equal(owned.indices, plain.indices)
            assert (owned.alpha, owned.d) == (plain.alpha, plain.d)
            np.testing.assert_array_equal(owned.cov, plain.cov)
            assert owned.bound.alpha == plain.bound.alpha and owned.bound.d == plain.bound.d
        else:
            cut += 1
    assert cut <= 2


def test_lines_of_a_simulated_building_are_inside_their_own_3_sigma_ellipses():
    # the known answer of line honesty: corridor-loop's scanner without systematic errors
    # (noise and 5 cm quanta stay), every 2nd pose, seed 1; the inflated covariance holds at
    # most 1 % of the lines outside 3 sigma only with the end beams the lines' own and the
    # lines seen only beyond the calibrated incidence dropped (measured, inflated / naive:
    # 0.05 / 0.97 % with both rules, 0.35 / 2.49 % with the end-beam rule alone, 1.64 /
    # 5.67 % with neither)
    import dataclasses

    from scenarios.library import build_scenario
    from slam.evaluation.line_honesty import score_lines

    scenario = build_scenario("corridor-loop")
    scenario = dataclasses.replace(scenario, scanner=scenario.scanner.ideal())
    both = score_lines(scenario, ExtractionConfig(), every=2, seed=1)
    owned = score_lines(scenario, ExtractionConfig(max_incidence=math.pi / 2), every=2, seed=1)
    neither = score_lines(
        scenario, ExtractionConfig(own_beams=False, max_incidence=math.pi / 2), every=2, seed=1
    )
    assert both.errors.shape[0] > 1500
    assert both.outside("inflated") <= 0.01 < neither.outside("inflated")
    assert owned.outside("inflated") <= 0.01  # the end-beam rule alone suffices for inflated
    assert both.outside("naive") < 0.5 * owned.outside("naive")


def test_a_constant_range_offset_does_not_cut_a_walls_own_grazing_beams():
    # a constant 5 cm range offset is not a line in polar form: at 80° incidence a wall's own
    # end beam misses the line of the others by about 1.4 r_b (7 cm), ten times its 5 mm
    # noise; the rule allows the part of the offset the line does not carry, so over 200
    # scans no beam of the wall is cut (measured 0 of 200; 198 without that allowance)
    from features import SystematicParams

    rng = np.random.default_rng(1)
    cfg = ExtractionConfig(sigma_r=0.005, systematic=SystematicParams(r_b=0.05))
    bearings = np.radians(np.arange(10.0, 170.01, 0.5))
    cut = 0
    for _ in range(200):
        r = wall_ranges(bearings) + 0.05 + rng.normal(0.0, 0.005, bearings.size)
        cut += the_wall(extract_lines(Scan(bearings, r), cfg)).n_points < bearings.size
    assert cut <= 2


def test_scores_of_several_seeds_join_into_one_set():
    # two seeds' scores joined: every line kept in order, and the fraction outside 3 sigma is
    # the line-weighted mean of the two (a known answer from the parts themselves)
    from scenarios.library import build_scenario
    from slam.evaluation.line_honesty import LineScores, score_lines

    scenario = build_scenario("corridor")
    parts = [score_lines(scenario, ExtractionConfig(), every=10, seed=s) for s in (1, 2)]
    joined = LineScores.joined(parts)
    n = [p.errors.shape[0] for p in parts]
    assert joined.errors.shape == (sum(n), 2)
    np.testing.assert_array_equal(joined.errors[n[0] :], parts[1].errors)
    np.testing.assert_array_equal(joined.nees["inflated"][: n[0]], parts[0].nees["inflated"])
    np.testing.assert_array_equal(joined.n_points, np.concatenate([p.n_points for p in parts]))
    np.testing.assert_array_equal(joined.purity, np.concatenate([p.purity for p in parts]))
    expected = sum(p.outside("naive") * k for p, k in zip(parts, n, strict=True)) / sum(n)
    assert joined.outside("naive") == pytest.approx(expected, abs=1e-12)
    with pytest.raises(LineslamError, match="at least one"):
        LineScores.joined([])


def test_a_line_seen_only_beyond_the_calibrated_incidence_is_dropped():
    # the wall y = 1 m from the origin: bearings 10-18° meet it at 72-80° incidence, beyond
    # the 70° the paper calibrated its incidence error to, so no line of it is kept; seen on
    # to 30° (60° incidence, well inside whatever the fit's angle error) the line is kept,
    # and with max_incidence = pi/2 the grazing one is too
    rng = np.random.default_rng(2)
    grazing = np.radians(np.arange(10.0, 18.01, 0.5))
    r = wall_ranges(grazing) + rng.normal(0.0, SIGMA, grazing.size)
    cfg = ExtractionConfig(sigma_r=SIGMA, min_length=0.3)
    assert extract_lines(Scan(grazing, r), cfg) == []
    kept = extract_lines(
        Scan(grazing, r), ExtractionConfig(sigma_r=SIGMA, max_incidence=math.pi / 2)
    )
    assert len(kept) == 1
    reach = np.radians(np.arange(10.0, 30.01, 0.5))
    r2 = wall_ranges(reach) + rng.normal(0.0, SIGMA, reach.size)
    assert len(extract_lines(Scan(reach, r2), cfg)) == 1
    with pytest.raises(LineslamError, match="max_incidence"):
        ExtractionConfig(max_incidence=0.0)

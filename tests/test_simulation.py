"""The simulated PLS: quantizer statistics, ray casting, each error term, odometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from features import FeatureError, Pose2, SystematicParams, wrap_angle
from scenarios.world import World, polyline
from sensors.odometry import OdometryModel, delta_to_rtr, relative_pose, simulate_odometry
from sensors.pls_model import ScannerErrorModel
from sensors.quantizer import quantize_ranges, quantizer_error_moments, range_quantum
from sensors.raycast import cast_rays, pls_bearings
from sensors.simulated_pls import SimulatedPLS

NO_SYSTEMATIC = dict(r_b=0.0, k=0.0, w=0.0, warmup_drift=0.0, band_width=math.inf)


def test_quantizer_matches_eqs_33_to_35():
    """Mean and std of the truncating quantizer's error over two quanta, simulated vs analytic.
    20,000 draws per range: the standard error of the mean is 2.5 cm / sqrt(2e4) = 0.18 mm, of
    the std ~0.13 mm, so the 1 mm tolerance is more than 5 standard errors."""
    rng = np.random.default_rng(33)
    r = np.linspace(2.0, 2.1, 41)
    draws = quantize_ranges(np.repeat(r[:, None], 20000, axis=1), rng, 0.017, 0.05, False)
    mean, std = quantizer_error_moments(r, 0.017, 0.05)
    np.testing.assert_allclose((draws - r[:, None]).mean(axis=1), mean, atol=1e-3)
    np.testing.assert_allclose(draws.std(axis=1), std, atol=1e-3)
    # the shape of Fig. 2: mean -q_r/2 with a periodic ripple of ~0.17 cm, std up to ~2.5 cm
    assert np.mean(mean) == pytest.approx(-0.025, abs=2e-4)
    assert 0.0012 < 0.5 * (mean.max() - mean.min()) < 0.0022
    assert 0.024 < std.max() < 0.026
    # compensation removes the -q_r/2
    comp = quantize_ranges(np.repeat(r[:, None], 20000, axis=1), rng, 0.017, 0.05, True)
    assert np.mean(comp - r[:, None]) == pytest.approx(0.0, abs=5e-4)


def test_the_range_quantum_is_read_off_the_ranges():
    """Known answers: walls seen by the simulated PLS through its 5 cm quantizer (compensated,
    so the grid sits 2.5 cm off whole quanta), the same with a 3 cm calibration shift below
    2.5 m (the steps keep the quantum), and the same walls written as a CARMEN log writes them
    (text with 2 or 3 decimals) on 1 cm and 1 mm grids; unquantized and empty input has none."""
    rng = np.random.default_rng(7)
    walls = polyline([(-1.0, 4.0), (9.0, 4.0), (9.0, -3.0), (-1.0, -3.0)], closed=True)
    bearings = pls_bearings()
    true = [cast_rays(Pose2(x, 0.3 * x - 1.0, 0.1 * x), bearings, walls)[0] for x in range(6)]
    pls = [quantize_ranges(r, rng, 0.017, 0.05) for r in true]
    assert range_quantum(pls) == 0.05
    shifted = [np.where(r < 2.5, r + 0.03, r) for r in pls]
    assert range_quantum(shifted) == 0.05
    for quantum, digits in ((0.01, 2), (0.001, 3)):
        text = [np.array([float(f"{v:.{digits}f}") for v in r]) for r in true]
        assert range_quantum(text) == quantum
        assert range_quantum([r.astype(np.float32) for r in text]) == quantum  # a ROS bag's
    assert range_quantum(true) is None  # ray-cast ranges: no grid
    assert range_quantum([]) is None and range_quantum([np.full(5, np.nan)]) is None


def _brute_force_ranges(T, bearings, walls, max_range=50.0):
    heading = T.theta + bearings
    ux, uy = np.cos(heading)[:, None], np.sin(heading)[:, None]
    p = walls[None, :, 0] - np.array([T.x, T.y])
    e = walls[None, :, 1] - walls[None, :, 0]
    den = ux * e[..., 1] - uy * e[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (p[..., 0] * e[..., 1] - p[..., 1] * e[..., 0]) / den
        s = (p[..., 0] * uy - p[..., 1] * ux) / den
    ok = (np.abs(den) > 1e-12) & (t > 1e-9) & (s >= 0) & (s <= 1) & (t <= max_range)
    best = np.where(ok, t, np.inf).min(axis=1)
    return np.where(np.isfinite(best), best, np.nan)


def test_culled_ray_caster_equals_brute_force():
    """The bearing-interval culling changes nothing: 200 random poses (180° and 360° scans)
    in a 104-wall world agree with the all-pairs intersection to 1e-12."""
    from scenarios.library import loop_world

    walls = loop_world().walls
    rng = np.random.default_rng(4)
    for k in range(200):
        T = Pose2(rng.uniform(0.3, 29.7), rng.uniform(0.3, 1.7), rng.uniform(-np.pi, np.pi))
        bearings = pls_bearings() if k % 2 else np.linspace(-np.pi, np.pi, 721)[:-1]
        ranges, _ = cast_rays(T, bearings, walls)
        np.testing.assert_allclose(ranges, _brute_force_ranges(T, bearings, walls), rtol=1e-12)


def test_simulated_pls_reports_like_a_pls():
    walls = polyline([(3, -20), (3, 20)])
    pls = SimulatedPLS(ScannerErrorModel(**NO_SYSTEMATIC, sigma_n=0.0, q_r=0.0))
    sim = pls.measure(walls, Pose2(0, 0, 0), np.random.default_rng(0), stamp=1.5)
    assert sim.scan.n_beams == 361 and sim.scan.stamp == 1.5
    np.testing.assert_allclose(np.diff(sim.scan.angles), np.deg2rad(0.5))
    front = np.abs(sim.scan.angles) < np.arctan2(20, 3)
    np.testing.assert_allclose(sim.incidence[front], np.abs(sim.scan.angles[front]), atol=1e-9)
    seen = front & (sim.incidence <= np.deg2rad(80.0))
    np.testing.assert_allclose(sim.scan.ranges[seen], 3.0 / np.cos(sim.scan.angles[seen]))
    # no wall there, or met beyond 80° incidence: no return
    assert np.all(np.isnan(sim.scan.ranges[~seen]))
    assert np.sum(front & ~seen) > 0
    # beyond 50 m: no return either
    far = SimulatedPLS().measure(
        polyline([(60, -5), (60, 5)]), Pose2(0, 0, 0), np.random.default_rng(0)
    )
    assert np.all(np.isnan(far.scan.ranges))


def test_each_error_term_changes_ranges_as_specified():
    r = np.array([0.9, 1.2, 1.9, 2.1, 3.5])
    beta = np.array([0.0, 0.3, 0.0, 0.6, 1.0])
    zero = ScannerErrorModel(**NO_SYSTEMATIC)
    np.testing.assert_array_equal(zero.systematic_error(r, beta), 0.0)
    only = lambda **kw: ScannerErrorModel(**{**NO_SYSTEMATIC, **kw})  # noqa: E731
    np.testing.assert_allclose(only(r_b=0.04).systematic_error(r, beta), 0.04)
    np.testing.assert_allclose(only(w=0.02).systematic_error(r, beta), 0.02 * np.abs(np.tan(beta)))
    # one band: a global slope k r (what the band compensation avoids)
    np.testing.assert_allclose(only(k=0.03).systematic_error(r, beta), 0.03 * r)
    # bands 1 m wide: linear within a band, reset at the band's start (normal incidence)
    banded = only(k=0.03, band_width=1.0)
    np.testing.assert_allclose(banded.systematic_error(r[[0, 2]], 0.0), 0.03 * np.array([0.9, 0.9]))
    just_below, just_above = banded.systematic_error(np.array([1.999, 2.001]), 0.0)
    assert just_below == pytest.approx(0.03 * 0.999) and just_above == pytest.approx(0.03 * 0.001)
    # the band jump: at 1.6 m, turning the target pushes the return into the next band where
    # 1.6 / sqrt(cos beta) = 2, a drop of k sqrt(cos beta) * band_width (~2.4 cm near 50°)
    edge = math.acos((1.6 / 2.0) ** 2)
    before, after = banded.systematic_error(
        np.array([1.6, 1.6]), np.array([edge - 1e-4, edge + 1e-4])
    )
    assert math.degrees(edge) == pytest.approx(50.2, abs=0.1)
    assert after - before == pytest.approx(-0.03 * math.sqrt(math.cos(edge)) * 1.0, rel=1e-3)
    # warm-up drift decays with the time constant
    warm = only(warmup_drift=0.03, warmup_tau=600.0)
    assert warm.systematic_error(1.0, 0.0, t=0.0) == pytest.approx(0.03)
    assert warm.systematic_error(1.0, 0.0, t=600.0) == pytest.approx(0.03 / math.e)
    assert warm.systematic_error(1.0, 0.0, t=np.inf) == 0.0
    # without noise and quantization, measure() adds exactly the systematic error
    model = ScannerErrorModel(sigma_n=0.0, q_r=0.0)
    rng = np.random.default_rng(0)
    np.testing.assert_allclose(
        model.measure(r, beta, rng, t=100.0), r + model.systematic_error(r, beta, t=100.0)
    )
    assert np.all(model.ideal().systematic_error(r, beta) == 0.0)


def test_drawn_scanners_respect_the_bounds_and_the_seed():
    bounds = SystematicParams(r_b=0.05, k=0.03, w=0.02)
    drawn = [ScannerErrorModel.draw(np.random.default_rng(s), bounds) for s in range(200)]
    assert all(abs(m.r_b) <= 0.05 and 0 <= m.k <= 0.03 and 0 <= m.w <= 0.02 for m in drawn)
    assert len({m.r_b for m in drawn}) == 200  # each run its own scanner
    again = ScannerErrorModel.draw(np.random.default_rng(7), bounds)
    assert again == drawn[7]
    with pytest.raises(FeatureError, match="band_width"):
        ScannerErrorModel(band_width=0.0)


def test_odometry_noise_matches_the_model():
    """20,000 draws of one increment: the (rot1, trans, rot2) variances match the alpha model
    (sample variances of 20,000 draws have a relative sd of 1 %; 5 % tolerance) and the
    (dx, dy, dtheta) covariance matches the linearised one (10 %: linearisation)."""
    model = OdometryModel(alpha1=0.01, alpha2=0.002, alpha3=0.004, alpha4=0.001)
    true_delta = np.array([0.4, 0.1, 0.3])
    rng = np.random.default_rng(44)
    draws = np.array([model.sample(true_delta, rng) for _ in range(20000)])
    rtr = np.array([delta_to_rtr(d) for d in draws])
    expected = model.rtr_variances(*delta_to_rtr(true_delta))
    np.testing.assert_allclose(rtr.var(axis=0), expected, rtol=0.05)
    np.testing.assert_allclose(draws.mean(axis=0), true_delta, atol=3e-3)
    np.testing.assert_allclose(
        np.cov(draws.T), model.increment_covariance(true_delta), rtol=0.10, atol=2e-6
    )


def test_odometry_systematic_errors():
    # a wheel base read 2 % too long under-reports rotations by 2 %
    model = OdometryModel(0, 0, 0, 0, wheel_base_error=0.02)
    rot1, trans, rot2 = delta_to_rtr(
        model.sample(np.array([0.0, 0.0, 1.0]), np.random.default_rng(0))
    )
    assert wrap_angle(rot1 + rot2) == pytest.approx(1.0 / 1.02)
    # a right wheel 1 % larger than assumed: a straight 1 m run is read as an arc turning left
    # by 0.01 / b rad over 1.005 m, so it also drifts sideways by half that angle
    model = OdometryModel(0, 0, 0, 0, wheel_radius_error_right=0.01, wheel_base=0.5)
    measured = model.sample(np.array([1.0, 0.0, 0.0]), np.random.default_rng(0))
    assert measured[2] == pytest.approx(0.02, rel=1e-9)
    assert measured[1] == pytest.approx(1.005 * np.sin(0.01), rel=1e-3)
    assert np.hypot(measured[0], measured[1]) == pytest.approx(1.005, rel=1e-4)
    # and turning on the spot with unequal wheels moves the robot a little
    turned = model.sample(np.array([0.0, 0.0, 1.0]), np.random.default_rng(0))
    assert np.hypot(turned[0], turned[1]) > 1e-4
    # and the simulated sequence has one increment per step, with covariances
    poses = [Pose2(0.1 * k, 0.0, 0.0) for k in range(5)]
    odo = simulate_odometry(poses, np.arange(5) * 0.4, OdometryModel(), np.random.default_rng(1))
    assert len(odo) == 4 and odo[0].cov.shape == (3, 3)
    np.testing.assert_allclose(relative_pose(poses[0], poses[1]), [0.1, 0.0, 0.0])


def test_bad_inputs_to_the_simulator():
    with pytest.raises(FeatureError, match="ascending"):
        cast_rays(Pose2(0, 0, 0), np.array([0.2, 0.1]), polyline([(3, -1), (3, 1)]))
    with pytest.raises(FeatureError, match="2 pi"):
        cast_rays(Pose2(0, 0, 0), np.linspace(-4, 4, 50), polyline([(3, -1), (3, 1)]))
    with pytest.raises(FeatureError, match="sigma_n"):
        quantizer_error_moments(np.array([1.0]), sigma_n=0.0)
    with pytest.raises(FeatureError, match="one value per wall"):
        SimulatedPLS().measure(
            polyline([(3, -1), (3, 1)]),
            Pose2(0, 0, 0),
            np.random.default_rng(0),
            reflectivity=[1.0, 1.0],
        )
    # a standing robot still has a regular increment covariance
    assert np.linalg.det(OdometryModel().increment_covariance(np.zeros(3))) > 0


def test_world_validation():
    from scenarios.world import ScenarioError

    with pytest.raises(ScenarioError, match="zero length"):
        World(np.array([[[0, 0], [0, 0]]]))
    with pytest.raises(ScenarioError, match="reflectivity"):
        World(polyline([(0, 0), (1, 0)]), reflectivity=[1.0, 2.0])

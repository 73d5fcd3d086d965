"""The polar line fit (eqs. 7-11): exact recovery, covariance, Monte Carlo, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from features import FeatureError, fit_line, line_ranges, wrap_angle
from tests.helpers import segment

# (alpha, d, first incidence deg, last incidence deg): frontal, oblique up to 80°, short, long,
# alpha near +-pi and near 0, d from 0.3 m to 30 m.
EXACT_CASES = [
    (0.0, 3.0, -20.0, 20.0),  # frontal, symmetric
    (0.3, 2.0, 40.0, 80.0),  # oblique, up to 80° incidence
    (-1.2, 5.0, -80.0, -60.0),  # oblique on the other side
    (np.pi - 1e-3, 4.0, -10.0, 30.0),  # alpha just below pi
    (-np.pi + 1e-3, 4.0, -30.0, 10.0),  # alpha just above -pi
    (np.pi, 1.0, -5.0, 5.0),  # alpha exactly pi must come back as +pi
    (1e-4, 10.0, -3.0, 3.0),  # near 0, short segment far away
    (0.7, 0.3, -60.0, 60.0),  # very close wall, long segment
    (-2.0, 30.0, -2.0, 2.0),  # 30 m, 9 beams
    (2.5, 15.0, 20.0, 21.0),  # 3 beams
]


@pytest.mark.parametrize(("alpha", "d", "b1", "b2"), EXACT_CASES)
def test_fit_recovers_exact_lines(alpha, d, b1, b2):
    phi, r = segment(alpha, d, b1, b2)
    fit = fit_line(phi, r)
    # Noise-free ranges: Gauss-Newton converges to the exact line; 1e-9 leaves room for the
    # conditioning of 9-beam, 30 m segments (machine precision times cond(H^T H) ~ 1e5).
    assert abs(wrap_angle(fit.alpha - alpha)) < 1e-9
    assert fit.d == pytest.approx(d, abs=1e-9 * max(1.0, d))
    assert -np.pi < fit.alpha <= np.pi
    assert fit.d >= 0.0


def test_alpha_pi_is_reported_as_plus_pi():
    phi, r = segment(np.pi, 2.0, -10.0, 10.0)
    assert fit_line(phi, r).alpha == pytest.approx(np.pi, abs=1e-12)


def _numerical_jacobian(phi, alpha, d, h=1e-6):
    """Central differences of eq. 2 w.r.t. (alpha, d)."""
    j_alpha = (line_ranges(phi, alpha + h, d) - line_ranges(phi, alpha - h, d)) / (2 * h)
    j_d = (line_ranges(phi, alpha, d + h) - line_ranges(phi, alpha, d - h)) / (2 * h)
    return np.column_stack((j_alpha, j_d))


@pytest.mark.parametrize(("alpha", "d", "b1", "b2"), EXACT_CASES[:6])
def test_covariance_is_eq11_at_the_solution(alpha, d, b1, b2):
    """cov = sigma_r^2 (H^T H)^-1 with H the derivative of eq. 2 (checked numerically)."""
    rng = np.random.default_rng(11)
    phi, r = segment(alpha, d, b1, b2)
    r = r + rng.normal(0.0, 0.02, r.size)
    fit = fit_line(phi, r, sigma_r=0.02)
    H = _numerical_jacobian(phi, fit.alpha, fit.d)
    expected = 0.02**2 * np.linalg.inv(H.T @ H)
    # central differences with h = 1e-6 are accurate to ~1e-9 relative; 1e-6 is generous
    np.testing.assert_allclose(fit.cov, expected, rtol=1e-6)
    assert fit.cov[0, 1] == fit.cov[1, 0]
    # the full matrix, not conditional variances: an asymmetric segment has a clear alpha-d
    # correlation, and it is kept
    if abs(b1 + b2) > 10.0:
        assert abs(fit.cov[0, 1]) / np.sqrt(fit.cov[0, 0] * fit.cov[1, 1]) > 0.1


def test_fit_is_a_least_squares_stationary_point():
    """At the returned solution the gradient H^T (r_m - r(alpha, d)) vanishes (eq. 9 step ~ 0)."""
    rng = np.random.default_rng(5)
    phi, r = segment(0.4, 3.0, -30.0, 50.0)
    r = r + rng.normal(0.0, 0.03, r.size)
    fit = fit_line(phi, r)
    H = _numerical_jacobian(phi, fit.alpha, fit.d)
    step = np.linalg.solve(H.T @ H, H.T @ (r - line_ranges(phi, fit.alpha, fit.d)))
    assert np.all(np.abs(step) < 1e-9)


def test_sigma_r_estimated_from_residuals():
    rng = np.random.default_rng(3)
    phi, r = segment(0.2, 4.0, -45.0, 45.0, step_deg=0.25)  # 361 points
    r = r + rng.normal(0.0, 0.03, r.size)
    fit = fit_line(phi, r, sigma_r=None)
    # the residual estimate of sigma has relative std ~ 1/sqrt(2 (n - 2)) ~ 3.7 %; 12 % is 3+ sd
    assert fit.sigma_r == pytest.approx(0.03, rel=0.12)
    np.testing.assert_allclose(fit.cov, fit_line(phi, r, sigma_r=fit.sigma_r).cov, rtol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    alpha=st.floats(-np.pi, np.pi),
    d=st.floats(0.3, 30.0),
    b1=st.floats(-75.0, 60.0),
    span=st.floats(2.0, 15.0),
    rotation=st.floats(-np.pi, np.pi),
)
def test_rotation_of_bearings_rotates_alpha_only(alpha, d, b1, span, rotation):
    """Property: shifting every bearing by theta shifts alpha by theta; d and cov unchanged."""
    phi, r = segment(alpha, d, b1, b1 + span)
    fit = fit_line(phi, r)
    turned = fit_line(phi + rotation, r)
    assert abs(wrap_angle(turned.alpha - fit.alpha - rotation)) < 1e-8
    assert turned.d == pytest.approx(fit.d, rel=1e-9)
    np.testing.assert_allclose(turned.cov, fit.cov, rtol=1e-6, atol=1e-14)


def _monte_carlo(alpha, d, b1, b2, sigma, draws, seed):
    rng = np.random.default_rng(seed)
    phi, r_true = segment(alpha, d, b1, b2)
    errors = np.empty((draws, 2))
    nees = np.empty(draws)
    for i in range(draws):
        fit = fit_line(phi, r_true + rng.normal(0.0, sigma, r_true.size), sigma_r=sigma)
        e = np.array([wrap_angle(fit.alpha - alpha), fit.d - d])
        errors[i] = e
        nees[i] = e @ np.linalg.solve(fit.cov, e)
    predicted = fit_line(phi, r_true, sigma_r=sigma).cov
    return errors, nees, predicted


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "alpha", "d", "b1", "b2"),
    [("frontal", 0.1, 3.0, -15.0, 35.0), ("oblique", -0.8, 2.0, 35.0, 70.0)],
)
def test_monte_carlo_covariance_matches_eq11(name, alpha, d, b1, b2):
    draws = 2000
    errors, nees, predicted = _monte_carlo(alpha, d, b1, b2, 0.024, draws, seed=2003)
    empirical = np.cov(errors.T)
    # Diagonal: the sample variance of 2000 draws has relative sd sqrt(2/1999) ~ 3.2 %, so
    # 10 % is a 3-sigma tolerance.
    np.testing.assert_allclose(np.diag(empirical), np.diag(predicted), rtol=0.10)
    # Off-diagonal: within 10 % of sqrt(var_a var_d) (i.e. the correlation to within 0.1),
    # and the correlation has the predicted sign.
    scale = np.sqrt(predicted[0, 0] * predicted[1, 1])
    assert abs(empirical[0, 1] - predicted[0, 1]) <= 0.10 * scale
    rho = predicted[0, 1] / scale
    assert abs(rho) > 0.2, f"{name}: pick a geometry with a clear alpha-d correlation"
    assert np.sign(empirical[0, 1]) == np.sign(predicted[0, 1])
    # Mean NEES: draws * mean ~ chi2(2 * draws); two-sided 95 % band.
    low, high = stats.chi2.ppf([0.025, 0.975], 2 * draws) / draws
    assert low <= nees.mean() <= high, (name, nees.mean(), low, high)


@pytest.mark.parametrize(
    ("phi", "r", "message"),
    [
        ([0.1], [1.0], "at least 2 points"),
        ([], [], "at least 2 points"),
        ([0.1, 0.2], [1.0], "differ in length"),
        ([0.1, np.nan, 0.3], [1.0, 1.0, 1.0], "finite"),
        ([0.1, 0.2, 0.3], [1.0, np.inf, 1.0], "finite"),
        ([0.1, 0.2, 0.3], [1.0, -1.0, 1.0], "positive"),
        ([[0.1, 0.2]], [[1.0, 1.0]], "1-D"),
        ([0.3, 0.3, 0.3], [1.0, 2.0, 3.0], "ray through the sensor"),
        (["a", "b"], [1.0, 2.0], "numeric"),
        ([0.1, 0.2], [1.0, 1e7], "within"),
        # a 3 m wall seen from -90° to +90°: the end beams graze it, no polar line exists
        (np.deg2rad([-90.0, 0.0, 90.0]), [1e3, 3.0, 1e3], "grazing"),
    ],
)
def test_bad_input_raises_clear_value_error(phi, r, message):
    with pytest.raises(ValueError, match=message):
        fit_line(phi, r)


def test_sigma_none_needs_three_points_and_sigma_must_be_valid():
    phi, r = segment(0.0, 2.0, -1.0, -0.5)
    with pytest.raises(FeatureError, match="at least 3 points"):
        fit_line(phi, r, sigma_r=None)
    with pytest.raises(FeatureError, match="sigma_r"):
        fit_line(phi, r, sigma_r=-0.1)
    with pytest.raises(FeatureError, match="sigma_r"):
        fit_line(phi, r, sigma_r="x")

"""Systematic line errors (sec. 2.2): one-step solution, closed forms, quantization, containment."""

from __future__ import annotations

import numpy as np
import pytest

from features import (
    FeatureError,
    SystematicParams,
    closed_form_bound,
    constant_bias_closed_form,
    fit_line,
    incidence_bias_closed_form,
    systematic_bound,
    wrap_angle,
)
from tests.helpers import segment

PAPER = SystematicParams()


def injected_errors(phi, r_true, alpha, params: SystematicParams, eps: float = 0.0) -> dict:
    """Each source's range error, computed independently of the library from eq. 32's terms."""
    beta = phi - alpha  # incidence angle of each beam on the true line
    delta = np.mod(r_true, params.q_r) * 2.0 * np.pi / params.q_r  # eq. 30
    d = r_true * np.cos(beta)
    tilted = d / (np.cos(params.tilt) * np.cos(phi) * np.cos(alpha) + np.sin(phi) * np.sin(alpha))
    return {
        "constant": np.full(r_true.size, params.r_b),
        "range": params.k * (r_true - r_true.min()),  # eq. 20
        "incidence": params.w * np.abs(np.tan(beta)),  # eq. 23
        "quantization": params.b * np.sin(delta + eps),  # eq. 30
        "tilt": tilted - r_true,
    }


def refit_error(phi, r_true, dr, alpha, d) -> np.ndarray:
    fit = fit_line(phi, r_true + dr)
    return np.array([wrap_angle(fit.alpha - alpha), fit.d - d])


def random_geometry(rng, d_range=(1.5, 8.0), beta_max=60.0, min_span=10.0, max_span=60.0):
    alpha = rng.uniform(-np.pi, np.pi)
    d = rng.uniform(*d_range)
    b1 = rng.uniform(-beta_max, beta_max - min_span)
    span = rng.uniform(min_span, min(max_span, beta_max - b1))
    return alpha, d, b1, b1 + span


def test_one_step_solution_matches_exact_refit_for_every_source():
    """Eqs. 15-16 (one Gauss-Newton step) vs a converged refit of the biased ranges.

    Geometry: segments spanning 10-60°, incidence within ±60°, d from 1.5 to 8 m (so that the
    5 cm bias is a small perturbation, r_b / d <= 3 %). The prediction is first order: besides
    the 5 % relative tolerance we allow the second-order terms the linearisation drops,
    ~|dα dd| / d + dα² for the angle and d dα² + dd² / d for the distance.
    """
    rng = np.random.default_rng(15)
    params = SystematicParams(tilt=np.deg2rad(2.0))
    for _ in range(300):
        alpha, d, b1, b2 = random_geometry(rng)
        phi, r_true = segment(alpha, d, b1, b2)
        bound = systematic_bound(phi, r_true, alpha, d, params)
        eps = rng.uniform(0.0, 2.0 * np.pi)
        for name, dr in injected_errors(phi, r_true, alpha, params, eps).items():
            actual = refit_error(phi, r_true, dr, alpha, d)
            if name == "quantization":  # eq. 30 at this phase: Q (cos eps, sin eps)
                predicted = bound.quantization_matrix @ np.array([np.cos(eps), np.sin(eps)])
            else:
                predicted = np.array(bound.sources[name])
            second = np.array(
                [
                    abs(actual[0] * actual[1]) / d + actual[0] ** 2,
                    d * actual[0] ** 2 + actual[1] ** 2 / d,
                ]
            )
            tolerance = 0.05 * np.abs(actual) + second
            assert np.all(np.abs(predicted - actual) <= tolerance), (name, b1, b2, d)


def _displacement_error(closed, summed, d):
    """Error of (dα, dd) as a displacement at the line, (d·dα, dd) in metres, relative to the
    size of the summed error. Components that nearly cancel (e.g. dd of the range source on a
    near-symmetric segment) are judged against the whole error, not against themselves."""
    closed, summed = np.asarray(closed), np.asarray(summed)
    scale = np.hypot(d * summed[0], summed[1])
    return np.abs(np.array([d, 1.0]) * (closed - summed)) / scale


def cartesian_regression_error(phi, alpha, d, r_b):
    """Eqs. 12-14: the Cartesian route the closed form eqs. 18-19 was derived from."""
    p = wrap_angle(phi - alpha) + 0.5 * np.pi
    r = d / np.sin(p) + r_b
    x, y, n = r * np.cos(p), r * np.sin(p), p.size
    k = (n * np.sum(x * y) - x.sum() * y.sum()) / (n * np.sum(x * x) - x.sum() ** 2)
    q = (y.sum() - k * x.sum()) / n
    return np.array([k, q - d])


def test_closed_forms_agree_with_the_sums():
    """Eqs. 21-22 and 25-28 vs the sums of eqs. 15-16; eqs. 18-19 vs the Cartesian sums 13-14.

    At least 30 points, incidence within ±70° (the integral approximation of eq. 17 degrades
    where 1/sin^3 varies fast near grazing incidence), all three (s, t) cases of eq. 28.
    Tolerance 5 % of the error's size (see _displacement_error).
    """
    rng = np.random.default_rng(17)
    cases = {"straddle": 0, "below": 0, "above": 0}
    for _ in range(600):
        alpha, d, b1, b2 = random_geometry(rng, (0.5, 10.0), beta_max=70.0, min_span=15.0)
        phi, r = segment(alpha, d, b1, b2)
        assert phi.size >= 30
        summed = systematic_bound(phi, r, alpha, d, PAPER).sources
        closed = closed_form_bound(phi[0], phi[-1], alpha, d, PAPER)
        for name in ("range", "incidence"):
            assert np.all(_displacement_error(closed[name], summed[name], d) <= 0.05), (
                name,
                b1,
                b2,
            )
        # normalised bearings are beta + 90°: the segment straddles the normal when b1 < 0 < b2
        cases["straddle" if b1 <= 0.0 <= b2 else ("below" if b2 < 0.0 else "above")] += 1
        # the constant-bias closed form is linear in r_b; compare at a small bias where the
        # Cartesian regression is linear too
        small = 1e-4
        cartesian = cartesian_regression_error(phi, alpha, d, small)
        ours = constant_bias_closed_form(
            *sorted(wrap_angle(phi[[0, -1]] - alpha) + np.pi / 2), d, small
        )
        # linearisation is the only difference here: measured worst 0.2 %, allow 1 %
        assert np.all(_displacement_error(ours, cartesian, d) <= 0.01)
    assert min(cases.values()) >= 50, cases


@pytest.mark.parametrize(("b1", "b2"), [(-30.0, 25.0), (-50.0, -20.0), (15.0, 45.0)])
def test_incidence_closed_form_cases(b1, b2):
    """The three sign cases of eqs. 25-28 by hand: straddling, below and above the normal."""
    alpha, d = 0.4, 3.0
    phi, r = segment(alpha, d, b1, b2)
    summed = systematic_bound(phi, r, alpha, d, PAPER).sources["incidence"]
    p1, pn = np.deg2rad([b1, b2]) + np.pi / 2
    closed = incidence_bias_closed_form(p1, pn, d, PAPER.w)
    assert np.all(_displacement_error(closed, summed, d) <= 0.05)
    # the incidence error always makes ranges longer, so the line moves away: dd > 0
    assert closed[1] > 0 and summed[1] > 0


def test_quantization_value_is_the_maximum_over_the_phase():
    """Eq. 31's extremum equals the maximum of |dα(ε)| and |dd(ε)| over a fine grid of ε."""
    rng = np.random.default_rng(31)
    eps = np.linspace(0.0, 2.0 * np.pi, 7201)
    for _ in range(50):
        alpha, d, b1, b2 = random_geometry(rng, (0.5, 12.0), beta_max=75.0)
        phi, r = segment(alpha, d, b1, b2)
        bound = systematic_bound(phi, r, alpha, d, PAPER)
        # the one-step errors for every phase, by eqs. 15-16 written independently here
        p = wrap_angle(phi - alpha) + np.pi / 2
        a = 1.0 / np.sin(p)
        b = d * np.cos(p) / np.sin(p) ** 2
        saa, sab, sbb = a @ a, a @ b, b @ b
        det = sab**2 - sbb * saa
        delta = np.mod(d * a, PAPER.q_r) * 2 * np.pi / PAPER.q_r
        dr = PAPER.b * np.sin(delta[None, :] + eps[:, None])  # (phases, points)
        dalpha = (dr @ a * sab - dr @ b * saa) / det
        dd = (dr @ b * sab - dr @ a * sbb) / det
        q_alpha, q_d = bound.sources["quantization"]
        # a grid step of 0.05° misses the peak by at most 1 - cos(0.025°) ~ 1e-7 relative
        assert abs(q_alpha) == pytest.approx(np.abs(dalpha).max(), rel=1e-6)
        assert abs(q_d) == pytest.approx(np.abs(dd).max(), rel=1e-6)
        # and Q spans exactly these curves
        curve = bound.quantization_matrix @ np.vstack((np.cos(eps), np.sin(eps)))
        np.testing.assert_allclose(curve[0], dalpha, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(curve[1], dd, rtol=1e-9, atol=1e-15)


def test_worst_case_is_the_sum_of_absolute_values():
    phi, r = segment(-0.7, 2.5, -20.0, 35.0)
    bound = systematic_bound(phi, r, -0.7, 2.5, SystematicParams(tilt=0.01))
    assert set(bound.sources) == {"constant", "range", "incidence", "quantization", "tilt"}
    vectors = bound.source_vectors()
    assert bound.alpha == pytest.approx(np.abs(vectors[:, 0]).sum(), rel=1e-12)
    assert bound.d == pytest.approx(np.abs(vectors[:, 1]).sum(), rel=1e-12)
    without_tilt = systematic_bound(phi, r, -0.7, 2.5, PAPER)
    assert "tilt" not in without_tilt.sources


def test_each_source_scales_linearly_with_its_parameter():
    phi, r = segment(1.1, 4.0, -35.0, 10.0)
    base = systematic_bound(phi, r, 1.1, 4.0, PAPER).sources
    doubled = systematic_bound(
        phi, r, 1.1, 4.0, SystematicParams(r_b=0.1, k=0.06, w=0.04, b=0.0034)
    ).sources
    for name in ("constant", "range", "incidence", "quantization"):
        np.testing.assert_allclose(doubled[name], 2.0 * np.array(base[name]), rtol=1e-12)
    zero = systematic_bound(phi, r, 1.1, 4.0, SystematicParams(0.0, 0.0, 0.0, 0.0)).sources
    assert all(v == (0.0, 0.0) for v in zero.values())


@pytest.mark.slow
def test_bound_contains_the_true_error(record_property):
    """Inject every source alone at full size and all together with random signs and magnitudes
    up to the parameters (random quantization phase, random tilt up to 1°), refit, and compare
    with the bound computed from the biased data's own fit, as a user would.

    The one-step solution is first order, so 1 % is allowed for the terms it drops (measured
    worst excess over 2000 draws: none; the tolerance only covers other seeds).
    """
    rng = np.random.default_rng(2003)
    params = SystematicParams(tilt=np.deg2rad(1.0))
    ratios = []
    for trial in range(2000):
        alpha, d, b1, b2 = random_geometry(rng, (0.5, 8.0), beta_max=75.0)
        phi, r_true = segment(alpha, d, b1, b2)
        eps = rng.uniform(0.0, 2.0 * np.pi)
        if trial % 2 == 0:
            scale = rng.uniform(-1.0, 1.0, 5)  # all sources together, random signs and sizes
        else:
            scale = np.zeros(5)
            scale[trial // 2 % 5] = rng.choice([-1.0, 1.0])  # one source alone, full size
        # the tilt error is even in the tilt angle: only its size matters
        injected = injected_errors(
            phi, r_true, alpha, SystematicParams(tilt=abs(scale[4]) * params.tilt), eps
        )
        signed = ("constant", "range", "incidence", "quantization")
        dr = injected["tilt"] + sum(s * injected[n] for s, n in zip(scale[:4], signed, strict=True))
        error = np.abs(refit_error(phi, r_true, dr, alpha, d))
        fit = fit_line(phi, r_true + dr)
        bound = systematic_bound(phi, r_true + dr, fit.alpha, fit.d, params)
        worst = np.array([bound.alpha, bound.d])
        assert np.all(error <= 1.01 * worst), (trial, error, worst)
        ratios.append(error / worst)
    median = np.median(ratios, axis=0)
    record_property("median_error_over_bound_alpha", float(median[0]))
    record_property("median_error_over_bound_d", float(median[1]))
    # The worst case is loose but not vacuous: typically the true error is a third of it.
    assert np.all((median > 0.05) & (median < 0.9)), median


def test_bound_depends_on_the_fitted_line_not_on_the_measured_ranges():
    """Sec. 2.2 evaluates every source on the fitted line's ranges: noise on r changes nothing."""
    rng = np.random.default_rng(6)
    phi, r = segment(0.9, 3.0, -25.0, 30.0)
    clean = systematic_bound(phi, r, 0.9, 3.0)
    noisy = systematic_bound(phi, r + rng.normal(0.0, 0.05, r.size), 0.9, 3.0)
    np.testing.assert_array_equal(clean.vectors, noisy.vectors)


def test_bound_is_the_same_for_bearings_given_across_the_pi_cut():
    phi, r = segment(np.pi, 3.0, -20.0, 20.0)
    params = SystematicParams(tilt=0.01)
    reference = systematic_bound(phi, r, np.pi, 3.0, params)
    for shifted, alpha in ((wrap_angle(phi), np.pi), (phi - 2 * np.pi, -np.pi)):
        other = systematic_bound(shifted, r, alpha, 3.0, params)
        np.testing.assert_allclose(other.vectors, reference.vectors, rtol=1e-9, atol=1e-15)


def test_bad_input():
    phi, r = segment(0.0, 2.0, -10.0, 10.0)
    with pytest.raises(FeatureError, match="d > 0"):
        systematic_bound(phi, r, 0.0, 0.0)
    with pytest.raises(FeatureError, match="not in front"):
        systematic_bound(phi, r, np.pi, 2.0)
    with pytest.raises(FeatureError, match="differ in length"):
        systematic_bound(phi, r[:-1], 0.0, 2.0)
    with pytest.raises(FeatureError, match="q_r"):
        SystematicParams(q_r=0.0)
    with pytest.raises(FeatureError, match="finite"):
        SystematicParams(r_b=float("nan"))
    with pytest.raises(FeatureError, match="visible segment"):
        closed_form_bound(-1.0, 2.0, 0.0, 1.0)
    with pytest.raises(FeatureError, match="d > 0"):
        closed_form_bound(-0.2, 0.2, 0.0, 0.0)
    with pytest.raises(FeatureError, match="spanning"):
        closed_form_bound(0.1, 0.1 + 1e-12, 0.0, 1.0)
    with pytest.raises(FeatureError, match="grazing"):
        systematic_bound([-np.pi / 2, 0.0, 0.1], [1.0, 1.0, 1.0], 0.0, 1.0)
    with pytest.raises(FeatureError, match="duplicate bearings"):
        systematic_bound([0.2, 0.2, 0.2], [1.0, 1.0, 1.0], 0.0, 1.0)
    with pytest.raises(FeatureError, match="SystematicParams"):
        systematic_bound(phi, r, 0.0, 2.0, {"r_b": 0.05})
    with pytest.raises(FeatureError, match="real number"):
        SystematicParams(k=True)
    with pytest.raises(FeatureError, match="alpha"):
        systematic_bound(phi, r, np.array([0.0, 1.0]), 2.0)
    # numpy scalars are fine, and a zero bias is a zero error, not a division by zero
    assert SystematicParams(r_b=np.float32(0.05)).r_b == pytest.approx(0.05)
    zero = closed_form_bound(-0.2, 0.2, 0.0, 2.0, SystematicParams(r_b=0.0))
    assert zero["constant"] == (0.0, 0.0)

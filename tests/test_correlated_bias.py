"""The correlated noise policies: the roots, geometry and correlation law of
features.correlated_bias; the EKF's state augmentation, the Schmidt-Kalman consider filter and
the graph's Gauss-Markov bias variables against generalised least squares with the full
correlated covariance; Monte Carlo consistency against chi-square bounds; refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from features import ExtractionConfig, Pose2, Scan, SystematicParams, extract_lines
from features.correlated_bias import bias_correlation, bias_roots, observation_geometry
from features.errors import FeatureError, LineslamError
from features.noise import NoisePolicy, line_covariances
from slam.backends.ekf import EKFEstimator, FilterError, LineEKF
from slam.backends.graph import GraphEstimator
from slam.core.estimator import CorrelatedBias, EstimatorError, Observation
from slam.line_slam import SlamConfig, build_line_slam, correlated_bias

MODEL = CorrelatedBias(band_width=1.0)
#: the pose is known to 1e-7 m / rad: the landmark then is observed directly (h = line)
TINY = np.eye(3) * 1e-14


def wall_scan(alpha=0.4, d=2.0, first=-50.0, last=40.0):
    beta = np.radians(np.arange(first, last + 1e-9, 0.5))
    return Scan(alpha + beta, d / np.cos(beta))


# --- features.correlated_bias ----------------------------------------------------------------


def test_correlation_law():
    """rho = exp(-max |dg| / band width): 1 for the same geometry, e^-1 one band width away
    in any component, 1 for a scanner of one band, the estimator's one value per source for
    one pair or many; a band width <= 0 is refused."""
    g = np.array([2.0, 3.0, 5.0])
    assert bias_correlation(g, g, 1.0) == 1.0
    assert bias_correlation(g, g + [0.0, 1.0, 0.3], 1.0) == pytest.approx(math.exp(-1.0))
    assert bias_correlation(g, g + [0.0, 0.0, -0.7], 0.7) == pytest.approx(math.exp(-1.0))
    assert bias_correlation(g, g + 5.0, math.inf) == 1.0
    model = CorrelatedBias(band_width=1.0, sources=3)  # one rho per source, for many pairs
    far = bias_correlation(g, g + [0.0, 1.0, 0.3], 1.0)
    rows = model.rho(np.stack([g, g]), np.stack([g, g + [0.0, 1.0, 0.3]]))
    np.testing.assert_array_equal(rows, [[1.0] * 3, [far] * 3])
    np.testing.assert_array_equal(model.rho(g, g + [0.0, 1.0, 0.3]), [far] * 3)
    with pytest.raises(FeatureError):
        bias_correlation(g, g, 0.0)
    with pytest.raises(FeatureError):
        SystematicParams(band_width=-1.0)


def test_observation_geometry_is_the_equivalent_ranges_of_the_ends():
    """For a wall at d = 2 seen with end points at incidence 30 and 60 degrees the geometry is
    (d, r / sqrt(cos beta)) with r = d / cos beta."""
    d = 2.0
    beta = np.radians([30.0, 60.0])
    r = d / np.cos(beta)
    ends = np.column_stack((r * np.cos(beta), r * np.sin(beta)))  # on the line x = d
    g = observation_geometry([d], ends[None])
    np.testing.assert_allclose(g[0], [d, *(r / np.sqrt(np.cos(beta)))], rtol=1e-12)
    with pytest.raises(FeatureError):
        observation_geometry([0.0], ends[None])


def test_roots_hold_the_signed_sources_and_the_policy_keeps_the_white_part():
    """A correlated line's root has the signed constant, range and incidence errors as its
    columns, so L L^T is the inflated-sources policy's systematic part without quantization;
    its covariance is eq. 11 plus the quantization ellipse; its geometry is that of its end
    points."""
    config = ExtractionConfig(policy="correlated")
    (line,) = extract_lines(wall_scan(), config)
    np.testing.assert_allclose(line.bias_root, line.bound.vectors[:3].T, rtol=0, atol=0)
    Q = line.bound.quantization_matrix
    np.testing.assert_allclose(line.cov, line.cov_random + Q @ Q.T, rtol=1e-12)
    (sources_line,) = extract_lines(wall_scan(), ExtractionConfig(policy="inflated-sources"))
    L = line.bias_root
    np.testing.assert_allclose(sources_line.cov, line.cov + L @ L.T, rtol=1e-12)
    np.testing.assert_allclose(
        line.geometry, observation_geometry([line.d], line.endpoints[None])[0]
    )
    assert bias_roots(np.zeros((4, 3, 2))).shape == (4, 2, 3)
    (naive,) = extract_lines(wall_scan(), ExtractionConfig(policy="naive"))
    assert naive.bias_root is None and naive.geometry is None
    tilted = ExtractionConfig(policy="correlated", systematic=SystematicParams(tilt=0.01))
    assert extract_lines(wall_scan(), tilted)[0].bias_root.shape == (2, 4)
    assert correlated_bias(tilted).sources == 4 and correlated_bias(config).sources == 3
    assert correlated_bias(ExtractionConfig(policy="correlated-consider")).consider
    assert correlated_bias(ExtractionConfig(policy="inflated")) is None
    cov = line_covariances(
        np.eye(2)[None], np.ones((1, 2)), np.ones((1, 4, 2)), np.zeros((1, 2, 2)), "correlated"
    )
    np.testing.assert_array_equal(cov, np.eye(2)[None])


# --- estimators against generalised least squares ------------------------------------------


def correlated_problem(rng, n=7, sources=3):
    """n observations of one landmark from the origin (so h(pose, line) = line), each with its
    root, white covariance and geometry; and the full covariance of their stacked errors under
    the Gauss-Markov model."""
    roots = [rng.normal(size=(2, sources)) * 0.01 for _ in range(n)]
    R = [np.diag(rng.uniform(0.5, 2.0, 2) * 1e-4) for _ in range(n)]
    geometry = [np.array([2.0, 3.0 + 0.4 * t, 4.0 + 0.1 * t * t]) for t in range(n)]
    C = np.zeros((2 * n, 2 * n))
    for a in range(n):
        for b in range(n):
            corr = np.ones(sources)
            for t in range(min(a, b), max(a, b)):
                corr = corr * MODEL.rho(geometry[t + 1], geometry[t])
            C[2 * a : 2 * a + 2, 2 * b : 2 * b + 2] = roots[a] @ np.diag(corr) @ roots[b].T
        C[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] += R[a]
    return roots, R, geometry, C


def gls(zs, C):
    """The best linear estimate of a line observed directly n times with error covariance C,
    and its covariance."""
    A = np.tile(np.eye(2), (len(zs), 1))
    W = np.linalg.inv(C)
    cov = np.linalg.inv(A.T @ W @ A)
    return cov @ A.T @ W @ np.concatenate(zs), cov


def filtered(zs, roots, R, geometry, model=MODEL):
    ekf = LineEKF(np.zeros(3), TINY, Pose2(0, 0, 0), correlated=model)
    # held about the world origin (its world form), the line is observed directly: h = line
    ekf.add_landmark(zs[0], R[0], None, roots[0], geometry[0], ref=np.zeros(2))
    for t in range(1, len(zs)):
        ekf.update([(0, zs[t], R[t])], None, roots[t][None], geometry[t][None])
    return ekf


def test_ekf_with_correlated_states_is_generalised_least_squares():
    """With the pose known, the EKF's landmark after n correlated observations is the GLS
    estimate under the full covariance of the Gauss-Markov errors, mean and covariance (to
    1e-9 relative: the pose's 1e-7 uncertainty)."""
    rng = np.random.default_rng(5)
    roots, R, geometry, C = correlated_problem(rng)
    zs = [np.array([0.3, 2.0]) + rng.normal(size=2) * 0.01 for _ in roots]
    mean, cov = gls(zs, C)
    ekf = filtered(zs, roots, R, geometry)
    np.testing.assert_allclose(ekf.landmark(0), mean, rtol=1e-9)
    np.testing.assert_allclose(ekf.landmark_cov(0), cov, rtol=1e-6, atol=1e-12)


def test_consider_filter_reports_the_covariance_of_its_own_estimate():
    """The Schmidt-Kalman consider filter never moves the bias states (their mean stays 0) and
    its covariance is exactly that of the estimate it makes: the estimate is linear in the
    measurements, z -> A z, so its error covariance is A C A^T; it is no smaller than the GLS
    covariance."""
    rng = np.random.default_rng(6)
    roots, R, geometry, C = correlated_problem(rng)
    consider = CorrelatedBias(1.0, consider=True)
    n = len(roots)

    def estimate(zs):
        return filtered(zs, roots, R, geometry, consider)

    base = [np.array([0.3, 2.0])] * n
    ekf = estimate(base)
    assert np.all(ekf.x[ekf.lines_end :] == 0.0)
    # the estimate is affine in z: its matrix column by column
    A = np.zeros((2, 2 * n))
    for c in range(2 * n):
        dz = [z.copy() for z in base]
        dz[c // 2][c % 2] += 1e-3
        A[:, c] = (estimate(dz).landmark(0) - ekf.landmark(0)) / 1e-3
    np.testing.assert_allclose(ekf.landmark_cov(0), A @ C @ A.T, rtol=1e-6)
    _, optimal = gls(base, C)
    assert np.min(np.linalg.eigvalsh(ekf.landmark_cov(0) - optimal)) > -1e-15


def test_graph_with_bias_variables_is_generalised_least_squares():
    """The graph's per-observation bias variables and Gauss-Markov factors give the same
    landmark marginal as GLS (1e-6 relative: gtsam's QR and the pose's 1e-7 prior)."""
    rng = np.random.default_rng(7)
    roots, R, geometry, C = correlated_problem(rng, n=5)
    zs = [np.array([0.3, 2.0]) + rng.normal(size=2) * 0.01 for _ in roots]
    mean, cov = gls(zs, C)
    graph = GraphEstimator(np.zeros(3), Pose2(0, 0, 0), P0=TINY, correlated=MODEL)
    for t, z in enumerate(zs):
        j = None if t == 0 else 0  # held about the world origin: observed directly
        graph.correct([Observation(z, R[t], None, j, roots[t], geometry[t], ref=np.zeros(2))])
    np.testing.assert_allclose(graph.landmark(0), mean, rtol=1e-7)
    np.testing.assert_allclose(graph.landmark_covs()[0], cov, rtol=1e-5)


def test_correlated_filter_is_consistent_where_its_model_holds():
    """Monte Carlo, 400 draws of data from the model itself (seed 8): the EKF's landmark NEES
    averages 2 within the chi-square 99 % interval of the mean of 400 chi2(2)."""
    rng = np.random.default_rng(8)
    roots, R, geometry, C = correlated_problem(rng)
    line = np.array([0.3, 2.0])
    chol = np.linalg.cholesky(C)
    values = []
    for _ in range(400):
        e = chol @ rng.normal(size=C.shape[0])
        zs = [line + e[2 * t : 2 * t + 2] for t in range(len(roots))]
        ekf = filtered(zs, roots, R, geometry)
        err = ekf.landmark(0) - line
        values.append(err @ np.linalg.solve(ekf.landmark_cov(0), err))
    low, high = chi2.ppf([0.005, 0.995], 2 * 400) / 400
    assert low <= np.mean(values) <= high


# --- the recipe and refusals ----------------------------------------------------------------


def test_zero_roots_make_the_correlated_filter_the_naive_one():
    """A scanner profile without systematic error (all bounds zero): the correlated states are
    never observed and the EKF's trajectory is the naive one to round-off."""
    from scenarios.library import build_scenario
    from sensors.pls_model import ScannerErrorModel
    from slam.pipeline import run
    from slam.sources import SimulatedSource

    scanner = ScannerErrorModel().ideal()
    source = SimulatedSource(build_scenario("corridor"), seed=3, steps=60, scanner=scanner)
    zero = SystematicParams(r_b=0.0, k=0.0, w=0.0, b=0.0)
    estimates = []
    for policy in ("naive", "correlated"):
        extraction = ExtractionConfig(policy=policy, systematic=zero)
        slam = build_line_slam(
            SlamConfig(noise=policy), source.pose0, source.T_robot_laser, extraction
        )
        estimates.append(run(source, slam).estimate)
    np.testing.assert_allclose(estimates[1], estimates[0], rtol=0, atol=1e-10)


def test_the_correlated_filters_covariance_stays_exactly_symmetric():
    """Carrying the correlated states scales their rows and columns of P in turn; with the
    block between them symmetrised, every update of a corridor run (policy and consider
    filter, 80 steps) leaves P symmetric to the last bit (without it a quarter of the updates
    left a 1e-17 asymmetry)."""
    from scenarios.library import build_scenario
    from slam.pipeline import run
    from slam.sources import SimulatedSource

    source = SimulatedSource(build_scenario("corridor-loop"), seed=1, steps=80)
    for policy in ("correlated", "correlated-consider"):
        slam = build_line_slam(SlamConfig(noise=policy), source.pose0, source.T_robot_laser)
        checked = []
        update = slam.estimator.filter._check

        def check(x_new, P_new, update=update, checked=checked):
            checked.append(np.array_equal(P_new, P_new.T))
            return update(x_new, P_new)

        slam.estimator.filter._check = check
        run(source, slam)
        assert len(checked) >= 70 and all(checked)


def test_refusals():
    """Missing roots, a misshapen root, geometries that do not match the observations, a
    consider graph and a consider isam2 configuration
    are refused with clear errors, and a refused correction leaves the filter as it was."""
    ekf = EKFEstimator(np.zeros(3), TINY, Pose2(0, 0, 0), correlated=MODEL)
    z, R = np.array([0.3, 2.0]), np.eye(2) * 1e-4
    with pytest.raises(EstimatorError, match="bias root"):
        ekf.correct([Observation(z, R)])
    with pytest.raises(EstimatorError, match="bias root"):
        ekf.correct([Observation(z, R, None, None, np.zeros((2, 2)), np.ones(3))])
    ekf.correct([Observation(z, R, None, None, np.zeros((2, 3)), np.ones(3))])
    with pytest.raises(EstimatorError, match="geometries"):  # one geometry per observation
        ekf.filter.linearise([(0, z, R)], roots=np.zeros((1, 2, 3)), geometries=np.ones((2, 3)))
    x, P = ekf.filter.x.copy(), ekf.filter.P.copy()
    with pytest.raises(FilterError):
        ekf.filter.update([(0, z, R)])  # no roots
    np.testing.assert_array_equal(ekf.filter.x, x)
    np.testing.assert_array_equal(ekf.filter.P, P)
    with pytest.raises(EstimatorError, match="consider"):
        GraphEstimator(np.zeros(3), Pose2(0, 0, 0), correlated=CorrelatedBias(consider=True))
    with pytest.raises(LineslamError, match="consider"):
        SlamConfig(backend="isam2", noise="correlated-consider")
    assert NoisePolicy.parse("correlated-consider").correlated

"""The bias-state policy and first-estimates Jacobians: line sensitivities against refits,
landmark augmentation against numerical derivatives, the reduction to the naive policy for a
bias-free scanner, convergence of the states, and the observability property of FEJ."""

from __future__ import annotations

import math

import numpy as np
import pytest

from features import (
    BIAS_PARAMETERS,
    ExtractionConfig,
    Pose2,
    Scan,
    SystematicParams,
    extract_lines,
    wrap_angle,
)
from scenarios.library import build_scenario
from sensors.pls_model import ScannerErrorModel
from slam.backends.ekf import LineEKF
from slam.core.models import new_landmark, observe_line
from slam.evaluation.metrics import summarize
from slam.line_slam import SlamConfig, build_line_slam
from slam.pipeline import run
from slam.sources import SimulatedSource

NOISE_FREE = ExtractionConfig(sigma_r=0.01, policy="bias-state", min_length=0.3)


def wall_scan(alpha, d, first_deg, last_deg, dr=lambda r, beta: 0.0):
    """Bearings over incidence angles first..last (deg) of the wall (alpha, d), ranges with
    the range error ``dr(r, beta)`` added."""
    beta = np.radians(np.arange(first_deg, last_deg + 1e-9, 0.5))
    r = d / np.cos(beta)
    return Scan(alpha + beta, r + dr(r, beta))


@pytest.mark.parametrize(
    ("alpha", "d", "first", "last"), [(0.3, 2.5, -40, 50), (-1.2, 1.6, 10, 70), (2.8, 4.0, -65, -5)]
)
def test_sensitivities_predict_the_refitted_line(alpha, d, first, last):
    """The columns of LineFeature.sensitivity are d(alpha, d)/d(k, w): a refit of ranges with
    dr = dk r or dr = dw |tan beta| moves the line by J (dk, dw) (first order: 1 % of the
    change for these small parameters)."""
    assert BIAS_PARAMETERS == ("k", "w")
    base = extract_lines(wall_scan(alpha, d, first, last), NOISE_FREE)
    assert len(base) == 1 and base[0].sensitivity.shape == (2, 2)
    J = base[0].sensitivity
    for column, dr in enumerate((lambda r, b: 1e-3 * r, lambda r, b: 1e-3 * np.abs(np.tan(b)))):
        moved = extract_lines(wall_scan(alpha, d, first, last, dr), NOISE_FREE)[0]
        change = np.array([wrap_angle(moved.alpha - base[0].alpha), moved.d - base[0].d])
        predicted = 1e-3 * J[:, column]
        assert np.allclose(change, predicted, rtol=0.01, atol=1e-7), (column, change, predicted)


def test_other_policies_carry_no_sensitivity_and_bias_free_bias_state_is_naive():
    scan = wall_scan(0.3, 2.5, -40, 50, lambda r, b: 0.01 * np.sin(7 * b))
    assert extract_lines(scan, ExtractionConfig(policy="inflated"))[0].sensitivity is None
    zero = SystematicParams(r_b=0.0, k=0.0, w=0.0, b=0.0, q_r=0.05)
    naive = extract_lines(scan, ExtractionConfig(systematic=zero, policy="naive"))[0]
    bias = extract_lines(scan, ExtractionConfig(systematic=zero, policy="bias-state"))[0]
    assert np.array_equal(naive.cov, bias.cov)


def test_landmark_augmentation_with_bias_states_matches_numerical_derivatives():
    """The new landmark is g(pose, z - J_b b): its cross-covariance with pose and bias comes
    from [G_pose, -G_z J_b], checked against central differences of g."""
    rng = np.random.default_rng(1)
    mount = Pose2(0.2, 0.0, 0.0)
    pose, bias = np.array([1.0, -2.0, 0.4]), np.array([0.01, 0.005])
    P0 = np.diag([0.01, 0.02, 0.003])
    B0 = np.diag([0.02**2, 0.01**2])
    ekf = LineEKF(pose, P0, mount, bias0=bias, bias_cov0=B0)
    z, R = np.array([0.7, 2.3]), np.diag([1e-4, 4e-4])
    J_b = rng.normal(0.0, 1.0, (2, 2))
    j = ekf.add_landmark(z, R, J_b)

    def g(v):  # the new landmark as a function of [pose, bias], about its fixed reference point
        return new_landmark(v[:3], z - J_b @ v[3:], mount, ref=ekf.refs[j])[0]

    v0, G = np.concatenate((pose, bias)), np.zeros((2, 5))
    for i in range(5):
        h = np.zeros(5)
        h[i] = 1e-6
        G[:, i] = (g(v0 + h) - g(v0 - h)) / 2e-6
    _, _, _, G_z = new_landmark(pose, z - J_b @ bias, mount, ref=ekf.refs[j])
    P_prior = np.zeros((5, 5))
    P_prior[:3, :3], P_prior[3:, 3:] = P0, B0
    assert np.allclose(ekf.landmark(j), g(v0), atol=1e-12)
    assert np.allclose(ekf.P[5:7, :5], G @ P_prior, atol=1e-9)
    assert np.allclose(ekf.landmark_cov(j), G @ P_prior @ G.T + G_z @ R @ G_z.T, atol=1e-9)


def test_bias_state_with_a_bias_free_scanner_reduces_to_the_naive_filter():
    """Zero bounds: zero prior variance, R = cov_random, so the same trajectory and map as the
    naive policy to round-off (the states never move)."""
    scenario = build_scenario("l-corridor")
    zero = SystematicParams(r_b=0.0, k=0.0, w=0.0, b=0.0, q_r=0.05)
    ideal = ScannerErrorModel().ideal()
    results = {}
    for policy in ("naive", "bias-state"):
        source = SimulatedSource(scenario, seed=3, steps=150, scanner=ideal)
        ex = ExtractionConfig(systematic=zero, policy=policy)
        config = SlamConfig(backend="ekf", noise=policy)
        slam = build_line_slam(config, source.pose0, source.T_robot_laser, ex)
        results[policy] = run(source, slam)
    naive, bias = results["naive"], results["bias-state"]
    assert bias.bias is not None and np.all(bias.bias == 0.0)
    assert np.allclose(naive.estimate, bias.estimate, atol=1e-9)
    assert np.allclose(naive.landmarks, bias.landmarks, atol=1e-9)
    assert np.allclose(naive.estimate_cov, bias.estimate_cov, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["ekf", "isam2"])
def test_bias_states_converge_to_a_single_band_scanners_parameters(backend):
    """A scanner whose range error is the states' model (one signal band: dr = k r + w |tan
    beta|, no constant offset or warm-up) on the whole corridor-loop (1216 scans): k and w end
    within 3 sigma of their true values, sigma well below the prior."""
    scenario = build_scenario("corridor-loop")
    scanner = ScannerErrorModel(r_b=0.0, k=0.02, w=0.015, band_width=math.inf, warmup_drift=0.0)
    source = SimulatedSource(scenario, seed=0, scanner=scanner)
    ex = ExtractionConfig(policy="bias-state")
    config = SlamConfig(backend=backend, noise="bias-state")
    result = run(source, build_line_slam(config, source.pose0, source.T_robot_laser, ex))
    bias = summarize(result, {}, source.true_lines)["bias"]
    for name, truth in (("k", 0.02), ("w", 0.015)):
        b = bias[name]
        assert b["truth"] == truth
        assert abs(b["estimate"] - truth) < 3.0 * b["std"], (name, b)
        assert b["std"] < 0.2 * b["prior_std"], (name, b)


def observability_singular_values(fej: bool) -> np.ndarray:
    """Singular values (relative) of the observability matrix [H_k Phi_k ... Phi_1] of 12 steps
    of a robot circling in a room of four walls, as the filter linearised it."""
    from slam.core.models import motion

    mount = Pose2(0.0, 0.0, 0.0)
    walls = np.array([[0.0, 3.0], [np.pi / 2, 2.5], [np.pi, 3.5], [-np.pi / 2, 2.0]])
    rng = np.random.default_rng(0)
    truth = np.array([0.3, 0.1, 0.2])
    ekf = LineEKF(truth + [0.01, -0.01, 0.005], np.diag([1e-4, 1e-4, 1e-5]), mount, fej=fej)
    R = np.diag([1e-4, 1e-4])
    for w in walls:
        ekf.add_landmark(observe_line(truth, w, mount)[0] + rng.normal(0, 0.01, 2), R)
    n = ekf.x.size
    Phi, rows = np.eye(n), []
    for _ in range(12):
        delta = np.array([0.3, 0.0, 0.25])
        truth = motion(truth, delta)[0]
        ekf.predict(delta + rng.normal(0, 0.01, 3), np.diag([1e-4, 1e-4, 1e-4]))
        F = np.eye(n)
        F[:3, :3] = ekf.last_F
        Phi = F @ Phi
        pairs = [
            (j, observe_line(truth, w, mount)[0] + rng.normal(0, 0.01, 2), R)
            for j, w in enumerate(walls)
        ]
        _, cols, H, _, _ = ekf.linearise(pairs)
        H_full = np.zeros((H.shape[0], n))
        H_full[:, cols] = H
        rows.append(H_full @ Phi)
        ekf.update(pairs)
    sv = np.linalg.svd(np.vstack(rows), compute_uv=False)
    return sv / sv[0]


def test_fej_keeps_the_three_unobservable_directions_unobservable():
    """Huang et al.: SLAM's global translation and rotation are unobservable, and the
    linearised system should say so (a 3-dimensional null space). Linearised at the latest
    estimates the standard EKF's observability matrix has full rank — its smallest singular
    values are ~1e-3 to 1e-4, spurious information — while FEJ's has exactly three zero ones."""
    standard = observability_singular_values(fej=False)
    fej = observability_singular_values(fej=True)
    assert standard.size == fej.size == 11  # 3 pose + 4 lines x 2
    assert np.all(fej[-3:] < 1e-12) and fej[-4] > 1e-2
    assert np.all(standard[-3:] > 1e-5)


def test_fej_linearises_each_landmark_at_its_first_estimate():
    mount = Pose2(0.1, 0.0, 0.0)
    ekf = LineEKF([0.0, 0.0, 0.0], np.diag([1e-4, 1e-4, 1e-5]), mount, fej=True)
    first = ekf.landmark(ekf.add_landmark([0.1, 2.0], np.diag([1e-3, 1e-3])))
    ekf.update([(0, np.array([0.13, 1.9]), np.diag([1e-4, 1e-4]))])
    assert not np.allclose(ekf.landmark(0), first)  # the estimate moved...
    pairs = [(0, np.array([0.12, 1.95]), np.diag([1e-4, 1e-4]))]
    nu, cols, H, _, z_hat = ekf.linearise(pairs)
    ref = ekf.refs[0]
    z_first, H_pose, H_line = observe_line(ekf.pose, first, mount, ref)
    assert np.allclose(H[:, :3], H_pose) and np.allclose(H[:, 3:], H_line)  # ...H did not
    z_now = observe_line(ekf.pose, ekf.landmark(0), mount, ref)[0]
    assert np.allclose(z_hat, z_now) and not np.allclose(z_hat, z_first)  # innovations: latest

"""The three-cornered hat and the NEES against an uncertain reference: known answers on
simulated measurements."""

import numpy as np
import pytest
from scipy.stats import chi2

from slam.evaluation.reference_noise import (
    ReferenceNoiseError,
    nees_with_reference,
    reference_noise,
    three_cornered_hat,
)

N = 200_000


def _measurements(rng, sds):
    truth = rng.normal(0.0, 0.3, size=(N, 3))
    return truth, [truth + rng.normal(0.0, 1.0, size=(N, 3)) * sd for sd in sds]


def test_hat_recovers_each_measurements_sd():
    # sample variances of N = 200,000 differences are within ~0.3 % (1 sigma); the smallest
    # variance is recovered from differences ~20x larger, so ~7 % (1 sigma) on it and ~3.5 %
    # on its sd: a 15 % bound on the sds is more than four sigma
    rng = np.random.default_rng(7)
    sds = [
        np.array([0.02, 0.01, 0.004]),
        np.array([0.005, 0.03, 0.01]),
        np.array([0.01, 0.005, 0.02]),
    ]
    _, (a, b, c) = _measurements(rng, sds)
    found = three_cornered_hat(a - b, a - c, b - c)
    for est, sd in zip(found, sds, strict=True):
        np.testing.assert_allclose(np.sqrt(est), sd, rtol=0.15)


def test_a_shared_error_goes_to_the_third_measurement():
    # the reference and the scan match share an error s: the hat gives the reference only its
    # own part, and s to the odometry (a lower bound for the reference, as documented)
    rng = np.random.default_rng(8)
    truth = rng.normal(0.0, 0.3, size=(N, 3))
    shared = rng.normal(0.0, 0.02, size=(N, 3))
    ref = truth + shared + rng.normal(0.0, 0.01, size=(N, 3))
    icp = truth + shared + rng.normal(0.0, 0.005, size=(N, 3))
    odo = truth + rng.normal(0.0, 0.03, size=(N, 3))
    out = reference_noise(ref, odo, icp)["variance"]
    np.testing.assert_allclose(np.sqrt(out["reference"]), 0.01, rtol=0.15)
    np.testing.assert_allclose(np.sqrt(out["scan_matching"]), 0.005, rtol=0.3)
    np.testing.assert_allclose(np.sqrt(out["odometry"]), np.hypot(0.03, 0.02), rtol=0.05)


def test_headings_are_differenced_on_the_circle():
    # a heading near ±pi: the wrapped differences, not 2 pi jumps
    rng = np.random.default_rng(9)
    truth = np.column_stack((np.zeros(5000), np.zeros(5000), np.full(5000, np.pi - 1e-3)))
    ref, odo, icp = (truth + rng.normal(0.0, sd, size=truth.shape) for sd in (0.01, 0.02, 0.005))
    for x in (ref, odo, icp):
        x[:, 2] = np.remainder(x[:, 2] + np.pi, 2 * np.pi) - np.pi
    out = reference_noise(ref, odo, icp)["variance"]
    np.testing.assert_allclose(np.sqrt(out["reference"][2]), 0.01, rtol=0.2)


def test_a_perfect_estimate_is_consistent_only_with_the_references_error_counted():
    # the estimate is the truth and claims 1 mm; the reference errs by 2 cm / 0.5 deg: against
    # it the NEES is far above chi-square(3), with its error counted the mean is 3 within the
    # 99.9 % interval of the mean of n chi-square(3) values
    rng = np.random.default_rng(10)
    n = 4000
    truth = rng.normal(0.0, 0.3, size=(n, 3))
    var_ref = np.array([0.02, 0.02, np.radians(0.5)]) ** 2
    reference = truth + rng.normal(0.0, 1.0, size=(n, 3)) * np.sqrt(var_ref)
    covs = np.repeat(np.diag([1e-6, 1e-6, 1e-8])[None], n, axis=0)
    assert np.mean(nees_with_reference(reference, truth, covs, np.zeros(3))) > 30
    mean = np.mean(nees_with_reference(reference, truth, covs, var_ref))
    low, high = chi2.ppf([0.0005, 0.9995], 3 * n) / n
    assert low < mean < high


def test_too_few_or_mismatched_differences_are_refused():
    with pytest.raises(ReferenceNoiseError, match="N >= 3"):
        three_cornered_hat(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ReferenceNoiseError, match="three"):
        three_cornered_hat(np.zeros((5, 3)), np.zeros((5, 2)), np.zeros((5, 3)))

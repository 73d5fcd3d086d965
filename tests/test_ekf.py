"""The line EKF: sparse vs filterpy updates, failure atomicity, augmentation, consistency."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from features import Pose2, wrap_angle
from slam.backends.ekf import FilterError, LineEKF
from slam.core.models import line_to_world, motion, new_landmark, observe_line

MOUNT = Pose2(0.2, 0.0, 0.0)
LANDMARKS = np.array([[0.0, 4.0], [np.pi / 2, 2.0], [-np.pi / 2, 1.5], [2.5, 3.0]])


def filter_with_landmarks(engine="sparse", seed=0):
    rng = np.random.default_rng(seed)
    ekf = LineEKF(
        [0.3, 0.1, 0.2], np.diag([0.02, 0.03, 0.01]), MOUNT, engine=engine, psd_check="full"
    )
    for line in LANDMARKS:
        z, _, _ = observe_line(ekf.x[:3], line + rng.normal(0, [0.02, 0.05]), MOUNT)
        ekf.add_landmark(z, np.diag([0.01, 0.02]) ** 2 * 10)
        ekf.predict(np.array([0.1, 0.0, 0.05]), np.diag([1e-3, 1e-3, 1e-4]))
    return ekf


def pairs_for(ekf, rng, which=(0, 2, 3)):
    out = []
    for j in which:
        z, _, _ = observe_line(ekf.x[:3], LANDMARKS[j], MOUNT)
        R = np.array([[4e-4, 1e-4], [1e-4, 9e-4]])
        out.append((j, z + rng.multivariate_normal([0, 0], R), R))
    return out


def test_sparse_update_equals_filterpy():
    """The O(n^2) expanded Joseph update and filterpy's dense one agree to round-off."""
    a, b = filter_with_landmarks("sparse"), filter_with_landmarks("filterpy")
    pairs = pairs_for(a, np.random.default_rng(3))
    nis_a, nis_b = a.update(pairs), b.update(pairs)
    np.testing.assert_allclose(a.x, b.x, atol=1e-12)
    np.testing.assert_allclose(a.P, b.P, atol=1e-12)
    assert nis_a == pytest.approx(nis_b, rel=1e-9)


def test_stacked_and_sequential_updates_gain_the_same_information():
    """With exact measurements (zero innovation, so both linearise at the same point) the
    covariance after one stacked update equals the one after the lines applied one by one."""
    stacked, sequential = filter_with_landmarks(), filter_with_landmarks()
    pairs = []
    for j in (0, 1, 3):
        z, _, _ = observe_line(stacked.x[:3], stacked.landmark(j), MOUNT, stacked.refs[j])
        pairs.append((j, z, np.diag([4e-4, 9e-4])))
    stacked.update(pairs)
    for p in pairs:
        sequential.update([p])
    np.testing.assert_allclose(stacked.P, sequential.P, atol=1e-10)
    assert np.trace(stacked.P) < np.trace(filter_with_landmarks().P)


def test_updates_reuse_a_covariance_only_the_filter_holds():
    """The update writes into the covariance the update before it replaced, unless something
    outside the filter holds that array: a covariance read off the filter keeps its values."""
    ekf, rng = filter_with_landmarks(), np.random.default_rng(4)
    ekf.update(pairs_for(ekf, rng))
    first = id(ekf.P)
    ekf.update(pairs_for(ekf, rng))
    ekf.update(pairs_for(ekf, rng))
    assert id(ekf.P) == first  # two arrays, taking turns
    held = ekf.P
    kept = held.copy()
    for _ in range(3):
        ekf.update(pairs_for(ekf, rng))
    assert ekf.P is not held
    np.testing.assert_array_equal(held, kept)
    before = ekf.P.copy()
    with pytest.raises(FilterError, match="not positive definite"):  # a failed update
        ekf.update([(0, ekf.landmark(0), -np.eye(2))])
    np.testing.assert_array_equal(ekf.P, before)
    ekf.update(pairs_for(ekf, rng))
    twin = filter_with_landmarks()  # the same updates, each covariance a new array
    rng = np.random.default_rng(4)
    for _ in range(7):
        twin.update(pairs_for(twin, rng))
        twin._spare = None
    np.testing.assert_array_equal(twin.P, ekf.P)


def test_block_sparse_prediction_equals_the_dense_one():
    ekf = filter_with_landmarks()
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    delta, Q = np.array([0.4, -0.1, 0.3]), np.diag([2e-3, 1e-3, 5e-4])
    ekf.predict(delta, Q)
    _, F_pose, F_delta = motion(x0[:3], delta)
    n = x0.size
    F = np.eye(n)
    F[:3, :3] = F_pose
    G = np.zeros((n, 3))
    G[:3] = F_delta
    np.testing.assert_allclose(ekf.P, F @ P0 @ F.T + G @ Q @ G.T, atol=1e-14)
    np.testing.assert_allclose(ekf.x[3:], x0[3:])


def test_augmentation_has_the_full_cross_covariances():
    """P_new = J blkdiag(P, R) J^T with J the Jacobian of (state, z) -> (state, new line)."""
    ekf = filter_with_landmarks()
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    z, R = np.array([0.7, 3.0]), np.array([[3e-4, 5e-5], [5e-5, 2e-3]])
    j = ekf.add_landmark(z, R)
    assert j == 4 and ekf.x.size == x0.size + 2
    line, G_pose, G_z = local_line(x0[:3], z)
    n = x0.size
    J = np.zeros((n + 2, n + 2))
    J[:n, :n] = np.eye(n)
    J[n:, :3] = G_pose
    J[n:, n:] = G_z
    big = np.zeros((n + 2, n + 2))
    big[:n, :n], big[n:, n:] = P0, R
    np.testing.assert_allclose(ekf.P, J @ big @ J.T, atol=1e-14)
    np.testing.assert_allclose(ekf.landmark(j), line)
    np.testing.assert_allclose(ekf.refs[j], new_landmark(x0[:3], z, MOUNT)[1])
    # the local form is the same line: the world form back from it
    world, _, _ = line_to_world(x0[:3], z, MOUNT)
    n_ = np.array([np.cos(line[0]), np.sin(line[0])])
    assert line[1] + n_ @ ekf.refs[j] == pytest.approx(world[1], abs=1e-12)


def local_line(pose, z):
    """A new landmark as the filter holds it: its local form about the point of the line
    nearest the sensor, with the Jacobians of that form w.r.t. the pose and the measurement."""
    line, _, G_pose, G_z = new_landmark(pose, z, MOUNT)
    return line, G_pose, G_z


def test_a_new_landmarks_jacobians_match_numerical_derivatives():
    """new_landmark's local line about its (fixed) reference point, differentiated centrally
    w.r.t. the pose and the measurement (1e-6 steps), 5 km from the origin
    as at it; its normal points from the sensor to the wall."""
    z = np.array([0.4, 2.5])
    for pose in (np.array([0.3, -0.2, 0.7]), np.array([5000.3, -3000.2, 0.7])):
        line, ref, G_pose, G_z = new_landmark(pose, z, MOUNT, point=np.array([2.0, 1.5]))

        def f(p, zz, ref=ref):
            return new_landmark(p, zz, MOUNT, ref=ref)[0]

        for G, vary, n in ((G_pose, "pose", 3), (G_z, "z", 2)):
            num = np.zeros((2, n))
            for i in range(n):
                h = np.zeros(n)
                h[i] = 1e-6
                if vary == "pose":
                    num[:, i] = (f(pose + h, z) - f(pose - h, z)) / 2e-6
                else:
                    num[:, i] = (f(pose, z + h) - f(pose, z - h)) / 2e-6
            # central differences of 5 km coordinates in steps of 1e-6 m carry 5e-7 of rounding
            np.testing.assert_allclose(G, num, atol=2e-6)
        assert abs(line[1]) < 1e-9  # the reference point lies on the line
        sensor = Pose2(*pose).compose(MOUNT)
        n_ = np.array([np.cos(line[0]), np.sin(line[0])])
        assert n_ @ (ref - [sensor.x, sensor.y]) == pytest.approx(z[1], abs=1e-9)


@pytest.mark.parametrize("engine", ["sparse", "filterpy"])
@pytest.mark.parametrize(
    "bad",
    [
        "nan-measurement",
        "indefinite-R",
        "unknown-landmark",
        "nan-odometry",
        "negative-Q",
        "float-id",
        "bad-shape",
        "bad-landmark",
    ],
)
def test_a_failed_operation_leaves_the_filter_untouched(bad, engine):
    ekf = filter_with_landmarks(engine)
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    good = pairs_for(ekf, np.random.default_rng(1))[0]
    with pytest.raises(FilterError):
        if bad == "nan-measurement":
            ekf.update([good, (1, np.array([np.nan, 1.0]), good[2])])
        elif bad == "indefinite-R":
            ekf.update([(good[0], good[1], -100.0 * np.eye(2))])
        elif bad == "unknown-landmark":
            ekf.update([good, (17, good[1], good[2])])
        elif bad == "nan-odometry":
            ekf.predict(np.array([np.nan, 0.0, 0.0]), np.eye(3))
        elif bad == "negative-Q":
            ekf.predict(np.array([0.1, 0.0, 0.0]), -np.eye(3))
        elif bad == "float-id":
            ekf.update([(0.7, good[1], good[2])])
        elif bad == "bad-shape":
            ekf.update([(0, np.zeros(3), good[2])])
        else:
            ekf.add_landmark(np.zeros(3), np.eye(3))
    np.testing.assert_array_equal(ekf.x, x0)
    np.testing.assert_array_equal(ekf.P, P0)


def test_construction_validates_its_inputs():
    with pytest.raises(FilterError, match="start pose"):
        LineEKF([0.0, 0.0], np.eye(3), MOUNT)
    with pytest.raises(FilterError, match="P0 is not finite"):
        LineEKF([0.0, 0.0, 0.0], np.full((3, 3), np.nan), MOUNT)
    with pytest.raises(FilterError, match="engine"):
        LineEKF([0.0, 0.0, 0.0], np.eye(3), MOUNT, engine="cuda")


@pytest.mark.slow
def test_filter_is_consistent_on_data_from_its_own_model():
    """Monte Carlo: a robot drives with odometry noise past four walls observed with Gaussian
    (alpha, d) noise of the assumed covariance. Over 200 runs the final pose NEES averages to
    the chi2(3) mean: the 95 % band of the mean of 200 draws."""
    runs, steps = 200, 25
    Q = np.diag([4e-4, 4e-4, 1e-4])
    R = np.array([[2.5e-5, 1e-5], [1e-5, 4e-4]])
    nees = []
    for run in range(runs):
        rng = np.random.default_rng(1000 + run)
        truth = np.array([0.0, 0.0, 0.0])
        ekf = LineEKF(truth, np.diag([1e-8, 1e-8, 1e-10]), MOUNT)
        for line in LANDMARKS:
            z, _, _ = observe_line(truth, line, MOUNT)
            ekf.add_landmark(z + rng.multivariate_normal([0, 0], R), R)
        for _ in range(steps):
            delta = np.array([0.1, 0.0, 0.03])
            truth = motion(truth, delta)[0]
            ekf.predict(delta + rng.multivariate_normal(np.zeros(3), Q), Q)
            pairs = []
            for j, line in enumerate(LANDMARKS):
                z, _, _ = observe_line(truth, line, MOUNT)
                pairs.append((j, z + rng.multivariate_normal([0, 0], R), R))
            ekf.update(pairs)
        e = ekf.x[:3] - truth
        e[2] = wrap_angle(e[2])
        nees.append(e @ np.linalg.solve(ekf.P[:3, :3], e))
    low, high = stats.chi2.ppf([0.025, 0.975], 3 * runs) / runs
    assert low <= np.mean(nees) <= high, (np.mean(nees), low, high)
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0)


# --- pose clones: the joint covariance of a past and the current pose ----------------------


class AugmentedReference:
    """The filter with a frozen copy of its pose as three more states that no update corrects
    (their gain rows zero), by the dense textbook formulas: ``F P Fᵀ + Q`` over the whole
    state, the Joseph form ``(I - K H) P (I - K H)ᵀ + K R Kᵀ`` for that gain, and a new line's
    rows ``G P_head``. Its first three rows are what the clone's must be."""

    def __init__(self, ekf):
        n = ekf.x.size
        self.P = np.zeros((n + 3, n + 3))
        self.P[:3, :3] = ekf.P[:3, :3]
        self.P[:3, 3:] = ekf.P[:3, :]
        self.P[3:, :3] = ekf.P[:, :3]
        self.P[3:, 3:] = ekf.P

    def predict(self, pose, delta, Q):
        _, F_pose, F_delta = motion(pose, delta)
        m = self.P.shape[0]
        F, G = np.eye(m), np.zeros((m, 3))
        F[3:6, 3:6], G[3:6] = F_pose, F_delta
        self.P = F @ self.P @ F.T + G @ Q @ G.T

    def update(self, ekf, pairs, roots=None, zero_from=None):
        nu, cols, H, R, _ = ekf.linearise(pairs, None, roots)  # the filter's own, before
        m = self.P.shape[0]
        H_aug = np.zeros((H.shape[0], m))
        H_aug[:, 3 + cols] = H
        S = H_aug @ self.P @ H_aug.T + R
        K = self.P @ H_aug.T @ np.linalg.inv(S)
        K[:3] = 0.0  # the clone is never corrected
        if zero_from is not None:
            K[3 + zero_from :] = 0.0  # a consider filter's bias states are not either
        A = np.eye(m) - K @ H_aug
        self.P = A @ self.P @ A.T + K @ R @ K.T

    def add_landmark(self, ekf, z, R):
        _, G_pose, G_z = local_line(ekf.x[:3], z)
        m = self.P.shape[0]
        J = np.zeros((m + 2, m))
        J[:m] = np.eye(m)
        J[m:, 3:6] = G_pose
        self.P = J @ self.P @ J.T
        self.P[m:, m:] += G_z @ R @ G_z.T

    def add_correlated_landmark(self, ekf, z, R, root):
        """The new line enters after the lines, its bias state ``u ~ N(0, I)`` at the end:
        ``line = g(head, z)`` with the error ``G e_head + G_z e_z - G_z L u``."""
        _, G_pose, G_z = local_line(ekf.x[:3], z)
        m, S = self.P.shape[0], root.shape[1]
        a = 3 + ekf.lines_end  # where the new line goes in the augmented state
        Sigma = np.zeros((m + 2 + S, m + 2 + S))  # [old, e_z, u_new]
        Sigma[:m, :m] = self.P
        Sigma[m : m + 2, m : m + 2] = R
        Sigma[m + 2 :, m + 2 :] = np.eye(S)
        J = np.zeros((m + 2 + S, m + 2 + S))
        old = np.r_[0:a, a + 2 : m + 2]
        J[old, np.arange(m)] = 1.0
        J[a : a + 2, 3:6] = G_pose
        J[a : a + 2, m : m + 2] = G_z
        J[a : a + 2, m + 2 :] = -G_z @ root
        J[m + 2 :, m + 2 :] = np.eye(S)
        self.P = J @ Sigma @ J.T


def test_a_clone_keeps_the_cross_covariance_of_the_dense_augmented_filter():
    """Through predictions, stacked updates and a new landmark, the clone's cross-covariance
    with the state equals that of the pose copied into the state as three never-corrected
    states (AugmentedReference), and its own covariance stays as it was; round-off only."""
    rng = np.random.default_rng(11)
    ekf = filter_with_landmarks(seed=4)
    clone = ekf.clone_pose()
    ref = AugmentedReference(ekf)
    P_then = ekf.P[:3, :3].copy()
    for step in range(4):
        delta, Q = np.array([0.2, 0.02, 0.1]), np.diag([2e-3, 1e-3, 4e-4])
        ref.predict(ekf.x[:3], delta, Q)
        ekf.predict(delta, Q)
        pairs = pairs_for(ekf, rng, which=(0, 1, 3) if step % 2 else (2, 3))
        ref.update(ekf, pairs)
        ekf.update(pairs)
        if step == 1:
            z, R = np.array([0.7, 2.5]), np.diag([4e-4, 9e-4])
            ref.add_landmark(ekf, z, R)
            ekf.add_landmark(z, R)
    np.testing.assert_allclose(ref.P[3:, 3:], ekf.P, atol=1e-12)  # the same filter
    _, _, cross = ekf.clones.get(clone)
    np.testing.assert_allclose(cross, ref.P[:3, 3:], atol=1e-12)
    then, now, joint = ekf.clone_joint(clone)
    np.testing.assert_array_equal(joint[:3, :3], P_then)  # frozen
    np.testing.assert_allclose(joint, ref.P[:6, :6], atol=1e-12)  # clone and pose, jointly
    assert np.all(np.linalg.eigvalsh(joint) > 0)


def test_the_relative_pose_over_one_prediction_has_the_odometry_covariance():
    """Known answer: with only a prediction between the two poses, the pose seen from the
    clone is the odometry increment and its covariance is the increment's (first order: the
    relative pose's Jacobian cancels the start pose's uncertainty exactly)."""
    from slam.core.se2 import relative_with_covariance

    ekf = filter_with_landmarks(seed=2)
    clone = ekf.clone_pose()
    delta, Q = (
        np.array([0.3, -0.05, 0.2]),
        np.array([[2e-3, 3e-4, 0], [3e-4, 1e-3, 0], [0, 0, 5e-4]]),
    )
    ekf.predict(delta, Q)
    then, now, joint = ekf.clone_joint(clone)
    rel, cov = relative_with_covariance(then, now, joint)
    np.testing.assert_allclose(rel, delta, atol=1e-12)
    np.testing.assert_allclose(cov, Q, atol=1e-15)
    ekf.release_clone(clone)
    with pytest.raises(FilterError, match="no pose clone"):
        ekf.clone_joint(clone)


def test_a_clone_follows_the_correlated_bias_states_too():
    """The same with correlated bias states (and the consider filter): the carried states'
    transition, their columns, and a new landmark's line and bias state, against the dense
    filter with the pose copied in as never-corrected states; round-off only."""
    from slam.core.estimator import CorrelatedBias

    for consider in (False, True):
        rng = np.random.default_rng(5)
        model = CorrelatedBias(band_width=1.0, consider=consider)
        ekf = LineEKF([0.3, 0.1, 0.2], np.diag([0.02, 0.03, 0.01]), MOUNT, correlated=model)

        def root_and_geometry(rng=rng):
            return rng.normal(0.0, [[0.01, 0.005, 0.003], [0.02, 0.01, 0.004]]), rng.uniform(
                1.0, 4.0, 3
            )

        for line in LANDMARKS[:3]:
            z, _, _ = observe_line(ekf.x[:3], line, MOUNT)
            ekf.add_landmark(z, np.diag([4e-4, 9e-4]), None, *root_and_geometry())
        clone = ekf.clone_pose()
        ref = AugmentedReference(ekf)
        for step in range(3):
            delta, Q = np.array([0.2, 0.02, 0.1]), np.diag([2e-3, 1e-3, 4e-4])
            ref.predict(ekf.x[:3], delta, Q)
            ekf.predict(delta, Q)
            pairs = pairs_for(ekf, rng, which=(0, 2) if step != 1 else (1, 2))
            roots, geometries = zip(*(root_and_geometry() for _ in pairs), strict=True)
            roots, geometries = np.array(roots), np.array(geometries)
            # the reference: carry the observed states, then the textbook update on them
            x_c, P_c, idx, f = ekf._carried(pairs, geometries)
            m = ref.P.shape[0]
            A = np.eye(m)
            A[3 + idx, 3 + idx] = f
            ref.P = A @ ref.P @ A.T
            ref.P[3 + idx, 3 + idx] += 1.0 - f**2
            np.testing.assert_allclose(ref.P[3:, 3:], P_c, atol=1e-12)
            x_now, P_now = ekf.x, ekf.P
            ekf.x, ekf.P = x_c, P_c
            ref.update(ekf, pairs, roots, zero_from=ekf.lines_end if consider else None)
            ekf.x, ekf.P = x_now, P_now
            ekf.update(pairs, roots=roots, geometries=geometries)
            if step == 0:  # a new landmark: its line and its bias state join
                z, R = np.array([0.7, 2.5]), np.diag([4e-4, 9e-4])
                root, geometry = root_and_geometry()
                ref.add_correlated_landmark(ekf, z, R, root)
                ekf.add_landmark(z, R, None, root, geometry)
        np.testing.assert_allclose(ref.P[3:, 3:], ekf.P, atol=1e-11)
        _, _, cross = ekf.clones.get(clone)
        np.testing.assert_allclose(cross, ref.P[:3, 3:], atol=1e-11)

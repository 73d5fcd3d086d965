"""The scan-matching front end: the frame change, PL-ICP on simulated scans (exact motion,
honest covariance), and the fusion with odometry (stalls, jumps, agreement)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from features import Pose2
from scenarios.library import build_scenario
from scenarios.world import polyline
from sensors.odometry import Odometry, relative_pose
from sensors.pls_model import ScannerErrorModel
from sensors.simulated_pls import SimulatedPLS
from slam.frontend.scan_matching import (
    ScanMatchConfig,
    ScanMatcher,
    ScanMatchError,
    conjugate,
    in_view_score,
    laser_points,
)

MOUNT = Pose2(0.25, -0.04, 0.05)


def test_conjugation_is_the_composition_and_its_jacobian_the_derivative():
    delta = np.array([0.3, -0.1, 0.2])
    out, J = conjugate(MOUNT, delta)
    expected = MOUNT.compose(Pose2(*delta)).compose(MOUNT.inverse()).as_array()
    np.testing.assert_allclose(out, expected, atol=1e-12)
    h = 1e-6  # central differences: error O(h²) ≈ 1e-12, well below the 1e-8 asked
    numeric = np.column_stack(
        [
            (conjugate(MOUNT, delta + h * e)[0] - conjugate(MOUNT, delta - h * e)[0]) / (2 * h)
            for e in np.eye(3)
        ]
    )
    np.testing.assert_allclose(J, numeric, atol=1e-8)


#: a 12 m x 6 m room with a 1 m x 0.5 m pillar
ROOM = np.concatenate(
    (
        polyline([(-2, -1), (10, -1), (10, 5), (-2, 5)], closed=True),
        polyline([(6, 3), (7, 3), (7, 3.5), (6, 3.5)], closed=True),
    )
)


def scans_of_a_room(scanner: ScannerErrorModel, T_a: Pose2, T_b: Pose2, rng, interval=0.0):
    """Two PLS scans of :data:`ROOM` from the laser poses T_a and T_b, ``interval`` s apart."""
    walls = ROOM
    pls = SimulatedPLS(scanner)
    return pls.measure(walls, T_a, rng).scan, pls.measure(walls, T_b, rng, interval).scan


def match(scan_a, scan_b, seed):
    cfg = ScanMatchConfig()
    return cfg.match(laser_points(scan_b, cfg.min_range), laser_points(scan_a, cfg.min_range), seed)


def test_exact_ranges_give_the_exact_motion():
    scanner = build_scenario("office").scanner.ideal().noiseless()
    T_a, T_b = Pose2(2.0, 1.0, 0.1), Pose2(2.3, 1.12, 0.16)
    scan_a, scan_b = scans_of_a_room(scanner, T_a, T_b, np.random.default_rng(0))
    truth = relative_pose(T_a, T_b)
    x, H, sigma2, pairs, score = match(scan_a, scan_b, truth + [0.05, -0.04, 0.02])
    # flat walls, exact ranges: the chords between neighbouring beams are the walls, so the
    # motion is exact; only points paired across a corner keep a residual (rms 0.2 mm)
    np.testing.assert_allclose(x[:2], truth[:2], atol=1e-6)
    assert abs(x[2] - truth[2]) < 1e-7
    assert pairs > 200 and score < 1e-6


def test_the_match_covariance_with_its_floor_is_not_optimistic():
    """200 pairs of noisy, quantized PLS scans (random motions of up to 20 cm and 6°): the mean
    NEES of the match against the true motion, with the covariance the front end reports,
    lies below the upper end of the 95 % chi-square band of a mean of 200 chi2(3) values (a
    conservative covariance is allowed; an optimistic one is not)."""
    from scipy.stats import chi2

    scanner = build_scenario("office").scanner.ideal()  # noise and 5 cm quanta, no bias
    rng = np.random.default_rng(11)
    floor = np.diag(np.square(ScanMatchConfig().floor_sd))
    values = []
    for _ in range(200):
        T_a = Pose2(rng.uniform(0.0, 5.0), rng.uniform(0.0, 2.0), rng.uniform(-np.pi, np.pi))
        step = np.r_[rng.uniform(-0.2, 0.2, 2), rng.uniform(-0.1, 0.1)]
        T_b = T_a.compose(Pose2(*step))
        scan_a, scan_b = scans_of_a_room(scanner, T_a, T_b, rng)
        x, H, sigma2, pairs, _ = match(scan_a, scan_b, np.zeros(3))
        assert pairs >= ScanMatchConfig().min_pairs
        e = x - step
        e[2] = math.remainder(e[2], 2 * math.pi)
        values.append(e @ np.linalg.solve(sigma2 * np.linalg.inv(H) + floor, e))
    assert np.mean(values) < chi2.ppf(0.975, 3 * 200) / 200


def front_end_pair(rng):
    scanner = build_scenario("office").scanner.ideal()
    T_world_robot_a, step = Pose2(2.0, 1.0, 0.3), np.array([0.15, 0.02, 0.05])
    T_world_robot_b = T_world_robot_a.compose(Pose2(*step))
    scan_a, scan_b = scans_of_a_room(
        scanner, T_world_robot_a.compose(MOUNT), T_world_robot_b.compose(MOUNT), rng
    )
    return scan_a, scan_b, step


@pytest.mark.parametrize(
    ("odometry", "used"),
    [(np.zeros(3), "match"), (np.array([0.9, 0.3, 0.8]), "match"), (None, "fused")],
    ids=["stalled wheels", "a jump", "agreeing wheels"],
)
def test_the_front_end_recovers_the_motion_whatever_the_wheels_say(odometry, used):
    """Stalled or jumping wheel odometry is gated out and the match alone gives the motion;
    odometry that agrees is fused with it. Either way the robot's motion is recovered to the
    match's accuracy (2 cm, 0.5°: a few times its floor)."""
    scan_a, scan_b, step = front_end_pair(np.random.default_rng(5))
    odometry = step + [0.005, -0.004, 0.002] if odometry is None else odometry
    cov = np.diag([1e-4, 1e-4, 1e-4])
    front = ScanMatcher(MOUNT)
    assert front.increment(None, scan_a) is None
    out = front.increment(Odometry(1.0, odometry, cov), scan_b)
    assert front.counts[used] == 1
    np.testing.assert_allclose(out.delta[:2], step[:2], atol=0.02)
    assert abs(out.delta[2] - step[2]) < math.radians(0.5)
    assert np.all(np.linalg.eigvalsh(out.cov) > 0)


def test_fusion_is_the_information_weighted_mean():
    front = ScanMatcher(MOUNT, ScanMatchConfig(odometry_floor_sd=(1e-9, 1e-9, 1e-9)))
    z, C = np.array([1.0, 0.0, 0.1]), np.diag([0.01, 0.04, 0.01])
    u, Q = np.array([1.1, 0.1, 0.1]), np.diag([0.01, 0.01, 0.04])
    delta, cov = front._fuse(z.copy(), C, Odometry(0.0, u, Q))
    # per axis (diagonal covariances): (z/c + u/q) / (1/c + 1/q)
    np.testing.assert_allclose(delta, [1.05, 0.08, 0.1], atol=1e-9)
    np.testing.assert_allclose(np.diag(cov), [0.005, 0.008, 0.008], atol=1e-9)


def test_impossible_parameters_are_refused():
    with pytest.raises(ScanMatchError):
        ScanMatchConfig(trim=0.0)
    with pytest.raises(ScanMatchError):
        ScanMatchConfig(floor_sd=(0.0, 0.01, 0.01))


def test_the_scanners_quantum_sets_the_floor_and_how_sure_a_replacing_match_must_be():
    """The 1 cm LMS keeps the defaults; at 5 cm the floor is 5 cm and the limit 7 cm (the same
    4.9 cm least-squares part on the larger floor): a match 6 cm sure that disagrees with the
    odometry replaces it at 5 cm but not at 1 cm, where the limit is 5 cm."""
    assert ScanMatchConfig.for_scanner(0.01) == ScanMatchConfig()
    assert ScanMatchConfig().max_sd[0] == pytest.approx(0.05, abs=1e-15)
    pls = ScanMatchConfig.for_scanner(0.05)
    assert pls.floor_sd[:2] == (0.05, 0.05)
    assert pls.max_sd == (pytest.approx(math.hypot(0.05, 0.049), abs=1e-4), math.radians(1.0))
    z, C = np.array([0.5, 0.0, 0.0]), np.diag([0.06**2, 0.06**2, math.radians(0.5) ** 2])
    slipped = Odometry(0.0, np.array([0.0, 0.0, 0.0]), np.diag([1e-6, 1e-6, 1e-6]))
    for config, used in ((pls, "match"), (ScanMatchConfig.for_scanner(0.01), "odometry")):
        front = ScanMatcher(MOUNT, config)
        delta, _ = front._fuse(z.copy(), C, slipped)
        assert front.counts[used] == 1
        np.testing.assert_array_equal(delta, z if used == "match" else slipped.delta)


def test_a_kept_reference_scan_makes_the_increments_telescope():
    """A scanner standing still in the room, 40 noisy scans, with a wide "no motion" odometry
    (laser-only): matched scan to scan the increments' errors add up as a random walk; with
    the reference kept (5 cm, 1°) the increments sum to the last scan's match against the
    first, so the composed pose stays within one match's error (3 mm and 0.1° asked, 2.5 mm
    and 0.07° measured; scan to scan 2.5 cm and 0.4°), and every increment after the
    reference's first carries twice a match's covariance."""
    rng = np.random.default_rng(11)
    T = Pose2(2.0, 1.0, 0.3)
    pls = SimulatedPLS(ScannerErrorModel())
    scans = [pls.measure(ROOM, T.compose(MOUNT), rng).scan for _ in range(40)]
    wide = np.diag([1.0, 1.0, np.radians(30.0) ** 2])
    ends = {}
    for distance, turn in ((0.0, 0.0), (0.05, np.radians(1.0))):
        front = ScanMatcher(
            MOUNT, ScanMatchConfig(reference_distance=distance, reference_turn=turn)
        )
        pose, covs = Pose2(0.0, 0.0, 0.0), []
        front.increment(None, scans[0])
        for scan in scans[1:]:
            out = front.increment(Odometry(0.0, np.zeros(3), wide), scan)
            pose = pose.compose(Pose2(*out.delta))
            covs.append(out.cov)
        ends[distance] = (pose, front.references, covs)
    still, references, covs = ends[0.05]
    assert references == 1  # the first scan stayed the reference throughout
    assert math.hypot(still.x, still.y) < 0.003 and abs(math.degrees(still.theta)) < 0.1
    # the first increment is one match; later ones, differences of two (twice the variance)
    assert np.trace(covs[1]) == pytest.approx(2.0 * np.trace(covs[0]), rel=0.5)
    assert ends[0.0][1] == 40  # scan to scan: every scan was the next one's reference
    walked = ends[0.0][0]  # 2.5 cm and 0.4° after 40 scans, measured
    assert math.hypot(walked.x, walked.y) > 4 * math.hypot(still.x, still.y)


def test_turned_seeds_find_a_turn_that_neither_seed_is_near():
    """Laser-only, a scanner that starts to turn: 35° between two scans while both seeds
    (no motion, and the last increment, also none) say 0°. Without turned seeds no match is
    found (from 20° on, for this room and seed); with the laser-only seeds (10°, 20°, 30°
    either way) the turn is found within 0.2° (0.1° measured, the match's accuracy here)."""
    from slam.config import LASER_ONLY_SEED_TURNS

    rng = np.random.default_rng(3)
    T_a = Pose2(1.0, 2.0, 0.2)
    step = np.array([0.05, 0.02, math.radians(35.0)])
    scan_a, scan_b = scans_of_a_room(
        ScannerErrorModel(), T_a.compose(MOUNT), T_a.compose(Pose2(*step)).compose(MOUNT), rng
    )
    wide = Odometry(1.0, np.zeros(3), np.diag([1.0, 1.0, np.radians(30.0) ** 2]))
    found = {}
    for turns in ((), LASER_ONLY_SEED_TURNS):
        front = ScanMatcher(MOUNT, ScanMatchConfig(seed_turns=turns))
        front.increment(None, scan_a)
        found[turns] = front.increment(wide, scan_b).delta, front.counts
    (lost, counts), (delta, _) = found[()], found[LASER_ONLY_SEED_TURNS]
    assert counts["odometry"] == 1 and np.array_equal(lost, np.zeros(3))
    assert abs(math.degrees(delta[2]) - 35.0) < 0.2
    np.testing.assert_allclose(delta[:2], step[:2], atol=0.02)  # twice the 1 cm floor


def test_a_match_is_judged_by_what_the_reference_could_have_seen():
    """A scanner turned 90° on the spot: half its points lie outside the 180° the first scan
    saw, and cannot pair however right the match is. Over all its points (the score matches
    are compared by, and closing matches judged by) they count as misses, half of
    ``score_clip²``, which fails ``max_score``; over the points in view the exact ranges score
    ~0, and the front end accepts the match (unless told not to)."""
    scanner = build_scenario("office").scanner.ideal().noiseless()
    T_a = Pose2(2.0, 2.0, 0.0)
    step = np.array([0.0, 0.0, math.radians(90.0)])
    scan_a, scan_b = scans_of_a_room(
        scanner, T_a, T_a.compose(Pose2(*step)), np.random.default_rng(0)
    )
    cfg = ScanMatchConfig()
    src, ref = laser_points(scan_b, cfg.min_range), laser_points(scan_a, cfg.min_range)
    x, _, _, pairs, score = cfg.match(src, ref, step + [0.03, -0.02, 0.02])
    np.testing.assert_allclose(x, step, atol=1e-5)
    assert score > cfg.score_clip**2 / 3 and not cfg.good(pairs, score)
    view = in_view_score(src, ref, x, cfg.max_distance, cfg.max_gap, cfg.score_clip)
    assert view < 1e-5
    assert cfg.accepts(src, ref, x, pairs, score)
    assert not ScanMatchConfig(score_in_view=False).accepts(src, ref, x, pairs, score)


@pytest.mark.parametrize("interval", [0.2, 0.7])
def test_a_turn_the_wheels_missed_is_rescued_between_scans_far_apart(interval):
    """A 45° turn whose wheels report 15° (they slipped): neither seed (the odometry's, and
    the last increment, none) reaches the match's basin (about 25° wide in this room). 0.7 s
    apart (a log of few scans a second) the rescue's turned seeds find the turn within 0.2°
    (0.14° measured) and 2 cm
    (twice the floor); 0.2 s apart (a scanner's own rate) no rescue is tried and the
    odometry is used, as before."""
    rng = np.random.default_rng(3)
    T_a = Pose2(1.0, 2.0, 0.2)
    step = np.array([0.05, 0.02, math.radians(45.0)])
    scan_a, scan_b = scans_of_a_room(
        ScannerErrorModel(),
        T_a.compose(MOUNT),
        T_a.compose(Pose2(*step)).compose(MOUNT),
        rng,
        interval,
    )
    slipped = step - [0.0, 0.0, math.radians(30.0)]
    front = ScanMatcher(MOUNT)
    front.increment(None, scan_a)
    out = front.increment(Odometry(interval, slipped, np.diag([1e-4, 1e-4, 1e-4])), scan_b)
    if interval < front.config.rescue_interval:
        assert front.counts["odometry"] == 1 and front.rescued == 0
        np.testing.assert_array_equal(out.delta, slipped)
    else:
        assert front.rescued == 1 and front.counts["match"] == 1
        assert abs(math.degrees(out.delta[2]) - 45.0) < 0.2
        np.testing.assert_allclose(out.delta[:2], step[:2], atol=0.02)


def test_the_rescue_interval_must_not_be_negative():
    with pytest.raises(ScanMatchError):
        ScanMatchConfig(rescue_interval=-0.1)


def test_travel_the_wheels_counted_forward_while_reversing_is_rescued():
    """In a corridor of corridor-loop, the robot backs 0.4 m (and turns 5°) in 0.8 s while its
    wheels report 0.4 m forward (odometry that counts reversing as forward, as FR079's does):
    both seeds are 0.8 m from the truth and no match is found from them (the odometry is
    used); the rescue's reversed seed finds the motion within 2 cm (twice the floor) and
    0.2° (0.5 cm and 0.1° measured)."""
    scenario = build_scenario("corridor-loop")
    a, b = np.asarray(scenario.path.waypoints, dtype=float)[4:6, :2]
    q = a + 0.1 * (b - a)
    T_a = Pose2(q[0], q[1], math.atan2(*(b - a)[::-1]) + math.pi)
    step = np.array([-0.4, -0.01, math.radians(5.0)])
    pls = SimulatedPLS(ScannerErrorModel())
    rng = np.random.default_rng(4)
    scan_a = pls.measure(scenario.world.walls, T_a, rng).scan
    scan_b = pls.measure(scenario.world.walls, T_a.compose(Pose2(*step)), rng, 0.8).scan
    forward = Odometry(0.8, step * (-1.0, -1.0, 1.0), np.diag([1e-4, 1e-4, 1e-4]))
    found = {}
    for turns in ((), ScanMatchConfig.rescue_turns):
        front = ScanMatcher(Pose2(0.0, 0.0, 0.0), ScanMatchConfig(rescue_turns=turns))
        front.increment(None, scan_a)
        found[turns] = front.increment(forward, scan_b), front
    lost, without = found[()]
    out, front = found[ScanMatchConfig.rescue_turns]
    assert without.counts["odometry"] == 1 and np.array_equal(lost.delta, forward.delta)
    assert front.rescued == 1
    np.testing.assert_allclose(out.delta[:2], step[:2], atol=0.02)
    assert abs(out.delta[2] - step[2]) < math.radians(0.2)


def test_wheels_that_have_not_turned_for_two_scans_hold_a_standing_robot_still():
    """Three noisy scans of a room from one pose and odometry of exactly no motion: after the
    first still increment (a stall, perhaps: the match leads as before) the robot stands, the
    fusion takes the odometry's standing floor (2 mm, 0.11°), and the increment is within a
    millimetre and 0.05° of no motion with a covariance at most the floor's; wheels that turn
    again end it (the next increment fuses with the moving floor)."""
    rng = np.random.default_rng(9)
    scanner = build_scenario("office").scanner
    T = Pose2(2.0, 1.0, 0.3).compose(MOUNT)
    scans = [scans_of_a_room(scanner, T, T, rng)[0] for _ in range(4)]
    still, cov = np.zeros(3), np.diag([1e-12, 1e-12, 1e-12])
    front = ScanMatcher(MOUNT)
    front.increment(None, scans[0])
    first = front.increment(Odometry(1.0, still, cov), scans[1])
    second = front.increment(Odometry(2.0, still, cov), scans[2])
    assert np.sqrt(first.cov[0, 0]) > 0.005  # the match's own uncertainty, not the floor's
    # the heading's floor, 0.11°, is near the match's 0.25°: the match keeps a fifth of its say
    assert np.max(np.abs(second.delta[:2])) < 1e-3 and abs(second.delta[2]) < math.radians(0.05)
    assert np.all(np.sqrt(np.diag(second.cov)) <= 0.002 + 1e-9)
    moving = front.increment(Odometry(3.0, np.array([0.001, 0.0, 0.0]), cov), scans[3])
    assert np.sqrt(moving.cov[0, 0]) > 0.005

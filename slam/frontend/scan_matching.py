"""The scan-matching front end: the motion between consecutive scans from the scans themselves,
fused with the wheel odometry.

:func:`pl_icp` is a point-to-line ICP after Censi ("An ICP variant using a point-to-line
metric", ICRA 2008): each point of the new scan, carried into the previous scan's frame by the
current guess, is paired with its nearest point of the previous scan and that point's closer
neighbour in beam order, and the signed distance to the line through them is minimised by
Gauss-Newton over the pose (x, y, theta). Pairs farther than ``max_distance``, lines across a
gap wider than ``max_gap``, and the worst ``1 - trim`` of the pairs are left out. Its
covariance is the least-squares ``sigma^2 H^-1`` (H the Gauss-Newton normal matrix, sigma^2 the
residual variance) plus a floor for what the least-squares form does not see (pairing errors,
the scanner's systematic error shared by both scans): without the floor, the NEES of matched
increments over short relations of the raw logs was 27-300; with a floor of 1 cm and 0.25°
per match it was 0.3-3.1.

:class:`ScanMatcher` matches each scan against a *reference scan*: by default the scan just
before it; with ``reference_distance`` and ``reference_turn`` set (laser-only mapping sets them,
:meth:`slam.config.FrontEndSection.laser_only`), the reference is kept while the scanner stays
closer than that to it (and its matches succeed). The increment handed on is then the
difference of two poses in the reference's frame, so that the match errors do not add up while
the scanner stays near its reference (a scanner standing still stays where its first match put
it, instead of drifting as a random walk of scan-to-scan errors); its covariance is twice a
match's, the variance of a difference of two matches' errors. It seeds the match twice — with
the odometry increment and with the last increment (constant velocity: raw odometry stalls and
then jumps) — and keeps the better by the matcher's own score. A match is good if that score
is low over all its points, or over the points the reference scan could have seen (a scanner
that turned 50° between two scans has a quarter of its points outside the reference's 180°,
and they say nothing of the match). Where neither seed gives a good match of two scans far
apart in time, it matches once more from the odometry's seed turned by ``rescue_turns`` (the
wheels' turn is the part of odometry that slips) and from it reversed (odometry that counts a
reversing robot's travel as forward). A good match is fused with the odometry
(information-weighted) when the two agree within a chi-square gate; when they disagree
the match alone is used (the wheels slipped, stalled or jumped) if it is constrained in every
direction, else the odometry (a corridor's walls alone do not say how far the robot went along
it); without a good match the odometry is used as it is.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from features import LineslamError, Pose2, Scan, wrap_angle
from sensors.odometry import Odometry

#: The largest least-squares position sd (m) of a match that may replace the odometry:
#: sqrt(5² - 1²) cm, the default 5 cm limit less its 1 cm floor.
MAX_GEOMETRIC_SD = math.sqrt(0.05**2 - 0.01**2)


class ScanMatchError(LineslamError):
    """A scan matcher configured with impossible parameters."""


@njit(cache=True)
def _window(bearings, qx, qy, max_distance):
    """The index range of the reference points (``bearings`` ascending, as seen from the
    reference origin) that can lie within ``max_distance`` of the point (qx, qy): those within
    ``asin(max_distance / |q|)`` of its bearing (all of them when |q| <= max_distance)."""
    m = bearings.shape[0]
    rq = math.sqrt(qx * qx + qy * qy)
    if rq <= max_distance:
        return 0, m
    half = math.asin(max_distance / rq)
    b = math.atan2(qy, qx)
    return np.searchsorted(bearings, b - half), np.searchsorted(bearings, b + half, "right")


@njit(cache=True)
def _pair(src, ref, bearings, x, max_distance, max_gap, residual, normal):
    """Pair each point of ``src`` moved by pose ``x`` with a line of ``ref``: fills the signed
    point-to-line ``residual`` (inf where unpaired) and the line's unit ``normal``. The nearest
    point is searched among the reference points within the bearing window of
    :func:`_window` (exactly the candidates within ``max_distance``)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    n, m = src.shape[0], ref.shape[0]
    limit = max_distance * max_distance
    for i in range(n):
        residual[i] = np.inf
        qx = c * src[i, 0] - s * src[i, 1] + x[0]
        qy = s * src[i, 0] + c * src[i, 1] + x[1]
        best, j = limit, -1
        lo, hi = _window(bearings, qx, qy, max_distance)
        for k in range(lo, hi):
            d2 = (ref[k, 0] - qx) ** 2 + (ref[k, 1] - qy) ** 2
            if d2 < best:
                best, j = d2, k
        if j < 0:
            continue
        k2, best2 = -1, np.inf
        for k in (j - 1, j + 1):
            if 0 <= k < m:
                d2 = (ref[k, 0] - qx) ** 2 + (ref[k, 1] - qy) ** 2
                if d2 < best2:
                    best2, k2 = d2, k
        if k2 < 0:
            continue
        ex, ey = ref[k2, 0] - ref[j, 0], ref[k2, 1] - ref[j, 1]
        length = math.sqrt(ex * ex + ey * ey)
        if length < 1e-6 or length > max_gap:
            continue  # no line across a gap
        normal[i, 0], normal[i, 1] = -ey / length, ex / length
        residual[i] = normal[i, 0] * (qx - ref[j, 0]) + normal[i, 1] * (qy - ref[j, 1])


@njit(cache=True)
def _bearings(ref):
    """The bearings of ``ref``'s points from its origin, made non-decreasing (so that the
    search windows of :func:`_window` stay valid for any input)."""
    bearings = np.arctan2(ref[:, 1], ref[:, 0])
    for k in range(1, bearings.shape[0]):
        if bearings[k] < bearings[k - 1]:
            bearings[k] = bearings[k - 1]
    return bearings


@njit(cache=True)
def pl_icp(src, ref, x0, max_distance, max_gap, trim, max_iterations, score_clip):
    """Point-to-line ICP of ``src`` (N, 2) against ``ref`` (M, 2, in beam order: bearings
    ascending, as :func:`laser_points` gives them), from the guess ``x0`` (the pose of src's
    frame in ref's frame). Returns ``(x, H, sigma2, pairs,
    score)``: the pose, the Gauss-Newton normal matrix and residual variance at it, the number
    of pairs used, and the score (the mean of min(residual², score_clip²) over all of src,
    unpaired points counting score_clip²: lower is better)."""
    x = x0.copy()
    n = src.shape[0]
    bearings = _bearings(ref)
    residual = np.empty(n)
    normal = np.zeros((n, 2))
    H = np.zeros((3, 3))
    sigma2 = 0.0
    pairs = 0
    for _ in range(max_iterations):
        _pair(src, ref, bearings, x, max_distance, max_gap, residual, normal)
        a = np.abs(residual)
        finite = a[np.isfinite(a)]
        if finite.size < 10:
            pairs = 0
            break
        rank = min(finite.size - 1, int(trim * finite.size))
        threshold = np.partition(finite, rank)[rank]  # the rank-th smallest, as a sort gives
        c, s = math.cos(x[2]), math.sin(x[2])
        H[:] = 0.0
        g = np.zeros(3)
        sse = 0.0
        pairs = 0
        for i in range(n):
            if not a[i] <= threshold:
                continue
            dpx = -s * src[i, 0] - c * src[i, 1]  # d(R p)/d theta
            dpy = c * src[i, 0] - s * src[i, 1]
            J0, J1, J2 = normal[i, 0], normal[i, 1], normal[i, 0] * dpx + normal[i, 1] * dpy
            g[0] += J0 * residual[i]
            g[1] += J1 * residual[i]
            g[2] += J2 * residual[i]
            H[0, 0] += J0 * J0
            H[0, 1] += J0 * J1
            H[0, 2] += J0 * J2
            H[1, 1] += J1 * J1
            H[1, 2] += J1 * J2
            H[2, 2] += J2 * J2
            sse += residual[i] * residual[i]
            pairs += 1
        H[1, 0], H[2, 0], H[2, 1] = H[0, 1], H[0, 2], H[1, 2]
        if pairs < 10 or abs(np.linalg.det(H)) < 1e-12:
            pairs = 0
            break
        dx = -np.linalg.solve(H, g)
        x += dx
        x[2] = (x[2] + math.pi) % (2.0 * math.pi) - math.pi
        sigma2 = sse / max(pairs - 3, 1)
        if abs(dx[0]) + abs(dx[1]) < 1e-5 and abs(dx[2]) < 1e-6:
            break
    _pair(src, ref, bearings, x, max_distance, max_gap, residual, normal)
    return x, H, sigma2, pairs, _score(src, bearings, x, residual, score_clip, False)


@njit(cache=True)
def _score(src, bearings, x, residual, score_clip, in_view):
    """The mean of min(residual², score_clip²), unpaired points counting score_clip²: over
    all of src, or with ``in_view`` over the points of src (moved by ``x``) whose bearing
    from the reference's origin lies within the reference's ``bearings``."""
    score = 0.0
    counted = 0
    clip2 = score_clip * score_clip
    c, s = math.cos(x[2]), math.sin(x[2])
    for i in range(src.shape[0]):
        r2 = residual[i] * residual[i]
        paired = np.isfinite(residual[i])
        if in_view and not paired:
            b = math.atan2(
                s * src[i, 0] + c * src[i, 1] + x[1], c * src[i, 0] - s * src[i, 1] + x[0]
            )
            if b < bearings[0] or b > bearings[-1]:
                continue  # outside what the reference scan saw
        score += r2 if paired and r2 < clip2 else clip2
        counted += 1
    return score / max(counted, 1)


@njit(cache=True)
def in_view_score(src, ref, x, max_distance, max_gap, score_clip):
    """The score of :func:`pl_icp` at the pose ``x`` counted over the points of ``src`` that
    the reference scan ``ref`` could have seen (their bearing within its span): a point
    outside it says nothing of the match, and a scanner that turned between the two scans
    has many of them."""
    bearings = _bearings(ref)
    residual = np.empty(src.shape[0])
    normal = np.zeros((src.shape[0], 2))
    _pair(src, ref, bearings, x, max_distance, max_gap, residual, normal)
    return _score(src, bearings, x, residual, score_clip, True)


#: an odometry increment no larger than this in each component (m, rad) is no motion: logs
#: print their poses to a micrometre, and a pose logged again can differ in its last digit,
#: the more so after the log is carried into another world frame (on ACES 272 increments are
#: exactly zero and 2,336 within 1e-6, none between 1e-6 and 1e-5)
NO_MOTION = 1e-5


@dataclass(frozen=True)
class ScanMatchConfig:
    """Parameters of the front end (SI units). The covariance floor ``floor_sd`` (x, y in m,
    theta in rad) is added to each match's least-squares covariance (see the module
    docstring)."""

    max_distance: float = 0.5
    max_gap: float = 0.5
    trim: float = 0.9
    max_iterations: int = 40
    score_clip: float = 0.1
    #: fewer pairs than this (or a score above ``max_score``) is no match
    min_pairs: int = 40
    max_score: float = 0.004
    floor_sd: tuple[float, float, float] = (0.01, 0.01, math.radians(0.25))
    #: the gate of the odometry against the match (chi-square with 3 dof)
    gate_probability: float = 0.999
    #: a match that disagrees with the odometry replaces it only if it is constrained in every
    #: direction: its largest position sd and its heading sd at most these (m, rad); 5 cm,
    #: the 1 cm floor combined with MAX_GEOMETRIC_SD
    max_sd: tuple[float, float] = (math.hypot(0.01, MAX_GEOMETRIC_SD), math.radians(1.0))
    #: added to the odometry's covariance in the fusion (x, y in m, theta in rad)
    odometry_floor_sd: tuple[float, float, float] = (0.02, 0.02, 0.02)
    #: ... and in its place where the wheels have not turned since the scan before the last
    #: (two increments of no motion, :data:`NO_MOTION`, in a row): a robot standing still
    standing_floor_sd: tuple[float, float, float] = (0.002, 0.002, 0.002)
    min_range: float = 0.05
    #: the reference scan is kept while the scans lie closer than this (m) and turned less
    #: than this (rad) from it; 0 (the default): every scan is the next one's reference
    reference_distance: float = 0.0
    reference_turn: float = 0.0
    #: more seeds: the last increment turned by each of these (rad), each matched for five
    #: iterations and the best by score to the end; none by default, as the odometry's seed is
    #: close; laser-only mapping sets them, as a scanner that starts to turn is far from both
    #: of its seeds (no motion and the last increment)
    seed_turns: tuple[float, ...] = ()
    #: a match whose score over all its points fails ``max_score`` is still good if its score
    #: over the points the reference could have seen passes (:func:`in_view_score`); matches
    #: are compared with each other over all their points, so that a pose is never preferred
    #: for putting points out of view
    score_in_view: bool = True
    #: where neither seed gives a good match of two scans at least ``rescue_interval`` (s)
    #: apart, the odometry's seed turned by each of ``rescue_turns`` (rad), and that seed with
    #: its travel reversed turned by none and each of them, are matched briefly and the best of
    #: each to the end: wheels slip in a turn, and over a long interval (a log of one scan in
    #: 0.6-0.8 s) their turn can be 15° from the scanner's, or their travel 0.8 m from it where
    #: they count reversing as forward, beyond the basin of either seed. At a scanner's own
    #: rate the seeds are near (docs/raw-logs.md, "Logs of few scans a second")
    rescue_turns: tuple[float, ...] = tuple(math.radians(t) for t in (-20.0, -10.0, 10.0, 20.0))
    rescue_interval: float = 0.4
    #: the odometry's increment is replaced by the last increment (its covariance kept): the
    #: motion model of laser-only mapping, whose "odometry" is only a wide "no motion", so
    #: that a match weak along a corridor, and a scan without a match, keep the robot's pace
    constant_velocity: bool = False

    @classmethod
    def for_scanner(cls, quantum: float, **overrides) -> ScanMatchConfig:
        """The configuration for a scanner whose ranges come in steps of ``quantum`` (m): the
        position floor is the quantum, and at least 1 cm (the LMS's 1 cm quanta gave the
        honest covariances quoted in the module docstring; a PLS's 5 cm quanta move a match
        by up to a few cm). The position sd up to which a match may replace disagreeing
        odometry is the floor combined with :data:`MAX_GEOMETRIC_SD`, the least-squares part
        the default's 5 cm leaves at the 1 cm floor: how well the scan's geometry constrains a
        match does not depend on the quantum, and a match is never surer than its floor."""
        floor = max(0.01, float(quantum))
        values = {
            "floor_sd": (floor, floor, math.radians(0.25)),
            "max_sd": (math.hypot(floor, MAX_GEOMETRIC_SD), cls.max_sd[1]),
        }
        return cls(**{**values, **overrides})

    def good(self, pairs: int, score: float) -> bool:
        """Whether a match of ``pairs`` pairs and ``score`` is one: enough pairs, a low score."""
        return pairs >= self.min_pairs and score <= self.max_score

    def match(
        self, src, ref, seed, max_distance: float | None = None, iterations: int | None = None
    ):
        """:func:`pl_icp` of ``src`` against ``ref`` from ``seed`` with these parameters
        (``max_distance`` overrides the pairing distance, ``iterations`` the iterations)."""
        return pl_icp(
            src,
            ref,
            np.asarray(seed, dtype=float),
            self.max_distance if max_distance is None else max_distance,
            self.max_gap,
            self.trim,
            self.max_iterations if iterations is None else iterations,
            self.score_clip,
        )

    def accepts(self, src, ref, x, pairs: int, score: float) -> bool:
        """Whether the match ``x`` of ``src`` against ``ref`` (``pairs`` pairs, ``score`` over
        all points) is good: by :meth:`good`, or with ``score_in_view`` by its score over the
        points the reference could have seen."""
        if self.good(pairs, score):
            return True
        return self.score_in_view and self.good(
            pairs,
            in_view_score(
                src,
                ref,
                np.asarray(x, dtype=float),
                self.max_distance,
                self.max_gap,
                self.score_clip,
            ),
        )

    def __post_init__(self) -> None:
        if not (self.max_distance > 0 and self.max_gap > 0 and 0 < self.trim <= 1):
            raise ScanMatchError("scan matching needs positive distances and 0 < trim <= 1")
        if not 0 < self.gate_probability < 1 or min(self.floor_sd) <= 0:
            raise ScanMatchError("scan matching needs a gate in (0, 1) and a positive floor")
        if not self.rescue_interval >= 0:
            raise ScanMatchError("the rescue interval must be >= 0 s")
        if self.max_iterations < 1 or self.min_pairs < 1 or not self.max_score > 0:
            raise ScanMatchError(
                "scan matching needs max_iterations >= 1, min_pairs >= 1 and max_score > 0"
            )
        if min(self.max_sd) <= 0 or min(*self.odometry_floor_sd, *self.standing_floor_sd) <= 0:
            raise ScanMatchError("scan matching needs a positive max_sd and odometry floor")
        if not (self.reference_distance >= 0 and self.reference_turn >= 0):
            raise ScanMatchError("the reference scan's distance and turn must be >= 0")


def laser_points(scan: Scan, min_range: float) -> np.ndarray:
    """(N, 2) the scan's returns in the laser frame, in beam order."""
    ok = np.isfinite(scan.ranges) & (scan.ranges > min_range)
    r, a = scan.ranges[ok], scan.angles[ok]
    return np.ascontiguousarray(np.column_stack((r * np.cos(a), r * np.sin(a))))


def conjugate(T: Pose2, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``T ⊕ delta ⊕ T⁻¹`` — a motion of the child frame of ``T`` seen as a motion of its
    parent — and its Jacobian w.r.t. ``delta`` (3, 3): translation ``R_T t + (I - R_θ) t_T``,
    rotation θ."""
    x, y, th = delta
    c, s = math.cos(T.theta), math.sin(T.theta)
    ct, st = math.cos(th), math.sin(th)
    tx, ty = T.x, T.y
    out = np.array(
        [c * x - s * y + (1 - ct) * tx + st * ty, s * x + c * y - st * tx + (1 - ct) * ty, th]
    )
    J = np.array([[c, -s, st * tx + ct * ty], [s, c, -ct * tx + st * ty], [0.0, 0.0, 1.0]])
    return out, J


class ScanMatcher:
    """The front end: turns (odometry since the last scan, scan) into the increment the
    estimator predicts with (see the module docstring). ``counts`` says how often each source
    was used, ``references`` how many reference scans were taken; ``seconds`` is the time spent
    matching."""

    def __init__(self, T_robot_laser: Pose2, config: ScanMatchConfig | None = None):
        self.config = ScanMatchConfig() if config is None else config
        self.T_robot_laser = T_robot_laser
        self.T_laser_robot = T_robot_laser.inverse()
        self.reference: np.ndarray | None = None  # the reference scan's points, its laser frame
        self.T_ref_previous = Pose2(0.0, 0.0, 0.0)  # the last scan's laser in the reference's
        self.last = np.zeros(3)  # the last increment, laser frame
        self.counts = {"fused": 0, "match": 0, "odometry": 0}
        self.references = 0
        self.rescued = 0  # matches found only from the rescue's seeds (turned, reversed)
        self._stamp: float | None = None  # the last scan's stamp
        self._fresh = True
        self._still = False  # the last increment of the odometry was no motion (NO_MOTION)
        self._standing = False  # ... and the one before it: the robot stands still
        self.seconds = 0.0
        from scipy.stats import chi2

        self._gate = float(chi2.ppf(self.config.gate_probability, 3))

    def increment(self, odometry: Odometry | None, scan: Scan) -> Odometry | None:
        """The increment from the last scan to ``scan`` (robot frame), or ``odometry`` itself
        where there is nothing to match (the first scan, a scan without a good match)."""
        start = time.perf_counter()
        interval = math.inf if self._stamp is None else abs(scan.stamp - self._stamp)
        self._stamp = scan.stamp
        try:
            return self._increment(odometry, laser_points(scan, self.config.min_range), interval)
        finally:
            self.seconds += time.perf_counter() - start

    def _increment(
        self, odometry: Odometry | None, points: np.ndarray, interval: float
    ) -> Odometry | None:
        cfg = self.config
        still = (
            odometry is not None
            and not cfg.constant_velocity
            and float(np.max(np.abs(odometry.delta))) <= NO_MOTION
        )
        self._standing, self._still = still and self._still, still
        if self.reference is None or odometry is None:
            self._take_reference(points)
            return odometry
        if cfg.constant_velocity:  # no odometry: the motion model is the last increment
            odometry = Odometry(
                odometry.stamp, conjugate(self.T_robot_laser, self.last)[0], odometry.cov
            )
        u_laser, _ = conjugate(self.T_laser_robot, odometry.delta)
        T_ref_previous = self.T_ref_previous
        seeds = [T_ref_previous.compose(Pose2(*step)).as_array() for step in (u_laser, self.last)]
        if cfg.seed_turns:  # the turned seeds matched briefly, the best of them to the end
            seeds.append(self._best_turned(points, self.last, cfg.seed_turns))
        best = self._best_match(points, seeds)
        if best is None and cfg.rescue_turns and interval >= cfg.rescue_interval:
            # the wheels' turn off, or their direction: odometry that counts a reversing
            # robot's travel as forward (FR079's does, on 2 % of its scans)
            backward, _ = conjugate(self.T_laser_robot, odometry.delta * (-1.0, -1.0, 1.0))
            rescue = [
                self._best_turned(points, u_laser, cfg.rescue_turns),
                self._best_turned(points, backward, (0.0, *cfg.rescue_turns)),
            ]
            best = self._best_match(points, rescue)
            if best is not None:
                self.rescued += 1
        if best is None:
            self.counts["odometry"] += 1
            self.last = u_laser
            self._take_reference(points)
            return odometry
        x, H, sigma2, _, _ = best
        # the match as the laser's motion since the last scan: T_ref_previous^-1 (+) x, whose
        # Jacobian in x is the rotation by minus the previous scan's heading in the reference
        step_laser = T_ref_previous.inverse().compose(Pose2(*x)).as_array()
        c, s = math.cos(T_ref_previous.theta), math.sin(T_ref_previous.theta)
        R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        C_match = sigma2 * np.linalg.inv(H) + np.diag(np.square(cfg.floor_sd))
        # past the reference's first scan the increment is the difference of two matches,
        # each with the error of one: twice the variance
        shared = 1.0 if self._fresh else 2.0
        C_laser = shared * (R @ C_match @ R.T)
        z, J = conjugate(self.T_robot_laser, step_laser)  # the match as a motion of the robot
        C = J @ C_laser @ J.T
        delta, cov = self._fuse(z, C, odometry)
        self.last, _ = conjugate(self.T_laser_robot, delta)
        # the pose handed on, in the reference's frame: the increments telescope
        T_ref_current = T_ref_previous.compose(Pose2(*self.last))
        if (
            math.hypot(T_ref_current.x, T_ref_current.y) < cfg.reference_distance
            and abs(T_ref_current.theta) < cfg.reference_turn
        ):
            self.T_ref_previous = T_ref_current
            self._fresh = False
        else:
            self._take_reference(points)
        return Odometry(odometry.stamp, delta, cov)

    def _best_turned(self, points: np.ndarray, step: np.ndarray, turns) -> np.ndarray:
        """The pose reached by five iterations from the seed ``step`` (laser frame, from the
        last scan) turned by each of ``turns``, the best of them by score."""
        seeds = (
            self.T_ref_previous.compose(Pose2(*(step + (0.0, 0.0, turn)))).as_array()
            for turn in turns
        )
        brief = [self.config.match(points, self.reference, seed, iterations=5) for seed in seeds]
        return min(brief, key=lambda m: m[4])[0]

    def _best_match(self, points: np.ndarray, seeds):
        """The best good match of ``points`` against the reference from ``seeds``, or None."""
        best = None
        for seed in seeds:
            x, H, sigma2, pairs, score = self.config.match(points, self.reference, seed)
            if (best is None or score < best[4]) and self.config.accepts(
                points, self.reference, x, pairs, score
            ):
                best = (x, H, sigma2, pairs, score)
        return best

    def _take_reference(self, points: np.ndarray) -> None:
        """The scan of ``points`` becomes the reference scan."""
        self.reference = points
        self.T_ref_previous = Pose2(0.0, 0.0, 0.0)
        self._fresh = True  # the next scan's match is its increment
        self.references += 1

    def _fuse(self, z, C, odometry: Odometry):
        """The match fused with the odometry if they agree (chi-square gate), else alone. A
        robot whose wheels have not turned for two increments stands still if the match
        agrees with that at the standing floor; else the wheels stalled as it moved, and the
        odometry's usual floor holds."""
        floors = [self.config.odometry_floor_sd]
        if self._standing:
            floors.insert(0, self.config.standing_floor_sd)
        diff = z - odometry.delta
        diff[2] = wrap_angle(diff[2])
        for floor in floors:
            Q = odometry.cov + np.diag(np.square(floor))
            try:
                d2 = float(diff @ np.linalg.solve(C + Q, diff))
                Ci, Qi = np.linalg.inv(C), np.linalg.inv(Q)
            except np.linalg.LinAlgError:
                d2 = np.inf
            if d2 <= self._gate:
                break
        if not d2 <= self._gate:  # they disagree: the match, if it is sure in every direction
            sd_xy = math.sqrt(float(np.max(np.linalg.eigvalsh(C[:2, :2]))))
            if sd_xy <= self.config.max_sd[0] and math.sqrt(C[2, 2]) <= self.config.max_sd[1]:
                self.counts["match"] += 1
                return z, C
            self.counts["odometry"] += 1
            return odometry.delta.copy(), odometry.cov
        cov = np.linalg.inv(Ci + Qi)
        cov = 0.5 * (cov + cov.T)
        # the information-weighted mean, taken about the match so the angle stays unwrapped
        delta = z - cov @ (Qi @ diff)
        delta[2] = wrap_angle(delta[2])
        self.counts["fused"] += 1
        return delta, cov

    def report(self) -> dict:
        """What the front end did: how often each source was used, and its time per scan."""
        n = sum(self.counts.values())
        return {
            "engine": "pl-icp",
            **self.counts,
            "reference_scans": self.references,
            "rescued": self.rescued,
            "ms_per_scan": 1e3 * self.seconds / max(n, 1),
        }

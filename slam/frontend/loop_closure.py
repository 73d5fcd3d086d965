"""Loop closure: recognising a place seen before, and the pose constraint it gives.

The closer sees the scans that update the map (every scan, or the recipe's keyframes) and keeps its
own *keyframes* among them — the laser points of a scan every ``keyframe_distance`` of travel (or
``keyframe_angle`` of turn), with the step they were taken at and each point's normal. At every
``every``-th scan it sees it looks for keyframes that are old (at least ``min_travel`` of travel
ago, so not the scans the front end just matched) and near: within ``search_radius`` plus three
standard deviations of the current position. It matches the current scan against the nearest few
(and, while the position is less sure than the keyframes' spacing, a few more of those within
reach, the ones tried least recently, so that search after search the same wrong ones are not
all it tries) by point-to-line ICP (:func:`slam.frontend.scan_matching.pl_icp`) from the
estimated relative pose and from that pose turned by ±``seed_turn`` (drift is mostly heading),
and accepts a match only if it is good (enough pairs, a low score) and well constrained in every
direction (the matched covariance's largest standard deviation at most ``max_sd``: a corridor's
walls alone do not say where along it the robot is), and only if it agrees with the estimated
relative pose of the two steps within a chi-square gate that includes the estimate's own joint
uncertainty and an allowance for drift that grows with the travel between the two scans (a
corridor's next door looks like this one). An accepted match is a constraint between the
keyframe's pose and the current one, with the match's covariance; the estimator adds it under a
robust kernel, so that one false closure cannot wreck the map. A match that only the drift
allowance explains waits for a match of a later scan that implies the same correction of the map
(:meth:`LoopCloser._confirmed`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from features import LineslamError, Pose2, Scan
from sensors.odometry import relative_pose
from slam.core.motion_filter import MotionFilter
from slam.core.se2 import loop_discrepancy
from slam.frontend.scan_matching import ScanMatchConfig, conjugate, laser_points
from slam.frontend.submaps import Cloud, fuse, match_cloud, point_normals


class LoopClosureError(LineslamError):
    """A loop closer configured with impossible parameters."""


@dataclass(frozen=True)
class LoopClosureConfig:
    """Parameters of the loop closer (SI units, radians); ``enabled`` says whether the recipe
    has one (:func:`slam.line_slam.build_line_slam`). Its keyframes (the places a revisit is
    matched against) follow their own rule, ``keyframe_distance`` and ``keyframe_angle``, with
    the recipe's :class:`~slam.core.motion_filter.MotionFilter`."""

    enabled: bool = False
    keyframe_distance: float = 0.5
    keyframe_angle: float = math.radians(20.0)
    every: int = 5
    min_travel: float = 8.0
    search_radius: float = 3.0
    candidates: int = 3
    #: ... and, while the position's sd exceeds ``keyframe_distance`` (so that the nearest
    #: keyframes by the estimate need not be the nearest ones), this many more of those within
    #: reach, the ones tried least recently: else the same few fail search after search while
    #: the place seen again lies among the others
    explore: int = 2
    seed_turn: float = math.radians(8.0)
    #: the submap a revisit is matched against: the candidate keyframe and this many of its
    #: neighbours on each side (those old enough to be candidates themselves), fused in the
    #: candidate's frame (:mod:`slam.frontend.submaps`); 0: the candidate keyframe alone. Two
    #: (five keyframes, about 2.5 m of travel) improved all three raw logs; four did less well
    #: on Intel
    submap_neighbours: int = 2
    #: the gate's allowance for drift the estimate's covariance does not hold, per metre of
    #: travel between the two scans (position sd as a fraction of it, heading sd in rad/m):
    #: line updates of a building's walls share their systematic error, so the estimate's
    #: relative covariance over a long loop is optimistic (on the raw logs its difference from
    #: true revisits was 0.3-1.3 m where it claimed 3-10 cm)
    drift: tuple[float, float] = (0.02, math.radians(0.1))
    #: ... and a match that needs it is accepted once a match of a later scan, within the next
    #: ``confirm_searches`` searches, agrees with it around their loop (:meth:`LoopCloser.
    #: _consistent`)
    confirm_searches: int = 3
    #: how a closing match is made and judged: a wider pairing distance and more pairs than
    #: the front end's; ``max_sd`` (position) refuses a match not constrained in every
    #: direction; ``gate_probability`` is the gate against the estimated relative pose; and the
    #: covariance floor is three times the LMS front end's (whatever the range quantum),
    #: because between scans taken from different viewpoints the scanner's systematic range
    #: errors (incidence, range) do not cancel as between consecutive scans; a closing match
    #: is judged by its score over every point of the scan (:meth:`ScanMatchConfig.good`), seen
    #: by the submap or not, so that a closure needs overlap
    match: ScanMatchConfig = field(
        default_factory=lambda: ScanMatchConfig(
            max_distance=0.6,
            min_pairs=80,
            max_score=0.004,
            max_sd=(0.05, math.pi),
            floor_sd=(0.03, 0.03, math.radians(0.5)),
            gate_probability=0.999,
        )
    )

    def __post_init__(self) -> None:
        if self.keyframe_distance <= 0 or self.search_radius <= 0 or self.every < 1:
            raise LoopClosureError("loop closure needs positive distances and every >= 1")
        if self.candidates < 1 or self.explore < 0:
            raise LoopClosureError("loop closure needs candidates >= 1 and explore >= 0")
        if self.submap_neighbours < 0 or self.confirm_searches < 0 or min(self.drift) < 0:
            raise LoopClosureError(
                "loop closure needs submap_neighbours >= 0, confirm_searches >= 0 and a drift "
                "allowance >= 0"
            )


@dataclass(frozen=True)
class LoopConstraint:
    """The pose of step ``k_to`` seen from step ``k_from`` (robot frame), with covariance."""

    k_from: int
    k_to: int
    delta: np.ndarray
    cov: np.ndarray
    score: float
    #: the width of the robust kernel on the whitened error (:func:`slam.backends.
    #: graph_factors.loop_factor`): the whitened distance of the match from the estimate when
    #: it was accepted, at least 1 (:meth:`LoopCloser._kernel`)
    kernel: float = 1.0


class LoopCloser:
    """Keyframes and the search for revisits (see the module docstring). ``attempts`` counts
    the matches tried, ``accepted`` the constraints found (kept in ``constraints``)."""

    def __init__(self, T_robot_laser: Pose2, config: LoopClosureConfig | None = None):
        self.config = LoopClosureConfig() if config is None else config
        self.match = self.config.match
        self.T_robot_laser = T_robot_laser
        self.T_laser_robot = T_robot_laser.inverse()
        # (step, travel, points, normals), the points in the keyframe's laser frame
        self.keyframes: list[tuple[int, float, np.ndarray, np.ndarray]] = []
        self.travel = 0.0
        self._last_pose: np.ndarray | None = None
        self._places = MotionFilter(self.config.keyframe_distance, self.config.keyframe_angle)
        self.attempts = 0
        self.calls = 0
        self.searches = 0
        #: matches that need the drift allowance, held for confirmation: (search, the travel
        #: then, constraint)
        self._held: list[tuple[int, float, LoopConstraint]] = []
        #: the travel at each keyframe's step
        self._travel_at: dict[int, float] = {}
        #: the search at which each keyframe (by index) was last matched against
        self._tried: dict[int, int] = {}
        self.accepted = 0
        self.constraints: list[LoopConstraint] = []  # every constraint found
        from scipy.stats import chi2

        self._gate = float(chi2.ppf(self.match.gate_probability, 3))

    def observe(self, k: int, scan: Scan, estimator) -> list[LoopConstraint]:
        """Keep ``scan`` (step ``k``) as a keyframe if due, and return the loop constraints
        found for it. ``estimator`` gives the current pose, its covariance and the estimated
        pose of any earlier step (``pose_at(k)``)."""
        cfg = self.config
        pose = estimator.pose
        if self._last_pose is not None:
            self.travel += float(np.hypot(*(pose[:2] - self._last_pose[:2])))
        self._last_pose = pose
        points = laser_points(scan, self.match.min_range)
        found: list[LoopConstraint] = []
        if self.calls % cfg.every == 0 and len(points) >= self.match.min_pairs:
            found = self._search(k, pose, estimator, points)
        self.calls += 1
        if self._places.due(pose):
            normals = point_normals(points, self.match.max_gap)
            self.keyframes.append((k, self.travel, points, normals))
            self._travel_at[k] = self.travel
            self._places.accept(pose)
        return found

    def _search(self, k, pose, estimator, points) -> list[LoopConstraint]:
        cfg = self.config
        sd = math.sqrt(max(float(np.max(np.linalg.eigvalsh(estimator.pose_cov[:2, :2]))), 0.0))
        radius = cfg.search_radius + 3.0 * sd
        near = []
        old = 0  # keyframes are in order of travel: from here on they are recent
        for index, (step, travel, _, _) in enumerate(self.keyframes):
            if self.travel - travel < cfg.min_travel:
                break
            old = index + 1
            key_pose = estimator.pose_at(step)
            distance = float(np.hypot(*(key_pose[:2] - pose[:2])))
            if distance <= radius:
                near.append((distance, index, key_pose, self.travel - travel))
        near.sort(key=lambda item: item[0])
        explore = cfg.explore if sd > cfg.keyframe_distance else 0
        rest = (  # beyond the nearest, the least recently tried first
            sorted(near[cfg.candidates :], key=lambda item: self._tried.get(item[1], -1))
            if explore
            else []
        )
        found = []
        for _, index, key_pose, travel in near[: cfg.candidates] + rest[:explore]:
            self._tried[index] = self.searches
            step = self.keyframes[index][0]
            ref = self._reference(index, old, key_pose, estimator)
            c = self._verify(step, k, key_pose, pose, ref, points)
            if c is None:
                continue
            if self._distance(c, estimator, 0.0) <= self._gate:
                found.append(c)  # explained by the estimate's own uncertainty
            elif self._distance(c, estimator, travel) <= self._gate:
                found.extend(self._confirmed(c, estimator))  # needs the drift allowance
        self.searches += 1
        found = [self._kernel(c, estimator) for c in found]
        self.accepted += len(found)
        self.constraints.extend(found)
        return found

    def _confirmed(self, c: LoopConstraint, estimator) -> list[LoopConstraint]:
        """A match that only the drift allowance explains is held until a match of a later
        scan (within ``confirm_searches`` searches) agrees with it around their loop
        (:meth:`_consistent`). Returns the pair when confirmed (each once), else nothing.
        Aliasing (the next door) rarely repeats consistently from another viewpoint; true
        drift does."""
        out = []
        keep = []
        for searched, travel, used in self._held:
            if self.searches - searched > self.config.confirm_searches:
                continue
            keep.append((searched, travel, used))
            if searched == self.searches:
                continue  # another keyframe matched by the same scan: not independent
            if self._consistent(used, c, estimator, self.travel - travel):
                out.extend(x for x in (used, c) if x not in out)
        self._held = [h for h in keep if h[2] not in out]
        if not out:
            self._held.append((self.searches, self.travel, c))
        return out

    def _consistent(self, a: LoopConstraint, b: LoopConstraint, estimator, travel: float):
        """Whether two matches of a revisit, ``a`` (a₁ seen from the keyframe a₀) and the later
        ``b`` (b₁ from b₀), agree around the loop a₁ → a₀ → b₀ → b₁ within the chi-square gate
        (:func:`slam.core.se2.loop_discrepancy`): the two old keyframes' relative pose and the
        two current scans' are the estimate's, with their joint-marginal covariance and the
        drift allowance for the travel between each pair (``travel`` between the current
        ones). Unlike the matches' own gate, this does not ask how far the map has drifted
        (both matches say it has, by the same amount if both are true), only that the drift
        between the two current scans, and between the two keyframes, is what the estimate
        allows."""
        if a.k_from == b.k_from:
            r, C_r = np.zeros(3), np.zeros((3, 3))
        else:
            r, C_r = estimator.relative_pose(a.k_from, b.k_from)
            old = abs(self._travel_at.get(b.k_from, 0.0) - self._travel_at.get(a.k_from, 0.0))
            C_r = C_r + self._allowance(old)
        g, C_g = estimator.relative_pose(a.k_to, b.k_to)
        e, S = loop_discrepancy(
            a.delta, a.cov, r, C_r, b.delta, b.cov, g, C_g + self._allowance(travel)
        )
        try:
            return float(e @ np.linalg.solve(S, e)) <= self._gate
        except np.linalg.LinAlgError:
            return False

    def _kernel(self, c: LoopConstraint, estimator) -> LoopConstraint:
        """``c`` with its kernel as wide as its whitened distance from the estimate now, the
        residual it was verified with (at least 1). A closure that the drift allowance let in
        is many of its own standard deviations from the estimate by design (the estimate
        drifted); under a kernel of 1 the graph would take it for an outlier and keep the
        loop open. The kernel still guards against what it is for: a closure that the rest
        of the map, corrected by the others, later finds further off than when it came."""
        e, _ = self._residual(c, estimator)
        try:
            distance = math.sqrt(max(float(e @ np.linalg.solve(c.cov, e)), 0.0))
        except np.linalg.LinAlgError:
            distance = 1.0
        return replace(c, kernel=max(1.0, distance))

    @staticmethod
    def _residual(c: LoopConstraint, estimator) -> tuple[np.ndarray, np.ndarray]:
        """The match minus the estimate of the same relative pose (the angle wrapped), and the
        estimate's (joint-marginal) covariance of it."""
        estimate, cov = estimator.relative_pose(c.k_from, c.k_to)
        e = c.delta - estimate
        e[2] = math.remainder(e[2], 2 * math.pi)
        return e, cov

    def _allowance(self, travel: float) -> np.ndarray:
        """The drift allowance's (3, 3) covariance for ``travel`` (m) of the robot."""
        sd_xy, sd_theta = self.config.drift[0] * travel, self.config.drift[1] * travel
        return np.diag([sd_xy**2, sd_xy**2, sd_theta**2])

    def _distance(self, c: LoopConstraint, estimator, travel: float) -> float:
        """The chi-square distance of the match from the estimate of the same relative pose,
        the estimate's own (joint-marginal) uncertainty and the drift allowance for the
        ``travel`` between them included (inf where the sum is singular)."""
        e, cov = self._residual(c, estimator)
        try:
            return float(e @ np.linalg.solve(cov + self._allowance(travel) + c.cov, e))
        except np.linalg.LinAlgError:
            return math.inf

    def _reference(self, index: int, old: int, key_pose, estimator):
        """What the keyframe ``index`` is matched as: its points alone, or with
        ``submap_neighbours`` the :class:`~slam.frontend.submaps.Cloud` of it and its
        neighbours among the first ``old`` keyframes, in its laser frame."""
        n = self.config.submap_neighbours
        if n == 0:
            return self.keyframes[index][2]
        parts = [
            (estimator.pose_at(step), points, normals)
            for step, _, points, normals in self.keyframes[
                max(0, index - n) : min(old, index + n + 1)
            ]
        ]
        return Cloud(*fuse(parts, self.T_laser_robot, key_pose))

    def _verify(self, k_from, k_to, pose_from, pose_to, ref, src) -> LoopConstraint | None:
        """Match the current scan ``src`` against the keyframe's points or submap ``ref``
        (a :class:`~slam.frontend.submaps.Cloud`); the constraint, or None if no seed gives a
        good, well-constrained match."""
        cfg, m = self.config, self.match
        guess_robot = relative_pose(Pose2(*pose_from), Pose2(*pose_to))
        guess, _ = conjugate(self.T_laser_robot, guess_robot)
        best = None
        for turn in (0.0, cfg.seed_turn, -cfg.seed_turn):
            self.attempts += 1
            seed = Pose2(0.0, 0.0, turn).compose(Pose2(*guess)).as_array()
            if isinstance(ref, Cloud):
                x, H, sigma2, pairs, score = match_cloud(
                    src, ref, seed, m.max_distance, m.trim, m.max_iterations, m.score_clip
                )
            else:
                x, H, sigma2, pairs, score = m.match(src, ref, seed)
            if m.good(pairs, score) and (best is None or score < best[4]):
                best = (x, H, sigma2, pairs, score)
        if best is None:
            return None
        x, H, sigma2, _, score = best
        C_laser = sigma2 * np.linalg.inv(H) + np.diag(np.square(m.floor_sd))
        if math.sqrt(float(np.max(np.linalg.eigvalsh(C_laser[:2, :2])))) > m.max_sd[0]:
            return None  # not constrained in every direction (a corridor)
        delta, J = conjugate(self.T_robot_laser, x)
        return LoopConstraint(k_from, k_to, delta, J @ C_laser @ J.T, float(score))

    def report(self) -> dict:
        return {
            "keyframes": len(self.keyframes),
            "attempts": self.attempts,
            "closures": self.accepted,
        }

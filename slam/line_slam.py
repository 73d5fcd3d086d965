"""The per-scan recipe of line SLAM: :class:`LineSlam` and the small factories that build it.

Every command (``run``, ``replay``, ``online``, ``demo``, ``compare``) maps through
:meth:`LineSlam.register_scan`::

    extract -> (match scans) -> predict -> associate -> correct (update, add landmarks)
    -> extents -> (close loops)

With a keyframe rule (the configuration's ``[keyframes]``) only a *keyframe* — a scan taken at least
that distance or turn after the last keyframe — goes on from predict to the map update; the
scans between are matched by the front end and predicted (each still has its pose), but their
lines do not update the map. Consecutive scans of one wall share their systematic error, so
updating with every scan of a slow robot counts the same error many times over as if it were
independent; and a graph of keyframes is a fraction of the size.

The estimator behind it is any :class:`~slam.core.estimator.Estimator` of
:mod:`slam.backends.registry`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from features import (
    BIAS_PARAMETERS,
    ExtractionConfig,
    LineFeature,
    NoisePolicy,
    Pose2,
    Scan,
    extract_lines,
)
from features.extraction import pls_profile
from sensors.odometry import Odometry
from slam.backends.registry import EstimatorOptions, build_estimator
from slam.config import ConfigError, ExtractionSection, FrontEndSection, SlamConfig
from slam.core.estimator import CorrelatedBias, Estimator, Observation, PoseGraph
from slam.core.extents import Extents, endpoints_to_world, project_on_lines
from slam.core.models import line_to_world
from slam.core.motion_filter import MotionFilter
from slam.core.walls import Walls, world_walls
from slam.frontend.association import NEW, SKIP, AssociationConfig, associate
from slam.frontend.loop_closure import LoopCloser
from slam.frontend.scan_matching import ScanMatcher

__all__ = ["LineSlam", "SlamConfig", "StepRecord", "build_line_slam"]


@dataclass(frozen=True)
class StepRecord:
    """What one scan did. ``lines`` are the extracted lines; per line, ``assignment`` is the
    association's verdict (a landmark index, :data:`~slam.frontend.association.NEW` or
    :data:`~slam.frontend.association.SKIP`), ``landmarks`` the landmark it updated or created (-1
    for none) and ``created`` whether it created it. ``pose`` (3,) and ``pose_cov`` (3, 3) after the
    correction; ``nis`` with ``nis_dof`` degrees of freedom (``nis_dof`` 0 without an update;
    ``nis`` nan for an estimator that has none); ``bias`` (B,) and ``bias_cov`` (B, B) the bias
    states."""

    lines: list[LineFeature]
    assignment: np.ndarray
    landmarks: np.ndarray
    created: np.ndarray
    pose: np.ndarray
    pose_cov: np.ndarray
    nis: float
    nis_dof: int
    bias: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bias_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    #: the scan updated the map (every scan without a keyframe rule)
    keyframe: bool = True

    @property
    def n_lines(self) -> int:
        return len(self.lines)

    @property
    def n_matched(self) -> int:
        return int(np.sum((self.landmarks >= 0) & ~self.created))

    @property
    def n_new(self) -> int:
        return int(np.sum(self.created))


class LineSlam:
    """Line SLAM, one scan at a time: an estimator, the extraction profile, the association
    and the map's extents (the interval of each landmark's wall seen so far). ``extract``
    (default :func:`features.extract_lines`) extracts a scan's lines with the profile; a
    :class:`features.extraction.SharedExtraction` shares the work among runs of the same
    scans under other policies."""

    def __init__(
        self,
        estimator: Estimator,
        extraction: ExtractionConfig,
        association: AssociationConfig,
        extents: Extents,
        front_end: ScanMatcher | None = None,
        loop_closer: LoopCloser | None = None,
        keyframes: tuple[float, float] | None = None,
        extract=None,
        config: SlamConfig | None = None,
    ):
        self.estimator, self.extraction, self.association = estimator, extraction, association
        self.extract = extract_lines if extract is None else extract
        self.extents = extents
        #: each landmark's observed segments, for the map's walls (:class:`Walls`)
        self.walls = Walls()
        #: each step's pose as it was reported
        self.poses: list[np.ndarray] = []
        self.front_end = front_end
        self.loop_closer = loop_closer
        self.keyframes = keyframes
        #: the keyframe rule on the estimated poses (None: every scan is a keyframe)
        self._motion = None if keyframes is None else MotionFilter(*keyframes)
        #: the resolved configuration the recipe was built from (None when built by hand)
        self.config = config
        self.steps = 0
        self.n_keyframes = 0
        self.T_robot_laser = estimator.T_robot_laser

    def _keyframe_due(self) -> bool:
        """Every scan is a keyframe without a rule; with one, the first scan and then each
        scan at least its distance or its turn from the last keyframe's (estimated) pose."""
        return self._motion is None or self._motion.due(self.estimator.pose)

    def register_scan(self, odometry: Odometry | None, scan: Scan) -> StepRecord:
        """Map one scan; ``odometry`` is the motion since the previous scan (None at the
        first)."""
        lines = self.extract(scan, self.extraction)  # extract
        if self.front_end is not None:  # the motion from the scans, fused with the odometry
            odometry = self.front_end.increment(odometry, scan)
        if odometry is not None:
            self.estimator.predict(odometry)  # predict
        if not self._keyframe_due():  # between keyframes: the prediction is the step
            self.steps += 1
            n = len(lines)
            unused, not_created = np.full(n, -1), np.zeros(n, dtype=bool)
            skip = np.full(n, SKIP)
            return self._record(lines, skip, unused, not_created, float("nan"), 0, keyframe=False)
        ends_world = endpoints_to_world(  # associate, against the predicted pose
            [ln.endpoints for ln in lines], self.estimator.pose, self.T_robot_laser
        )
        assoc = associate(self.estimator.view(), lines, ends_world, self.extents, self.association)
        used = np.flatnonzero((assoc.assignment >= 0) | (assoc.assignment == NEW))
        correction = self.estimator.correct(  # correct: update with matches, add new landmarks
            [_observation(lines[i], assoc, i) for i in used]
        )
        landmarks = np.full(len(lines), -1)
        created = np.zeros(len(lines), dtype=bool)
        landmarks[used], created[used] = correction.landmarks, correction.created
        lines_now = np.array(  # each used line's landmark: as created, or as updated
            [
                correction.initial_lines[m]
                if correction.created[m]
                else self.estimator.landmark(int(correction.landmarks[m]))
                for m in range(used.size)
            ]
        ).reshape(-1, 2)
        refs = self.estimator.landmark_refs()[correction.landmarks].reshape(-1, 2)
        m_used = np.arange(used.size)
        intervals = project_on_lines(ends_world[used], lines_now, refs)[m_used, m_used]
        for m in m_used:  # extents: a new wall starts, a known one grows
            if correction.created[m]:  # ids are given in line order: extents stay aligned
                self.extents.add(intervals[m])
            else:
                self.extents.extend(int(correction.landmarks[m]), intervals[m])
        for m, i in enumerate(used):  # walls: what each landmark's observations covered
            self.walls.observe(int(correction.landmarks[m]), self.steps, lines[i].endpoints)
        if self.loop_closer is not None:  # close loops: constraints to places seen before
            closures = self.loop_closer.observe(self.steps, scan, self.estimator)
            if closures:
                self.estimator.add_constraints(closures)
        self.steps += 1
        self.n_keyframes += 1
        if self._motion is not None:
            self._motion.accept(self.estimator.pose)
        return self._record(
            lines, assoc.assignment, landmarks, created, correction.nis, correction.dof
        )

    def poses_now(self, steps) -> np.ndarray:
        """(N, 3) the poses of ``steps`` as they stand: a pose graph's current estimate of
        each (after a loop closure, the corrected path), a filter's pose as it was reported."""
        steps = np.asarray(steps, dtype=int)
        if isinstance(self.estimator, PoseGraph):
            return np.array([self.estimator.pose_at(int(k)) for k in steps]).reshape(-1, 3)
        return np.array(self.poses).reshape(-1, 3)[steps]

    def map_snapshot(self, poses=None) -> dict:
        """The map as it stands, in the world, for a view (``viz`` draws it as it is): each
        wall (:func:`slam.core.walls.wall_segments`, carried with ``poses`` (K, 3), default
        the poses as they stand: a pose graph's current estimate of each step that saw a
        wall, a filter's pose of that step as it was reported), its landmark's world line and
        covariance, its interval along that line, and the loop closures found so far as (C,
        2, 2) segments between the positions they join. Keys: ``map_lines``, ``map_covs``,
        ``map_extents`` (one row per wall) and ``map_closures``."""
        e = self.estimator
        graph = isinstance(e, PoseGraph)
        if poses is None:
            poses = np.array(self.poses).reshape(-1, 3)
            if graph:
                for k in set(self.walls.step):
                    poses[k] = e.pose_at(k)
        m = world_walls(
            self.walls,
            e.landmarks(),
            e.landmark_refs(),
            e.landmark_covs(),
            poses,
            self.T_robot_laser,
        )
        closures = np.zeros((0, 2, 2))
        found = self.loop_closer.constraints if self.loop_closer is not None else []
        if graph and found:
            closures = np.array([[e.pose_at(c.k_from)[:2], e.pose_at(c.k_to)[:2]] for c in found])
        return {
            "map_lines": m["lines"][m["owner"]],
            "map_covs": m["covs"][m["owner"]],
            "map_extents": m["intervals"],
            "map_closures": closures,
        }

    def _record(self, lines, assignment, landmarks, created, nis, dof, keyframe=True):
        e = self.estimator
        pose, cov = e.pose, e.pose_cov
        self.poses.append(pose)
        return StepRecord(
            lines, assignment, landmarks, created, pose, cov, nis, dof, e.bias, e.bias_cov, keyframe
        )

    def lines_in_world(self, lines: list[LineFeature], pose) -> tuple[list, list]:
        """The lines (sensor frame) seen from robot ``pose`` as world lines with their
        covariances (for display)."""
        world, covs = [], []
        for ln in lines:
            line_w, _, G_z = line_to_world(pose, [ln.alpha, ln.d], self.T_robot_laser)
            world.append(line_w)
            covs.append(G_z @ ln.cov @ G_z.T)
        return world, covs


def _observation(line: LineFeature, assoc, i: int) -> Observation:
    j = int(assoc.assignment[i])
    return Observation(
        np.array([line.alpha, line.d]),
        line.cov,
        None if assoc.sensitivities is None else assoc.sensitivities[i],
        None if j == NEW else j,
        line.bias_root,
        line.geometry,
        0.5 * (line.endpoints[0] + line.endpoints[1]),  # the segment's middle: its reference point
    )


def bias_prior(extraction: ExtractionConfig):
    """The prior of the bias states (:data:`features.BIAS_PARAMETERS`) under the extraction's
    policy: zero mean and the configured bounds as standard deviations (the bound read as one
    sigma, as the inflated policy reads it); None unless the policy is ``bias-state``."""
    if extraction.policy is not NoisePolicy.BIAS_STATE:
        return None
    bounds = np.array([getattr(extraction.systematic, name) for name in BIAS_PARAMETERS])
    return np.zeros(bounds.size), np.diag(bounds**2)


def correlated_bias(extraction: ExtractionConfig) -> CorrelatedBias | None:
    """The landmarks' correlated bias model under the extraction's policy (its band width the
    extraction's scanner model's, :attr:`features.SystematicParams.band_width`); None unless
    the policy is ``correlated`` or ``correlated-consider``."""
    if not extraction.policy.correlated:
        return None
    return CorrelatedBias(
        extraction.systematic.band_width,
        extraction.policy is NoisePolicy.CORRELATED_CONSIDER,
        4 if extraction.systematic.tilt != 0.0 else 3,  # the sources of features.bias_roots
    )


def build_line_slam(
    config: SlamConfig,
    pose0,
    T_robot_laser: Pose2,
    extraction: ExtractionConfig | None = None,
    extract=None,
    scanner: str = "pls",
    real_scanner: bool = False,
) -> LineSlam:
    """The recipe for ``config`` starting at ``pose0``. ``extraction`` is the scanner's
    profile (default: the PLS profile with the config's noise policy, a ``real_scanner``'s
    with lines at any incidence, :func:`features.extraction.pls_profile`; ``scanner`` names
    it), which the config's ``[extraction]`` overrides; ``extract`` see :class:`LineSlam`. The
    recipe's :attr:`LineSlam.config` is ``config`` resolved: the extraction and the scan
    matcher as used, every value explicit."""
    if extraction is None:
        if config.extraction.scanner not in ("auto", "pls"):
            raise ConfigError(
                f"the {config.extraction.scanner} profile needs a log that names its range step: "
                "a simulated or live scanner maps with the pls profile"
            )
        extraction = pls_profile(config.noise, real=real_scanner)
    extraction = config.extraction.apply(extraction)
    extents = Extents()
    estimator = build_estimator(
        config.backend,
        pose0,
        T_robot_laser,
        bias_prior(extraction),
        EstimatorOptions(config.ekf, config.graph),
        extents,
        correlated_bias(extraction),
    )
    front_end, front = None, config.front_end
    if front.engine == "icp":
        matching = front.matcher(extraction.systematic.q_r)
        front_end = ScanMatcher(T_robot_laser, matching)
        front = FrontEndSection(front.engine, _plain_dict(matching))
    closer = LoopCloser(T_robot_laser, config.loop_closure) if config.loop_closure.enabled else None
    resolved = replace(
        config, extraction=ExtractionSection.of(extraction, scanner), front_end=front
    )
    return LineSlam(
        estimator,
        extraction,
        config.association,
        extents,
        front_end,
        closer,
        config.keyframes.rule,
        extract,
        resolved,
    )


def _plain_dict(section) -> dict:
    """A frozen section's fields as a dict (tuples kept)."""
    return {f.name: getattr(section, f.name) for f in fields(section)}

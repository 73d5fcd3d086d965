"""The SLAM run loop: a source of steps, a back end, and the recorder.

A step is ``StepInput`` (odometry since the last step, a scan, and — in simulation — the truth).
The loop per step reads like a recipe::

    predict(odometry) -> extract lines -> associate -> update -> add landmarks -> record

Sources (simulation now; logs and a live scanner later) and back ends (the EKF now; gtsam later)
stay behind these small interfaces.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from features import (
    BIAS_PARAMETERS,
    ExtractionConfig,
    LineFeature,
    LineslamError,
    NoisePolicy,
    Pose2,
    Scan,
    extract_lines,
)
from scenarios.library import Scenario
from sensors.odometry import Odometry, simulate_odometry
from sensors.simulated_pls import SimulatedPLS
from slam.association import (
    NEW,
    SKIP,
    AssociationConfig,
    Extents,
    associate,
    endpoints_to_world,
    project_on_lines,
)
from slam.ekf import LineEKF


@dataclass(frozen=True)
class StepInput:
    """One step of data. ``odometry`` is None at the first step; ``truth_pose`` (the robot's
    true pose) and ``wall_ids`` (the wall each beam hit, -1 for none) exist only in simulation."""

    stamp: float
    odometry: Odometry | None
    scan: Scan
    truth_pose: np.ndarray | None = None
    wall_ids: np.ndarray | None = None


class SimulatedSource:
    """Steps of a scenario: true poses, noisy odometry and simulated PLS scans (seeded)."""

    def __init__(self, scenario: Scenario, seed: int, steps: int | None = None, scanner=None):
        self.scenario = scenario
        self.rng = np.random.default_rng(seed)
        stamps, poses = scenario.timeline()
        if steps is not None:
            stamps, poses = stamps[:steps], poses[:steps]
        self.stamps, self.poses = stamps, poses
        self.odometry = simulate_odometry(poses, stamps, scenario.odometry, self.rng)
        self.pls = SimulatedPLS(scenario.scanner if scanner is None else scanner)
        self.T_robot_laser = scenario.T_robot_laser
        #: the simulated scanner's values of the bias-state parameters: w, and the global slope
        #: of its range error — k for a single-band scanner; 0 for a banded one, whose slope k
        #: resets at every band edge (a sawtooth without a global slope)
        errors = self.pls.errors
        self.bias_truth = {
            "k": errors.k if np.isinf(errors.band_width) else 0.0,
            "w": errors.w,
        }
        lines = scenario.world.lines_world()
        self.wall_line_ids = true_line_ids(lines)
        #: (K, 2) the true (alpha, d) of each true-line id (landmark labels are these ids)
        self.true_lines = np.array(
            [
                lines[np.flatnonzero(self.wall_line_ids == k)[0]]
                for k in range(self.wall_line_ids.max() + 1)
            ]
        )

    def __len__(self) -> int:
        return len(self.poses)

    def __iter__(self) -> Iterator[StepInput]:
        walls = self.scenario.world.walls
        for k, pose in enumerate(self.poses):
            T_world_laser = pose.compose(self.T_robot_laser)
            sim = self.pls.measure(
                walls,
                T_world_laser,
                self.rng,
                float(self.stamps[k]),
                self.scenario.world.reflectivity,
            )
            yield StepInput(
                float(self.stamps[k]),
                self.odometry[k - 1] if k else None,
                sim.scan,
                pose.as_array(),
                sim.wall_ids,
            )


def true_line_ids(lines_world: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Label walls that lie on the same infinite line with the same id."""
    ids = np.full(lines_world.shape[0], -1)
    reps: list[np.ndarray] = []
    for w, line in enumerate(lines_world):
        for k, rep in enumerate(reps):
            if abs(np.angle(np.exp(1j * (line[0] - rep[0])))) < tol and abs(line[1] - rep[1]) < tol:
                ids[w] = k
                break
        else:
            ids[w] = len(reps)
            reps.append(line)
    return ids


@dataclass
class StepRecord:
    pose: np.ndarray
    pose_cov: np.ndarray
    n_lines: int
    n_matched: int
    n_new: int
    nis: float
    nis_dof: int
    assignment: np.ndarray
    bias: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bias_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


#: the back ends: the EKF, the EKF with first-estimates Jacobians, gtsam iSAM2 and batch LM
BACKENDS = ("ekf", "ekf-fej", "isam2", "batch")


def bias_prior(extraction: ExtractionConfig):
    """The prior of the bias states (:data:`features.BIAS_PARAMETERS`) under the extraction's
    policy: zero mean and the configured bounds as standard deviations (the bound read as one
    sigma, as the inflated policy reads it); None unless the policy is ``bias-state``."""
    if extraction.policy is not NoisePolicy.BIAS_STATE:
        return None
    bounds = np.array([getattr(extraction.systematic, name) for name in BIAS_PARAMETERS])
    return np.zeros(bounds.size), np.diag(bounds**2)


def make_backend(
    name: str,
    pose0,
    T_robot_laser: Pose2,
    extraction: ExtractionConfig,
    association: AssociationConfig | None = None,
    update_mode: str = "stacked",
    robust: str = "none",
):
    """The back end ``name`` (one of :data:`BACKENDS`) starting at ``pose0``, with bias states
    when the extraction's policy is ``bias-state``."""
    association = AssociationConfig() if association is None else association
    prior = bias_prior(extraction)
    if name in ("ekf", "ekf-fej"):
        return EKFBackend(
            np.asarray(pose0, dtype=float),
            T_robot_laser,
            association,
            update_mode=update_mode,
            bias_prior=prior,
            fej=name == "ekf-fej",
        )
    if name in ("isam2", "batch"):
        from slam.graph import GraphBackend

        return GraphBackend(
            np.asarray(pose0, dtype=float),
            T_robot_laser,
            association,
            robust=robust,
            bias_prior=prior,
        )
    raise LineslamError(f"unknown back end {name!r}; choose one of {', '.join(BACKENDS)}")


def finish_backend(result, backend, name: str):
    """The reported result of a run: the graph back ends' own trajectory and marginals (see
    :func:`slam.graph.finish_run`), with the finishing time counted in the run time."""
    if name not in ("isam2", "batch"):
        return result
    from dataclasses import replace

    from slam.graph import finish_run

    start = time.perf_counter()
    result = finish_run(result, backend, name)
    return replace(result, runtime_s=result.runtime_s + time.perf_counter() - start)


@dataclass
class EKFBackend:
    """The EKF back end: block-sparse predict, gated association, stacked or sequential update,
    landmark creation, and the landmarks' extents."""

    pose0: np.ndarray
    T_robot_laser: Pose2
    association: AssociationConfig = field(default_factory=AssociationConfig)
    update_mode: str = "stacked"
    engine: str = "sparse"
    P0: np.ndarray = field(default_factory=lambda: np.diag([1e-6, 1e-6, 1e-8]))
    #: (mean, covariance) of the scanner-parameter states, or None for none
    bias_prior: tuple | None = None
    fej: bool = False

    def __post_init__(self) -> None:
        b0, B0 = (None, None) if self.bias_prior is None else self.bias_prior
        self.ekf = LineEKF(
            self.pose0,
            self.P0,
            self.T_robot_laser,
            engine=self.engine,
            bias0=b0,
            bias_cov0=B0,
            fej=self.fej,
        )
        self.extents = Extents()

    def step(self, odometry: Odometry | None, lines: list[LineFeature]) -> StepRecord:
        ekf = self.ekf
        if odometry is not None:
            ekf.predict(odometry.delta, odometry.cov)
        ends_world = endpoints_to_world(
            [ln.endpoints for ln in lines], ekf.x[:3], self.T_robot_laser
        )
        assoc = associate(ekf, lines, ends_world, self.extents, self.association)
        J_b = assoc.sensitivities
        used = [i for i, j in enumerate(assoc.assignment) if j >= 0]
        pairs = [
            (int(assoc.assignment[i]), np.array([lines[i].alpha, lines[i].d]), lines[i].cov)
            for i in used
        ]
        sens = None if J_b is None else J_b[used]
        nis, dof = 0.0, 0
        if pairs:
            if self.update_mode == "stacked":
                nis, dof = ekf.update(pairs, sens), 2 * len(pairs)
            else:
                for m, pair in enumerate(pairs):
                    nis += ekf.update([pair], None if sens is None else sens[m : m + 1])
                    dof += 2
        # extents grow with what was matched; new lines become landmarks
        for i, j in enumerate(assoc.assignment):
            if j >= 0:
                self.extents.extend(j, self._interval(j, ends_world[i]))
        n_new = 0
        for i, j in enumerate(assoc.assignment):
            if j == NEW:
                new = ekf.add_landmark(
                    [lines[i].alpha, lines[i].d],
                    lines[i].cov,
                    None if J_b is None else J_b[i],
                )
                self.extents.add(self._interval(new, ends_world[i]))
                assoc.assignment[i] = -(10 + new)  # remember which landmark it created
                n_new += 1
        return StepRecord(
            ekf.pose,
            ekf.pose_cov,
            len(lines),
            len(pairs),
            n_new,
            nis,
            dof,
            assoc.assignment,
            ekf.bias,
            ekf.bias_cov,
        )

    def _interval(self, j: int, ends_world: np.ndarray) -> np.ndarray:
        return project_on_lines(ends_world[None], self.ekf.landmark(j)[None])[0, 0]


def created_landmark(code: int) -> int | None:
    """Decode the landmark index a NEW line created (see EKFBackend.step)."""
    return -code - 10 if code <= -10 else None


@dataclass
class RunResult:
    stamps: np.ndarray
    estimate: np.ndarray
    estimate_cov: np.ndarray
    truth: np.ndarray | None
    odometry_poses: np.ndarray
    nis: np.ndarray
    nis_dof: np.ndarray
    landmarks: np.ndarray
    landmark_covs: np.ndarray
    extents: np.ndarray
    landmark_labels: np.ndarray
    association_correct: int
    association_total: int
    association_possible: int
    runtime_s: float
    lines_per_step: float
    nees_pose: np.ndarray | None = None  # set by back ends with their own NEES (gtsam)
    #: (K, B) and (K, B, B): the bias states' estimate and covariance after each step
    bias: np.ndarray | None = None
    bias_cov: np.ndarray | None = None
    #: the true values of the bias parameters (simulation), by name
    bias_truth: dict | None = None


def dead_reckoning(pose0: np.ndarray, odometry: list[Odometry]) -> np.ndarray:
    """Odometry integrated from the start pose."""
    from slam.models import motion

    poses = [np.asarray(pose0, dtype=float)]
    for o in odometry:
        poses.append(motion(poses[-1], o.delta)[0])
    return np.array(poses)


class NullObserver:
    """Watches nothing: the loop always calls an observer, so it never asks "is viz on"."""

    def on_step(self, k, step, lines, record, backend) -> None:
        pass

    def finish(self, backend) -> None:
        pass


class Observers:
    """Several observers watched as one."""

    def __init__(self, *observers):
        self.observers = observers

    def on_step(self, k, step, lines, record, backend) -> None:
        for o in self.observers:
            o.on_step(k, step, lines, record, backend)

    def finish(self, backend) -> None:
        for o in self.observers:
            o.finish(backend)


class ProgressObserver:
    """A tqdm progress bar over the steps of a run (silent with ``quiet``)."""

    def __init__(self, total: int, label: str, quiet: bool = False):
        import sys

        from tqdm import tqdm

        self.bar = tqdm(
            total=total, desc=label, unit="step", disable=quiet, file=sys.stderr, leave=False
        )

    def on_step(self, k, step, lines, record, backend) -> None:
        self.bar.update(1)

    def finish(self, backend) -> None:
        self.bar.close()


class TraceObserver:
    """Keeps, per step, the finished values a visualisation needs — the scan points and the
    extracted segments carried into the world with the *estimated* pose, their association
    class, the observations as world lines with covariances — and every ``map_every`` steps
    (and at the end) a snapshot of the landmarks, their marginal covariances and extents."""

    def __init__(self, map_every: int = 10):
        self.map_every = map_every
        self.seconds = 0.0
        self.data = {
            k: []
            for k in (
                "step",
                "scan_points",
                "line_segments",
                "line_classes",
                "obs_world",
                "obs_covs",
                "map_step",
                "map_lines",
                "map_covs",
                "map_extents",
            )
        }

    def on_step(self, k, step, lines, record, backend) -> None:
        from slam.models import line_to_world

        start = time.perf_counter()
        ekf = backend.ekf
        T_world_laser = Pose2(*ekf.x[:3]).compose(backend.T_robot_laser)
        points = step.scan.points()
        points = points[np.all(np.isfinite(points), axis=1)]
        d = self.data
        d["step"].append(k)
        d["scan_points"].append(T_world_laser.transform_points(points))
        d["line_segments"].append([T_world_laser.transform_points(ln.endpoints) for ln in lines])
        d["line_classes"].append(
            np.array([0 if c >= 0 else (1 if c <= -10 else 2) for c in record.assignment], int)
        )
        obs, covs = [], []
        for ln in lines:
            line_w, _, G_z = line_to_world(ekf.x[:3], [ln.alpha, ln.d], backend.T_robot_laser)
            obs.append(line_w)
            covs.append(G_z @ ln.cov @ G_z.T)
        d["obs_world"].append(obs)
        d["obs_covs"].append(covs)
        if k % self.map_every == 0:
            self._snapshot(k, backend)
        self.seconds += time.perf_counter() - start

    def _snapshot(self, k, backend) -> None:
        ekf = backend.ekf
        lo, hi = backend.extents.arrays()
        self.data["map_step"].append(k)
        self.data["map_lines"].append(ekf.landmarks())
        self.data["map_covs"].append([ekf.landmark_cov(j) for j in range(ekf.n_landmarks)])
        self.data["map_extents"].append(np.column_stack((lo, hi)) if len(lo) else np.zeros((0, 2)))

    def finish(self, backend) -> None:
        last = self.data["step"][-1] if self.data["step"] else 0
        if not self.data["map_step"] or self.data["map_step"][-1] != last:
            self._snapshot(last, backend)

    def trace(self, result: RunResult) -> dict:
        """Everything :meth:`viz.rerun_log.Recording.log_run` logs, as plain values."""
        from slam.metrics import per_step_metrics

        out = dict(self.data)
        out.update(per_step_metrics(result))
        out["pose"], out["pose_cov"] = result.estimate, result.estimate_cov
        out["trajectory_estimate"] = result.estimate
        out["trajectory_truth"] = result.truth
        out["trajectory_odometry"] = result.odometry_poses
        if result.bias is not None:  # per parameter: estimate and sd after each step
            out["bias"] = {
                name: {
                    "estimate": result.bias[:, i],
                    "std": np.sqrt(result.bias_cov[:, i, i]),
                    "truth": (result.bias_truth or {}).get(name),
                }
                for i, name in enumerate(BIAS_PARAMETERS[: result.bias.shape[1]])
            }
        return out


def run_slam(source, backend: EKFBackend, extraction: ExtractionConfig, observer=None) -> RunResult:
    """Run the loop over every step of ``source`` (a :class:`SimulatedSource`, a
    :class:`slam.replay.LogSource`, ...); scores association against the truth where the source
    knows each beam's wall.
    ``observer`` (e.g. a :class:`TraceObserver`) sees every step's finished values."""
    observer = NullObserver() if observer is None else observer
    stamps, est, cov, nis, dof, truth, bias, bias_cov = [], [], [], [], [], [], [], []
    labels: dict[int, int] = {}
    correct = total = possible = 0
    n_lines = 0
    start = time.perf_counter()
    for k, step in enumerate(source):
        lines = extract_lines(step.scan, extraction)  # extract
        record = backend.step(step.odometry, lines)  # predict, associate, update, add
        observer.on_step(k, step, lines, record, backend)  # show
        stamps.append(step.stamp)  # record
        est.append(record.pose)
        cov.append(record.pose_cov)
        nis.append(record.nis)
        dof.append(record.nis_dof)
        bias.append(record.bias)
        bias_cov.append(record.bias_cov)
        n_lines += len(lines)
        if step.truth_pose is not None:
            truth.append(step.truth_pose)
        if step.wall_ids is not None:  # simulation: the true wall of every beam is known
            c, t, p = score_association(
                lines,
                record.assignment,
                step.wall_ids,
                source.wall_line_ids,
                labels,
                backend.association.min_match_length,
            )
            correct, total, possible = correct + c, total + t, possible + p
    observer.finish(backend)
    runtime = time.perf_counter() - start
    ekf = backend.ekf
    L = ekf.n_landmarks
    lo, hi = backend.extents.arrays()
    return RunResult(
        stamps=np.array(stamps),
        estimate=np.array(est),
        estimate_cov=np.array(cov),
        truth=np.array(truth) if truth else None,
        odometry_poses=dead_reckoning(est[0], source.odometry),
        nis=np.array(nis),
        nis_dof=np.array(dof),
        landmarks=ekf.landmarks(),
        landmark_covs=np.array([ekf.landmark_cov(j) for j in range(L)]).reshape(L, 2, 2),
        extents=np.column_stack((lo, hi)) if L else np.zeros((0, 2)),
        landmark_labels=np.array([labels.get(j, -1) for j in range(L)]),
        association_correct=correct,
        association_total=total,
        association_possible=possible,
        runtime_s=runtime,
        lines_per_step=n_lines / max(1, len(stamps)),
        bias=np.array(bias) if bias and bias[0].size else None,
        bias_cov=np.array(bias_cov) if bias and bias[0].size else None,
        bias_truth=getattr(source, "bias_truth", None),
    )


def score_association(
    lines, assignment, wall_ids, wall_line_ids, labels: dict, min_length: float = 0.0
) -> tuple[int, int, int]:
    """(correct, made, possible) for one step; ``labels`` maps landmark -> true line id and is
    filled when a landmark is created. A pairing is correct when the line and the landmark lie on
    the same true infinite line; it was possible when the line is long enough to be used
    (``min_length``) and some landmark already had its label. Precision = correct / made,
    recall = correct / possible."""
    correct = made = possible = 0
    known = set(labels.values())
    for line, code in zip(lines, assignment, strict=True):
        hits = wall_ids[line.indices]
        hits = hits[hits >= 0]
        if hits.size == 0:
            continue
        values, counts = np.unique(hits, return_counts=True)
        true_line = int(wall_line_ids[values[np.argmax(counts)]])
        created = created_landmark(int(code))
        if created is not None:
            labels[created] = true_line
        if true_line in known and line.length >= min_length:
            possible += 1
        if code >= 0:
            made += 1
            correct += labels.get(int(code), -2) == true_line
    return correct, made, possible


def default_extraction(policy: str | NoisePolicy) -> ExtractionConfig:
    return ExtractionConfig(policy=NoisePolicy.parse(policy))


__all__ = [
    "BACKENDS",
    "EKFBackend",
    "bias_prior",
    "finish_backend",
    "make_backend",
    "NullObserver",
    "Observers",
    "ProgressObserver",
    "TraceObserver",
    "summarize",
    "write_run_outputs",
    "RunResult",
    "SKIP",
    "SimulatedSource",
    "StepInput",
    "default_extraction",
    "run_slam",
]


def summarize(result: RunResult, meta: dict, true_lines: np.ndarray | None = None) -> dict:
    """The numbers of ``summary.json`` (issue 4's keys), from a finished run; ``true_lines``
    (K, 2) are the true lines that landmark labels index."""
    from slam.metrics import ate_rmse, chi2_band, nees, pose_errors

    out = dict(meta)
    steps = len(result.stamps)
    out.update(
        steps=steps,
        landmarks=int(result.landmarks.shape[0]),
        runtime_s=result.runtime_s,
        steps_per_s=steps / result.runtime_s if result.runtime_s > 0 else float("inf"),
        lines_per_step=result.lines_per_step,
    )
    if result.bias is not None:
        out["bias"] = bias_summary(result)
    used = result.nis_dof > 0
    out["nis_per_dof_mean"] = (
        float(np.mean(result.nis[used] / result.nis_dof[used])) if used.any() else None
    )
    if result.truth is not None:
        e = pose_errors(result.estimate, result.truth)
        if result.nees_pose is not None:  # the back end's own (body-frame) NEES
            n = np.asarray(result.nees_pose)[1:]
        else:
            n = nees(e[1:], result.estimate_cov[1:])  # step 0 is the known start
        low, high = chi2_band(3)
        out.update(
            association_precision=(
                result.association_correct / result.association_total
                if result.association_total
                else None
            ),
            association_recall=(
                result.association_correct / result.association_possible
                if result.association_possible
                else None
            ),
            associations=result.association_total,
            ate_rmse_m=ate_rmse(result.estimate, result.truth),
            odometry_ate_rmse_m=ate_rmse(result.odometry_poses, result.truth),
            final_position_error_m=float(np.hypot(*e[-1, :2])),
            final_heading_error_deg=float(np.degrees(e[-1, 2])),
            nees_pose_mean=float(np.mean(n)),
            nees_pose_in_band_fraction=float(np.mean((n >= low) & (n <= high))),
            nees_band=[low, high],
        )
        out.update(map_errors(result, true_lines))
    return out


def bias_summary(result: RunResult) -> dict:
    """The bias states at the end of a run: estimate and standard deviation per parameter, and
    in simulation the true value and its distance in sigmas."""
    est, cov = result.bias[-1], result.bias_cov[-1]
    out = {}
    for i, name in enumerate(BIAS_PARAMETERS[: est.size]):
        sd = float(np.sqrt(cov[i, i]))
        entry = {
            "estimate": float(est[i]),
            "std": sd,
            "prior_std": float(np.sqrt(result.bias_cov[0][i, i])),
        }
        if result.bias_truth is not None and name in result.bias_truth:
            truth = float(result.bias_truth[name])
            entry["truth"] = truth
            entry["error_sigmas"] = (float(est[i]) - truth) / sd if sd > 0 else None
        out[name] = entry
    return out


def map_errors(result: RunResult, world_lines) -> dict:
    """RMS errors of the landmarks against the true line each was created from."""
    if world_lines is None or result.landmarks.shape[0] == 0:
        return {"map_alpha_rmse_deg": None, "map_d_rmse_m": None, "nees_landmark_mean": None}
    labelled = result.landmark_labels >= 0
    est = result.landmarks[labelled]
    true = np.asarray(world_lines)[result.landmark_labels[labelled]]
    signed = np.column_stack(
        (np.angle(np.exp(1j * (est[:, 0] - true[:, 0]))), est[:, 1] - true[:, 1])
    )
    covs = result.landmark_covs[labelled]
    landmark_nees = np.einsum("ni,ni->n", signed, np.linalg.solve(covs, signed[..., None])[..., 0])
    da, dd = np.abs(signed[:, 0]), np.abs(signed[:, 1])
    # RMS errors are dominated by the odd phantom line (a segment across recess corners seen at
    # grazing incidence): the medians and the count of such outliers are reported beside them
    return {
        "map_alpha_rmse_deg": float(np.degrees(np.sqrt(np.mean(da**2)))),
        "map_d_rmse_m": float(np.sqrt(np.mean(dd**2))),
        "map_alpha_median_deg": float(np.degrees(np.median(da))),
        "map_d_median_m": float(np.median(dd)),
        "map_outliers": int(np.sum((dd > 0.5) | (da > np.radians(5.0)))),
        # landmark NEES against the true line each landmark was created from (2 dof)
        "nees_landmark_mean": float(np.mean(landmark_nees)),
        "nees_landmark_median": float(np.median(landmark_nees)),
    }


def write_run_outputs(result: RunResult, summary: dict, out) -> list[str]:
    """summary.json, trajectory.tum, truth.tum, odometry.tum and map.json under ``out``."""
    import json
    from pathlib import Path

    from slam.metrics import write_tum

    out = Path(out)
    files = ["summary.json", "trajectory.tum", "odometry.tum", "map.json"]
    write_tum(out / "trajectory.tum", result.stamps, result.estimate)
    write_tum(out / "odometry.tum", result.stamps, result.odometry_poses)
    if result.truth is not None:
        write_tum(out / "truth.tum", result.stamps, result.truth)
        files.insert(2, "truth.tum")
    landmarks = [
        {
            "id": j,
            "alpha": float(result.landmarks[j, 0]),
            "d": float(result.landmarks[j, 1]),
            "cov": result.landmark_covs[j].tolist(),
            "extent": result.extents[j].tolist(),
        }
        for j in range(result.landmarks.shape[0])
    ]
    (out / "map.json").write_text(json.dumps({"frame": "world", "landmarks": landmarks}, indent=1))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return files

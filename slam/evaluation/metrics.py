"""Scoring a run: NEES, NIS, chi-square bands, ATE, association against the truth, map errors,
and the numbers of ``summary.json``.

There is one NEES (:func:`nees`); the back ends differ only in the error they hand it (the
EKF's world-frame error, the graph's body-frame error: see :attr:`RunResult.nees_pose`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from features import BIAS_PARAMETERS, wrap_angle
from slam.core.result import RunResult
from slam.core.statistics import chi2_band, nees


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 3) world-frame pose errors with the heading wrapped."""
    e = np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float)
    e[:, 2] = wrap_angle(e[:, 2])
    return e


def pose_nees(result: RunResult) -> np.ndarray:
    """(K - 1,) pose NEES of every step after the first (the known start): the back end's own
    (:attr:`RunResult.nees_pose`) where it has one, else the world-frame error against the
    world-frame covariance."""
    if result.nees_pose is not None:
        return np.asarray(result.nees_pose)[1:]
    e = pose_errors(result.estimate, result.truth)
    return nees(e[1:], result.estimate_cov[1:])


def ate_rmse(estimate: np.ndarray, truth: np.ndarray) -> float:
    """RMS position error without alignment (both start at the same pose)."""
    d = np.asarray(estimate)[:, :2] - np.asarray(truth)[:, :2]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def step_metrics(step, record) -> dict:
    """One step's pose NEES (world frame, against the truth where the step has it), NIS per
    dof with its 95 % band (nan without an update) and position error (nan without truth) —
    what a live view shows as the run goes (the reported result's may differ: a back end's own
    NEES, a smoother's final estimate)."""
    dof = np.array([record.nis_dof])
    low, high = nis_band(dof)
    out = {
        "nees_pose": float("nan"),
        "position_error_m": float("nan"),
        "nis_per_dof": record.nis / record.nis_dof if record.nis_dof > 0 else float("nan"),
        "nis_band_low": float(low[0]),
        "nis_band_high": float(high[0]),
    }
    if step.truth_pose is not None:
        e = pose_errors(record.pose[None], np.asarray(step.truth_pose)[None])
        out["position_error_m"] = float(np.hypot(e[0, 0], e[0, 1]))
        try:
            out["nees_pose"] = float(nees(e, record.pose_cov[None])[0])
        except np.linalg.LinAlgError:  # a singular covariance has no NEES
            pass
    return out


def nis_band(dof: np.ndarray, probability: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """The two-sided ``probability`` band of NIS / dof for each step's own number of dof (nan
    where a step had no update, dof 0)."""
    from scipy.stats import chi2

    dof = np.asarray(dof)
    used, safe = dof > 0, np.maximum(dof, 1)
    tail = 0.5 * (1.0 - probability)
    low = np.where(used, chi2.ppf(tail, safe) / safe, np.nan)
    high = np.where(used, chi2.ppf(1.0 - tail, safe) / safe, np.nan)
    return low, high


def per_step_metrics(result) -> dict:
    """Per-step pose NEES (nan at the known start), NIS per dof (nan without an update) and
    position error of a run, with the 95 % chi2(3) band."""
    n_steps = len(result.stamps)
    out = {"nees_band": list(chi2_band(3))}
    if result.truth is not None:
        e = pose_errors(result.estimate, result.truth)
        nees_all = np.full(n_steps, np.nan)
        nees_all[1:] = pose_nees(result)
        out["nees_pose"] = nees_all
        out["position_error_m"] = np.hypot(e[:, 0], e[:, 1])
    else:
        out["nees_pose"] = np.full(n_steps, np.nan)
        out["position_error_m"] = np.full(n_steps, np.nan)
    dof = np.asarray(result.nis_dof)
    with np.errstate(invalid="ignore", divide="ignore"):
        out["nis_per_dof"] = np.where(dof > 0, result.nis / np.maximum(dof, 1), np.nan)
    out["nis_band_low"], out["nis_band_high"] = nis_band(dof)
    return out


def score_association(
    record, wall_ids, wall_line_ids, labels: dict, min_length: float = 0.0
) -> tuple[int, int, int]:
    """(correct, made, possible) for one step (a :class:`slam.line_slam.StepRecord`);
    ``wall_ids`` (beams,) the wall each beam hit, ``wall_line_ids`` the true line of each wall;
    ``labels`` maps landmark -> true line id and is filled when a landmark is created. A
    pairing is correct when the line and the landmark lie on the same true infinite line; it
    was possible when the line is long enough to be used (``min_length``) and some landmark
    already had its label. Precision = correct / made,
    recall = correct / possible."""
    correct = made = possible = 0
    known = set(labels.values())
    for i, wall in enumerate(most_hit_walls(record.lines, wall_ids).tolist()):
        if wall < 0:
            continue
        line, true_line = record.lines[i], int(wall_line_ids[wall])
        if record.created[i]:
            labels[int(record.landmarks[i])] = true_line
        if true_line in known and line.length >= min_length:
            possible += 1
        if record.assignment[i] >= 0:
            made += 1
            correct += labels.get(int(record.assignment[i]), -2) == true_line
    return correct, made, possible


def most_hit_walls(lines, wall_ids) -> np.ndarray:
    """(m,) the wall most of each line's beams hit (``wall_ids`` (beams,): the wall each beam
    hit, -1 none); of equally many, the lowest wall id; -1 for a line none of whose beams hit
    a wall."""
    if not lines:
        return np.zeros(0, dtype=int)
    beams = np.concatenate([ln.indices for ln in lines])
    owner = np.repeat(np.arange(len(lines)), [ln.indices.size for ln in lines])
    hits = np.asarray(wall_ids)[beams]
    seen = hits >= 0
    n_walls = int(hits.max()) + 1 if seen.any() else 1
    m = len(lines)
    tally = np.bincount(owner[seen] * n_walls + hits[seen], minlength=m * n_walls)
    tally = tally.reshape(m, n_walls)
    best = np.argmax(tally, axis=1)  # the first of equal counts: the lowest wall id
    return np.where(tally.any(axis=1), best, -1)


class AssociationScore:
    """An observer of a run (:func:`slam.pipeline.run`) that scores the association against
    the truth of a source that knows each beam's wall (a simulation): every step that updated
    the map, by :func:`score_association`; :meth:`scored` puts the totals and the landmarks'
    true-line labels into the run's result. Without that truth it scores nothing."""

    def __init__(self, wall_line_ids, min_length: float = 0.0):
        self.wall_line_ids, self.min_length = wall_line_ids, min_length
        self.labels: dict[int, int] = {}
        self.correct = self.total = self.possible = 0

    def on_step(self, k, step, record, slam) -> None:
        if step.wall_ids is None or self.wall_line_ids is None or not record.keyframe:
            return
        c, t, p = score_association(
            record, step.wall_ids, self.wall_line_ids, self.labels, self.min_length
        )
        self.correct, self.total, self.possible = (
            self.correct + c,
            self.total + t,
            self.possible + p,
        )

    def finish(self, slam) -> None:
        pass

    def scored(self, result: RunResult) -> RunResult:
        """``result`` with the association's counts and each landmark's label (-1: none)."""
        L = len(result.landmarks)
        return replace(
            result,
            landmark_labels=np.array([self.labels.get(j, -1) for j in range(L)], dtype=int),
            association_correct=self.correct,
            association_total=self.total,
            association_possible=self.possible,
        )


def summarize(
    result: RunResult,
    meta: dict,
    true_lines: np.ndarray | None = None,
    true_walls: np.ndarray | None = None,
    returns: np.ndarray | None = None,
) -> dict:
    """The numbers of ``summary.json`` from a finished run, after the provenance ``meta``;
    ``true_lines`` (K, 2) are the true lines that landmark labels index. ``map`` says how good
    the drawn walls are (:mod:`slam.evaluation.map_quality`): against the laser ``returns`` (N,
    2) of the run, and against the world's ``true_walls`` (W, 2, 2) in simulation."""
    out = dict(meta)
    steps = len(result.stamps)
    if result.interrupted:  # a Ctrl-C ended the mapping after these steps
        out["interrupted"] = True
    out.update(
        steps=steps,
        landmarks=int(result.landmarks.shape[0]),
        runtime_s=result.runtime_s,
        steps_per_s=steps / result.runtime_s if result.runtime_s > 0 else float("inf"),
        lines_per_step=result.lines_per_step,
    )
    if result.bias is not None:
        out["bias"] = bias_summary(result)
    if result.front_end is not None:
        out["front_end"] = result.front_end
    if result.loop_closure is not None:
        out["loop_closure"] = result.loop_closure
    if result.graph is not None:
        out["graph"] = result.graph
    if result.walls is not None and (returns is not None or true_walls is not None):
        from slam.evaluation.map_quality import wall_support, walls_against_truth

        quality = {}
        if returns is not None:
            quality.update(wall_support(result.walls, returns))
        if true_walls is not None:
            truth = walls_against_truth(result.walls, true_walls)
            quality.update({f"truth_{k}": v for k, v in truth.items()})
        out["map"] = quality
    used = result.nis_dof > 0
    out["nis_per_dof_mean"] = (
        float(np.mean(result.nis[used] / result.nis_dof[used])) if used.any() else None
    )
    if result.truth is not None:
        e = pose_errors(result.estimate, result.truth)
        n = pose_nees(result)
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


#: a simulated run whose ATE exceeds this many times its odometry's (or 10 cm, if more) has
#: diverged: it ended worse than not mapping at all, by far
DIVERGED_ATE_FACTOR = 10.0


def divergence(summary: dict) -> str | None:
    """Why a simulated run's summary counts as diverged (its ATE more than
    :data:`DIVERGED_ATE_FACTOR` times the odometry's, or 10 cm), or None."""
    ate, odometry = summary.get("ate_rmse_m"), summary.get("odometry_ate_rmse_m")
    if ate is None or odometry is None:
        return None
    limit = DIVERGED_ATE_FACTOR * max(odometry, 0.1)
    if not ate <= limit:  # nan too
        return (
            f"diverged: ATE {ate:.3g} m, more than {DIVERGED_ATE_FACTOR:g}x the odometry's "
            f"{odometry:.3g} m"
        )
    return None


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
    signed = np.column_stack((wrap_angle(est[:, 0] - true[:, 0]), est[:, 1] - true[:, 1]))
    landmark_nees = nees(signed, result.landmark_covs[labelled])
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

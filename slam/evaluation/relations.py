"""The relations metric of Kümmerle et al., "On measuring the accuracy of SLAM algorithms"
(Autonomous Robots 27(4), 2009).

A relation ``(t1, t2, δ_ref)`` is the true relative pose of the robot from time t1 to t2. The
estimate's relative pose is ``δ_est = x(t1)⁻¹ · x(t2)`` and the error of the relation is
``ε = δ_ref⁻¹ · δ_est`` (eq. 2 of the paper: ``δ_est ⊖ δ_ref``); its translational error is
``|trans(ε)|`` and its rotational error ``|rot(ε)|``. Reported: mean ± std of the absolute and
squared translational (m, m²) and rotational (deg, deg²) errors and the largest translational
error, over the relations whose two stamps match an estimated pose within a tolerance.

**Consistency.** Where the estimator gives the covariance of its relative poses (the joint
marginal of the two poses, :meth:`slam.backends.graph.GraphEstimator.relative_poses`; for a filter,
the joint covariance of the two poses as it reported them, kept by :class:`FilterRelations`
from pose clones), each relation also
gets its relative-pose NEES ``eᵀ Σ⁻¹ e`` with ``e = δ_est − δ_ref`` ((x, y, θ) in the frame of
the pose at t1, θ wrapped) against χ²(3): reported are its mean (3 when consistent) and the
fraction of relations inside χ²(3)'s two-sided 95 % interval (95 % when consistent).

Relation files hold one relation per line, ``t1 t2 dx dy dz roll pitch yaw`` (metres, radians);
``#`` starts a comment.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from features import LineslamError, wrap_angle
from slam.core.se2 import relative_poses, relative_with_covariance
from slam.core.statistics import chi2_band

#: stamps closer than this (s) are the same instant (CARMEN prints microseconds)
DEFAULT_TOLERANCE = 0.01
#: the metric is refused when fewer than this fraction of the relations can be matched
MIN_MATCHED_FRACTION = 0.9


class RelationsError(LineslamError):
    """An unreadable relations file, or too few relations matched to score a trajectory."""


@dataclass(frozen=True)
class Relations:
    t1: np.ndarray
    t2: np.ndarray
    #: (N, 3) the true relative poses (dx, dy, dyaw) of the robot from t1 to t2
    delta: np.ndarray

    def __len__(self) -> int:
        return int(self.t1.size)


def read_relations(path: str | Path) -> Relations:
    """Parse a relations file; a malformed line is an error naming the line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise RelationsError(f"cannot read relations file {path}: {exc.strerror}") from None
    rows = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 8:
            raise RelationsError(
                f"{path}, line {line_no}: expected 8 fields (t1 t2 dx dy dz roll pitch yaw), "
                f"got {len(fields)}"
            )
        try:
            values = [float(v) for v in fields]
        except ValueError as exc:
            raise RelationsError(f"{path}, line {line_no}: {exc}") from None
        if not np.all(np.isfinite(values)):
            raise RelationsError(f"{path}, line {line_no}: values must be finite")
        rows.append(values)
    if not rows:
        raise RelationsError(f"{path} holds no relation")
    data = np.array(rows)
    return Relations(data[:, 0], data[:, 1], data[:, [2, 3, 7]])


def write_relations(path: str | Path, relations: Relations) -> None:
    """Write relations in the file format :func:`read_relations` reads (2-D: z, roll and
    pitch are 0), stamps to the microsecond."""
    with open(path, "w") as fh:
        for a, b, (dx, dy, dyaw) in zip(relations.t1, relations.t2, relations.delta, strict=True):
            fh.write(f"{a:.6f} {b:.6f} {dx:.6f} {dy:.6f} 0 0 0 {dyaw:.6f}\n")


def relations_from_trajectory(stamps, poses, pairs) -> Relations:
    """The relations a trajectory itself implies for index pairs ``pairs`` (tests, synthetic
    ground truth)."""
    stamps, poses = np.asarray(stamps, float), np.asarray(poses, float)
    i, j = np.asarray(pairs, int).T
    return Relations(stamps[i], stamps[j], relative_poses(poses[i], poses[j]))


def match_stamps(stamps: np.ndarray, query: np.ndarray, tolerance: float) -> np.ndarray:
    """Index of the estimated pose nearest in time to each query stamp, -1 beyond tolerance."""
    order = np.argsort(stamps, kind="stable")
    sorted_stamps = stamps[order]
    right = np.clip(np.searchsorted(sorted_stamps, query), 1, max(1, sorted_stamps.size - 1))
    left = right - 1
    if sorted_stamps.size == 1:
        right = left = np.zeros_like(right)
    nearest = np.where(
        np.abs(sorted_stamps[left] - query) <= np.abs(sorted_stamps[right] - query), left, right
    )
    ok = np.abs(sorted_stamps[nearest] - query) <= tolerance
    return np.where(ok, order[nearest], -1)


def matched_pairs(
    stamps, relations: Relations, tolerance: float, min_fraction: float = MIN_MATCHED_FRACTION
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The steps ``(i, j)`` whose stamps match each relation's ``(t1, t2)`` (-1 where none)
    and which relations matched both; raises :class:`RelationsError` for a negative tolerance
    or when fewer than ``min_fraction`` of the relations within the trajectory's time span
    match (so a replay can refuse them before it runs), or none lies within it. A relation
    with a stamp outside the span (a log cut short, or mapped for its first steps only) is
    not scored (:func:`outside_span` counts them)."""
    stamps = np.asarray(stamps, dtype=float)
    if not 0.0 <= tolerance < np.inf:  # an endless one matches a relation to any pose
        raise RelationsError(f"the stamp tolerance must be finite and >= 0 s, got {tolerance}")
    i = match_stamps(stamps, relations.t1, tolerance)
    j = match_stamps(stamps, relations.t2, tolerance)
    ok = (i >= 0) & (j >= 0)
    inside = len(relations) - outside_span(stamps, relations, tolerance)
    matched = int(ok.sum())
    span = (
        f"(trajectory {stamps.min():.3f} to {stamps.max():.3f} s, relations "
        f"{relations.t1.min():.3f} to {relations.t2.max():.3f} s)"
        if stamps.size and len(relations)
        else ""
    )
    if inside == 0:
        raise RelationsError(
            f"none of the {len(relations)} relations lies within the trajectory's time span "
            f"{span}: are they from this log, stamped with its ipc timestamps?"
        )
    if matched < min_fraction * inside:
        raise RelationsError(
            f"only {matched} of the {inside} relations within the trajectory's time span "
            f"({matched / inside:.0%}) have both stamps within {tolerance:g} s of an estimated "
            f"pose {span}; at least {min_fraction:.0%} are needed — is the trajectory from the "
            "log these relations belong to, stamped with its ipc timestamps?"
        )
    return i, j, ok


def outside_span(stamps, relations: Relations, tolerance: float) -> int:
    """How many relations have a stamp outside ``[min(stamps), max(stamps)]`` (± the
    tolerance): relations the trajectory cannot be scored on."""
    stamps = np.asarray(stamps, dtype=float)
    if stamps.size == 0:
        return len(relations)
    lo, hi = stamps.min() - tolerance, stamps.max() + tolerance
    t = np.concatenate((relations.t1, relations.t2)).reshape(2, -1)
    return int(np.sum(np.any((t < lo) | (t > hi), axis=0)))


def evaluate_relations(
    stamps,
    poses,
    relations: Relations,
    tolerance: float = DEFAULT_TOLERANCE,
    min_fraction: float = MIN_MATCHED_FRACTION,
    relative=None,
) -> dict:
    """The metric (module docstring) of the trajectory ``(stamps, poses)`` on ``relations``;
    raises :class:`RelationsError` when fewer than ``min_fraction`` of them match. With
    ``relative`` (the estimator's ``relative_poses``: (N, 2) step pairs -> relative poses and
    covariances) also the relative-pose NEES, as ``nees`` (a summary) and ``per_relation``
    (arrays, for files and figures)."""
    stamps, poses = np.asarray(stamps, float), np.asarray(poses, float)
    if stamps.ndim != 1 or poses.shape != (stamps.size, 3) or stamps.size == 0:
        raise RelationsError(
            f"a trajectory needs N stamps and (N, 3) poses, got {stamps.shape} and {poses.shape}"
        )
    i, j, ok = matched_pairs(stamps, relations, tolerance, min_fraction)
    total, matched = len(relations), int(ok.sum())
    est = relative_poses(poses[i[ok]], poses[j[ok]])
    err = relative_poses(relations.delta[ok], est)
    trans = np.hypot(err[:, 0], err[:, 1])
    rot = np.degrees(np.abs(err[:, 2]))
    out = {
        "total": total,
        "matched": matched,
        "outside_span": outside_span(stamps, relations, tolerance),
        "tolerance_s": tolerance,
        "trans_abs_mean_m": float(trans.mean()),
        "trans_abs_std_m": float(trans.std()),
        "trans_sq_mean_m2": float(np.mean(trans**2)),
        "trans_sq_std_m2": float(np.std(trans**2)),
        "rot_abs_mean_deg": float(rot.mean()),
        "rot_abs_std_deg": float(rot.std()),
        "rot_sq_mean_deg2": float(np.mean(rot**2)),
        "rot_sq_std_deg2": float(np.std(rot**2)),
        "trans_abs_max_m": float(trans.max()),
    }
    if relative is not None:
        pairs = np.column_stack((i[ok], j[ok]))
        values = relative_nees(relations.delta[ok], *relative(pairs))
        values[pairs[:, 0] == pairs[:, 1]] = np.nan  # both stamps on one pose: no relative pose
        out["nees"] = nees_summary(values)
        out["nees_by_span"] = nees_by_span(relations.t2[ok] - relations.t1[ok], values)
        out["per_relation"] = {
            "t1": relations.t1[ok],
            "t2": relations.t2[ok],
            "trans_err_m": trans,
            "rot_err_deg": rot,
            "nees": values,
        }
    return out


def pose_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3) ``a − b`` of relative poses (x, y, θ), θ wrapped: the error of an estimate
    ``a`` against ``b`` as :func:`relative_nees` takes it."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[:, 2] = wrap_angle(d[:, 2])
    return d


def relative_nees(true_delta: np.ndarray, est_delta: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """(N,) NEES of N estimated relative poses (x, y, θ) with (N, 3, 3) covariances against
    the true ones (module docstring); nan where a covariance is singular."""
    e = pose_difference(est_delta, true_delta)
    out = np.full(len(e), np.nan)
    for n in range(len(e)):
        try:
            out[n] = float(e[n] @ np.linalg.solve(covs[n], e[n]))
        except np.linalg.LinAlgError:
            pass
    return out


def nees_summary(values: np.ndarray, dof: int = 3, probability: float = 0.95) -> dict:
    """Mean, median and the fractions below, inside and above the two-sided ``probability``
    interval of chi-square(dof), over the finite per-relation NEES values (``undefined``
    counts the others: a singular covariance, or both stamps on one pose)."""
    low, high = chi2_band(dof, 1, probability)
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"dof": dof, "count": 0, "undefined": int(values.size), "mean": None}
    return {
        "dof": dof,
        "count": int(finite.size),
        "undefined": int(values.size - finite.size),
        "mean": float(np.mean(finite)),
        "median": float(np.median(finite)),
        "interval": [low, high],
        "in_interval_fraction": float(np.mean((finite >= low) & (finite <= high))),
        "below_fraction": float(np.mean(finite < low)),
        "above_fraction": float(np.mean(finite > high)),
        "expected_fraction": probability,
    }


#: the edges (s) of :func:`nees_by_span`'s bins: decades of the time a relation spans
SPAN_EDGES_S = (0.0, 1.0, 10.0, 100.0, np.inf)


def nees_by_span(spans, values, edges=SPAN_EDGES_S) -> list[dict]:
    """:func:`nees_summary` of the relations in each bin ``[edges[i], edges[i + 1])`` of the
    time they span (s; a relation backwards in time by its absolute span), for the bins that
    hold any, with the bin as ``span_s`` (``[low, None]`` for one without an upper end):
    whether an estimate's inconsistency is local (short relations: the front end, the lines
    of one place) or global (long ones: drift, loop closures)."""
    spans = np.abs(np.asarray(spans, dtype=float))
    values = np.asarray(values, dtype=float)
    if spans.shape != values.shape:
        raise RelationsError(f"{spans.size} spans for {values.size} NEES values")
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (spans >= lo) & (spans < hi)
        if m.any():
            upper = float(hi) if np.isfinite(hi) else None  # JSON has no infinity
            out.append({"span_s": [float(lo), upper], **nees_summary(values[m])})
    return out


class FilterRelations:
    """A filter's relative poses for the relations' pairs, with their covariance: an observer
    of the run (:func:`slam.pipeline.run`) that clones the estimator's pose at each relation's
    earlier step (``clone_pose``), reads the joint covariance of that clone and the pose at
    the later step (``clone_joint``) and releases a clone after its last relation. The poses
    are those the filter reported at the two steps (the trajectory the relations score).

    ``stamps`` are the steps' stamps (all of the run's, known before it starts); pairs are
    matched as :func:`evaluate_relations` matches them."""

    def __init__(self, stamps, relations: Relations, tolerance: float = DEFAULT_TOLERANCE):
        i, j, ok = matched_pairs(stamps, relations, tolerance, min_fraction=0.0)
        ok &= i != j
        early, late = np.minimum(i, j)[ok], np.maximum(i, j)[ok]
        self._clone_at = set(early.tolist())
        self._read_at: dict[int, set[int]] = {}
        self._release_at: dict[int, list[int]] = {}
        last: dict[int, int] = {}
        for e, l in zip(early.tolist(), late.tolist(), strict=True):
            self._read_at.setdefault(l, set()).add(e)
            last[e] = max(last.get(e, l), l)
        for e, l in last.items():
            self._release_at.setdefault(l, []).append(e)
        self._open: dict[int, int] = {}
        self._joints: dict[tuple[int, int], tuple] = {}
        self.max_open = 0  # the most clones held at once

    def on_step(self, k, step, record, slam) -> None:
        estimator = slam.estimator
        if k in self._clone_at:
            self._open[k] = estimator.clone_pose()
            self.max_open = max(self.max_open, len(self._open))
        for e in self._read_at.get(k, ()):
            self._joints[(e, k)] = estimator.clone_joint(self._open[e])
        for e in self._release_at.get(k, ()):
            estimator.release_clone(self._open.pop(e))

    def finish(self, slam) -> None:
        pass

    def relative_poses(self, pairs) -> tuple[np.ndarray, np.ndarray]:
        """For step pairs ``(i, j)``: the pose of j seen from i (N, 3) and its (N, 3, 3)
        covariance; nan for a pair that was not tracked (its steps were not both mapped, or
        they are one step)."""
        pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
        rels = np.full((len(pairs), 3), np.nan)
        covs = np.full((len(pairs), 3, 3), np.nan)
        swap = np.r_[3:6, 0:3]
        for n, (i, j) in enumerate(pairs.tolist()):
            found = self._joints.get((min(i, j), max(i, j)))
            if found is None:
                continue
            pose_early, pose_late, joint = found
            if i < j:
                rels[n], covs[n] = relative_with_covariance(pose_early, pose_late, joint)
            else:  # the relation runs back in time: the same joint, the other way round
                rels[n], covs[n] = relative_with_covariance(
                    pose_late, pose_early, joint[np.ix_(swap, swap)]
                )
        return rels, covs

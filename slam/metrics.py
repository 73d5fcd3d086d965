"""Consistency and accuracy metrics: NEES, NIS, chi-square bands, ATE; TUM trajectories."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from features import LineslamError, wrap_angle


def chi2_band(dof: int, runs: int = 1, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided ``probability`` interval of the mean of ``runs`` chi-square(dof) values
    (``runs * mean ~ chi2(runs * dof)``)."""
    from scipy.stats import chi2

    tail = 0.5 * (1.0 - probability)
    low, high = chi2.ppf([tail, 1.0 - tail], runs * dof) / runs
    return float(low), float(high)


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 3) world-frame pose errors with the heading wrapped."""
    e = np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float)
    e[:, 2] = wrap_angle(e[:, 2])
    return e


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """(N,) normalised estimation error squared of (N, k) errors with (N, k, k) covariances."""
    return np.einsum("ni,ni->n", errors, np.linalg.solve(covariances, errors[..., None])[..., 0])


def ate_rmse(estimate: np.ndarray, truth: np.ndarray) -> float:
    """RMS position error without alignment (both start at the same pose)."""
    d = np.asarray(estimate)[:, :2] - np.asarray(truth)[:, :2]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def write_tum(path: Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """TUM trajectory file: ``t x y z qx qy qz qw`` per line, 2-D poses (z = 0, yaw only)."""
    with open(path, "w") as fh:
        for t, (x, y, th) in zip(stamps, poses, strict=True):
            fh.write(
                f"{t:.6f} {x:.6f} {y:.6f} 0 0 0 {math.sin(0.5 * th):.9f} {math.cos(0.5 * th):.9f}\n"
            )


class TrajectoryError(LineslamError):
    """A trajectory file that cannot be read."""


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a (2-D) TUM trajectory: stamps (N,) and poses (N, 3); ``#`` lines are comments."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty file is reported below, not warned
            data = np.loadtxt(path, ndmin=2, comments="#")
    except OSError as exc:
        raise TrajectoryError(f"cannot read trajectory {path}: {exc}") from None
    except ValueError as exc:
        raise TrajectoryError(
            f"{path} is not a TUM trajectory (t x y z qx qy qz qw per line): {exc}"
        ) from None
    if data.shape[0] == 0 or data.shape[1] != 8 or not np.all(np.isfinite(data)):
        raise TrajectoryError(
            f"{path} is not a TUM trajectory: need 8 finite numbers per line (t x y z qx qy qz "
            f"qw), got {data.shape[1] if data.size else 0} columns in {data.shape[0]} lines"
        )
    yaw = 2.0 * np.arctan2(data[:, 6], data[:, 7])
    return data[:, 0], np.column_stack((data[:, 1], data[:, 2], wrap_angle(yaw)))


def per_step_metrics(result) -> dict:
    """Per-step pose NEES (nan at the known start), NIS per dof (nan without an update) and
    position error of a run, with the 95 % chi2(3) band."""
    n_steps = len(result.stamps)
    out = {"nees_band": list(chi2_band(3))}
    if result.truth is not None:
        e = pose_errors(result.estimate, result.truth)
        nees_all = np.full(n_steps, np.nan)
        if getattr(result, "nees_pose", None) is not None:
            nees_all[1:] = np.asarray(result.nees_pose)[1:]
        else:
            nees_all[1:] = nees(e[1:], result.estimate_cov[1:])
        out["nees_pose"] = nees_all
        out["position_error_m"] = np.hypot(e[:, 0], e[:, 1])
    else:
        out["nees_pose"] = np.full(n_steps, np.nan)
        out["position_error_m"] = np.full(n_steps, np.nan)
    from scipy.stats import chi2

    dof = np.asarray(result.nis_dof)
    used = dof > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        out["nis_per_dof"] = np.where(used, result.nis / np.maximum(dof, 1), np.nan)
    # the 95 % band of NIS / dof for each step's own number of dof
    out["nis_band_low"] = np.where(
        used, chi2.ppf(0.025, np.maximum(dof, 1)) / np.maximum(dof, 1), np.nan
    )
    out["nis_band_high"] = np.where(
        used, chi2.ppf(0.975, np.maximum(dof, 1)) / np.maximum(dof, 1), np.nan
    )
    return out

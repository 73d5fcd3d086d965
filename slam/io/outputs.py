"""The files of a run: TUM trajectories (read and written), ``map.json``, ``summary.json``,
and the trace a rerun recording is made from."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np

from features import BIAS_PARAMETERS, LineslamError, Pose2, wrap_angle
from slam.core.result import RunResult
from slam.evaluation.metrics import per_step_metrics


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
    """Read a TUM trajectory as a 2-D one: stamps (N,) and poses (N, 3), x, y and the heading
    (the yaw of each orientation); ``#`` lines are comments. A quaternion of zero length is a
    :class:`TrajectoryError`."""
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
    qx, qy, qz, qw = data[:, 4:8].T
    norm = np.sqrt(qx**2 + qy**2 + qz**2 + qw**2)
    if np.any(norm < 1e-9):
        k = int(np.argmax(norm < 1e-9))
        raise TrajectoryError(
            f"{path} is not a TUM trajectory: pose {k + 1} (t = {data[k, 0]:g}) has a zero "
            "quaternion, which is no orientation"
        )
    # the heading of the quaternion's rotation (its z-y-x yaw): a 3-D trajectory's, tilted or
    # not, and any scale of the quaternion
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), qw**2 + qx**2 - qy**2 - qz**2)
    return data[:, 0], np.column_stack((data[:, 1], data[:, 2], wrap_angle(yaw)))


def write_run_outputs(
    result: RunResult,
    summary: dict,
    out,
    scans=(),
    T_robot_laser: Pose2 | None = None,
    per_relation: dict | None = None,
    returns: np.ndarray | None = None,
) -> list[str]:
    """summary.json, trajectory.tum (and trajectory_as_it_was.tum for a smoother: each pose as
    it stood at its own step), truth.tum (with a reference), odometry.tum, map.json and
    the map for robots and GIS tools (:mod:`slam.io.map_export`: map.pgm + map.yaml, whose free
    space comes from the kept ``scans`` of a :class:`~slam.io.map_export.ScanKeeper`, taken with the
    laser at ``T_robot_laser``, whose walls are occupied where ``returns`` (N, 2, world; default
    those of the kept ``scans``) back them; map.geojson) and map.png (the walls with their ±2σ bands
    and the trajectory) under ``out``; with ``per_relation`` (the relations metric's per-relation
    arrays) relations.csv and, with their NEES, relations_nees.png. The estimate, map.json and
    summary.json are written before the larger map files, so that a disk that fills leaves them
    whole. Returns the file names."""
    from slam.io.map_export import MapExportError, map_geojson, occupancy_grid, write_occupancy
    from viz.slam_figures import write_map_figure

    out = Path(out)
    mount = Pose2(0.0, 0.0, 0.0) if T_robot_laser is None else T_robot_laser
    files = ["summary.json", "trajectory.tum", "odometry.tum", "map.json"]
    write_tum(out / "trajectory.tum", result.stamps, result.estimate)
    if result.estimate_as_it_was is not None:  # a smoother's: each pose as it stood at its step
        write_tum(out / "trajectory_as_it_was.tum", result.stamps, result.estimate_as_it_was)
        files.append("trajectory_as_it_was.tum")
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
            "ref": result.landmark_refs[j].tolist(),
            "local": result.landmarks_local[j].tolist(),
            "local_cov": result.landmark_covs_local[j].tolist(),
            "segments": result.walls[result.wall_owner == j].tolist(),
        }
        for j in range(result.landmarks.shape[0])
    ]
    (out / "map.json").write_text(json.dumps({"frame": "world", "landmarks": landmarks}, indent=1))
    relation_files = []
    if per_relation is not None:
        relation_files = write_relations(
            out, per_relation, (summary.get("relations") or {}).get("nees")
        )
    # the estimate and the summary first: a disk that fills while the larger map files are
    # written leaves them whole
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    try:
        grid = occupancy_grid(result.walls, result.estimate, list(scans), mount, returns=returns)
        files += write_occupancy(out, grid)
    except MapExportError as exc:  # the other files are still written; the summary says why
        summary["occupancy_grid_error"] = str(exc)
    owner = result.wall_owner
    write_json(
        out / "map.geojson",
        map_geojson(
            result.landmarks, result.landmark_covs, result.walls, owner, result.wall_intervals
        ),
        indent=1,
    )
    write_map_figure(
        out / "map.png",
        result.landmarks[owner],
        result.landmark_covs[owner],
        result.wall_intervals,
        result.estimate,
    )
    files += ["map.geojson", "map.png"]
    files += relation_files
    if "occupancy_grid_error" in summary:  # the summary says why the grid is missing
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return files


def write_relations(out: Path, per_relation: dict, nees: dict | None) -> list[str]:
    """relations.csv (per relation: t1, t2, translational and rotational error, NEES) and,
    with the NEES, relations_nees.png; returns the file names."""
    from viz.slam_figures import write_relations_nees_figure

    columns = ["t1", "t2", "trans_err_m", "rot_err_deg", "nees"]
    table = np.column_stack(
        [np.asarray(per_relation.get(c, np.full(len(per_relation["t1"]), np.nan))) for c in columns]
    )
    np.savetxt(out / "relations.csv", table, delimiter=",", header=",".join(columns), comments="")
    files = ["relations.csv"]
    if nees is not None and "nees" in per_relation:
        write_relations_nees_figure(
            out / "relations_nees.png",
            per_relation["t1"],
            per_relation["t2"],
            per_relation["nees"],
            nees["interval"],
        )
        files.append("relations_nees.png")
    return files


def write_json(path: Path, value, indent: int = 2) -> None:
    """``value`` as JSON (with a final newline)."""
    Path(path).write_text(json.dumps(value, indent=indent) + "\n")


def run_trace(trace: dict, result: RunResult) -> dict:
    """What :meth:`viz.rerun_log.Recording.log_run` logs of a run: the per-step values a
    :class:`viz.trace.TraceObserver` kept (``trace``) with the run's trajectories and per-step
    metrics."""
    out = dict(trace)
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


def writable_folder(out) -> Path:
    """Create ``out`` if needed and prove it is writable before any work is done."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".lineslam-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise LineslamError(f"cannot write to output folder {out}: {exc.strerror}") from None
    return out


def writable_file(path) -> Path:
    """Prove before any work that ``path`` can be written (its folder exists, it is no folder)."""
    path = Path(path)
    if path.is_dir():
        raise LineslamError(f"{path} is a folder; give a file name such as {path / 'run.rrd'}")
    writable_folder(path.parent if str(path.parent) else Path("."))
    return path

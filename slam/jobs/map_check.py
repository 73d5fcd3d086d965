"""``lineslam eval --map``: the support of a finished run's walls by the returns of its log,
read back from the run's folder (``map.json``, ``trajectory.tum``) and the log itself."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from features import LineslamError
from slam.evaluation.map_quality import scan_returns, wall_support
from slam.evaluation.relations import match_stamps
from slam.io.outputs import read_tum


class MapCheckError(LineslamError):
    """A run folder or a log that cannot be checked."""


def read_walls(path: Path) -> np.ndarray:
    """(S, 2, 2) the walls of a ``map.json``."""
    try:
        doc = json.loads(Path(path).read_text())
        walls = [seg for lm in doc["landmarks"] for seg in lm["segments"]]
        return np.array(walls, dtype=float).reshape(-1, 2, 2)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MapCheckError(f"{path} is not a lineslam map.json with walls: {exc}") from None


def check_map(run_dir, log_path, trajectory=None, tolerance: float = 0.01) -> dict:
    """The support of the walls of the run in ``run_dir`` by the returns of ``log_path`` (a
    CARMEN log or a ROS bag), each scan seen from the pose of ``trajectory`` (default the
    run's ``trajectory.tum``) at its stamp (within ``tolerance`` s; scans without one are left
    out and counted)."""
    from sensors.carmen import read_carmen
    from sensors.rosbag import is_bag, read_bag

    run_dir, log_path = Path(run_dir), Path(log_path)
    walls = read_walls(run_dir / "map.json")
    stamps, poses = read_tum(Path(trajectory) if trajectory else run_dir / "trajectory.tum")
    if not log_path.exists():
        raise MapCheckError(f"no such log: {log_path}")
    log = read_bag(log_path) if is_bag(log_path) else read_carmen(log_path)
    scan_stamps = np.array([r.scan.stamp for r in log.readings])
    index = match_stamps(stamps, scan_stamps, tolerance)
    placed = index >= 0
    if not placed.any():
        raise MapCheckError(
            f"no scan of {log_path} has a pose in the trajectory within {tolerance:g} s: "
            "is it the log the run mapped?"
        )
    scans = [
        (int(index[n]), r.scan.angles, r.scan.ranges)
        for n, r in enumerate(log.readings)
        if placed[n]
    ]
    returns = scan_returns(scans, poses, log.T_robot_laser)
    out = wall_support(walls, returns)
    out.update(scans_used=int(placed.sum()), scans_unplaced=int((~placed).sum()))
    out.update(run=str(run_dir), log=str(log_path))
    return out

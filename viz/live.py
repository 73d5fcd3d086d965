"""Watching a map grow: the live observer sends each finished step to a rerun recording.

The observer runs on the mapping thread after a step's recipe, so what it costs is bounded
instead of queued:

- **rate** — at most ``rate_hz`` sends a second (30 by default, above a PLS's 25 Hz and a
  viewer's refresh): a scan that arrives sooner after the last send is not sent; ``rate_hz=0``
  sends every step.
- **budget** — sending may take at most ``budget`` of the wall clock (a tenth by default):
  after a send that took *c* seconds the next waits at least *c* (1 − budget) / budget. A
  25 Hz scanner leaves 40 ms between scans; with the mapping taking a few milliseconds, the
  observer never delays the next scan.
- **what is sent** — each send carries the step's scan, extracted lines and robot pose with
  its 2σ ellipse; when the map changed since it was last sent (a keyframe updated it, or a
  loop was closed), the map's lines with their ±2σ bands, the landmarks in line space and the
  loop closures found so far. At most every ``detail_s`` (1 s) a send also carries the
  metrics of *every* step since the last such send (so their series have no gaps), the
  bias states, the step's observations in line space and the trajectory as reported so far
  (at most :data:`TRAJECTORY_POINTS` points; :meth:`LiveObserver.log_result` sends the whole
  final one). Each entity costs about a millisecond to send whatever its size, so the
  layers keep a typical send to four entities.

At the end (:meth:`LiveObserver.finish`) the last step and the final map are sent whatever the
rate. ``seconds`` is the time the observer took, ``sends`` how many times it sent.
"""

from __future__ import annotations

import time

import numpy as np

from features import BIAS_PARAMETERS
from viz.trace import MAP_KEYS, STEP_KEYS, map_values, step_values

#: the most points of the trajectory sent with a live map (evenly thinned, last one kept)
TRAJECTORY_POINTS = 2000


def thin(path: np.ndarray, most: int = TRAJECTORY_POINTS) -> np.ndarray:
    """At most ``most`` rows of ``path``, evenly spaced, the first and last kept."""
    path = np.asarray(path)
    if len(path) <= most:
        return path
    return path[np.unique(np.linspace(0, len(path) - 1, most).round().astype(int))]


class LiveObserver:
    """Sends a run to ``recording`` (a :class:`viz.rerun_log.Recording`) under ``prefix`` as it
    maps (see the module docstring). ``metrics(step, record)`` gives a step's
    ``nees_pose``, ``nis_per_dof`` and ``position_error_m`` (nan where unknown);
    ``nees_band`` is the 95 % band drawn with the pose NEES. ``clock`` is for tests."""

    def __init__(
        self,
        recording,
        prefix: str,
        metrics,
        nees_band: tuple[float, float],
        rate_hz: float = 30.0,
        budget: float = 0.1,
        detail_s: float = 1.0,
        clock=time.perf_counter,
    ):
        if rate_hz < 0 or not 0 < budget <= 1:
            raise ValueError(
                f"live rate {rate_hz} Hz and budget {budget}: need rate >= 0 and 0 < budget <= 1"
            )
        self.recording, self.prefix, self.metrics = recording, prefix, metrics
        self.nees_band = tuple(nees_band)
        self.rate_hz, self.budget, self.clock = rate_hz, budget, clock
        self.detail_s = detail_s
        self._next_detail = -np.inf
        self.seconds = 0.0
        self.sends = 0
        self._next = -np.inf  # the clock's earliest time for the next send
        self._pending: dict[str, list] = {
            "step": [],
            "nees_pose": [],
            "nis_per_dof": [],
            "position_error_m": [],
        }
        self._map_changed = False
        self._closures = 0
        self._poses: list[np.ndarray] = []
        self._truth: list[np.ndarray] = []
        self._bias: list[tuple[np.ndarray, np.ndarray]] = []  # unsent (estimate, sd)
        self._last = None  # (k, step, record) of the last step not yet sent
        self._slam = None  # the recipe of the steps seen

    def on_step(self, k, step, record, slam) -> None:
        start = self.clock()
        self._slam = slam
        metrics = self.metrics(step, record)
        self._pending["step"].append(k)
        for name in ("nees_pose", "nis_per_dof", "position_error_m"):
            self._pending[name].append(metrics.get(name, np.nan))
        if len(record.bias):
            self._bias.append((np.asarray(record.bias), np.sqrt(np.diag(record.bias_cov))))
        self._poses.append(np.asarray(record.pose, dtype=float))
        if step.truth_pose is not None:
            self._truth.append(np.asarray(step.truth_pose, dtype=float))
        closer = getattr(slam, "loop_closer", None)
        closures = len(closer.constraints) if closer is not None else 0
        self._map_changed |= bool(record.keyframe) or closures != self._closures
        self._closures = closures
        self._last = (k, step, record)
        if self.rate_hz == 0 or start >= self._next:
            self._send(slam)
            cost = self.clock() - start
            period = 0.0 if self.rate_hz == 0 else 1.0 / self.rate_hz
            self._next = start + max(period, cost / self.budget)
        self.seconds += self.clock() - start

    def _send(self, slam, final: bool = False) -> None:
        k, step, record = self._last
        self._last = None
        now = self.clock()
        detail = final or self.rate_hz == 0 or now >= self._next_detail
        values = step_values(step, record, slam)
        one = {"step": [k], "pose": record.pose[None], "pose_cov": record.pose_cov[None]}
        one.update({key: [values[key]] for key in STEP_KEYS})
        rec = self.recording
        rec.log_steps(self.prefix, one, observations=detail)
        if self._map_changed or final:
            snapshot = map_values(slam)
            rec.log_maps(
                self.prefix, {"map_step": [k], **{key: [snapshot[key]] for key in MAP_KEYS}}
            )
            self._map_changed = False
        if detail:
            self._send_detail(rec)
            self._next_detail = now + self.detail_s
        self.sends += 1

    def _send_detail(self, rec) -> None:
        series = {key: np.asarray(v) for key, v in self._pending.items()}
        series["nees_band"] = self.nees_band
        rec.log_metrics(self.prefix, series)
        if self._bias:
            estimate = np.array([b[0] for b in self._bias])
            sd = np.array([b[1] for b in self._bias])
            names = BIAS_PARAMETERS[: estimate.shape[1]]
            rec.log_bias(
                self.prefix,
                {
                    "step": series["step"],
                    "bias": {
                        n: {"estimate": estimate[:, i], "std": sd[:, i]}
                        for i, n in enumerate(names)
                    },
                },
            )
            self._bias.clear()
        for v in self._pending.values():
            v.clear()
        rec.log_trajectories(
            self.prefix,
            {
                "trajectory_estimate": thin(np.array(self._poses)),
                "trajectory_truth": thin(np.array(self._truth)) if self._truth else None,
            },
        )

    def finish(self, slam) -> None:
        """Send the last step, the final map and every metric not yet sent, whatever the
        rate."""
        start = self.clock()
        if self._last is not None:
            self._send(slam, final=True)
        elif self._pending["step"]:  # the last step was sent, some metrics were not
            self._send_detail(self.recording)
        self.seconds += self.clock() - start

    def log_result(self, result) -> None:
        """The finished run: its whole trajectories (estimate as finally solved, odometry,
        truth) and the final map at its last step (the back end's final landmarks with the
        extents mapped)."""
        if not len(result.stamps) or self._slam is None:
            return
        start = self.clock()
        k = len(result.stamps) - 1
        snapshot = map_values(self._slam)
        n = min(len(result.landmarks), len(snapshot["map_extents"]))
        snapshot["map_lines"] = np.asarray(result.landmarks)[:n]
        snapshot["map_covs"] = np.asarray(result.landmark_covs).reshape(-1, 2, 2)[:n]
        snapshot["map_extents"] = snapshot["map_extents"][:n]
        self.recording.log_maps(
            self.prefix, {"map_step": [k], **{key: [snapshot[key]] for key in MAP_KEYS}}
        )
        self.recording.log_trajectories(
            self.prefix,
            {
                "trajectory_estimate": result.estimate,
                "trajectory_truth": result.truth,
                "trajectory_odometry": result.odometry_poses,
            },
        )
        self.seconds += self.clock() - start

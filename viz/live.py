"""Watching a map grow: the live observer sends each finished step to a rerun recording.

The observer runs on the mapping thread after a step's recipe, so what it costs is bounded
instead of queued:

- **rate** — at most ``rate_hz`` sends a second (30 by default, above a PLS's 25 Hz and a
  viewer's refresh): a scan that arrives sooner after the last send waits for the next one;
  ``rate_hz=0`` sends everything at every step, with no budget.
- **budget** — sending may take at most ``budget`` of the wall clock (a tenth by default):
  after a send that took *c* seconds the next waits at least *c* (1 − budget) / budget. A
  25 Hz scanner leaves 40 ms between scans; with the mapping taking a few milliseconds, the
  observer never delays the next scan.
- **what is sent** — every step is kept until it is sent, so the recording has all of them:
  each send carries the scans, extracted lines and robot poses (with 2σ ellipses) of every
  step since the last send, one column per entity; when the map changed since it was last
  sent (a keyframe updated it, or a loop was closed), the map's lines with their ±2σ bands,
  the landmarks in line space and the loop closures found so far, as they stand at the send.
  At most every ``detail_s`` (1 s) a send also carries the metrics (pose NEES, NIS per dof
  with its band, position error), the bias states and the observations in line space of every
  step since the last such send, and the trajectory so far as it stands (the recipe's
  ``poses_now``: a pose graph's current estimate, so that a closed loop bends the path drawn
  behind the robot; a filter's poses as reported), at most :data:`TRAJECTORY_POINTS` points
  (:meth:`LiveObserver.log_result` sends the whole final one). An entity costs about half a
  millisecond to send whatever its rows, so the layers keep a typical send to four entities.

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
    return path[thinned_rows(len(path), most)]


def thinned_rows(n: int, most: int = TRAJECTORY_POINTS) -> np.ndarray:
    """The rows :func:`thin` keeps of ``n``: at most ``most``, evenly spaced, both ends."""
    if n <= most:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, most).round().astype(int))


class LiveObserver:
    """Sends a run to ``recording`` (a :class:`viz.rerun_log.Recording`) under ``prefix`` as it
    maps (see the module docstring). ``metrics(step, record)`` gives a step's ``nees_pose``,
    ``nis_per_dof``, ``nis_band_low``/``nis_band_high`` and ``position_error_m`` (nan where
    unknown; the pose NEES is left out at the known start, step 0); ``nees_band`` is the 95 %
    band drawn with the pose NEES. ``clock`` is for tests."""

    SERIES = ("nees_pose", "nis_per_dof", "nis_band_low", "nis_band_high", "position_error_m")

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
        self.seconds = 0.0
        self.sends = 0
        self._next = -np.inf  # the clock's earliest time for the next send
        self._next_detail = -np.inf
        #: steps not yet sent: the scan layer, and the detail layer (observations, metrics)
        self._scans: dict[str, list] = {k: [] for k in ("step", "pose", "pose_cov", *STEP_KEYS)}
        self._detail: dict[str, list] = {k: [] for k in ("step", "obs_world", "obs_covs")}
        self._series: dict[str, list] = {k: [] for k in self.SERIES}
        self._bias: list[tuple[np.ndarray, np.ndarray]] = []  # (estimate, sd) per step
        self._map_changed = False
        self._closures = 0
        self._poses: list[np.ndarray] = []
        self._truth: list[np.ndarray] = []
        self._k = None  # the last step seen
        self._map_step = None  # the step of the last map sent
        self._slam = None  # the recipe of the steps seen

    def on_step(self, k, step, record, slam) -> None:
        start = self.clock()
        self._slam, self._k = slam, k
        values = step_values(step, record, slam)
        self._scans["step"].append(k)
        self._scans["pose"].append(np.asarray(record.pose, dtype=float))
        self._scans["pose_cov"].append(np.asarray(record.pose_cov, dtype=float))
        for key in STEP_KEYS:
            self._scans[key].append(values[key])
        self._detail["step"].append(k)
        self._detail["obs_world"].append(values["obs_world"])
        self._detail["obs_covs"].append(values["obs_covs"])
        metrics = self.metrics(step, record)
        if k == 0:
            metrics["nees_pose"] = np.nan  # the known start
        for name in self.SERIES:
            self._series[name].append(metrics.get(name, np.nan))
        if len(record.bias):
            self._bias.append((np.asarray(record.bias), np.sqrt(np.diag(record.bias_cov))))
        self._poses.append(np.asarray(record.pose, dtype=float))
        if step.truth_pose is not None:
            self._truth.append(np.asarray(step.truth_pose, dtype=float))
        closer = getattr(slam, "loop_closer", None)
        closures = len(closer.constraints) if closer is not None else 0
        self._map_changed |= bool(record.keyframe) or closures != self._closures
        self._closures = closures
        if self.rate_hz == 0 or start >= self._next:
            self._send(slam)
            cost = self.clock() - start
            period = 0.0 if self.rate_hz == 0 else 1.0 / self.rate_hz
            self._next = start + max(period, cost / self.budget)
        self.seconds += self.clock() - start

    def _send(self, slam, final: bool = False) -> None:
        rec = self.recording
        if self._scans["step"]:
            scans = dict(self._scans)
            scans["pose"], scans["pose_cov"] = np.array(scans["pose"]), np.array(scans["pose_cov"])
            rec.log_scans(self.prefix, scans)
            self._scans = {key: [] for key in self._scans}
        if self._map_changed or (final and self._map_step != self._k):
            snapshot = map_values(slam)
            rec.log_maps(
                self.prefix,
                {"map_step": [self._k], **{key: [snapshot[key]] for key in MAP_KEYS}},
            )
            self._map_changed, self._map_step = False, self._k
        now = self.clock()
        if final or self.rate_hz == 0 or now >= self._next_detail:
            self._send_detail(rec)
            self._next_detail = now + self.detail_s
        self.sends += 1

    def _send_detail(self, rec) -> None:
        steps = np.asarray(self._detail["step"])
        if len(steps):
            rec.log_observations(self.prefix, self._detail)
            series = {key: np.asarray(v, dtype=float) for key, v in self._series.items()}
            rec.log_metrics(self.prefix, {"step": steps, "nees_band": self.nees_band, **series})
        if self._bias:
            estimate = np.array([b[0] for b in self._bias])
            sd = np.array([b[1] for b in self._bias])
            names = BIAS_PARAMETERS[: estimate.shape[1]]
            bias = {n: {"estimate": estimate[:, i], "std": sd[:, i]} for i, n in enumerate(names)}
            rec.log_bias(self.prefix, {"step": steps, "bias": bias})
        self._detail = {key: [] for key in self._detail}
        self._series = {key: [] for key in self._series}
        self._bias = []
        rows = thinned_rows(len(self._poses))
        poses_now = getattr(self._slam, "poses_now", None)  # a graph's corrected path
        estimate = poses_now(rows) if poses_now else np.array(self._poses).reshape(-1, 3)[rows]
        rec.log_trajectories(
            self.prefix,
            {
                "trajectory_estimate": estimate,
                "trajectory_truth": thin(np.array(self._truth)) if self._truth else None,
            },
        )

    def finish(self, slam) -> None:
        """Send every step not yet sent and the final map, whatever the rate."""
        start = self.clock()
        if self._k is not None:
            self._send(slam, final=True)
        self.seconds += self.clock() - start

    def log_result(self, result) -> None:
        """The finished run: its whole trajectories (estimate as finally solved, odometry,
        truth), the final map at its last step (the back end's final walls: its landmarks over
        the segments their observations covered) and the true scanner parameters of a
        simulation with bias states."""
        if not len(result.stamps) or self._slam is None:
            return
        start = self.clock()
        k = len(result.stamps) - 1
        snapshot = map_values(self._slam)
        owner = np.asarray(result.wall_owner, dtype=int)
        snapshot["map_lines"] = np.asarray(result.landmarks)[owner]
        snapshot["map_covs"] = np.asarray(result.landmark_covs).reshape(-1, 2, 2)[owner]
        snapshot["map_extents"] = np.asarray(result.wall_intervals).reshape(-1, 2)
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
        if result.bias is not None and result.bias_truth:
            names = BIAS_PARAMETERS[: result.bias.shape[1]]
            steps = np.arange(len(result.stamps))
            self.recording.log_bias_truth(
                self.prefix, steps, {n: result.bias_truth.get(n) for n in names}
            )
        self.seconds += self.clock() - start

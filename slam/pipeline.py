"""The loop over a source: every step through the recipe, watched by an observer, into a
:class:`~slam.core.result.RunResult`.

Observers see each finished step (``on_step(k, step, record, slam)``) and the end
(``finish(slam)``, after the last step of a run that had any); the loop always has one
(:class:`NullObserver` when nothing watches), so it never asks "is anything watching".
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import replace

import numpy as np

from slam.core.extents import intervals_to_world
from slam.core.models import dead_reckoning
from slam.core.result import RunResult
from slam.core.walls import world_walls
from slam.evaluation.metrics import AssociationScore
from slam.line_slam import LineSlam


class NullObserver:
    """Watches nothing."""

    def on_step(self, k, step, record, slam) -> None:
        pass

    def finish(self, slam) -> None:
        pass


class Observers:
    """Several observers watched as one, in order."""

    def __init__(self, *observers):
        self.observers = [o for o in observers if o is not None]

    def on_step(self, k, step, record, slam) -> None:
        for o in self.observers:
            o.on_step(k, step, record, slam)

    def finish(self, slam) -> None:
        for o in self.observers:
            o.finish(slam)


class ProgressObserver:
    """A tqdm progress bar over the steps of a run (silent with ``quiet``, and when standard
    error is not a terminal: a log or a pipe gets no carriage-return updates)."""

    def __init__(self, total: int | None, label: str, quiet: bool = False):
        from tqdm import tqdm

        self.bar = tqdm(
            total=total,
            desc=label,
            unit="step",
            disable=True if quiet else None,  # None: off unless stderr is a terminal
            file=sys.stderr,
            leave=False,
        )

    def on_step(self, k, step, record, slam) -> None:
        self.bar.update(1)

    def finish(self, slam) -> None:
        self.bar.close()


class _Interrupt:
    """Ctrl-C (or SIGTERM) between steps stops the loop at once (a blocking read of the next
    scan ends); one while a step or the finishing runs is remembered and takes effect after
    it, so an estimator is never left half updated."""

    def __init__(self):
        self.requested = False
        self.busy = False

    def handler(self, signum, frame):
        self.requested = True
        if not self.busy:
            raise KeyboardInterrupt

    @contextmanager
    def guarding(self):
        self.busy = True
        try:
            yield
        finally:
            self.busy = False


@contextmanager
def _sigint(guard: _Interrupt | None):
    """Install the guard's handler of SIGINT (Ctrl-C) and SIGTERM (a service manager's stop, a
    plain ``kill``) for the loop, so that both end a session the same way (main thread only:
    elsewhere the signals cannot arrive)."""
    if guard is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, guard.handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run(source, slam: LineSlam, observer=None, interruptible: bool = False) -> RunResult:
    """Map every step of ``source`` (a :mod:`slam.sources` source) with ``slam`` and finish
    its estimator; scores association against the truth where the source knows each beam's
    wall. With ``interruptible``, Ctrl-C (or a KeyboardInterrupt from the source) ends the
    loop between steps and what was mapped is kept and finished (the result's
    ``interrupted`` says so). The run time includes the finishing."""
    guard = _Interrupt() if interruptible else None
    with _sigint(guard):
        return _run(source, slam, observer, guard)


def _run(source, slam: LineSlam, observer, guard: _Interrupt | None) -> RunResult:
    busy = guard.guarding if guard is not None else _nothing
    score = AssociationScore(source.wall_line_ids, slam.association.min_match_length)
    observer = Observers(observer, score)
    history = _History()
    interrupted = False
    start = time.perf_counter()
    try:
        for k, step in enumerate(source):
            with busy():
                t0 = time.perf_counter()
                record = slam.register_scan(step.odometry, step.scan)  # the recipe
                history.add(step, record, time.perf_counter() - t0)  # record
                observer.on_step(k, step, record, slam)  # show, score
            if guard is not None and guard.requested:
                interrupted = True
                break
    except KeyboardInterrupt:
        if guard is None:
            raise
        interrupted = True
    with busy():  # the finishing, too, completes before a Ctrl-C takes effect
        if history.stamps:
            observer.finish(slam)
        result = score.scored(history.result(source, slam))
        if history.stamps:
            result = slam.estimator.finish(result)
        result = world_map(result, slam)
        return replace(result, runtime_s=time.perf_counter() - start, interrupted=interrupted)


def world_map(result: RunResult, slam: LineSlam) -> RunResult:
    """``result`` with its map in the world: the landmarks' world forms and covariances, their
    extents, and the walls their observations covered, carried with the result's poses."""
    refs = slam.estimator.landmark_refs().reshape(-1, 2)
    local = np.asarray(result.landmarks_local, dtype=float).reshape(-1, 2)
    covs_local = np.asarray(result.landmark_covs_local, dtype=float).reshape(-1, 2, 2)
    m = world_walls(slam.walls, local, refs, covs_local, result.estimate, slam.T_robot_laser)
    lo, hi = slam.extents.arrays()
    extents = np.column_stack((lo, hi)) if len(lo) else np.zeros((0, 2))
    n = min(len(extents), len(local))
    return replace(
        result,
        landmarks=m["lines"],
        landmark_covs=m["covs"],
        extents=intervals_to_world(extents[:n], local[:n], refs[:n]),
        landmark_refs=refs,
        walls=m["segments"],
        wall_owner=m["owner"],
        wall_intervals=m["intervals"],
    )


class _History:
    """What a run reports of each step, gathered as the loop goes."""

    def __init__(self):
        self.stamps, self.est, self.cov, self.truth, self.seconds = [], [], [], [], []
        self.nis, self.dof, self.bias, self.bias_cov = [], [], [], []
        self.n_lines = 0

    def add(self, step, record, seconds: float) -> None:
        self.stamps.append(step.stamp)
        self.est.append(record.pose)
        self.cov.append(record.pose_cov)
        self.nis.append(record.nis)
        self.dof.append(record.nis_dof)
        self.bias.append(record.bias)
        self.bias_cov.append(record.bias_cov)
        self.seconds.append(seconds)
        self.n_lines += record.n_lines
        if step.truth_pose is not None:
            self.truth.append(step.truth_pose)

    def result(self, source, slam: LineSlam) -> RunResult:
        """The run as the estimator stood at its last step (before its ``finish``)."""
        estimator = slam.estimator
        n = len(self.stamps)
        lo, hi = slam.extents.arrays()
        biased = bool(self.bias) and self.bias[0].size > 0
        return RunResult(
            stamps=np.array(self.stamps),
            estimate=np.array(self.est).reshape(n, 3),
            estimate_cov=np.array(self.cov).reshape(n, 3, 3),
            truth=np.array(self.truth) if self.truth else None,
            odometry_poses=dead_reckoning(self.est[0], source.odometry[: max(0, n - 1)])
            if n
            else np.zeros((0, 3)),
            nis=np.array(self.nis, dtype=float),
            nis_dof=np.array(self.dof, dtype=int),
            landmarks=estimator.landmarks(),
            landmark_covs=estimator.landmark_covs(),
            landmarks_local=estimator.landmarks(),
            landmark_covs_local=estimator.landmark_covs(),
            extents=np.column_stack((lo, hi)) if estimator.n_landmarks else np.zeros((0, 2)),
            landmark_labels=np.full(estimator.n_landmarks, -1, dtype=int),
            association_correct=0,
            association_total=0,
            association_possible=0,
            runtime_s=0.0,
            lines_per_step=self.n_lines / max(1, n),
            bias=np.array(self.bias) if biased else None,
            bias_cov=np.array(self.bias_cov) if biased else None,
            bias_truth=source.bias_truth,
            step_seconds=np.array(self.seconds),
            front_end=None if slam.front_end is None else slam.front_end.report(),
            loop_closure=None if slam.loop_closer is None else slam.loop_closer.report(),
        )


@contextmanager
def _nothing():
    yield

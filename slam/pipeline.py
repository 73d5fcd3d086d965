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

from sensors.odometry import Odometry
from slam.evaluation.metrics import score_association
from slam.line_slam import LineSlam
from slam.core.models import motion
from slam.core.result import RunResult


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


def dead_reckoning(pose0: np.ndarray, odometry: list[Odometry]) -> np.ndarray:
    """(K + 1, 3) odometry integrated from the start pose."""
    poses = [np.asarray(pose0, dtype=float)]
    for o in odometry:
        poses.append(motion(poses[-1], o.delta)[0])
    return np.array(poses)


class _Interrupt:
    """Ctrl-C between steps stops the loop at once (a blocking read of the next scan ends);
    Ctrl-C while a step or the finishing runs is remembered and takes effect after it, so an
    estimator is never left half updated."""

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
    """Install the guard's SIGINT handler for the loop (main thread only: elsewhere Ctrl-C
    cannot arrive)."""
    if guard is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, guard.handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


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
    observer = NullObserver() if observer is None else observer
    stamps, est, cov, nis, dof, truth, bias, bias_cov, seconds = ([] for _ in range(9))
    labels: dict[int, int] = {}
    correct = total = possible = 0
    n_lines = 0
    interrupted = False
    start = time.perf_counter()
    try:
        for k, step in enumerate(source):
            with busy():
                t0 = time.perf_counter()
                record = slam.register_scan(step.odometry, step.scan)  # the recipe
                seconds.append(time.perf_counter() - t0)
                observer.on_step(k, step, record, slam)  # show
                stamps.append(step.stamp)  # record
                est.append(record.pose)
                cov.append(record.pose_cov)
                nis.append(record.nis)
                dof.append(record.nis_dof)
                bias.append(record.bias)
                bias_cov.append(record.bias_cov)
                n_lines += record.n_lines
                if step.truth_pose is not None:
                    truth.append(step.truth_pose)
                # simulation: the true wall of every beam is known (scored where the map updated)
                if step.wall_ids is not None and record.keyframe:
                    c, t, p = score_association(
                        record,
                        step.wall_ids,
                        source.wall_line_ids,
                        labels,
                        slam.association.min_match_length,
                    )
                    correct, total, possible = correct + c, total + t, possible + p
            if guard is not None and guard.requested:
                interrupted = True
                break
    except KeyboardInterrupt:
        if guard is None:
            raise
        interrupted = True
    with busy():  # the finishing, too, completes before a Ctrl-C takes effect
        if stamps:
            observer.finish(slam)
        estimator = slam.estimator
        L = estimator.n_landmarks
        lo, hi = slam.extents.arrays()
        n = len(stamps)
        result = RunResult(
            stamps=np.array(stamps),
            estimate=np.array(est).reshape(n, 3),
            estimate_cov=np.array(cov).reshape(n, 3, 3),
            truth=np.array(truth) if truth else None,
            odometry_poses=dead_reckoning(est[0], source.odometry[: max(0, n - 1)])
            if n
            else np.zeros((0, 3)),
            nis=np.array(nis, dtype=float),
            nis_dof=np.array(dof, dtype=int),
            landmarks=estimator.landmarks(),
            landmark_covs=estimator.landmark_covs(),
            extents=np.column_stack((lo, hi)) if L else np.zeros((0, 2)),
            landmark_labels=np.array([labels.get(j, -1) for j in range(L)], dtype=int),
            association_correct=correct,
            association_total=total,
            association_possible=possible,
            runtime_s=0.0,
            lines_per_step=n_lines / max(1, n),
            bias=np.array(bias) if bias and bias[0].size else None,
            bias_cov=np.array(bias_cov) if bias and bias[0].size else None,
            bias_truth=getattr(source, "bias_truth", None),
            step_seconds=np.array(seconds),
            front_end=None if slam.front_end is None else slam.front_end.report(),
            loop_closure=None if slam.loop_closer is None else slam.loop_closer.report(),
        )
        if n:
            result = estimator.finish(result)
        return replace(result, runtime_s=time.perf_counter() - start, interrupted=interrupted)


@contextmanager
def _nothing():
    yield

"""Mapping a stream of scans as they come: live from a scanner, or again from a recording.

:func:`map_live` runs the same pipeline as every other command over a
:class:`~slam.sources.LiveSource` (odometry from a pose follower, or a random walk), lets
Ctrl-C end the session without losing what was mapped, finishes the estimator, and reports the
session: scans, landmarks, processing time per scan and latency. A recording of a session
replayed through it gives the online map bit for bit.
"""

from __future__ import annotations

import time

import numpy as np

from features import ExtractionConfig, LineslamError, Scan, extract_lines
from slam.core.result import RunResult
from slam.line_slam import LineSlam
from slam.pipeline import Observers, run
from slam.sources import LiveSource


class LatencyObserver:
    """The time from a scan's arrival (``arrival()``, wall clock) to the end of its mapping."""

    def __init__(self, arrival):
        self.arrival = arrival
        self.latency: list[float] = []

    def on_step(self, k, step, record, slam) -> None:
        self.latency.append(time.time() - self.arrival())

    def finish(self, slam) -> None:
        pass


class StatusObserver:
    """A live status line (``write(text)``) at most once every ``every_s`` seconds; ``extra()``
    adds the caller's counters (for example the telegrams the driver dropped)."""

    def __init__(self, write, extra=lambda: "", every_s: float = 1.0):
        self.write, self.extra, self.every_s = write, extra, every_s
        self.last = time.monotonic()

    def on_step(self, k, step, record, slam) -> None:
        if time.monotonic() - self.last > self.every_s:
            self.last = time.monotonic()
            self.write(f"{k + 1} scans, {slam.estimator.n_landmarks} landmarks{self.extra()}")

    def finish(self, slam) -> None:
        pass


def warm_up(extraction: ExtractionConfig) -> None:
    """Load the compiled kernels now, not inside the first scan's processing time."""
    angles = np.linspace(-np.pi / 2, np.pi / 2, 361)
    extract_lines(Scan(angles, 2.0 / np.maximum(np.cos(angles), 0.2)), extraction)


def map_live(
    scans,
    slam: LineSlam,
    follower=None,
    odometry_model=None,
    observer=None,
    arrival=None,
) -> tuple[RunResult, dict]:
    """Map every scan of ``scans`` (an iterable of :class:`~features.Scan`) with ``slam``;
    ``follower`` (with ``pose_at(stamp)``) gives odometry, ``arrival()`` each scan's arrival
    time. Returns the finished result and the session's statistics."""
    warm_up(slam.extraction)
    latency = LatencyObserver(arrival) if arrival is not None else None
    link = LinkGuard(scans)
    source = LiveSource(link, follower, odometry_model)
    result = run(source, slam, Observers(latency, observer), interruptible=True)
    stats = session_statistics(result, latency)
    stats["link_error"] = link.error
    return result, stats


def session_scans(driver, count: int, on_telegram=None):
    """A live session's scans from a scanner's ``driver``: its handshake, then up to ``count``
    scans (``on_telegram`` sees each telegram). A handshake that fails fails as the link would,
    inside the stream, so that the session of no scan is still reported."""
    driver.start()
    yield from driver.scans(count, on_telegram=on_telegram)


class LinkGuard:
    """The scans of a link, until it fails: a read error or a lost device (``OSError``, which
    pyserial's errors are, or a driver's :class:`~features.LineslamError`) ends the stream as
    its end would, and :attr:`error` says what happened after how many scans (None while it
    has not failed). A session so ended is finished and reported like any other."""

    def __init__(self, scans):
        self.scans = scans
        self.count = 0
        self.error: str | None = None

    def __iter__(self):
        stream = iter(self.scans)
        while True:
            try:
                scan = next(stream)
            except StopIteration:
                return
            except (OSError, LineslamError) as exc:
                reason = " ".join(str(exc).split()) or type(exc).__name__
                self.error = f"the scanner's link failed after {self.count} scans: {reason}"
                return
            self.count += 1
            yield scan


def session_statistics(result: RunResult, latency: LatencyObserver | None = None) -> dict:
    """The numbers of a live session's ``summary.json``."""
    received = len(result.stamps)
    seconds = result.step_seconds
    return {
        "scans_received": received,
        "interrupted": result.interrupted,
        "landmarks": int(result.landmarks.shape[0]),
        "runtime_s": result.runtime_s,
        # the mean includes the first scan's one-off loading of the EKF's compiled kernels
        "mean_processing_ms": 1e3 * float(np.mean(seconds)) if received else None,
        "median_processing_ms": 1e3 * float(np.median(seconds)) if received else None,
        "latency_ms_median": 1e3 * float(np.median(latency.latency))
        if latency is not None and latency.latency
        else None,
        "pose": result.estimate[-1].tolist() if received else [0.0, 0.0, 0.0],
        "map": result.landmarks.tolist(),
        # each landmark's marginal covariance as the finished estimator reports it
        "map_covs": result.landmark_covs.tolist(),
    }

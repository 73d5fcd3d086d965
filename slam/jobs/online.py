"""Mapping a stream of scans as they come: live from a scanner, or again from a recording.

:func:`map_live` runs the same pipeline as every other command over a
:class:`~slam.sources.LiveSource` (odometry from a pose follower, or a random walk), lets
Ctrl-C end the session without losing what was mapped, finishes the estimator, and reports the
session: scans, landmarks, processing time per scan and latency. A recording of a session
replayed through it gives the online map bit for bit.
"""

from __future__ import annotations

import time
from contextlib import suppress

import numpy as np

from features import ExtractionConfig, LineslamError, Scan, extract_lines, one_line
from sensors.pls_driver import STREAM_TIMEOUT_S
from sensors.recording import ODOMETRY_MAX_AGE_S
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
    if follower is not None:
        steps = max(len(result.stamps) - 1, 0)
        stats["odometry_increments"] = source.followed
        if steps and not source.followed:
            stats["odometry_error"] = (
                f"no odometry reading matched the scans' times within "
                f"{ODOMETRY_MAX_AGE_S:g} s ({len(follower.poses)} read, {follower.malformed} "
                "malformed): mapped without odometry"
            )
    return result, stats


class RecordingFollower:
    """``follower`` (an :class:`~sensors.recording.OdometryFollower`) whose every pose given to
    a scan is recorded by ``recorder`` at the scan's stamp, so that the recording replays with
    the odometry the session mapped with (:class:`slam.sources.RecordedSession`)."""

    def __init__(self, follower, recorder):
        self.follower, self.recorder = follower, recorder

    @property
    def poses(self):
        return self.follower.poses

    @property
    def malformed(self) -> int:
        return self.follower.malformed

    def pose_at(self, stamp: float):
        pose = self.follower.pose_at(stamp)
        if pose is not None:
            self.recorder.odometry(pose, stamp)
        return pose


#: the keys of a session's statistics that say what failed, each only when it did: the
#: scanner's output that could not be stopped, a recording that stopped, an odometry source
#: none of whose readings was used
SESSION_WARNINGS = ("stop_error", "recording_error", "odometry_error")


def map_session(
    link: ScannerLink, slam: LineSlam, count: int, recorder=None, follower=None, observer=None
) -> tuple[RunResult, dict]:
    """A live session: up to ``count`` scans of ``link`` mapped by :func:`map_live` (every
    telegram to ``recorder``'s file when one is given), then the scanner's output stopped
    (after a session that was not interrupted and whose link did not fail) and the link and
    the recording closed. What fails after the mapping does not lose it: a stop the scanner
    does not answer and a recording that stopped (:class:`~sensors.recording.Recorder`) are
    sentences under :data:`SESSION_WARNINGS` in the statistics."""
    try:
        result, stats = map_live(
            link.scans(count, recorder.telegram if recorder is not None else None),
            slam,
            follower=follower,
            observer=observer,
            arrival=lambda: link.last_arrival,
        )
        if not stats["interrupted"] and stats["link_error"] is None:
            try:  # a scanner that does not answer now still leaves the session mapped
                link.driver.stop()
            except (OSError, LineslamError) as exc:
                stats["stop_error"] = f"the scanner's output could not be stopped: {one_line(exc)}"
    finally:
        with suppress(OSError):  # a device that is gone cannot be closed cleanly: nothing is lost
            link.driver.close()
        if recorder is not None:
            recorder.close()
    if recorder is not None and recorder.error is not None:
        stats["recording_error"] = recorder.error
    return result, stats


class ScannerLink:
    """A live session's scanner: the driver ``open_driver()`` gives (opened now: a port that
    cannot be opened is an error before the session), its handshake and its scans. When the
    link fails (a read error, a lost device: ``OSError`` or a driver's
    :class:`~features.LineslamError`; or a scanner that falls silent, no scan for
    :data:`~sensors.pls_driver.STREAM_TIMEOUT_S` before the count is reached) and
    ``reconnect_s`` > 0, the port is opened again every ``retry_s`` seconds for up to
    ``reconnect_s`` seconds (a USB adapter that re-enumerates comes back under the same name,
    a ``/dev/serial/by-id`` link), the handshake is done again, and the scans go on;
    otherwise, or when no scanner answers in that time, the failure stands.
    :attr:`reconnects` counts the links reopened; :attr:`dropped` and :attr:`telegrams_lost`
    add up every driver's counters."""

    def __init__(self, open_driver, reconnect_s: float = 0.0, retry_s: float = 0.5):
        if not (reconnect_s >= 0.0 and retry_s > 0.0):
            raise LineslamError(f"--reconnect takes seconds >= 0, got {reconnect_s}")
        self.open_driver, self.reconnect_s, self.retry_s = open_driver, reconnect_s, retry_s
        self.driver = open_driver()
        self.reconnects = 0
        self._closed: list = []  # the drivers of links that failed

    def scans(self, count: int, on_telegram=None):
        """Up to ``count`` scans: the handshake, then the stream, across reconnections. A
        handshake that fails fails as the link would, inside the stream, so that a session of
        no scan is still reported."""
        produced = 0
        self.driver.start()
        while True:
            try:
                for scan in self.driver.scans(count - produced, on_telegram=on_telegram):
                    produced += 1
                    yield scan
                if produced >= count:
                    return
                # the stream ended before its count: the scanner went silent (its power, its
                # cable, a scanner that stopped sending), a failure of the link like any other
                raise LinkLost(f"the scanner sent no scan for {STREAM_TIMEOUT_S:g} s")
            except (OSError, LineslamError) as exc:
                if self.reconnect_s <= 0.0:
                    raise
                self._reopen(exc)

    def _reopen(self, failure: Exception) -> None:
        with suppress(OSError):
            self.driver.close()
        deadline = time.monotonic() + self.reconnect_s
        while True:
            time.sleep(self.retry_s)
            try:
                driver = self.open_driver()
            except (OSError, LineslamError):
                driver = None
            if driver is not None:
                try:
                    driver.start()
                except (OSError, LineslamError):
                    with suppress(OSError):
                        driver.close()
                else:
                    self._closed.append(self.driver)
                    self.driver = driver
                    self.reconnects += 1
                    return
            if time.monotonic() >= deadline:
                reason = one_line(failure)
                raise LinkLost(f"{reason}; no scanner answered within {self.reconnect_s:g} s")

    @property
    def drivers(self) -> list:
        return [*self._closed, self.driver]

    @property
    def dropped(self) -> dict:
        total: dict = {}
        for driver in self.drivers:
            for cause, n in {**driver.parser.dropped, **driver.dropped}.items():
                total[cause] = total.get(cause, 0) + n
        return total

    @property
    def telegrams_lost(self) -> int:
        return sum(driver.telegrams_lost for driver in self.drivers)

    @property
    def last_arrival(self) -> float:
        return self.driver.last_arrival

    def report(self) -> dict:
        """The link's numbers for a session's ``summary.json``."""
        dropped = self.dropped
        return {
            "telegrams_lost": self.telegrams_lost,
            "garbage_bytes": dropped.get("garbage_bytes", 0),
            "telegrams_dropped": dropped,
            "reconnects": self.reconnects,
        }


class LinkLost(LineslamError):
    """A scanner's link that failed and did not come back."""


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
                self.error = f"the scanner's link failed after {self.count} scans: {one_line(exc)}"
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

"""The live view of a command (``run``, ``replay``, ``online``): where its recording goes and
the observer that sends it as the run maps.

:class:`ViewerOptions` says where: ``--rrd FILE`` writes the file as it goes (watched by
:class:`viz.rrd_guard.RrdGuard`, so a killed session's file still verifies), ``--spawn`` opens a
viewer, ``--connect URL`` sends to a running one, ``--serve [PORT]`` serves the recording over gRPC
for viewers to connect to; any of them at once. ``--view-rate`` caps the sends a second
(:mod:`viz.live`)."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from dataclasses import dataclass

from slam.core.statistics import chi2_band
from slam.evaluation.metrics import step_metrics


@dataclass(frozen=True)
class ViewerOptions:
    """Where a command's recording goes: ``rrd`` a file written as it goes, ``spawn`` a viewer
    opened for it, ``connect`` a running viewer's URL, ``serve`` a gRPC port for viewers (any
    of them at once); ``view_rate`` the most sends a second (0: every scan)."""

    rrd: str | None = None
    spawn: bool = False
    connect: str | None = None
    serve: int | None = None
    view_rate: float = 30.0

    @property
    def watching(self) -> bool:
        """Whether a recording or a viewer was asked for."""
        return bool(self.rrd or self.spawn or self.connect or self.serve is not None)


class LiveView:
    """The recording of one run, its sinks opened now, and :attr:`observer` to hand the
    pipeline. :meth:`close` sends the finished run and closes everything (a sink that could not
    take everything is a one-line warning, not an error: the run's own outputs come first);
    ``seconds`` is what the view cost (observer and closing)."""

    def __init__(
        self, options: ViewerOptions, prefix: str, bias=False, walls=None, announce=sys.stderr
    ):
        from viz.live import LiveObserver
        from viz.rerun_log import Recording, blueprint
        from viz.rrd_guard import RrdGuard

        self.guard = RrdGuard(options.rrd) if options.rrd else None  # before the file is opened
        try:
            self.recording = Recording(
                rrd_path=options.rrd,
                spawn=options.spawn,
                connect=options.connect,
                serve=options.serve,
                blueprint=blueprint([prefix], bias),
            )
        except BaseException:
            if self.guard is not None:
                self.guard.release()
            raise
        if self.recording.url is not None and announce is not None:
            print(f"viewers connect with: rerun --connect {self.recording.url}", file=announce)
        self.recording.warm_up()
        if walls is not None:
            self.recording.log_walls(prefix, walls)
        self.observer = LiveObserver(
            self.recording, prefix, step_metrics, chi2_band(3), rate_hz=options.view_rate
        )
        self.seconds = 0.0

    def close(self, result=None) -> None:
        """Send the finished run (its final trajectories and map) if there is one, then close
        the recording (the file's footer) and end the file's watch."""
        import time

        start, before = time.perf_counter(), self.observer.seconds
        try:
            if result is not None:
                self.observer.log_result(result)
        finally:
            problem = self.recording.close()  # never raises; the footer is written
            if self.guard is not None:
                self.guard.release()
            if problem is not None:
                print(
                    f"lineslam: the live view could not send everything: {problem}", file=sys.stderr
                )
        self.seconds = before + time.perf_counter() - start


@contextmanager
def closed_if_failed(view: LiveView | None):
    """Around the mapping: if it fails (or is interrupted), close ``view`` — what was sent is
    kept and the file gets its footer — and let the failure go on."""
    try:
        yield
    except BaseException:
        if view is not None:
            view.close()
        raise


def open_live_view(
    options: ViewerOptions, prefix: str, bias: bool = False, walls=None
) -> LiveView | None:
    """The live view ``options`` ask for, or None."""
    return LiveView(options, prefix, bias, walls) if options.watching else None

"""The live view: what is sent while a run maps, how often, and a killed session's file."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from viz.live import LiveObserver, thin


def read_chunks(path):
    from rerun.chunk import RrdReader

    return RrdReader(str(path)).stream().to_chunks()


def entity_rows(chunks, entity) -> dict[int, int]:
    """{step: number of instances} of ``entity``'s rows (one strip or point per instance)."""
    out = {}
    for c in chunks:
        if c.entity_path == entity:
            rb = c.to_record_batch()
            name = next(n for n in rb.schema.names if n.endswith((":strips", ":positions")))
            steps, values = rb.column("step").to_pylist(), rb.column(name).to_pylist()
            for step, value in zip(steps, values, strict=True):
                out[step] = len(value)
    return out


class FakeRecording:
    """Records the calls the observer makes."""

    def __init__(self, clock=None, cost=0.0):
        self.calls: list[tuple[str, dict]] = []
        self.times: list[float] = []  # the clock at each call
        self.clock, self.cost = clock, cost

    def _call(self, name, trace):
        self.calls.append((name, trace))
        if self.clock is not None:
            self.times.append(self.clock.t)
            self.clock.t += self.cost  # sending takes time

    def log_scans(self, prefix, trace):
        self._call("scans", trace)

    def log_observations(self, prefix, trace):
        self._call("observations", trace)

    def log_bias_truth(self, prefix, steps, truth):
        self._call("bias_truth", {"step": steps, "truth": truth})

    def log_metrics(self, prefix, trace):
        self._call("metrics", trace)

    def log_maps(self, prefix, trace):
        self._call("maps", trace)

    def log_trajectories(self, prefix, trace):
        self._call("trajectories", trace)

    def log_bias(self, prefix, trace):
        self._call("bias", trace)

    def sent(self, name):
        return [t for n, t in self.calls if n == name]


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def corridor(steps=40, seed=3, backend="ekf"):
    from scenarios.library import build_scenario
    from slam.line_slam import SlamConfig, build_line_slam
    from slam.sources import SimulatedSource

    source = SimulatedSource(build_scenario("corridor"), seed=seed, steps=steps)
    slam = build_line_slam(SlamConfig(backend=backend), source.pose0, source.T_robot_laser)
    return source, slam


class paced:  # noqa: N801  (reads as a function)
    """The source's steps with the fake clock advanced by ``period`` before each."""

    def __init__(self, source, clock, period):
        self.source, self.clock, self.period = source, clock, period

    def __getattr__(self, name):
        return getattr(self.source, name)

    def __iter__(self):
        for step in self.source:
            self.clock.t += self.period
            yield step


def observer(recording, clock, **kw):
    from slam.core.statistics import chi2_band
    from slam.evaluation.metrics import step_metrics

    return LiveObserver(recording, "inflated", step_metrics, chi2_band(3), clock=clock, **kw)


def test_sends_are_capped_by_the_rate_and_every_steps_metrics_still_arrive():
    """A 25 Hz scanner (a step every 0.04 s) watched at 10 Hz: a send at most every 0.1 s,
    that is at steps 0, 3, 6, ... (0.12 s apart); the metrics series has every step once."""
    from slam.pipeline import run

    source, slam = corridor(steps=31)
    clock = Clock()
    rec = FakeRecording()
    live = observer(rec, clock, rate_hz=10.0)
    run(paced(source, clock, 0.04), slam, live)
    sent = [t["step"][-1] for t in rec.sent("scans")]
    assert sent == list(range(0, 31, 3))  # 30 is both due and the last step
    # every step is sent once, scans with the next send, metrics with the next detail send
    for layer in ("scans", "observations", "metrics"):
        steps = np.concatenate([t["step"] for t in rec.sent(layer)])
        np.testing.assert_array_equal(steps, np.arange(31))
    # the map goes with a send when it changed: with every scan a keyframe, with every send
    assert [t["map_step"][0] for t in rec.sent("maps")] == sent
    assert live.sends == len(sent) + 1  # and the final one, of what remained
    # detail (metrics, observations) at most once a second of the clock, and at the end
    detail = [t["step"][-1] for t in rec.sent("metrics")]
    assert len(detail) == 3 and detail[-1] == 30  # 0 s, 1.08 s, the end (1.2 s)


def test_sending_takes_at_most_its_budget_of_the_wall_clock():
    """Each entity sent costs 0.0125 s of (fake) clock; with a 10 % budget a send that took
    c waits 9c more before the next, so over 101 steps at 0.04 s the sends take at most a
    tenth of the time (the final send of the last step on top)."""
    from slam.pipeline import run

    source, slam = corridor(steps=101)
    clock = Clock()
    rec = FakeRecording(clock, cost=0.0125)
    live = observer(rec, clock, rate_hz=30.0, budget=0.1)
    run(paced(source, clock, 0.04), slam, live)
    starts = [t for (name, _), t in zip(rec.calls, rec.times, strict=True) if name == "scans"]
    ends = []  # the clock after each send's last call
    for i, start in enumerate(starts):
        later = starts[i + 1] if i + 1 < len(starts) else np.inf
        ends.append(max(t for t in rec.times if start <= t < later) + rec.cost)
    assert len(starts) > 5
    for i in range(len(starts) - 2):  # the last send is the final one, due whatever the rate
        cost = ends[i] - starts[i]
        assert starts[i + 1] - starts[i] >= cost / 0.1 - 1e-9
    assert live.seconds == pytest.approx(rec.cost * len(rec.calls))
    assert live.seconds <= 0.1 * clock.t + 0.05


def test_every_scan_is_sent_at_rate_zero_and_the_record_is_what_the_trace_keeps():
    """rate 0: every step; the values sent are those the after-the-run trace keeps."""
    from slam.pipeline import Observers, run
    from viz.trace import TraceObserver

    source, slam = corridor(steps=12)
    rec = FakeRecording()
    trace = TraceObserver(map_every=1)
    live = observer(rec, time.perf_counter, rate_hz=0)
    run(source, slam, Observers(trace, live))
    sent = rec.sent("scans")
    assert [list(t["step"]) for t in sent] == [[k] for k in range(12)]
    for k, t in enumerate(sent):
        np.testing.assert_array_equal(t["scan_points"][0], trace.data["scan_points"][k])
        np.testing.assert_array_equal(t["line_classes"][0], trace.data["line_classes"][k])
    obs = rec.sent("observations")
    for k, t in enumerate(obs):
        np.testing.assert_array_equal(t["obs_world"][0], trace.data["obs_world"][k])
    maps = rec.sent("maps")
    np.testing.assert_array_equal(maps[-1]["map_lines"][0], trace.data["map_lines"][-1])


def test_the_trajectory_is_thinned_to_its_cap_with_both_ends_kept():
    path = np.column_stack((np.arange(10_001.0), np.zeros(10_001), np.zeros(10_001)))
    thinned = thin(path, 2000)
    assert len(thinned) <= 2000
    assert thinned[0, 0] == 0 and thinned[-1, 0] == 10_000
    assert np.all(np.diff(thinned[:, 0]) > 0)
    assert thin(path[:5], 2000) is not None and len(thin(path[:5], 2000)) == 5


def test_an_in_memory_recording_holds_the_first_map_before_the_run_ends(tmp_path):
    """Read back mid-run (after step 20 of 40), the recording already holds the map as it
    stood at a sent step: as many segments as the map had walls then (at least one per
    landmark)."""
    from slam.pipeline import Observers, run
    from viz.rerun_log import Recording

    source, slam = corridor(steps=40)
    recording = Recording(memory=True)
    live = observer(recording, time.perf_counter, rate_hz=0)
    landmarks = {}
    seen = {}

    class Count:
        def on_step(self, k, step, record, slam):
            landmarks[k] = len(slam.map_snapshot()["map_lines"])
            assert landmarks[k] >= slam.estimator.n_landmarks
            if k == 20:  # mid-run: what has the sink received?
                recording.stream.flush()
                path = tmp_path / "mid.rrd"
                path.write_bytes(recording.memory.drain_as_bytes())
                seen.update(entity_rows(read_chunks(path), "/inflated/world/map/lines"))

        def finish(self, slam):
            pass

    run(source, slam, Observers(live, Count()))
    assert seen and max(seen) == 20
    assert all(seen[k] == landmarks[k] for k in seen) and seen[20] > 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
# the test reads the server's file while it is being written: it has no footer yet
@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_an_online_session_reaches_a_grpc_server_while_it_maps(tmp_path, capsys):
    """``lineslam emulate`` (the corridor at 25 Hz) -> ``online --connect`` a viewer-less
    gRPC server (``rerun --save``): the server holds the session's map before the session
    (75 scans, 3 s) ends."""
    from rerun.chunk import RrdReader  # noqa: F401  (read_chunks uses it)

    from slam.cli import main

    port = free_port()
    received, link = tmp_path / "received.rrd", tmp_path / "pls0"
    rerun = Path(sys.executable).with_name("rerun")
    server = subprocess.Popen(  # the rerun wrapper starts the server as its child
        [str(rerun), "--save", str(received), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    emulate = [sys.executable, "-m", "slam.cli", "emulate", "--scenario", "corridor"]
    emulator = subprocess.Popen(
        [*emulate, "--baud", "500000", "--link", str(link)], stdout=subprocess.PIPE, text=True
    )
    first_map = []
    done = threading.Event()

    def watch():
        while not done.is_set():
            if received.exists() and received.stat().st_size > 0:
                try:
                    rows = entity_rows(read_chunks(received), "/live/world/map/lines")
                except Exception:  # a message still being written
                    rows = {}
                if any(rows.values()):
                    first_map.append((time.monotonic(), min(k for k, n in rows.items() if n)))
                    return
            time.sleep(0.2)

    watcher = threading.Thread(target=watch, daemon=True)
    try:
        assert "lineslam emulate" in emulator.stdout.readline()
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        watcher.start()
        args = ["online", "--port", str(link), "--baud", "500000", "--scans", "75"]
        assert main([*args, "--backend", "ekf", "--connect", url, "--quiet", "--json"]) == 0
        ended = time.monotonic()
        done.set()
        watcher.join(5)
    finally:
        emulator.terminate()
        emulator.communicate(timeout=10)
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(10)
    summary = json.loads(capsys.readouterr().out)
    assert summary["scans_received"] == 75 and summary["landmarks"] > 0
    assert first_map, "the server received no map"
    seen_at, step = first_map[0]
    assert seen_at < ended  # before the session ended
    assert step < 74  # a map of the session in progress, not only the final one


@pytest.mark.slow
def test_a_session_killed_with_sigkill_leaves_a_recording_that_verifies(tmp_path):
    """``kill -9`` mid-run: the watcher gives the file its footer; ``rerun rrd verify``
    accepts it and it holds the scans sent before the kill."""
    from viz.rrd_guard import has_footer

    rrd = tmp_path / "killed.rrd"
    lineslam = Path(sys.executable).with_name("lineslam")
    proc = subprocess.Popen(
        [str(lineslam), "run", "--scenario", "corridor-loop", "--rrd", str(rrd), "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    while (not rrd.exists() or rrd.stat().st_size < 100_000) and time.monotonic() < deadline:
        assert proc.poll() is None, "the run ended before it could be killed"
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    assert not has_footer(rrd)  # mid-run: the file has no footer yet
    proc.kill()  # SIGKILL: no chance to write the footer
    proc.wait(10)
    while not has_footer(rrd) and time.monotonic() < deadline:
        time.sleep(0.1)
    rerun = Path(sys.executable).with_name("rerun")
    verified = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True)
    assert verified.returncode == 0, verified.stderr
    scans = entity_rows(read_chunks(rrd), "/inflated/world/scan")
    assert len(scans) >= 2 and all(n > 0 for n in scans.values())


def test_a_second_session_cannot_write_the_same_file_and_a_finished_file_is_kept(tmp_path):
    """The file is locked while a session writes it; after a normal close the watcher leaves
    it as it was (the footer is there)."""
    from features import LineslamError
    from slam.jobs.live_view import LiveView, ViewerOptions
    from viz.rrd_guard import has_footer

    rrd = tmp_path / "one.rrd"
    args = ViewerOptions(rrd=str(rrd))
    first = LiveView(args, "inflated")
    with pytest.raises(LineslamError, match="being written by another session"):
        LiveView(args, "inflated")
    first.close()
    assert has_footer(rrd)
    size, inode = rrd.stat().st_size, rrd.stat().st_ino
    second = LiveView(args, "inflated")  # free again
    second.close()
    assert has_footer(rrd) and rrd.stat().st_ino == inode and rrd.stat().st_size >= size - 10**6


def test_a_viewer_that_never_answers_is_a_warning_and_the_outputs_are_written(tmp_path, capsys):
    from slam.cli import main

    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    dead = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    argv = ["run", "--scenario", "corridor", "--steps", "20", "--connect", dead]
    assert main([*argv, "--rrd", str(rrd), "--out", str(out), "--json"]) == 0
    captured = capsys.readouterr()
    assert "could not send everything" in captured.err and "Traceback" not in captured.err
    assert json.loads(captured.out)["steps"] == 20
    assert (out / "summary.json").is_file() and (out / "map.png").is_file()
    from viz.rrd_guard import has_footer

    assert has_footer(rrd) and len(entity_rows(read_chunks(rrd), "/inflated/world/scan")) == 20


@pytest.mark.parametrize("backend", ["isam2", "ekf"])
def test_the_trajectory_sent_is_the_path_as_it_stands_now(backend):
    """A smoother's past poses move as it maps (a closed loop bends them most): the path the
    live view draws is its current estimate of every step, not each pose as it was reported;
    a filter's path is what it reported."""
    from slam.pipeline import run

    source, slam = corridor(steps=40, backend=backend)
    rec = FakeRecording()
    run(source, slam, observer(rec, time.perf_counter, rate_hz=0))
    sent = rec.sent("trajectories")[-1]["trajectory_estimate"]
    reported = np.concatenate([t["pose"] for t in rec.sent("scans")])  # as at each step
    assert sent.shape == reported.shape == (40, 3)
    if backend == "ekf":
        np.testing.assert_array_equal(sent, reported)
        return
    now = np.array([slam.estimator.pose_at(k) for k in range(40)])
    np.testing.assert_array_equal(sent, now)
    # iSAM2 re-smooths its past poses: some have moved by more than 1 mm since reported
    assert np.max(np.hypot(*(sent[:-1, :2] - reported[:-1, :2]).T)) > 1e-3

"""Benchmark of the live view: from a telegram's last byte to a viewer holding the map.

``lineslam emulate`` streams the office at 25 Hz over a pty at 500 kbaud with its odometry as
CARMEN lines; this process maps it as ``lineslam online --backend ekf --odometry carmen:FILE``
does (driver, default front end and keyframes) and
sends the live view with ``--connect`` to a viewer-less gRPC server (``rerun --save FILE``),
standing in for the viewer. A small watcher process notes the wall-clock time of every growth
of the server's file (polled every 2 ms); afterwards each noted prefix of the file is read back
to find when each step's scan and map were first held.

Reported (medians over the scans of a session, median over ``--repeats`` sessions):
- **map latency**: for each scan that updated the map (a keyframe), from its telegram's last
  byte to the server holding a map snapshot of that step or a later one;
- **scan latency**: the same for every scan sent to the view, its ``world/scan`` entity;
- the mapping's own latency (last byte -> map updated) with and without the view.

Writes the ``viz.live`` section of ``benchmarks/results.json``.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_features import RESULTS, write_section

WATCH = """
import os, sys, time
path, last = sys.argv[1], -1
while True:
    try:
        size = os.stat(path).st_size
    except FileNotFoundError:
        size = -1
    if size != last:
        print(time.time(), size, flush=True)
        last = size
    time.sleep(0.002)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Arrivals:
    """Each step's telegram arrival (wall clock) and whether it updated the map."""

    def __init__(self, driver):
        self.driver = driver
        self.arrival: dict[int, float] = {}
        self.keyframe: dict[int, bool] = {}

    def on_step(self, k, step, record, slam) -> None:
        self.arrival[k] = self.driver.last_arrival
        self.keyframe[k] = bool(record.keyframe)

    def finish(self, slam) -> None:
        pass


def session(link: Path, odometry: Path, scans: int, url: str | None):
    """One online session over ``link`` with the emulator's odometry, viewed at ``url`` (or
    not viewed)."""
    from sensors.pls_driver import PLSDriver
    from slam.cli import _config, _live_slam, build_parser
    from slam.cli.commands import _viewer
    from slam.jobs.live_view import open_live_view
    from slam.jobs.online import map_live
    from slam.pipeline import Observers

    argv = ["online", "--port", str(link), "--baud", "500000", "--backend", "ekf"]
    argv += ["--odometry", f"carmen:{odometry}"]
    args = build_parser().parse_args([*argv, *(["--connect", url] if url else [])])
    from sensors.recording import OdometryFollower

    slam = _live_slam(_config(args))
    follower = OdometryFollower(str(odometry))
    driver = PLSDriver(str(link), baud=500000)
    arrivals = Arrivals(driver)
    view = open_live_view(_viewer(args), "live")
    try:
        driver.start()
        observer = Observers(arrivals, view and view.observer)
        result, stats = map_live(
            driver.scans(scans),
            slam,
            follower=follower,
            observer=observer,
            arrival=lambda: driver.last_arrival,
        )
        driver.stop()
    finally:
        driver.close()
        if view is not None:
            view.close(result)
    return stats, arrivals, view


def held_steps(path: Path, size: int, entity: str) -> set[int]:
    """The steps of ``entity`` in the first ``size`` bytes of the rrd at ``path``."""
    from rerun.chunk import RrdReader

    prefix = path.with_suffix(".prefix.rrd")
    with open(path, "rb") as f:
        prefix.write_bytes(f.read(size))
    steps: set[int] = set()
    try:
        for c in RrdReader(str(prefix)).stream().to_chunks():
            if c.entity_path == entity:
                steps.update(c.to_record_batch().column("step").to_pylist())
    except Exception:  # a prefix without one complete message
        pass
    return steps


def first_held(path: Path, growth: list[tuple[float, int]], entity: str) -> dict[int, float]:
    """{step: the first time the server's file held ``entity`` at that step}."""
    import warnings

    first: dict[int, float] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # prefixes have no footer, by construction
        for t, size in growth:
            if size <= 0:
                continue
            for k in held_steps(path, size, entity):
                first.setdefault(k, t)
    return first


def latencies(first: dict[int, float], arrivals: Arrivals, only=None) -> list[float]:
    """Per step (``only`` those), from its arrival to the first held snapshot of a step at or
    after it."""
    held = sorted(first.items())
    out = []
    for k, arrived in arrivals.arrival.items():
        if only is not None and not only(k):
            continue
        later = [t for j, t in held if j >= k]
        if later:
            out.append(min(later) - arrived)
    return out


def viewed_session(tmp: Path, link: Path, odometry: Path, scans: int, rerun: Path) -> dict:
    port = free_port()
    received = tmp / f"received-{port}.rrd"
    server = subprocess.Popen(  # the rerun wrapper starts the server as its child
        [str(rerun), "--save", str(received), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    watcher = subprocess.Popen(
        [sys.executable, "-c", WATCH, str(received)], stdout=subprocess.PIPE, text=True
    )
    try:
        time.sleep(1.0)  # the server listening
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        stats, arrivals, view = session(link, odometry, scans, url)
        time.sleep(1.0)  # the last messages written
    finally:
        watcher.terminate()
        out, _ = watcher.communicate(timeout=10)
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(10)
    growth = [(float(t), int(s)) for t, s in (line.split() for line in out.splitlines())]
    maps = first_held(received, growth, "/live/world/map/lines")
    scans_held = first_held(received, growth, "/live/world/scan")
    map_latency = latencies(maps, arrivals, only=lambda k: arrivals.keyframe[k])
    scan_latency = latencies(scans_held, arrivals, only=lambda k: k in scans_held)
    return {
        "scans": stats["scans_received"],
        "keyframes": int(sum(arrivals.keyframe.values())),
        "sends": view.observer.sends,
        "map_latency_ms_median": 1e3 * statistics.median(map_latency),
        "map_latency_ms_p90": 1e3 * float(np.percentile(map_latency, 90)),
        "scan_latency_ms_median": 1e3 * statistics.median(scan_latency),
        "mapping_latency_ms_median": stats["latency_ms_median"],
        "view_seconds_per_scan_ms": 1e3 * view.seconds / max(stats["scans_received"], 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=375, help="scans per session (15 s)")
    parser.add_argument("--repeats", type=int, default=3)
    opts = parser.parse_args()
    rerun = Path(sys.executable).with_name("rerun")
    viewed, plain = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        link, odometry = tmp / "pls", tmp / "odometry.log"
        emulator = subprocess.Popen(
            [sys.executable, "-m", "slam.cli", "emulate", "--scenario", "office"]
            + ["--baud", "500000", "--link", str(link), "--odometry-out", str(odometry)],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            emulator.stdout.readline()
            for _ in range(opts.repeats):
                viewed.append(viewed_session(tmp, link, odometry, opts.scans, rerun))
                stats, _, _ = session(link, odometry, opts.scans, None)
                plain.append(stats["latency_ms_median"])
                print(viewed[-1], f"without the view: {plain[-1]:.2f} ms", flush=True)
        finally:
            emulator.terminate()
            emulator.wait(10)

    def median(key):
        return statistics.median(v[key] for v in viewed)

    section = {
        "setup": f"emulator office 25 Hz, 500 kbaud, EKF, {opts.scans} scans, "
        f"--connect a rerun --save gRPC server; medians of {opts.repeats} sessions",
        "map_latency_ms_median": median("map_latency_ms_median"),
        "map_latency_ms_p90": median("map_latency_ms_p90"),
        "scan_latency_ms_median": median("scan_latency_ms_median"),
        "mapping_latency_ms_median_viewed": median("mapping_latency_ms_median"),
        "mapping_latency_ms_median_not_viewed": statistics.median(plain),
        "view_ms_per_scan_median": median("view_seconds_per_scan_ms"),
        "sessions": viewed,
    }
    print(
        f"live view: telegram -> server holds the map {section['map_latency_ms_median']:.1f} ms "
        f"median (p90 {section['map_latency_ms_p90']:.1f}), its scan "
        f"{section['scan_latency_ms_median']:.1f} ms; mapping latency "
        f"{section['mapping_latency_ms_median_viewed']:.2f} ms viewed, "
        f"{section['mapping_latency_ms_median_not_viewed']:.2f} ms not"
    )
    write_section(RESULTS, "viz.live", section)


if __name__ == "__main__":
    main()

"""End to end over a real pseudo-terminal: emulator <-> pyserial driver."""

from __future__ import annotations

import numpy as np
import pytest

from sensors.emulator import Emulator
from sensors.pls_driver import DriverError, PLSDriver


def scan_source(n, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        ranges = np.round(1.0 + rng.uniform(0, 20, 361), 2)
        ranges[rng.integers(361, size=5)] = np.nan  # no returns
        yield ranges


def link(faults, n=200, seed=1):
    emulator = Emulator(
        scan_source(n, seed), baud=500000, faults=faults, seed=seed, scan_period=0.002
    )
    emulator.start()
    driver = PLSDriver(emulator.path, baud=500000, timeout=0.3, retries=5)
    return emulator, driver


def same(a, b):
    return np.array_equal(np.isnan(a), np.isnan(b)) and np.allclose(
        a[~np.isnan(a)], b[~np.isnan(b)]
    )


@pytest.mark.slow
def test_received_scans_equal_the_emulators():
    emulator, driver = link(0.0)
    try:
        driver.start()
        got = list(driver.scans(150))
        driver.stop()
    finally:
        driver.close()
        emulator.close()
    assert len(got) == 150
    assert all(same(g.ranges, s) for g, s in zip(got, emulator.sent, strict=False))
    assert all(v == 0 for v in driver.dropped.values())
    assert np.all(np.diff([g.stamp for g in got]) > 0)


@pytest.mark.slow
def test_with_faults_no_corrupted_scan_is_accepted_and_drops_are_counted():
    emulator, driver = link(0.1, n=300, seed=5)
    try:
        driver.start()  # may meet an injected NAK: the driver retries
        got = list(driver.scans(200, timeout=3.0))
    finally:
        driver.close()
        emulator.close()
    # every accepted scan is a clean one, in order: the corrupted ones never reach the caller,
    # and no clean one is lost (every lost telegram was an injected fault)
    assert len(got) == min(200, len(emulator.sent))
    assert all(same(g.ranges, s) for g, s in zip(got, emulator.sent, strict=False))
    assert emulator.injected["corrupted"] > 0
    assert driver.dropped["bad_crc"] + driver.dropped["garbage_bytes"] > 0


def test_a_port_that_cannot_be_opened_is_a_clear_error():
    with pytest.raises(DriverError, match="cannot open"):
        PLSDriver("/dev/does-not-exist")


def test_emulate_command_serves_a_driver_through_its_link(tmp_path):
    import subprocess
    import sys

    link = tmp_path / "pls0"
    cmd = [
        sys.executable,
        "-m",
        "slam.cli",
        "emulate",
        "--scenario",
        "corridor",
        "--baud",
        "38400",
        "--link",
        str(link),
        "--odometry-out",
        str(tmp_path / "odom.log"),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        assert "lineslam emulate" in proc.stdout.readline()
        driver = PLSDriver(str(link), baud=38400)
        try:
            driver.start()
            scans = list(driver.scans(5))
            driver.stop()
        finally:
            driver.close()
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    assert len(scans) == 5 and all(s.n_beams == 361 for s in scans)
    # the corridor's walls are within 50 m: most beams return
    assert np.mean(np.isfinite(scans[0].ranges)) > 0.5
    assert "sent" in out and not link.exists()
    # one CARMEN ODOM line per scan sent: the laser's dead reckoning from its true start pose
    from scenarios.library import build_scenario

    odom = [ln.split() for ln in (tmp_path / "odom.log").read_text().splitlines()]
    assert len(odom) >= 5 and all(f[0] == "ODOM" and len(f) == 10 for f in odom)
    xyt = np.array([[float(v) for v in f[1:4]] for f in odom])
    start = build_scenario("corridor").laser_poses(build_scenario("corridor").path.sample(0.04)[1])
    np.testing.assert_allclose(xyt[0], start[0].as_array(), atol=1e-6)  # printed to 1e-6
    # 40 ms apart at walking speed: a few cm per scan, never a jump
    assert np.all(np.hypot(*np.diff(xyt[:, :2], axis=0).T) < 0.1)


def test_online_mapping_with_a_recording_that_replays_bit_for_bit(tmp_path, capsys):
    """Emulator -> driver -> EKF for 60 scans, recorded, the laser mounted 0.2 m ahead and
    turned 5°; the replay gives the same map (the recording keeps the mount)."""
    import json
    import threading

    from scenarios.library import build_scenario
    from sensors.simulated_pls import SimulatedPLS
    from slam.cli import main

    scenario = build_scenario("corridor")
    stamps, poses = scenario.path.sample(0.04)
    sim = SimulatedPLS(scenario.scanner)
    rng = np.random.default_rng(0)
    laser = scenario.laser_poses(poses)
    scans = (
        sim.measure(scenario.world.walls, p, rng, float(t)).scan.ranges
        for t, p in zip(stamps, laser, strict=True)
    )
    emulator = Emulator(scans, baud=500000, scan_period=0.002)
    threading.Thread(target=emulator.serve, daemon=True).start()
    record = tmp_path / "session.rec"
    try:
        assert (
            main(
                [
                    "online",
                    "--port",
                    emulator.path,
                    "--baud",
                    "500000",
                    "--scans",
                    "60",
                    "--record",
                    str(record),
                    "--mount",
                    "0.2,-0.05,5",
                    "--backend",
                    "ekf",
                    "--quiet",
                    "--json",
                ]
            )
            == 0
        )
    finally:
        emulator.close()
    online = json.loads(capsys.readouterr().out)
    assert online["scans_received"] == 60 and online["landmarks"] >= 2
    assert online["mount"] == [0.2, -0.05, pytest.approx(np.radians(5.0))]
    assert online["telegrams_lost"] == 0 and online["garbage_bytes"] == 0
    assert main(["replay", str(record), "--backend", "ekf", "--json"]) == 0
    replay = json.loads(capsys.readouterr().out)
    assert replay["scans_received"] == 60 and replay["read_notes"] == []
    assert replay["map"] == online["map"] and replay["pose"] == online["pose"]  # bit for bit
    assert replay["mount"] == online["mount"]


@pytest.mark.slow
def test_a_live_session_ends_with_the_smoothed_result_its_recording_replays_to(tmp_path, capsys):
    """An emulated office session of 600 scans (12 m of its path) with online's defaults
    (iSAM2 as the scans come, the whole graph re-solved when the session ends): its
    trajectory.tum is the smoothed one, trajectory_as_it_was.tum each pose as it stood at its
    step, and the recording replayed with --backend batch gives the same final trajectory to
    1 mm (bit for bit, measured)."""
    import json
    import threading

    from scenarios.library import build_scenario
    from slam.cli import main
    from slam.io.outputs import read_tum
    from slam.jobs.emulate import emulated_scans

    emulator = Emulator(emulated_scans(build_scenario("office"), 2), baud=500000, scan_period=0.01)
    threading.Thread(target=emulator.serve, daemon=True).start()
    record, live, again = tmp_path / "office.rec", tmp_path / "live", tmp_path / "again"
    argv = ["online", "--port", emulator.path, "--baud", "500000", "--scans", "600"]
    argv += ["--record", str(record), "--out", str(live), "--quiet", "--json"]
    try:
        assert main(argv) == 0
    finally:
        emulator.close()
    online = json.loads(capsys.readouterr().out)
    assert online["backend"] == "batch" and online["scans_received"] == 600
    argv = ["replay", str(record), "--backend", "batch", "--out", str(again), "--json"]
    assert main(argv) == 0
    replayed = json.loads(capsys.readouterr().out)
    assert replayed["backend"] == "batch"
    _, smoothed = read_tum(live / "trajectory.tum")
    _, as_it_was = read_tum(live / "trajectory_as_it_was.tum")
    _, from_recording = read_tum(again / "trajectory.tum")
    np.testing.assert_allclose(smoothed, from_recording, rtol=0, atol=1e-3)
    assert replayed["map"] == online["map"]
    # the per-step estimates are another trajectory: each pose before the later scans
    assert np.max(np.abs(smoothed[:, :2] - as_it_was[:, :2])) > 1e-4


def test_a_recorder_killed_mid_run_leaves_a_readable_file(tmp_path):
    import subprocess
    import sys
    import time

    from sensors.recording import read_recording

    path = tmp_path / "killed.rec"
    code = (
        "import time, sys\n"
        "from sensors.recording import Recorder\n"
        f"r = Recorder({str(path)!r})\n"
        "k = 0\n"
        "while True:\n"
        "    r.telegram(bytes([2, 128]) + bytes(730), time.time()); k += 1\n"
        "    if k == 20: print('ready', flush=True)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.05)
    proc.kill()  # SIGKILL: no chance to clean up
    proc.wait(5)
    records, stopped = read_recording(path)
    assert len(records) >= 20 and all(len(r.payload) == 732 for r in records)
    assert stopped is None or "runs past the end of the file" in stopped  # the one in flight


def test_baud_change_and_recovery_after_a_reset():
    emulator = Emulator(scan_source(100, 3), baud=9600, scan_period=0.002)
    emulator.start()
    driver = PLSDriver(emulator.path, baud=9600, timeout=0.5)
    try:
        driver.set_baud(500000)
        assert emulator.baud == 500000 and driver.serial.baudrate == 500000
        driver.start()
        first = list(driver.scans(10))
        driver.reset()  # back to 9600 and values on request
        assert emulator.baud == 9600 and not emulator.streaming
        driver.set_baud(500000)
        driver.start()
        again = list(driver.scans(10))
    finally:
        driver.close()
        emulator.close()
    assert len(first) == len(again) == 10
    assert all(same(g.ranges, s) for g, s in zip(first, emulator.sent, strict=False))
    # after the reset the stream resumes: the scans are a contiguous run of what was sent
    # (those streamed while the reset was under way were discarded with the old session)
    start = next(k for k, s in enumerate(emulator.sent) if same(again[0].ranges, s))
    assert all(same(g.ranges, s) for g, s in zip(again, emulator.sent[start:], strict=False))
    assert start >= 10


def test_the_driver_finds_the_scanners_baud_rate_and_restores_9600():
    emulator = Emulator(scan_source(20, 4), baud=38400, scan_period=0.002)
    emulator.start()
    try:
        driver = PLSDriver(emulator.path, baud=None)  # probe: 9600 hears noise, 38400 answers
        assert driver.baud == 38400
        driver.start()
        assert len(list(driver.scans(3))) == 3
        driver.stop()
        driver.close(restore_baud=True)
        assert emulator.baud == 9600
    finally:
        emulator.close()


def test_at_the_wrong_baud_rate_nothing_is_accepted():
    emulator = Emulator(scan_source(20, 4), baud=38400, scan_period=0.002)
    emulator.start()
    try:
        driver = PLSDriver(emulator.path, baud=9600, timeout=0.2, retries=2)
        with pytest.raises(DriverError, match="no 0xa0 reply"):
            driver.start()
        driver.close()
    finally:
        emulator.close()


def test_online_with_carmen_odometry_from_the_emulator(tmp_path, capsys):
    """The emulator writes the robot's odometry as CARMEN ODOM lines; online reads them and
    ends near the true relative pose (line SLAM with odometry, 80 scans of a corridor)."""
    import json
    import threading

    from scenarios.library import build_scenario
    from sensors.odometry import OdometryModel, relative_pose, simulate_odometry
    from sensors.simulated_pls import SimulatedPLS
    from slam.cli import main
    from slam.pipeline import dead_reckoning

    scenario = build_scenario("corridor")
    stamps, poses = scenario.path.sample(0.04)
    stamps, poses = stamps[::5], poses[::5]  # every 5th scan position: 0.1 m apart
    rng = np.random.default_rng(2)
    sim = SimulatedPLS(scenario.scanner)
    # the laser sits at the robot's origin here, as online assumes
    scans = (
        sim.measure(scenario.world.walls, p, rng, float(t)).scan.ranges
        for t, p in zip(stamps, poses, strict=True)
    )
    increments = simulate_odometry(poses, stamps, OdometryModel(), rng)
    odometry = iter(map(tuple, dead_reckoning(poses[0].as_array(), increments)))
    odom_path = tmp_path / "odom.log"
    with open(odom_path, "w", encoding="utf-8") as odom_out:
        emulator = Emulator(
            # the PLS's own 40 ms: online keeps up with the scans (at 2 ms they outran the
            # mapping, and which logged pose a scan was paired with depended on the load)
            scans,
            baud=500000,
            scan_period=0.04,
            odometry=odometry,
            odometry_out=odom_out,
        )
        threading.Thread(target=emulator.serve, daemon=True).start()
        try:
            assert (
                main(
                    [
                        "online",
                        "--port",
                        emulator.path,
                        "--baud",
                        "500000",
                        "--scans",
                        "80",
                        "--odometry",
                        f"carmen:{odom_path}",
                        "--record",
                        str(tmp_path / "odom.rec"),
                        "--quiet",
                        "--json",
                    ]
                )
                == 0
            )
        finally:
            emulator.close()
    summary = json.loads(capsys.readouterr().out)
    assert summary["scans_received"] == 80 and summary["odometry_increments"] >= 75
    travelled = relative_pose(poses[0], poses[79])
    estimate = np.array(summary["pose"])
    assert np.hypot(*(estimate[:2] - travelled[:2])) < 0.3
    assert travelled[0] > 7.0  # the robot did move: 80 x 0.1 m
    # the recording keeps the odometry each scan was given: its replay is the session's map
    assert main(["replay", str(tmp_path / "odom.rec"), "--json", "--quiet"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    assert replayed["pose"] == summary["pose"] and replayed["map"] == summary["map"]
    assert replayed["odometry_increments"] == summary["odometry_increments"]


def test_odometry_older_than_a_second_is_no_odometry(tmp_path):
    """A follower whose last reading is more than ODOMETRY_MAX_AGE_S before a scan (a source
    that stopped, a file of another session) gives no pose: the scan gets the random walk's
    honest uncertainty, not "no motion"."""
    from sensors.recording import ODOMETRY_MAX_AGE_S, OdometryFollower

    path = tmp_path / "odom.log"
    path.write_text("".join(f"ODOM {0.1 * k} 0 0 0 0 0 {10 + 0.1 * k} h 0\n" for k in range(10)))
    follower = OdometryFollower(path)
    assert follower.pose_at(10.42) == (0.4, 0.0, 0.0)
    assert follower.pose_at(10.9 + ODOMETRY_MAX_AGE_S - 0.01) == (0.9, 0.0, 0.0)
    assert follower.pose_at(10.9 + ODOMETRY_MAX_AGE_S + 0.01) is None
    assert follower.pose_at(5.0) is None  # none yet


def test_a_recording_of_two_sessions_replays_its_last_and_says_so(tmp_path):
    """A file recorded into twice holds two sessions, each begun by its mount: the last is
    read (its scans, its mount, the odometry poses its scans were given), and a note says the
    earlier one is not mapped."""
    from sensors.recording import Recorder
    from slam.sources import recorded_session

    path = _recording_of(tmp_path, "twice.rec", n_scans=5)
    _recording_of(tmp_path, "twice.rec", n_scans=3)  # appended: a second session
    recorder = Recorder(path)
    recorder.odometry((1.0, 2.0, 0.5), 0.2)
    recorder.close()
    session = recorded_session(path)
    assert len(session.scans) == 3 and session.mount == (0.1, 0.0, 0.0)
    assert session.notes == [
        "holds 2 sessions: mapping the last; the earlier ones (5 scans) are not mapped"
    ]
    assert session.pose_at(0.2) == (1.0, 2.0, 0.5) and session.pose_at(0.3) is None


@pytest.mark.slow
def test_the_driver_recovers_from_scanner_resets_during_a_stream():
    emulator = Emulator(
        scan_source(400, 9), baud=500000, faults=0.3, seed=9, scan_period=0.002, boot_time=0.05
    )
    emulator.start()
    driver = PLSDriver(emulator.path, baud=500000, timeout=0.3, retries=8)
    try:
        driver.start()
        got = list(driver.scans(250, timeout=3.0))
    finally:
        driver.close()
        emulator.close()
    # every reset during the session was noticed; the emulator may power-cycle once more in
    # the moment between the driver's last scan and its shutdown
    injected, noticed = emulator.injected.get("resets", 0), driver.dropped.get("scanner_resets", 0)
    assert 1 <= noticed <= injected <= noticed + 1
    assert len(got) == 250
    # every accepted scan is one the emulator sent intact, in order
    sent = iter(emulator.sent)
    assert all(any(same(g.ranges, s) for s in sent) for g in got)


@pytest.mark.parametrize("backend", ["ekf", "isam2"])
def test_online_records_for_rerun_with_either_back_end(tmp_path, capsys, backend):
    import json
    import subprocess
    import sys
    import threading
    from pathlib import Path

    from slam.cli import main

    emulator = Emulator(scan_source(30, 6), baud=500000, scan_period=0.002)
    threading.Thread(target=emulator.serve, daemon=True).start()
    rrd = tmp_path / "live.rrd"
    try:
        assert (
            main(
                [
                    "online",
                    "--port",
                    emulator.path,
                    "--baud",
                    "500000",
                    "--scans",
                    "20",
                    "--backend",
                    backend,
                    "--rrd",
                    str(rrd),
                    "--quiet",
                    "--json",
                ]
            )
            == 0
        )
    finally:
        emulator.close()
    summary = json.loads(capsys.readouterr().out)
    assert summary["backend"] == backend and summary["scans_received"] == 20
    rerun = Path(sys.executable).with_name("rerun")
    assert (
        subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True).returncode == 0
    )
    from rerun.chunk import RrdReader

    entities = {c.entity_path for c in RrdReader(str(rrd)).stream().to_chunks()}
    assert {"/live/world/scan", "/live/world/map/lines", "/live/world/robot/pose"} <= entities


def test_every_telegram_damaged_in_transit_is_counted_lost_and_garbage_is_not():
    """A stream of 150 scans with faults (bit flips, dropped bytes, truncation, garbage in
    front of intact telegrams), read to its end: the telegrams that never became scans are
    exactly the damaged ones; garbage is counted in bytes, apart. (Seed 2 injects no scanner
    reset: the telegrams a rebooting scanner sends at its power-on rate are noise at the
    host's rate and are not counted.)"""
    emulator, driver = link(0.2, n=150, seed=2)
    try:
        driver.start()
        got = list(driver.scans(1000, timeout=0.5))  # to the end of the stream
    finally:
        driver.close()
        emulator.close()
    injected = emulator.injected
    assert injected["corrupted"] >= 10 and injected["garbage"] >= 5 and "resets" not in injected
    assert len(got) + injected["corrupted"] == 150
    assert driver.telegrams_lost == injected["corrupted"]
    assert driver.dropped["garbage_bytes"] > 0


def test_time_the_caller_takes_between_scans_is_not_silence():
    """A caller busy for longer than the timeout after a scan (a first update compiling its
    kernels, say) still gets every scan: only the time spent waiting for data counts."""
    import time

    emulator = Emulator(scan_source(30, 8), baud=500000, scan_period=0.002)
    emulator.start()
    driver = PLSDriver(emulator.path, baud=500000, timeout=0.3, retries=5)
    try:
        driver.start()
        got = []
        for scan in driver.scans(12, timeout=0.5):
            got.append(scan)
            if len(got) == 2:
                time.sleep(1.2)  # longer than the timeout
        driver.stop()
    finally:
        driver.close()
        emulator.close()
    assert len(got) == 12


@pytest.mark.slow
def test_an_unplugged_scanner_ends_the_session_with_its_results(tmp_path, capsys):
    """The emulator's pty closed mid-stream (a USB cable pulled): online ends in one line
    naming the link's failure and the scans mapped, exit 1, and still finishes the estimator
    and writes summary.json, the map and the recording."""
    import json
    import threading
    import time

    from scenarios.library import build_scenario
    from slam.cli import main
    from slam.jobs.emulate import emulated_scans

    emulator = Emulator(
        emulated_scans(build_scenario("corridor"), 0), baud=500000, scan_period=0.01
    )
    threading.Thread(target=emulator.serve, daemon=True).start()

    def unplug():
        while len(emulator.sent) < 40:
            time.sleep(0.01)
        emulator.close()

    threading.Thread(target=unplug, daemon=True).start()
    out, record = tmp_path / "out", tmp_path / "session.rec"
    argv = ["online", "--port", emulator.path, "--baud", "500000", "--scans", "1000"]
    argv += ["--backend", "ekf", "--out", str(out), "--record", str(record), "--quiet", "--json"]
    assert main(argv) == 1
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lineslam online: error: the scanner's link failed")
    assert "Traceback" not in captured.err
    summary = json.loads((out / "summary.json").read_text())
    assert 20 <= summary["scans_received"] <= 60 and "link failed" in summary["link_error"]
    assert all((out / name).is_file() for name in ("trajectory.tum", "map.json", "map.pgm"))
    assert main(["replay", str(record), "--backend", "ekf", "--json", "--quiet"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    assert replayed["scans_received"] == summary["scans_received"]


@pytest.mark.slow
def test_with_reconnect_a_session_goes_on_after_the_adapter_comes_back(tmp_path, capsys):
    """The port is a link (as udev's /dev/serial/by-id names a USB adapter) to the emulator's
    pty. Mid-stream the pty goes away and the link with it; 1.5 s later a scanner answers
    under the same name, streaming on where the first stopped. With ``--reconnect 10`` the
    session reopens the port, does the handshake again and maps all its scans: exit 0, one
    reconnection in summary.json, no link error. Without it the same unplugging ends the
    session (the test above)."""
    import json
    import os
    import threading
    import time

    from scenarios.library import build_scenario
    from slam.cli import main
    from slam.jobs.emulate import emulated_scans

    scans = emulated_scans(build_scenario("corridor"), 0)  # one stream, served by both
    port = tmp_path / "ttyUSB-scanner"
    first = Emulator(scans, baud=500000, scan_period=0.01)
    os.symlink(first.path, port)
    threading.Thread(target=first.serve, daemon=True).start()
    second = []

    def unplug_and_plug_back():
        while len(first.sent) < 40:
            time.sleep(0.01)
        first.close()
        port.unlink()
        time.sleep(1.5)
        emulator = Emulator(scans, baud=500000, scan_period=0.01)
        second.append(emulator)
        threading.Thread(target=emulator.serve, daemon=True).start()
        os.symlink(emulator.path, port)

    threading.Thread(target=unplug_and_plug_back, daemon=True).start()
    out = tmp_path / "out"
    argv = ["online", "--port", str(port), "--baud", "500000", "--scans", "120"]
    argv += ["--reconnect", "10", "--backend", "ekf", "--out", str(out), "--quiet", "--json"]
    try:
        assert main(argv) == 0
    finally:
        for emulator in second:
            emulator.close()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans_received"] == 120 and summary["reconnects"] == 1
    assert summary["link_error"] is None
    assert "error" not in capsys.readouterr().err


def test_reconnect_gives_up_after_its_time_with_the_links_failure():
    """A link that fails and never comes back: after ``reconnect_s`` the first failure stands,
    with the time waited; a port that cannot be opened at the start is an error at once."""
    import time

    from features import LineslamError
    from slam.jobs.online import LinkLost, ScannerLink

    class Driver:
        opened = 0

        def __init__(self):
            Driver.opened += 1
            if Driver.opened > 1:
                raise DriverError("cannot open /dev/ttyUSB0: no such device")
            self.parser = type("Parser", (), {"dropped": {}})()
            self.dropped, self.telegrams_lost = {"undecodable": 2}, 3

        def start(self):
            pass

        def scans(self, count, on_telegram=None):
            yield "scan"
            raise OSError("device reports readiness to read but returned no data")

        def close(self):
            pass

    link = ScannerLink(Driver, reconnect_s=0.3, retry_s=0.05)
    got, start = [], time.monotonic()
    with pytest.raises(LinkLost, match="returned no data; no scanner answered within 0.3 s"):
        for scan in link.scans(10):
            got.append(scan)
    assert got == ["scan"] and time.monotonic() - start >= 0.3 and link.reconnects == 0
    assert Driver.opened > 2  # tried again and again
    assert link.report()["telegrams_lost"] == 3 and link.dropped == {"undecodable": 2}
    with pytest.raises(LineslamError, match="no such device"):
        ScannerLink(Driver)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_under_heavy_noise_every_session_finishes_its_scans(seed):
    """A link corrupting a fifth of its telegrams, with the injected resets that come with it:
    the handshake retries with backoff, finds a scanner that reset back at 9600 baud, and
    survives a baud switch whose reply was lost; 100 scans arrive on every seed (seed 5's
    reset during the stream used to end it with 'no 0xa0 reply after 3 tries')."""
    import threading

    from scenarios.library import build_scenario
    from slam.jobs.emulate import emulated_scans

    scans = emulated_scans(build_scenario("corridor"), seed)
    emulator = Emulator(scans, baud=500000, faults=0.2, seed=seed, scan_period=0.01)
    threading.Thread(target=emulator.serve, daemon=True).start()
    driver = PLSDriver(emulator.path, baud=500000)
    try:
        driver.start()
        got = list(driver.scans(100, timeout=5.0))
    finally:
        driver.close()
        emulator.close()
    assert len(got) == 100


def test_a_closed_emulator_reads_nothing_under_its_old_descriptor(tmp_path):
    """An emulator served from a thread of the caller's own (not :meth:`Emulator.start`) and
    closed from another: close() returns only when the serving loop is out, so a file the
    process opens next, under the pty's freed descriptor number, is read whole by its reader
    (a loop still selecting on that number read the first 4 kB of a session's summary.json;
    with close() not waiting for the loop this test lost 4,096 of 12,000 bytes within 50
    attempts, measured)."""
    import os
    import threading
    import time

    payload = b"".join(b"%05d " % i for i in range(2000))  # 12 kB, more than one read of it
    for attempt in range(50):
        emulator = Emulator(iter(()), baud=500000)
        threading.Thread(target=emulator.serve, daemon=True).start()
        host = os.open(emulator.path, os.O_RDWR | os.O_NOCTTY)  # a host that hangs up
        time.sleep(0.01)  # the loop is serving
        os.close(host)
        master = emulator.master
        emulator.close()
        path = tmp_path / f"file{attempt}"
        path.write_bytes(payload)
        fd = os.open(path, os.O_RDONLY)
        time.sleep(0.01)  # time enough for a stale loop's next read
        try:
            got = b""
            while chunk := os.read(fd, 1 << 16):
                got += chunk
        finally:
            os.close(fd)
        assert got == payload, (
            f"attempt {attempt}: {len(got)} of {len(payload)} bytes (fd {fd}, pty {master})"
        )


def _recording_of(tmp_path, name, n_scans=5):
    """A recording of ``n_scans`` telegrams of a wall 2 m ahead, as ``online`` writes it."""
    from sensors.emulator import scan_telegram
    from sensors.recording import Recorder

    bearings = np.linspace(-np.pi / 2, np.pi / 2, 361)
    ranges = np.minimum(2.0 / np.maximum(np.cos(bearings), 1e-3), 8.0)
    path = tmp_path / name
    recorder = Recorder(path)
    recorder.mount((0.1, 0.0, 0.0), 0.0)
    for k in range(n_scans):
        recorder.telegram(scan_telegram(ranges), 0.1 * (k + 1))
    recorder.close()
    return path


def test_a_damaged_record_ends_the_reading_and_keeps_the_records_before_it(tmp_path):
    from sensors.recording import HEADER, MAGIC, read_recording
    from slam.sources import recorded_session

    path = _recording_of(tmp_path, "damaged.rec")
    data = bytearray(path.read_bytes())
    records, stopped = read_recording(path)
    assert len(records) == 6 and stopped is None  # a mount and five telegrams, read to the end
    # the kind byte of the fourth telegram (the fifth record) set to 0xff
    offset = len(MAGIC) + sum(HEADER.size + len(r.payload) for r in records[:4])
    data[offset] = 0xFF
    path.write_bytes(bytes(data))
    records, stopped = read_recording(path)
    assert len(records) == 4
    assert stopped.startswith(f"the record at byte {offset} is damaged (kind b'\\xff'")
    session = recorded_session(path)
    scans, notes = session.scans, session.notes
    assert len(scans) == 3 and notes == [stopped]


def test_a_telegram_with_a_bad_crc_is_skipped_and_counted(tmp_path):
    from sensors.recording import HEADER, MAGIC, read_recording
    from slam.sources import recorded_session

    path = _recording_of(tmp_path, "crc.rec")
    records, _ = read_recording(path)
    data = bytearray(path.read_bytes())
    offset = len(MAGIC) + sum(HEADER.size + len(r.payload) for r in records[:2]) + HEADER.size
    data[offset + 10] ^= 0x01  # a range bit of the second telegram: its CRC no longer holds
    path.write_bytes(bytes(data))
    session = recorded_session(path)
    scans, notes = session.scans, session.notes
    assert len(scans) == 4
    assert len(notes) == 1 and notes[0].startswith("1 damaged telegram skipped")
    assert "bad CRC" in notes[0]


def test_a_recording_without_a_scan_is_refused_in_one_line(tmp_path):
    import subprocess
    import sys

    from sensors.recording import Recorder, RecordingError
    from slam.sources import recorded_session

    path = tmp_path / "empty.rec"
    Recorder(path).close()
    with pytest.raises(RecordingError, match="holds no scan"):
        recorded_session(path)
    out = subprocess.run(
        [sys.executable, "-m", "slam.cli", "replay", str(path), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
    )
    assert out.returncode != 0 and "Traceback" not in out.stderr
    assert "holds no scan" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_emulate_leaves_a_file_that_is_not_a_link_alone(tmp_path, capsys):
    """--link at a user's file is refused in one line and the file is kept (a symlink of an
    earlier emulator is replaced, as the serve-through-its-link test shows)."""
    from slam.cli import main

    precious = tmp_path / "notes.txt"
    precious.write_text("mine\n")
    assert main(["emulate", "--link", str(precious)]) == 1
    err = capsys.readouterr().err
    assert "exists and is not a link" in err and err.count("\n") == 1
    assert precious.read_text() == "mine\n" and not precious.is_symlink()


def test_a_scanner_that_falls_silent_before_the_count_is_a_link_failure():
    """A stream that ends quietly (the driver waited its timeout for a scan) before the count
    is a failure of the link, said as such, and tried again with ``reconnect_s``; a stream
    that reaches its count ends without one."""
    from slam.jobs.online import LinkLost, ScannerLink

    class Driver:
        def __init__(self, scans=3):
            self.parser = type("Parser", (), {"dropped": {}})()
            self.dropped, self.telegrams_lost, self.n = {}, 0, scans

        def start(self):
            pass

        def scans(self, count, on_telegram=None):
            yield from ["scan"] * min(count, self.n)

        def close(self):
            pass

    got = []
    with pytest.raises(LinkLost, match="the scanner sent no scan for 5 s"):
        for scan in ScannerLink(Driver).scans(10):
            got.append(scan)
    assert got == ["scan"] * 3
    assert list(ScannerLink(Driver).scans(3)) == ["scan"] * 3
    # with reconnection a silent scanner is reopened and streams on to the count
    link = ScannerLink(Driver, reconnect_s=1.0, retry_s=0.01)
    assert list(link.scans(7)) == ["scan"] * 7 and link.reconnects == 2


def _office_emulator(n_scans):
    import itertools
    import threading

    from scenarios.library import build_scenario
    from slam.jobs.emulate import emulated_scans

    scans = itertools.islice(emulated_scans(build_scenario("corridor"), 3), n_scans)
    emulator = Emulator(scans, baud=500000, scan_period=0.005)
    threading.Thread(target=emulator.serve, daemon=True).start()
    return emulator


@pytest.mark.slow
def test_a_silent_scanner_ends_the_session_with_its_results(tmp_path, capsys):
    """The emulator sends 30 scans and then nothing (its scanner answering no more): online
    asked for 100 ends 5 s later with the 30 mapped and written, one line naming the silence,
    exit 1."""
    import json

    from slam.cli import main

    emulator = _office_emulator(30)
    out = tmp_path / "out"
    argv = ["online", "--port", emulator.path, "--baud", "500000", "--scans", "100"]
    argv += ["--backend", "ekf", "--out", str(out), "--quiet", "--json"]
    try:
        assert main(argv) == 1
    finally:
        emulator.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "lineslam online: error: the scanner's link failed after 30 scans: the scanner sent no "
        "scan for 5 s"
    ]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans_received"] == 30 and "sent no scan" in summary["link_error"]
    assert (out / "trajectory.tum").is_file() and (out / "map.json").is_file()


@pytest.mark.slow
def test_a_stop_the_scanner_does_not_answer_and_a_full_disk_lose_nothing_mapped(
    tmp_path, capsys, monkeypatch
):
    """After 40 scans the scanner does not answer the stop command, and the recording's disk
    filled at its 21st telegram: the session still writes its 40 scans' results, exits 0, and
    says each in a line; the recording holds the records written before the disk filled and
    replays to their scans."""
    import errno
    import json
    import os

    import sensors.recording
    from sensors.pls_driver import PLSDriver
    from slam.cli import main

    def no_reply(self):
        raise DriverError("no 0xa0 reply after 6 tries")

    real_fsync, calls = os.fsync, []

    def fsync(fd):
        calls.append(fd)
        if len(calls) > 22:  # the magic, the mount and 20 telegrams reach the disk
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(PLSDriver, "stop", no_reply)
    monkeypatch.setattr(sensors.recording.os, "fsync", fsync)
    emulator = _office_emulator(60)
    out, record = tmp_path / "out", tmp_path / "session.rec"
    argv = ["online", "--port", emulator.path, "--baud", "500000", "--scans", "40"]
    argv += ["--backend", "ekf", "--out", str(out), "--record", str(record), "--quiet", "--json"]
    try:
        assert main(argv) == 0
    finally:
        emulator.close()
    captured = capsys.readouterr()
    assert captured.err.strip().splitlines() == [
        "lineslam online: warning: the scanner's output could not be stopped: no 0xa0 reply "
        "after 6 tries",
        f"lineslam online: warning: recording to {record} stopped after 21 records: "
        "No space left on device",
    ]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans_received"] == 40 and summary["link_error"] is None
    assert "could not be stopped" in summary["stop_error"]
    assert "No space left" in summary["recording_error"]
    monkeypatch.setattr(sensors.recording.os, "fsync", real_fsync)
    assert main(["replay", str(record), "--backend", "ekf", "--json", "--quiet"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    # the 21st telegram's bytes reached the file before its fsync failed: 21 scans
    assert replayed["scans_received"] == 21


@pytest.mark.slow
def test_an_odometry_source_none_of_whose_readings_fit_the_scans_is_said(tmp_path, capsys):
    """online --odometry carmen:FILE where the file holds only another session's readings
    (stamped hours before the scans): the session maps as without odometry and says so in a
    line and in summary.json's odometry_error (it mapped silently before, a stale pose read
    as "no motion")."""
    import json

    from slam.cli import main

    stale = tmp_path / "old.log"
    stale.write_text("".join(f"ODOM {0.1 * k} 0 0 0 0 0 {100 + 0.1 * k} h 0\n" for k in range(50)))
    emulator = _office_emulator(30)
    out = tmp_path / "out"
    argv = ["online", "--port", emulator.path, "--baud", "500000", "--scans", "20"]
    argv += ["--odometry", f"carmen:{stale}", "--backend", "ekf", "--out", str(out), "--quiet"]
    try:
        assert main([*argv, "--json"]) == 0
    finally:
        emulator.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "lineslam online: warning: no odometry reading matched the scans' times within 1 s "
        "(50 read, 0 malformed): mapped without odometry"
    ]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["odometry_increments"] == 0 and "mapped without" in summary["odometry_error"]

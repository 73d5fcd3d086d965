"""An emulated PLS on a pseudo-terminal: the scanner's side of the serial protocol.

It answers commands with ACK/NAK and replies (sick_protocol.md §4-5), streams ``B0`` telegrams
of the simulator driving a scenario, pays its bytes out at the configured baud and parity rate
(a pty ignores both: bytes x bits per byte / baud), and with ``faults = P`` corrupts a telegram
with probability P (a bit flip, dropped bytes, truncation, garbage, or a NAK for a command).
"""

from __future__ import annotations

import os
import select
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from features import LineslamError
from sensors import pls

BITS_PER_BYTE = {"pls": 11, "lms": 10}  # 8E1 = start + 8 + parity + stop; 8N1 = 10


def host_baud(slave_fd: int) -> int | None:
    """The baud rate the host side configured on the pty (termios keeps it, though a pty does
    not act on it; parity it does not keep, so a parity mismatch cannot be emulated)."""
    import termios

    speeds = {
        getattr(termios, f"B{b}"): b
        for b in (9600, 19200, 38400, 500000)
        if hasattr(termios, f"B{b}")
    }
    try:
        return speeds.get(termios.tcgetattr(slave_fd)[4])
    except termios.error:
        return None


def scan_telegram(ranges_m: np.ndarray, status: int = 0x10) -> bytes:
    """A PLS ``B0`` reply in centimetres; ``nan`` (no return) is sent as ``0x1FFF``."""
    cm = np.where(np.isfinite(ranges_m), np.round(np.nan_to_num(ranges_m) * 100.0), 0x1FFF)
    words = np.clip(cm, 0, 0x1FFF).astype("<u2")
    count = len(words) & 0x3FF  # unit bits 00: cm
    return pls.frame(0xB0, count.to_bytes(2, "little") + words.tobytes(), 0x80, status)


class EmulatorError(LineslamError):
    """An emulator that cannot be served as asked."""


@dataclass
class Emulator:
    """The scanner's side of a pty. ``scans`` yields range arrays (metres) to stream."""

    scans: object  # an iterator of (361,) range arrays
    baud: int = 9600
    model: str = "pls"
    faults: float = 0.0
    seed: int = 0
    scan_period: float = 0.04
    boot_time: float = 0.3  # seconds from a reset to the power-on telegram
    odometry: object = None  # optional iterator of (x, y, theta), one pose per scan
    odometry_out: object = None  # a text file / FIFO / pty for CARMEN ODOM lines
    sent: list = field(default_factory=list)  # the range arrays streamed, in order
    injected: dict = field(default_factory=lambda: {"corrupted": 0, "naks": 0})

    def __post_init__(self) -> None:
        self.master, self.slave = os.openpty()
        self.path = os.ttyname(self.slave)
        self.rng = np.random.default_rng(self.seed)
        self.streaming = False
        self.stop_event = threading.Event()
        self.parser = pls.TelegramParser(from_scanner=False)
        self.power_on_at = None  # when a reset scanner has booted and sends its 90
        self._idle = threading.Event()  # set while no serve() loop runs (in any thread)
        self._idle.set()
        self._loops = 0  # serve() loops running
        self._loops_lock = threading.Lock()

    def _mismatched(self) -> bool:
        """The host listens at another baud rate: it would receive noise."""
        host = host_baud(self.slave)
        return host is not None and host != self.baud

    def _pay_out(self, data: bytes) -> None:
        """Write at the link's rate: a pty would otherwise deliver any baud instantly. If the
        host's port is set to another baud rate, it receives noise instead, as it would."""
        if self._mismatched():
            data = bytes(self.rng.integers(0, 256, len(data)).astype(np.uint8))
        chunk = max(1, self.baud // (BITS_PER_BYTE[self.model] * 100))  # ~10 ms of bytes
        for k in range(0, len(data), chunk):
            if self.stop_event.is_set():
                return
            piece = data[k : k + chunk]
            os.write(self.master, piece)
            time.sleep(len(piece) * BITS_PER_BYTE[self.model] / self.baud)

    def _corrupt(self, data: bytes) -> tuple[bytes, bool]:
        """A faulty transmission of ``data``; the flag says whether the telegram itself
        survived (garbage in front of an intact telegram)."""
        kind = self.rng.integers(4)
        b = bytearray(data)
        if kind == 0:  # a bit flip
            i = int(self.rng.integers(len(b)))
            b[i] ^= 1 << int(self.rng.integers(8))
        elif kind == 1:  # dropped bytes
            i = int(self.rng.integers(4, len(b)))
            del b[i : i + int(self.rng.integers(1, 5))]
        elif kind == 2:  # truncated
            b = b[: int(self.rng.integers(4, len(b)))]
        else:  # garbage in front of the intact telegram
            junk = self.rng.integers(0, 256, int(self.rng.integers(1, 30))).astype(np.uint8)
            self.injected["garbage"] = self.injected.get("garbage", 0) + 1
            return bytes(junk) + data, True
        self.injected["corrupted"] += 1
        return bytes(b), False

    def _reply(self, command: int, data: bytes = b"", status: int = 0x10) -> None:
        if self.faults and self.rng.random() < self.faults:
            self.injected["naks"] += 1
            self._pay_out(bytes([pls.NAK]))
            return
        self._pay_out(bytes([pls.ACK]) + pls.frame(command, data, 0x80, status))

    def _handle(self, t: pls.Telegram) -> None:
        if t.command == 0x20 and t.data[:1] == b"\x24":
            self._reply(0xA0, b"\x00")
            self.streaming = True
        elif t.command == 0x20 and t.data[:1] == b"\x25":
            self.streaming = False
            self._reply(0xA0, b"\x00")
        elif t.command == 0x20 and t.data[:1] in (b"\x40", b"\x41", b"\x42", b"\x48"):
            self._reply(0xA0, b"\x00")
            self.baud = {0x40: 38400, 0x41: 19200, 0x42: 9600, 0x48: 500000}[t.data[0]]
        elif t.command == 0x20:  # setup mode and other modes: accepted
            self._reply(0xA0, b"\x00")
        elif t.command == 0x30:
            self._send_scan()
        elif t.command == 0x10:  # reset: 91, then (after booting) the power-on 90 at 9600
            self._reply(0x91)
            self._power_cycle()
            self.injected["resets"] -= 1  # asked for, not a fault
        else:
            self._pay_out(bytes([pls.NAK]))

    def _power_cycle(self) -> None:
        """A reset as if the scanner lost power: streaming stops, the link falls back to
        9600 baud, and the power-on 90 follows after the boot time."""
        self.injected["resets"] = self.injected.get("resets", 0) + 1
        self.baud, self.streaming = 9600, False
        self.power_on_at = time.monotonic() + self.boot_time

    def _send_scan(self) -> bool:
        if self.faults and self.rng.random() < 0.02 * self.faults:
            self._power_cycle()
            return False
        try:
            ranges = next(self.scans)
        except StopIteration:
            self.streaming = False
            return False
        if self.odometry is not None and self.odometry_out is not None:
            x, y, th = next(self.odometry)
            now = time.time()  # the scan is sent now: its host stamp on the other side
            self.odometry_out.write(
                f"ODOM {x:.6f} {y:.6f} {th:.6f} 0 0 0 {now:.6f} emulator {now:.6f}\n"
            )
            self.odometry_out.flush()
        data = scan_telegram(ranges)
        intact = True
        if self.faults and self.rng.random() < self.faults:
            data, intact = self._corrupt(data)
        if intact:
            self.sent.append(np.asarray(ranges))
        self._pay_out(data)
        return True

    def serve(self) -> None:
        """Answer commands and stream scans until :meth:`stop`."""
        with self._loops_lock:
            self._loops += 1
            self._idle.clear()
        try:
            self._serve()
        finally:
            with self._loops_lock:
                self._loops -= 1
                if self._loops == 0:
                    self._idle.set()

    def _serve(self) -> None:
        next_scan = time.monotonic()
        while not self.stop_event.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.005)
            if ready:
                try:
                    chunk = os.read(self.master, 4096)
                except OSError:
                    break
                if self._mismatched():
                    continue  # at the wrong baud rate the scanner hears noise
                for t in self.parser.feed(chunk):
                    self._handle(t)
            if self.power_on_at is not None and time.monotonic() >= self.power_on_at:
                self.power_on_at = None
                self._pay_out(pls.frame(0x90, b"PLS emulator", 0x80, 0x10))
            if self.streaming and time.monotonic() >= next_scan:
                self._send_scan()
                next_scan = time.monotonic() + self.scan_period

    def start(self) -> threading.Thread:
        self.thread = threading.Thread(target=self.serve, daemon=True)
        self.thread.start()
        return self.thread

    def stop(self) -> None:
        self.stop_event.set()

    def close(self) -> None:
        """Stop serving and close the pty. The serving loop, in whatever thread it runs, is
        out before its descriptors close: a loop still reading a closed descriptor's number
        would read whatever file the process opens next under it."""
        self.stop()
        self._idle.wait(timeout=2.0)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


def serve_until_stopped(emulator: Emulator, link: str | None = None, ready=None) -> None:
    """Serve ``emulator`` until Ctrl-C or SIGTERM, with ``link`` (if given) a symlink to its
    pty for that long; ``ready()`` is called once the link exists, before serving. The pty is
    closed and the link removed however it ends. An existing symlink at ``link`` (an earlier
    emulator's) is replaced; any other file there is left as it is (an :class:`EmulatorError`);
    a link that cannot be made raises OSError."""
    import signal

    def interrupted(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupted)  # stop cleanly on Ctrl-C and on kill
    try:
        if link:
            if os.path.lexists(link) and not os.path.islink(link):
                raise EmulatorError(f"{link} exists and is not a link: choose another --link")
            if os.path.islink(link):
                os.remove(link)
            os.symlink(emulator.path, link)
        if ready is not None:
            ready()
        emulator.serve()
    except KeyboardInterrupt:
        pass
    finally:
        emulator.close()
        if link and os.path.islink(link):
            os.remove(link)

"""The PLS / LMS driver over pyserial: open, command with ACK and reply, stream scans.

It never hangs forever (every read has a timeout and every command a bounded number of retries),
never yields a scan from a telegram whose CRC failed, and counts what it dropped by cause
(``dropped``) and the measured-value telegrams that never became scans (``telegrams_lost``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from features import LineslamError, Scan
from sensors import pls


def frame_reset() -> bytes:
    return pls.frame(0x10)


#: seconds of waiting without a valid scan after which :meth:`PLSDriver.scans` ends its stream
STREAM_TIMEOUT_S = 5.0

PROFILES = {  # model: (parity, distance bits)
    "pls": ("E", 13),
    "lms": ("N", 13),
}


class DriverError(LineslamError):
    """The scanner did not answer as the protocol requires."""


@dataclass
class PLSDriver:
    """A scanner on a serial port (or a pty)."""

    port: str
    model: str = "pls"
    baud: int | None = 9600  # None: probe 9600, 38400, 19200, 500000
    timeout: float = 0.5
    retries: int = 6
    dropped: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        import termios

        import serial

        if self.model not in PROFILES:
            raise DriverError(f"unknown scanner model {self.model!r}; choose pls or lms")
        parity, self.distance_bits = PROFILES[self.model]
        settings = dict(bytesize=8, parity=parity, stopbits=1, timeout=0.05)
        try:
            try:
                self.serial = serial.Serial(self.port, self.baud or 9600, **settings)
            except termios.error:
                # a pty refuses to be opened again at the non-standard rate it was left at:
                # open at 9600 and switch
                self.serial = serial.Serial(self.port, 9600, **settings)
                self.serial.baudrate = self.baud or 9600
        except (serial.SerialException, OSError, termios.error) as exc:
            raise DriverError(f"cannot open {self.port}: {exc}") from None
        self.parser = pls.TelegramParser()
        self.queue: list = []  # (telegram, host time of arrival) parsed but not yet consumed
        if self.baud is None:
            self.baud = self.probe()

    def probe(self, rates=(9600, 38400, 19200, 500000)) -> int:
        """Find the scanner's baud rate: at each rate, ask for values on request (``20 25``,
        harmless in any state) and wait briefly for its ``A0`` reply."""
        for baud in rates:
            self._host_baud(baud)
            self.serial.reset_input_buffer()
            self.parser = pls.TelegramParser()
            self.queue.clear()
            self.serial.write(pls.stop_output())
            if self._read_until(lambda t: t.command == 0xA0, 0.3) is not None:
                return baud
        raise DriverError(
            f"no scanner answers on {self.port} at {', '.join(map(str, rates))} baud (check "
            "the cable, the baud rate and the parity: the PLS uses 8E1)"
        )

    def _recover(self) -> None:
        """After an unexpected power-on telegram: back to the session's baud rate and to
        continuous output (the scanner comes up at 9600 in values-on-request mode)."""
        target = self.baud
        self._host_baud(9600)
        self.baud = 9600
        if target != 9600:
            self.set_baud(target)
        self.start()

    def _host_baud(self, baud: int) -> None:
        """Set the host side's baud rate (only when it changes: re-applying the same rate to a
        pty with parity set can fail)."""
        if self.serial.baudrate == baud:
            return
        import termios

        try:
            self.serial.baudrate = baud
        except (OSError, ValueError, termios.error) as exc:
            raise DriverError(f"cannot set {self.port} to {baud} baud: {exc}") from None

    def close(self, restore_baud: bool = False) -> None:
        """Close the port; ``restore_baud`` first switches the scanner back to 9600."""
        try:
            if restore_baud and self.baud != 9600:
                self.set_baud(9600)
        finally:
            self.serial.close()

    def _next(self, timeout: float):
        """The next telegram (and its arrival time), or None after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while not self.queue:
            if time.monotonic() >= deadline:
                return None
            chunk = self.serial.read(4096)
            if chunk:
                arrived = time.time()
                self.queue.extend((t, arrived) for t in self.parser.feed(chunk))
        return self.queue.pop(0)

    def _read_until(self, predicate, timeout: float):
        deadline = time.monotonic() + timeout
        while True:
            item = self._next(max(0.0, deadline - time.monotonic()))
            if item is None:
                return None
            if predicate(item[0]):
                return item[0]

    def command(self, telegram: bytes, reply_code: int) -> pls.Telegram:
        """Send a command; wait for its ACK and reply (code ``reply_code``), retrying with
        backoff: each try waits half as long again as the one before for its reply, and
        pauses a little longer before it is sent (a link under noise loses a command, its
        ACK or its reply now and then; a scanner busy streaming answers late)."""
        for attempt in range(self.retries):
            if attempt:
                time.sleep(min(0.05 * 2**attempt, 1.0))
            self.serial.write(telegram)
            wait = self.timeout * 1.5**attempt
            reply = self._read_until(lambda t: t.command == reply_code, wait)
            if reply is not None:
                return reply
        raise DriverError(f"no {reply_code:#04x} reply after {self.retries} tries")

    def start(self) -> None:
        """Continuous output of all values (``20 24``). A scanner that does not answer may have
        reset itself in the handshake (back to 9600 baud): found there, it is set up again
        and asked once more."""
        try:
            reply = self.command(pls.continuous_output(), 0xA0)
        except DriverError:
            if not self._fell_back():
                raise
            reply = self.command(pls.continuous_output(), 0xA0)
        if reply.data[:1] != b"\x00":
            raise DriverError("the scanner refused continuous output")

    @property
    def telegrams_lost(self) -> int:
        """Measured-value telegrams that never became scans: damaged in transit (the parser's
        ``lost``), undecodable, or of the wrong size."""
        d = self.dropped
        return self.parser.lost + d.get("undecodable", 0) + d.get("wrong_size", 0)

    def stop(self) -> None:
        self.command(pls.stop_output(), 0xA0)

    def set_baud(self, baud: int) -> None:
        """Switch the link: setup mode with the password first (the PLS requires it), then
        ``20 4x``, then the host side."""
        if self.model == "pls":
            self.command(pls.setup_mode(), 0xA0)
        try:
            reply = self.command(pls.change_baud(baud), 0xA0)
        except DriverError:
            # the scanner may have switched and only its reply was lost: ask at the new rate
            if not self._answers_at(baud):
                raise
            self.baud = baud
            return
        if reply.data[:1] != b"\x00":
            raise DriverError(f"the scanner refused {baud} baud")
        time.sleep(0.05)
        self._host_baud(baud)
        self.baud = baud

    def reset(self, timeout: float = 10.0) -> None:
        """Reset (``10``): wait for ``91``, then for the power-on ``90`` at 9600 baud; the
        scanner is then back in values-on-request mode and must be set up again."""
        self.command(frame_reset(), 0x91)
        self._host_baud(9600)
        self.baud = 9600
        if self._read_until(lambda t: t.command == 0x90, timeout) is None:
            raise DriverError(f"no power-on telegram within {timeout} s after the reset")

    def _silence(self) -> bool:
        """The stream stopped: a scanner that reset itself has fallen back to 9600 baud and
        values-on-request (its power-on telegram was sent at 9600, unreadable at our rate).
        Ask at 9600; if it answers, set the session up again. Returns whether it did."""
        if not self._fell_back():
            return False
        self.start()
        return True

    def _answers_at(self, baud: int, tries: int = 3) -> bool:
        """Whether the scanner answers (a stop of its output, acknowledged) with the host at
        ``baud``; the host stays there if it does, else goes back to the session's rate."""
        self._host_baud(baud)
        for _ in range(tries):
            self.queue.clear()
            self.serial.write(pls.stop_output())
            if self._read_until(lambda t: t.command == 0xA0, 0.3) is not None:
                return True
        self._host_baud(self.baud)
        return False

    def _fell_back(self) -> bool:
        """Whether the scanner answers at 9600 baud (it reset itself); if so, the link is set
        back to the session's rate, the scanner still to be started."""
        target = self.baud
        if not self._answers_at(9600):
            return False
        self.dropped["scanner_resets"] = self.dropped.get("scanner_resets", 0) + 1
        self.baud = 9600
        if target != 9600:
            self.set_baud(target)
        return True

    def scans(
        self,
        count: int,
        timeout: float = STREAM_TIMEOUT_S,
        on_telegram=None,
        stall: float = 0.5,
    ) -> Iterator[Scan]:
        """Up to ``count`` scans with host timestamps (the arrival of the telegram's last byte
        minus its transmission time); stops after ``timeout`` s of waiting without a valid
        scan (the time the caller takes between scans does not count). After
        ``stall`` s of silence it checks whether the scanner reset and, if so, recovers.
        ``on_telegram(raw, stamp)`` sees every scan telegram before its scan is yielded."""
        bearings = np.linspace(-np.pi / 2, np.pi / 2, 361)
        bits = 11 if self.model == "pls" else 10
        produced = 0
        previous = None
        last = time.monotonic()
        while produced < count and time.monotonic() - last < timeout:
            item = self._next(0.1)
            if item is None:
                if time.monotonic() - last > stall and self._silence():
                    last = time.monotonic()
                continue
            t, arrived = item
            if t.command == 0x90:  # a power-on telegram we could read: set the scanner up again
                self.dropped["scanner_resets"] = self.dropped.get("scanner_resets", 0) + 1
                self._recover()
                last = time.monotonic()
                continue
            if t.command != 0xB0:
                continue
            try:
                values = pls.decode_measured_values(t, self.distance_bits)
            except pls.ProtocolError:
                self.dropped["undecodable"] = self.dropped.get("undecodable", 0) + 1
                continue
            if values.ranges.size != bearings.size:
                self.dropped["wrong_size"] = self.dropped.get("wrong_size", 0) + 1
                continue
            # the scan ended before its telegram was sent; telegrams that arrived in one read
            # are spaced by their transmission time
            duration = len(t.raw) * bits / self.baud
            stamp = arrived - duration
            if previous is not None and stamp <= previous:
                stamp = previous + duration
            previous = stamp
            if on_telegram is not None:
                on_telegram(t.raw, stamp)
            self.last_arrival = arrived  # host time the telegram's last byte was read
            produced += 1
            yield Scan(bearings, values.ranges, stamp)
            last = time.monotonic()  # the silence is counted from here, not the caller's time
        for cause, n in self.parser.dropped.items():
            self.dropped[cause] = n

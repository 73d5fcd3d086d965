"""The SICK PLS / LMS serial telegram protocol: pure functions, no I/O.

Frame (``../shared/docs/sick_protocol.md`` §2): ``STX(0x02) ADDR LEN(u16 LE) CMD DATA [STATUS]
CRC(u16 LE)``; LEN counts CMD through the status byte (replies) or the last data byte
(requests); the CRC covers STX through the byte before it. Bare ``0x06`` (ACK) and ``0x15``
(NAK) bytes are handshakes, not frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from features import LineslamError

STX, ACK, NAK = 0x02, 0x06, 0x15
HOST_ADDRESS = 0x00
MAX_LENGTH = 808  # the largest LMS reply (401 values and both index bytes); longer: resync


class ProtocolError(LineslamError, ValueError):
    """A telegram that cannot be decoded (bad frame, CRC, length or payload)."""


def crc16(data: bytes) -> int:
    """The SICK CRC-16 (§2.3): the register shifts once per byte (XOR 0x8005 when bit 15 was
    set), then takes ``(previous byte << 8) | byte``. CRC(b"123456789") = 0xA656; CRC(b"") = 0."""
    crc = 0
    previous = 0
    for byte in data:
        crc = ((crc << 1) & 0xFFFF) ^ 0x8005 if crc & 0x8000 else (crc << 1) & 0xFFFF
        crc ^= (previous << 8) | byte
        previous = byte
    return crc


def frame(
    command: int, data: bytes = b"", address: int = HOST_ADDRESS, status: int | None = None
) -> bytes:
    """A complete telegram: ``command`` and ``data`` (and ``status`` for a reply)."""
    body = bytes([command]) + bytes(data) + (b"" if status is None else bytes([status]))
    head = bytes([STX, address]) + len(body).to_bytes(2, "little")
    crc = crc16(head + body)
    return head + body + crc.to_bytes(2, "little")


@dataclass(frozen=True)
class Telegram:
    """One received telegram: ``address``, ``command`` (reply code), ``data`` (between the
    command and the status byte), ``status`` and the ``raw`` bytes."""

    address: int
    command: int
    data: bytes
    status: int
    raw: bytes


@dataclass
class TelegramParser:
    """Streaming parser: :meth:`feed` takes arbitrary chunks, returns the complete telegrams
    found so far; garbage, bad CRCs, impossible lengths and truncated frames are skipped
    (resynchronising at the next STX) and counted in ``dropped`` by cause; bare ACK/NAK bytes
    between frames are counted in ``acks`` / ``naks``. ``dropped`` counts what was thrown away,
    not telegrams: ``garbage_bytes`` bytes, ``bad_crc`` and ``bad_length`` candidate frame
    starts (one damaged telegram gives several: every STX byte inside it is tried). ``lost``
    counts the damaged *measured-value* telegrams: frames that failed but begin with the header
    of one (STX, the host address 0x80, any length, command B0) — random bytes match those
    three bytes once in 16 million, so garbage does not count, and a damaged telegram whose
    header bytes themselves were hit is missed."""

    buffer: bytearray = field(default_factory=bytearray)
    dropped: dict = field(
        default_factory=lambda: {"garbage_bytes": 0, "bad_crc": 0, "bad_length": 0}
    )
    acks: int = 0
    naks: int = 0
    lost: int = 0
    from_scanner: bool = True

    def _failed(self, buf, i: int) -> None:
        if len(buf) - i >= 5 and buf[i + 1] == 0x80 and buf[i + 4] == 0xB0:
            self.lost += 1

    def feed(self, chunk: bytes) -> list[Telegram]:
        self.buffer.extend(chunk)
        out = []
        buf = self.buffer
        i = 0
        while i < len(buf):
            byte = buf[i]
            if byte != STX:
                if byte == ACK:
                    self.acks += 1
                elif byte == NAK:
                    self.naks += 1
                else:
                    self.dropped["garbage_bytes"] += 1
                i += 1
                continue
            if len(buf) - i < 4:
                break  # wait for the length field
            length = buf[i + 2] | (buf[i + 3] << 8)
            minimum = 2 if self.from_scanner else 1
            if not minimum <= length <= MAX_LENGTH:
                self.dropped["bad_length"] += 1
                self._failed(buf, i)
                i += 1  # not a frame start: resynchronise at the next STX
                continue
            total = length + 6
            if len(buf) - i < total:
                break  # wait for the rest
            raw = bytes(buf[i : i + total])
            if crc16(raw[:-2]) != int.from_bytes(raw[-2:], "little"):
                self.dropped["bad_crc"] += 1
                self._failed(buf, i)
                i += 1  # a false STX or a corrupted frame: look for the next STX inside it
                continue
            body = raw[4:-2]
            if self.from_scanner:
                out.append(Telegram(raw[1], body[0], body[1:-1], body[-1], raw))
            else:
                out.append(Telegram(raw[1], body[0], body[1:], -1, raw))
            i += total
        del buf[:i]
        return out


def parse_telegram(raw: bytes, from_scanner: bool = True) -> Telegram:
    """Exactly one complete telegram, or a :class:`ProtocolError` saying what is wrong."""
    raw = bytes(raw)
    if len(raw) < 7 or raw[0] != STX:
        raise ProtocolError("not a telegram: it must start with STX and hold at least 7 bytes")
    length = raw[2] | (raw[3] << 8)
    if length + 6 != len(raw):
        raise ProtocolError(f"length field {length} does not match {len(raw)} bytes (L + 6)")
    expected = crc16(raw[:-2])
    if expected != int.from_bytes(raw[-2:], "little"):
        raise ProtocolError(
            f"bad CRC: the telegram carries {int.from_bytes(raw[-2:], 'little'):#06x}, "
            f"its bytes give {expected:#06x}"
        )
    body = raw[4:-2]
    if from_scanner:
        return Telegram(raw[1], body[0], body[1:-1], body[-1], raw)
    return Telegram(raw[1], body[0], body[1:], -1, raw)


UNITS_M = {0: 0.01, 1: 0.001, 2: 0.1}  # count-word bits 14-15: cm, mm, 10 cm


@dataclass(frozen=True)
class MeasuredValues:
    """A decoded ``B0`` reply: ranges in metres (``nan`` = no valid return), the raw flag bits,
    the status byte, and the count word's fields."""

    ranges: np.ndarray
    flags: np.ndarray
    status: int
    unit_m: float
    partial_index: int
    partial: bool


def decode_measured_values(telegram, distance_bits: int = 13, max_range_m: float = 50.0):
    """Decode a ``B0`` measured-values telegram (bytes or :class:`Telegram`), §4.3.

    ``distance_bits`` is 13 for the PLS and the LMS default modes (the top 3 bits are flags).
    Values of 0, at or above ``0x1FF7`` (the LMS's special codes), or beyond ``max_range_m``
    are "no return" (``nan``).
    """
    t = telegram if isinstance(telegram, Telegram) else parse_telegram(telegram)
    if t.command != 0xB0:
        raise ProtocolError(f"not a measured-values reply: code {t.command:#04x}, expected 0xb0")
    if len(t.data) < 2:
        raise ProtocolError("measured-values reply without a count word")
    count = int.from_bytes(t.data[:2], "little")
    n = count & 0x3FF
    unit_bits = (count >> 14) & 0x3
    if unit_bits not in UNITS_M:
        raise ProtocolError("measured-values reply with the reserved distance unit 11")
    if len(t.data) < 2 + 2 * n:
        raise ProtocolError(
            f"count word says {n} values but the reply holds {(len(t.data) - 2) // 2}"
        )
    words = np.frombuffer(t.data[2 : 2 + 2 * n], dtype="<u2").astype(np.int64)
    mask = (1 << distance_bits) - 1
    raw = words & mask
    unit = UNITS_M[unit_bits]
    ranges = raw * unit
    invalid = (raw == 0) | (ranges > max_range_m)
    if distance_bits == 13:
        invalid |= raw >= 0x1FF7
    ranges = np.where(invalid, np.nan, ranges)
    return MeasuredValues(
        ranges, words >> distance_bits, t.status, unit, (count >> 11) & 0x3, bool(count >> 13 & 1)
    )


def _telegram(telegram) -> Telegram:
    return telegram if isinstance(telegram, Telegram) else parse_telegram(telegram)


def decode_mode_reply(telegram) -> bool:
    """An ``A0`` mode-switch reply: True if the switch succeeded (data byte 0)."""
    t = _telegram(telegram)
    if t.command != 0xA0 or len(t.data) < 1:
        raise ProtocolError(f"not a mode-switch reply: code {t.command:#04x}")
    return t.data[0] == 0


def decode_errors(telegram) -> list[tuple[int, int, bool]]:
    """A ``B2`` error telegram (§4.5): (error type, error number, still relevant) pairs."""
    t = _telegram(telegram)
    if t.command != 0xB2 or len(t.data) % 2:
        raise ProtocolError("not an error telegram (B2 with type/number pairs)")
    return [
        (t.data[k] & 0x7F, t.data[k + 1], not t.data[k] & 0x80) for k in range(0, len(t.data), 2)
    ]


def decode_power_on(telegram) -> str:
    """A ``90`` power-on telegram (§4.4): its identification text."""
    t = _telegram(telegram)
    if t.command != 0x90:
        raise ProtocolError(f"not a power-on telegram: code {t.command:#04x}")
    return t.data.decode("ascii", errors="replace").strip("\x00 ")


def is_not_acknowledged(telegram) -> bool:
    """A ``92`` telegram: the scanner did not accept the last command (§4.1)."""
    return _telegram(telegram).command == 0x92


def status_level(status: int) -> str:
    """The general status of a reply's status byte (§4.6, bits 0-2)."""
    level = status & 0x07
    return "error" if level >= 3 else ("warning" if level == 2 else "ok")


# --- commands the driver sends (§4.1-4.2) ---------------------------------------------------


def request_scan() -> bytes:
    """``30 01``: one scan on request."""
    return frame(0x30, b"\x01")


def continuous_output() -> bytes:
    """``20 24``: continuous output of all values."""
    return frame(0x20, b"\x24")


def stop_output() -> bytes:
    """``20 25``: back to values on request."""
    return frame(0x20, b"\x25")


BAUD_CODES = {38400: 0x40, 19200: 0x41, 9600: 0x42, 500000: 0x48}


def change_baud(baud: int) -> bytes:
    """``20 4x``: switch the link to ``baud``."""
    try:
        return frame(0x20, bytes([BAUD_CODES[baud]]))
    except KeyError:
        raise ProtocolError(
            f"unsupported baud rate {baud}; choose one of {sorted(BAUD_CODES)}"
        ) from None


def setup_mode(password: bytes = b"SICK_PLS") -> bytes:
    """``20 00`` + password: installation (setup) mode, needed before a baud change on a PLS."""
    return frame(0x20, b"\x00" + password)

"""An append-only recording of a live session: every telegram with its host time.

Format (little-endian): the 8-byte magic ``LSLREC01``, then records of
``kind (1 byte) | host time (float64) | length (uint32) | payload``, kind ``T`` for a raw
telegram, ``O`` for the odometry pose given to the scan of the same host time (UTF-8
``x y theta``, after that scan's telegram) and ``M`` for the laser's mount on the robot (UTF-8
``x y theta``, metres and radians), which begins each session: a file recorded into again holds
one session after another. The file is flushed after every record, so a ``kill -9`` loses at
most the record being written; the reader stops cleanly at a truncated last record and
reports it.
"""

from __future__ import annotations

import math
import os
import struct
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path

from features import LineslamError

MAGIC = b"LSLREC01"
#: the oldest an odometry reading may be, in seconds before a scan, to give the scan's pose
ODOMETRY_MAX_AGE_S = 1.0
HEADER = struct.Struct("<cdI")


class RecordingError(LineslamError):
    """A file that is not a lineslam recording or holds no scan, a malformed mount record, a
    recording or odometry source that cannot be opened."""


class Recorder:
    """Appends records to ``path`` (created with the magic if new), each flushed to the disk
    as it is written. A write that fails (a disk that fills, a drive that goes away) ends the
    recording, not the session: the file keeps every record before it (a torn last one is
    read up to, :func:`read_recording`), later records are not written, and :attr:`error`
    says what failed after how many records (None while recording)."""

    def __init__(self, path: str | Path):
        path = Path(path)
        new = not path.exists() or path.stat().st_size == 0
        self.path = path
        self.records = 0
        self.error: str | None = None
        try:
            self.file = open(path, "ab")
        except OSError as exc:
            raise RecordingError(f"cannot open {path} for recording: {exc.strerror}") from None
        if new:
            try:
                self.file.write(MAGIC)
                self._flush()
            except OSError as exc:
                self.file.close()
                raise RecordingError(f"cannot write to {path}: {exc.strerror}") from None

    def _flush(self) -> None:
        self.file.flush()
        os.fsync(self.file.fileno())

    def _write(self, kind: bytes, stamp: float, payload: bytes) -> None:
        if self.error is not None:
            return
        try:
            self.file.write(HEADER.pack(kind, stamp, len(payload)) + payload)
            self._flush()
        except OSError as exc:
            reason = exc.strerror or type(exc).__name__
            self.error = f"recording to {self.path} stopped after {self.records} records: {reason}"
            with suppress(OSError):
                self.file.close()
            return
        self.records += 1

    def telegram(self, raw: bytes, stamp: float) -> None:
        self._write(b"T", stamp, raw)

    def mount(self, mount, stamp: float) -> None:
        self._write(b"M", stamp, " ".join(repr(float(v)) for v in mount).encode())

    def odometry(self, pose, stamp: float) -> None:
        """The odometry pose (x, y, theta) given to the scan stamped ``stamp``."""
        self._write(b"O", stamp, " ".join(repr(float(v)) for v in pose).encode())

    def close(self) -> None:
        """Close the file; a close that fails (its last buffer) is kept in :attr:`error`."""
        if self.file.closed:
            return
        try:
            self.file.close()
        except OSError as exc:
            if self.error is None:
                reason = exc.strerror or type(exc).__name__
                self.error = f"recording to {self.path} failed at its close: {reason}"


@dataclass(frozen=True)
class Record:
    kind: str
    stamp: float
    payload: bytes


#: the kinds of record a recorder writes
KINDS = ("T", "O", "M")


def read_recording(path: str | Path) -> tuple[list[Record], str | None]:
    """Every record up to the end of the file or the first damaged one, and None for a file
    read to its end, else a sentence saying where reading stopped and why: a record that runs
    past the end of the file (the last one, torn by a session killed mid-write, or one whose
    length is damaged), or a record whose header is not one a recorder writes (an unknown kind
    or a stamp that is not finite), after which no length can be trusted."""
    data = Path(path).read_bytes()
    if not data.startswith(MAGIC):
        raise RecordingError(f"{path} is not a lineslam recording (no {MAGIC.decode()} header)")
    records, i = [], len(MAGIC)
    stopped = None
    past_end = "runs past the end of the file (torn, or its length damaged)"
    while i < len(data):
        if i + HEADER.size > len(data):
            stopped = past_end
            break
        kind, stamp, length = HEADER.unpack_from(data, i)
        if kind.decode("latin-1") not in KINDS or not math.isfinite(stamp):
            stopped = f"is damaged (kind {kind!r}, stamp {stamp!r})"
            break
        if i + HEADER.size + length > len(data):
            stopped = past_end
            break
        records.append(
            Record(kind.decode(), stamp, data[i + HEADER.size : i + HEADER.size + length])
        )
        i += HEADER.size + length
    if stopped is None:
        return records, None
    n = len(records)
    return records, f"the record at byte {i} {stopped}: read up to it ({n} record{'s' * (n != 1)})"


def is_recording(path: str | Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(len(MAGIC)) == MAGIC


class OdometryFollower:
    """Reads CARMEN ``ODOM x y theta tv rv accel ipc_timestamp host logger_timestamp`` lines
    as they are appended to a file, FIFO or pty; malformed lines are counted, not fatal."""

    def __init__(self, path: str | Path):
        try:
            self.file = open(path, encoding="utf-8", errors="replace")  # noqa: SIM115
        except OSError as exc:
            raise RecordingError(f"cannot open odometry source {path}: {exc.strerror}") from None
        self.poses: list[tuple[float, tuple[float, float, float]]] = []
        self.malformed = 0
        self.partial = ""

    def poll(self) -> None:
        """Take every complete line written so far."""
        text = self.partial + self.file.read()
        lines = text.split("\n")
        self.partial = lines.pop()  # an incomplete last line waits for the rest
        for line in lines:
            fields = line.split()
            if not fields or fields[0] != "ODOM":
                continue
            try:
                x, y, th = (float(v) for v in fields[1:4])
                self.poses.append((float(fields[7]), (x, y, th)))
            except (ValueError, IndexError):
                self.malformed += 1

    def pose_at(self, stamp: float, slack: float = 0.05, max_age: float = ODOMETRY_MAX_AGE_S):
        """The latest pose logged no later than ``stamp + slack``; None if there is none yet,
        or if it is more than ``max_age`` seconds older than ``stamp`` (a source that stopped,
        or one from another session: its last pose would say the robot stood still)."""
        self.poll()
        best = None
        for t, pose in self.poses:
            if t <= stamp + slack:
                best = (t, pose)
            else:
                break
        if best is None or best[0] < stamp - max_age:
            return None
        return best[1]


def parse_pose(payload: bytes, what: str) -> tuple[float, float, float]:
    """The ``x y theta`` of a mount or odometry record; a :class:`RecordingError` if it is not
    three finite numbers."""
    try:
        x, y, theta = (float(v) for v in payload.decode().split())
    except (UnicodeDecodeError, ValueError):
        raise RecordingError(f"a malformed {what} record") from None
    if not all(math.isfinite(v) for v in (x, y, theta)):
        raise RecordingError(f"a malformed {what} record (not finite)")
    return x, y, theta

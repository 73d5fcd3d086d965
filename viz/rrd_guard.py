"""A recording file that survives its writer being killed.

rerun writes an ``.rrd`` file as it goes, but its footer (the index ``rerun rrd verify``
requires) only when the recording is closed; a session killed with ``kill -9`` leaves the
chunks without it. :class:`RrdGuard` starts a small watcher process (in its own session, so a
signal to the mapping's process group does not reach it) that waits on a pipe only the mapping
process holds. The pipe closes when that process ends, however it ends; the watcher then
looks at the file, and if it has no footer it rewrites it with ``rerun rrd merge
--continue-on-error``, which keeps every complete chunk and writes the footer. A session that
closed its recording normally has its footer and is left as it is.

Two sessions never write one file: the mapping process holds an exclusive ``flock`` on it for
as long as it writes (a second session asking for the same file gets a one-line error), and the
watcher waits for that lock before it rewrites anything (a session that took the file since
keeps it until it closes it, footer written); if the path is no longer the file it watched, or
has its footer by then, the watcher leaves it alone.

Run as ``python -m viz.rrd_guard PATH INODE`` by :class:`RrdGuard`; not meant to be called by hand.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
from pathlib import Path

from features import LineslamError


class RrdBusyError(LineslamError):
    """The recording file is being written by another session."""


def has_footer(path: Path) -> bool:
    """Whether ``path`` ends with a valid RRD footer."""
    import rerun_bindings

    try:
        return bool(rerun_bindings.check_for_rrd_footer(str(path)))
    except Exception:  # an unreadable or empty file has none
        return False


def finish(path: Path) -> bool:
    """Give ``path`` its footer if it has none; returns whether it was rewritten."""
    if not path.is_file() or path.stat().st_size == 0 or has_footer(path):
        return False
    tmp = path.with_name(path.name + ".finishing")
    command = [sys.executable, "-m", "rerun", "rrd", "merge", "--continue-on-error"]
    done = subprocess.run(
        [*command, str(path), "-o", str(tmp)], capture_output=True, timeout=600, check=False
    )
    if done.returncode == 0 and tmp.is_file():
        os.replace(tmp, path)
        return True
    tmp.unlink(missing_ok=True)
    return False


class RrdGuard:
    """Locks ``path`` for this process and watches it for as long as this process lives (see
    the module docstring); create it before the recording opens the file. :meth:`release`
    after the recording was closed gives up the lock, ends the watch and waits for it."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = open(self.path, "ab")  # noqa: SIM115  (held until release)
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise RrdBusyError(f"{self.path} is being written by another session") from None
        inode = os.fstat(self._lock.fileno()).st_ino
        read, self._write = os.pipe()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "viz.rrd_guard", str(self.path.resolve()), str(inode)],
            stdin=read,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        os.close(read)

    def release(self, timeout: float = 600.0) -> None:
        if self._write is None:
            return
        self._lock.close()  # the lock goes with it
        os.close(self._write)
        self._write = None
        self.process.wait(timeout=timeout)


def watch(path: Path, inode: int) -> None:
    """Wait for the mapping process to end, then finish ``path`` if it is still its file."""
    sys.stdin.buffer.read()  # returns when the mapping process closed its end or died
    try:
        lock = open(path, "rb")  # noqa: SIM115
    except OSError:
        return
    with lock:
        # wait for the lock: the dying process may close the pipe before its lock, and a
        # session that took the file since keeps it until it ends (with its own footer)
        fcntl.flock(lock, fcntl.LOCK_EX)
        if os.fstat(lock.fileno()).st_ino != inode:
            return  # replaced since: not the file this watch was for
        finish(path)


if __name__ == "__main__":
    watch(Path(sys.argv[1]), int(sys.argv[2]))

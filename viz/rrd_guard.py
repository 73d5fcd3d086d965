"""A recording file that survives its writer being killed.

rerun writes an ``.rrd`` file as it goes, but its footer (the index ``rerun rrd verify``
requires) only when the recording is closed; a session killed with ``kill -9`` leaves the
chunks without it. :class:`RrdGuard` starts a small watcher process (in its own session, so a
signal to the mapping's process group does not reach it) that waits on a pipe only the mapping
process holds. The pipe closes when that process ends, however it ends; the watcher then
looks at the file, and if it has no footer it rewrites it with ``rerun rrd merge
--continue-on-error``, which keeps every complete chunk and writes the footer. A session that
closed its recording normally has its footer and is left as it is.

Run as ``python -m viz.rrd_guard PATH`` by :class:`RrdGuard`; not meant to be called by hand.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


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
    """Watches ``path`` for as long as this process lives (see the module docstring).
    :meth:`close` after the recording was closed ends the watch and waits for it."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        read, self._write = os.pipe()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "viz.rrd_guard", str(self.path.resolve())],
            stdin=read,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        os.close(read)

    def close(self, timeout: float = 600.0) -> None:
        if self._write is None:
            return
        os.close(self._write)
        self._write = None
        self.process.wait(timeout=timeout)


def main() -> None:
    path = Path(sys.argv[1])
    sys.stdin.buffer.read()  # returns when the mapping process closed its end or died
    finish(path)


if __name__ == "__main__":
    main()

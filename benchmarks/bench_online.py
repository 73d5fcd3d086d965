"""Benchmark of live mapping: the emulator streams corridor-loop scans over a pty at
500 kbaud, ``lineslam online`` maps 200 of them; reported: the median latency from the last
byte of a telegram to the updated map, and the median processing time per scan. Writes the
``sensors.online`` section of ``benchmarks/results.json``."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_features import RESULTS, write_section


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "pls"
        emulator = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "slam.cli",
                "emulate",
                "--scenario",
                "corridor-loop",
                "--baud",
                "500000",
                "--link",
                str(link),
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            emulator.stdout.readline()
            time.sleep(0.2)
            run = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "slam.cli",
                    "online",
                    "--port",
                    str(link),
                    "--baud",
                    "500000",
                    "--scans",
                    "200",
                    "--quiet",
                    "--json",
                ],
                check=True,
                capture_output=True,
                text=True,
            )
        finally:
            emulator.terminate()
            emulator.wait(10)
    stats = json.loads(run.stdout)
    section = {
        k: stats[k]
        for k in (
            "scans_received",
            "latency_ms_median",
            "median_processing_ms",
            "mean_processing_ms",
            "telegrams_dropped",
        )
    }
    print(
        f"online, 200 scans at 500 kbaud: latency last byte -> map "
        f"{section['latency_ms_median']:.1f} ms median, processing "
        f"{section['median_processing_ms']:.1f} ms median per scan"
    )
    write_section(RESULTS, "sensors.online", section)


if __name__ == "__main__":
    main()

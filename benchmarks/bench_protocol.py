"""Benchmark of the PLS telegram parser: throughput in MB/s on a stream of full
361-value scan telegrams, whole and cut into 64-byte chunks, with 5 % garbage; median of
repeats. Writes the ``sensors.pls_protocol`` section of ``benchmarks/results.json``."""

from __future__ import annotations

import statistics
import time

import numpy as np
from bench_features import RESULTS, pin_to_one_core, write_section

from sensors.emulator import scan_telegram
from sensors.pls import TelegramParser, decode_measured_values


def main() -> None:
    pinning = pin_to_one_core()
    rng = np.random.default_rng(0)
    frames = [scan_telegram(rng.uniform(0.5, 40.0, 361)) for _ in range(200)]
    pieces = []
    for f in frames:
        pieces.append(bytes(rng.integers(3, 256, 36).astype(np.uint8)))  # ~5 % garbage
        pieces.append(f)
    stream = b"".join(pieces)
    rates = {}
    for name, chunk in (("whole", len(stream)), ("64_byte_chunks", 64)):
        runs = []
        for _ in range(7):
            parser = TelegramParser()
            start = time.perf_counter()
            found = 0
            for k in range(0, len(stream), chunk):
                found += len(parser.feed(stream[k : k + chunk]))
            runs.append(len(stream) / (time.perf_counter() - start) / 1e6)
            assert found == len(frames)
        rates[f"parser_mb_per_s_{name}"] = statistics.median(runs)
    start = time.perf_counter()
    for f in frames:
        decode_measured_values(f)
    rates["decode_us_per_scan"] = (time.perf_counter() - start) / len(frames) * 1e6
    link_mb_s = 500000 / 11 / 1e6  # the fastest PLS/LMS link: 500 kbaud at 11 bits per byte
    rates["fastest_link_mb_per_s"] = link_mb_s
    rates["affinity"] = pinning
    print(
        f"parser: {rates['parser_mb_per_s_whole']:.2f} MB/s whole, "
        f"{rates['parser_mb_per_s_64_byte_chunks']:.2f} MB/s in 64-byte chunks; decoding a "
        f"scan {rates['decode_us_per_scan']:.0f} µs; the fastest link carries "
        f"{link_mb_s:.3f} MB/s"
    )
    write_section(RESULTS, "sensors.pls_protocol", rates)


if __name__ == "__main__":
    main()

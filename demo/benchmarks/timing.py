"""Timing for the benchmarks: medians of several runs after a warm-up, never single measurements."""
from __future__ import annotations

import statistics
import time


def median_ms(call, calls: int, runs: int) -> float:
    """Median over `runs` of the mean time of `calls` back-to-back calls, in ms, after a warm-up of
    max(1, calls // 4) calls."""
    for _ in range(max(1, calls // 4)):
        call()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for _ in range(calls):
            call()
        times.append((time.perf_counter() - t0) / calls * 1e3)
    return statistics.median(times)

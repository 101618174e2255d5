"""Timing helpers: repeated ``time.perf_counter`` measurements after warm-up,
summarised as medians (and 99th percentiles)."""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

from torchcbf.apps.benchmark.sizes import BenchmarkSizes

__all__ = ["adaptive", "percentile", "stats", "timed"]


def timed(fn: Callable[[], object], n: int, warmup: int) -> list[float]:
    """Seconds of ``n`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def adaptive(fn: Callable[[], object], sizes: BenchmarkSizes) -> list[float]:
    """Warm up, then as many repeats as fit the budget (within the bounds).

    A warm-up call slower than the budget ends the warm-up (a second one would
    only cost time), so slow rows get ``min_repeats`` timings.
    """
    first = 0.0
    for _ in range(max(sizes.warmup, 1)):
        t0 = time.perf_counter()
        fn()
        first = time.perf_counter() - t0
        if first > sizes.budget_s:
            break
    n = int(sizes.budget_s / max(first, 1e-9))
    n = max(sizes.min_repeats, min(sizes.repeats, n))
    return timed(fn, n, 0)


def percentile(values: list[float], q: float) -> float:
    v = sorted(values)
    k = min(len(v) - 1, max(0, math.ceil(q * len(v)) - 1))
    return v[k]


def stats(times: list[float], *, batch: int = 1, p99: bool = False) -> dict:
    """Median [ms], states/s (``batch / median``), count and optionally p99."""
    med = statistics.median(times)
    out = {"median_ms": 1e3 * med, "states_per_s": batch / med, "n": len(times)}
    if p99:
        out["p99_ms"] = 1e3 * percentile(times, 0.99)
    return out

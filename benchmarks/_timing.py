"""Timing helper shared by the benchmark scripts (best of several repeats, one core)."""

from __future__ import annotations

import os
import time

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")


def best_time(fn, repeats: int, *, warmup: bool = False) -> float:
    """Shortest wall time of ``repeats`` calls of ``fn`` (s); optionally one untimed call first."""
    if warmup:
        fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best

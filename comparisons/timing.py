"""Timing helpers of the benchmarks (``comparisons/bench_*.py``)."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

__all__ = ["best_of"]


def best_of(fn: Callable[[], object], number: int, repeat: int) -> float:
    """Best time per call [µs] over ``repeat`` rounds of ``number`` calls of ``fn``.

    The best round is the one least disturbed by other processes on a shared machine.
    """
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best * 1e6

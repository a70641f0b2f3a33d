"""Timing helpers of the benchmarks (``comparisons/bench_*.py``) and their figures.

Every benchmark times only what a loop runs (setup, objectives and plant evaluations that
are not the thing measured stay outside the timed part) and states each target beside its
figure (:class:`Figure`); ``python -m cbf_tune.comparisons.bench`` collects them.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["Figure", "best_of", "interleaved", "load", "ratio"]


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


def interleaved(
    fns: Mapping[str, Callable[[], object]], number: int, rounds: int
) -> dict[str, np.ndarray]:
    """µs per call of each of ``fns``, per round: every round times ``number`` calls of
    each function in turn, so a busy machine slows them alike; ratios are then taken
    round by round (:meth:`Figure.ratio`)."""
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(number):
                fn()
            out[k].append((time.perf_counter() - t0) / number * 1e6)
    return {k: np.array(v) for k, v in out.items()}


def ratio(a: np.ndarray, b: np.ndarray) -> float:
    """The median over rounds of the per-round ratio a/b (interleaved rounds)."""
    return float(np.median(np.asarray(a) / np.asarray(b)))


def load() -> str:
    """The load averages (1, 5, 15 min) and the CPU count, for a benchmark's header."""
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} / {five:.2f} / {fifteen:.2f} on {os.cpu_count()} CPUs"


@dataclass(frozen=True)
class Figure:
    """One measured figure, its target (met if ``value <= target``) and its command."""

    what: str
    value: float
    unit: str
    target: float | None
    command: str
    note: str = ""

    @property
    def met(self) -> bool | None:
        return None if self.target is None else bool(self.value <= self.target)

    def fmt(self, x: float) -> str:
        if self.unit == "×":
            return f"{x:.2f}×"
        if self.unit == "s":
            return f"{x:.3g} s"
        return f"{x:.3g} {self.unit}"

    @property
    def verdict(self) -> str:
        return {None: "", True: "met", False: "NOT met"}[self.met]

    def line(self) -> str:
        tgt = "" if self.target is None else f"≤ {self.fmt(self.target)}"
        return f"{self.what:66s} {self.fmt(self.value):>11s} {tgt:>11s} {self.verdict:>8s}"

    def row(self) -> str:
        tgt = "" if self.target is None else f"≤ {self.fmt(self.target)}"
        fig = self.fmt(self.value) + (f" ({self.note})" if self.note else "")
        return f"| {self.what} | {fig} | {tgt} {self.verdict} | `{self.command}` |"

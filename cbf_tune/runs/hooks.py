"""Hooks of the run loop (:mod:`cbf_tune.runs.loop`): a progress bar, a callback.

A hook sees every completed step after the sink (:meth:`~cbf_tune.runs.loop.Hook.on_step`)
and the end (:meth:`~cbf_tune.runs.loop.Hook.on_stop`); the machine tuner's line per
step is :class:`cbf_tune.epics.cli.PrintSteps`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .loop import Hook, Step
from .stop import Stop

__all__ = ["Callback", "Progress"]


class Callback(Hook):
    """``fn(step_index, measurement, info)`` after every step (:func:`cbf_tune.tune`'s
    ``callback``; ``measurement`` is the sample's ``extra``, the plant's Measurement)."""

    def __init__(self, fn: Callable[[int, Any, Any], None]) -> None:
        self.fn = fn

    def on_step(self, step: Step) -> None:
        self.fn(step.index, step.sample.extra, step.info)


class Progress(Hook):
    """A rich progress bar: step, median J, min h so far (every 25 steps and the last)."""

    def __init__(self) -> None:
        self._bar: Any = None
        self._hmin = np.inf

    def on_start(self, steps: int | None) -> None:
        try:
            from rich.progress import BarColumn, TextColumn, TimeRemainingColumn
            from rich.progress import Progress as Bar
        except ImportError:  # pragma: no cover - rich is a dependency
            return
        bar = Bar(
            TextColumn("[bold]tuning"),
            BarColumn(),
            TextColumn("step {task.completed}/{task.total}"),
            TextColumn("J {task.fields[J]}"),
            TextColumn("min h {task.fields[hmin]}"),
            TimeRemainingColumn(),
            transient=True,
        )
        bar.start()
        self._bar, self._total = bar, steps
        self._task = bar.add_task("run", total=steps, J="-", hmin="-")

    def on_step(self, step: Step) -> None:
        if self._bar is None:
            return
        J, h = step.sample.J, step.sample.h
        self._hmin = float(np.nanmin([self._hmin, np.nanmin(h) if h.size else np.inf]))
        i = step.index
        if i % 25 == 0 or i == (self._total or 0) - 1:
            self._bar.update(
                self._task,
                completed=i + 1,
                J=f"{np.nanmedian(J):.4g}" if np.isfinite(J).any() else "nan",
                hmin=f"{self._hmin:.4g}",
            )

    def on_stop(self, stop: Stop, done: int) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

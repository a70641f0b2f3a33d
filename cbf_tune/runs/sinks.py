"""Sinks of the run loop (:mod:`cbf_tune.runs.loop`): the in-memory arrays of a record.

:class:`ArraySink` keeps every completed step in the :data:`~cbf_tune.runs.schema.SCHEMA`
arrays (:func:`~cbf_tune.runs.schema.step_row`) and the plant's other signals, with room
for a model plant's exact J, h, ∇J, ∇h at θ̂ (filled after the loop, in batched calls:
:func:`cbf_tune.runs.exact.fill_exact`); :meth:`ArraySink.arrays` cuts them to the
completed steps for a :class:`~cbf_tune.RunResult`. The machine tuner's sink is its
crash-safe journal (:class:`cbf_tune.epics.tuner.JournalSink`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .loop import Step
from .schema import allocate, step_row

__all__ = ["ArraySink"]


class ArraySink:
    """Preallocated per-step arrays of ``steps`` steps of B episodes.

    Parameters
    ----------
    steps, B, n, m : int
    exact : bool
        Allocate the model's exact arrays (``J_exact``, ``h_exact``, ``grad_J``, ``grad_h``).
    """

    wants_state = True

    def __init__(self, steps: int, B: int, n: int, m: int, *, exact: bool = False) -> None:
        self.steps, self.B = steps, B
        self.arr = allocate(steps, B, n, m, exact=exact)
        self.t = np.full(steps, np.nan)
        self.signals: dict[str, np.ndarray] = {}
        self.done = 0

    def record(self, step: Step) -> None:
        i, s = step.index, step.sample
        arr = self.arr
        self.t[i] = step.t
        for name, val in step_row(step.theta, s.J, s.h, step.state, step.info).items():
            arr[name][i] = val
        for k, v in s.signals.items():
            if k not in self.signals:
                self.signals[k] = np.full((self.steps, self.B), np.nan)
            self.signals[k][i] = np.asarray(v, dtype=float).reshape(self.B)
        self.done = i + 1

    def arrays(self) -> dict[str, Any]:
        """``t``, the schema arrays and ``signals``, cut to the completed steps."""
        cut = slice(0, self.done)
        out: dict[str, Any] = {k: v[cut] for k, v in self.arr.items()}
        out["t"] = self.t[cut]
        out["signals"] = {k: v[cut] for k, v in self.signals.items()}
        return out

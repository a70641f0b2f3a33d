"""The machine's source and sink for the run loop (:mod:`cbf_tune.runs.loop`).

:class:`MachineSource` is steps 2–5 of one machine step
(:mod:`cbf_tune.epics.tuner`): pace on the dt grid, check the proposal, write it and
wait for the readbacks, settle, acquire fresh readings with holds. It journals what
it refuses, holds or finds violated through the tuner's ``event``. It speaks to the
machine only through :class:`~cbf_tune.epics.client.Machine`'s interface (``check``,
``write``, ``readbacks``, ``acquire``), whatever protocol the machine's client uses.

:class:`JournalSink` appends one ``step`` line per completed step to the crash-safe
journal (the :func:`~cbf_tune.runs.schema.step_row` variables and the machine's fields).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import (
    BadReadingError,
    EPICSError,
    MachineSafetyError,
    ReadbackError,
    SafetyViolationError,
)
from ..runs.loop import Hook, Sample, Step
from ..runs.schema import step_row
from .readings import Measured
from .setup import now_iso

__all__ = ["JournalSink", "MachineSample", "MachineSource", "PrintSteps"]

log = logging.getLogger(__name__)


@dataclass
class MachineSample:
    """A machine step's own fields (the loop sample's ``extra``)."""

    t_begin: float
    theta: np.ndarray
    written: list[float] | None
    readback: list[float]
    action: str
    holds: int
    measured: Measured
    timing: dict[str, float] = field(default_factory=dict)


class MachineSource:
    """Check → write → settle → acquire-with-holds on a :class:`Machine` (module docstring).

    Parameters
    ----------
    machine : Machine
        Connected; its ``initial`` setpoints are the first step's reference.
    config : MachineConfig
    dry_run : bool
        Read everything, write nothing (each proposal's step limit is checked against the
        previous proposal).
    event : callable(kind, **fields)
        Journals an event (refused, hold, violation, write failures).
    intent_seconds : callable() -> float
        Seconds the tuner spent journaling the last write's intent.
    """

    def __init__(
        self,
        machine: Any,
        config: Any,
        *,
        dry_run: bool,
        event: Callable[..., None],
        intent_seconds: Callable[[], float] = lambda: 0.0,
    ) -> None:
        self.machine, self.config, self.dry_run = machine, config, dry_run
        self.event, self.intent_seconds = event, intent_seconds
        init = machine.initial
        self.last_setpoint: np.ndarray | None = None if init is None else init.copy()
        self.wrote = False
        self.holds = 0
        self.overruns = 0
        self.next_start = time.monotonic()

    def _pace(self, index: int) -> float:
        """Steps on a fixed grid of period dt; a step that starts late (the previous one took
        longer than dt, e.g. held) is an overrun and restarts the grid."""
        now = time.monotonic()
        if now <= self.next_start:
            time.sleep(self.next_start - now)
            t_begin = self.next_start
        else:
            if index > 0:
                self.overruns += 1
            t_begin = now
        self.next_start = t_begin + self.config.es.dt
        return t_begin

    def measure(self, theta: np.ndarray, t: float, index: int) -> Sample:
        t_begin = self._pace(index)
        theta = np.asarray(theta, dtype=float).reshape(-1)
        base = {"step": index, "t": t, "proposal": theta.tolist()}
        try:
            theta = self.machine.check(theta, previous=self.last_setpoint)
        except MachineSafetyError as exc:
            self.event("refused", **base, action="refused", reason=str(exc), written=None)
            raise
        timing: dict[str, float] = {}
        written, readback, action = self._write(theta, base, timing)
        settle = self.config.machine.settle
        if settle > 0:
            time.sleep(settle)
        timing["settle"] = settle
        meas, holds = self._acquire(index, base, written, readback)
        timing["read"] = meas.wait_s
        extra = MachineSample(t_begin, theta, written, readback, action, holds, meas, timing)
        h = np.asarray(meas.h, dtype=float).reshape(1, -1)
        return Sample(np.array([float(meas.J)]), h, dict(meas.values), extra)

    def _write(
        self, theta: np.ndarray, base: dict[str, Any], timing: dict[str, float]
    ) -> tuple[list[float] | None, list[float], str]:
        m = self.machine
        if self.dry_run:
            # the next step's limit is checked against what this one would have written
            # (the proposals of a real run), not against the unchanged machine
            self.last_setpoint = theta.copy()
            return None, m.readbacks().tolist(), "dry_run"
        # set first: an interrupt during the puts must still lead to the rollback
        self.wrote = True
        try:
            w = m.write(theta, previous=self.last_setpoint)
        except EPICSError as exc:  # the journal says what failed, then the run stops
            readback = isinstance(exc, ReadbackError)
            extra = {"readback": m.readbacks().tolist()} if readback else {}
            self.event(
                "readback_failed" if readback else "write_failed",
                **base,
                action="stopped",
                reason=str(exc),
                written=theta.tolist(),
                **extra,
            )
            raise
        self.last_setpoint = theta.copy()
        timing.update(intent=self.intent_seconds(), write=w["write_s"], readback=w["readback_s"])
        return theta.tolist(), w["readback"], "applied"

    def _acquire(
        self, i: int, base: dict[str, Any], written: Any, readback: Any
    ) -> tuple[Measured, int]:
        retries = self.config.machine.max_retries
        holds = 0

        def on_hold(attempt: int, bad: Measured) -> None:
            nonlocal holds
            holds = attempt
            self.holds += 1
            self.event(
                "hold",
                **base,
                attempt=attempt,
                action="held",
                reason=bad.problem,
                written=written,
                readback=readback,
                readings=[r.to_dict() for r in bad.readings],
            )
            log.warning(
                "step %d: bad reading, attempt %d of %d (%s); %s",
                i,
                attempt,
                retries + 1,
                bad.problem,
                "the run stops"
                if attempt > retries
                else "retrying after a fresh update (or max_age)",
            )

        try:
            return self.machine.acquire(on_hold=on_hold), holds
        except SafetyViolationError as exc:
            bad = exc.measured
            self.event(
                "violation",
                **base,
                action="stopped",
                reason=bad.violation,
                written=written,
                readback=readback,
                readings=[r.to_dict() for r in bad.readings],
            )
            raise SafetyViolationError(f"safety violation at step {i}: {bad.violation}") from exc
        except BadReadingError as exc:
            raise BadReadingError(f"step {i}: {exc}") from exc


class JournalSink:
    """One journal ``step`` line per completed machine step (module docstring)."""

    wants_state = True

    def __init__(self, journal: Any, h_floor: float) -> None:
        self.journal, self.h_floor = journal, h_floor
        self.work: list[float] = []  # seconds of work of each recorded step

    def record(self, step: Step) -> None:
        x: MachineSample = step.sample.extra
        h = step.sample.h[0]
        row = step_row(x.theta[None, :], step.sample.J, step.sample.h, step.state, step.info)
        line: dict[str, Any] = {"step": step.index, "t": step.t, "time": now_iso()}
        line.update({name: val[0].tolist() for name, val in row.items()})
        meas = x.measured
        line.update(
            signals=dict(meas.values),
            proposal=x.theta.tolist(),
            written=x.written,
            readback=x.readback,
            readings=[r.to_dict() for r in meas.readings],
        )
        x.timing["total"] = time.monotonic() - x.t_begin
        reason = ""
        if step.floor:
            reason = f"h = {h.tolist()} below the hard floor h_floor = {self.h_floor:g}"
        elif x.holds:
            reason = f"applied after {x.holds} held attempt(s)"
        line.update(action=x.action, reason=reason, holds=x.holds, timing=x.timing)
        self.journal.append(line)
        self.work.append(x.timing["total"])


class PrintSteps(Hook):
    """Print one line per completed machine step (a hook of the run loop)."""

    def on_step(self, step: Step) -> None:
        x = step.sample.extra
        th = " ".join(f"{v:+.5f}" for v in x.theta)
        hs = " ".join(f"{v:+.4f}" for v in step.sample.h[0])
        held = f"  (after {x.holds} held attempt(s))" if x.holds else ""
        J = float(step.sample.J[0])
        print(f"step {step.index:5d}  J {J:+.5g}  h {hs}  θ {th}{held}", flush=True)

r"""The run loop: ask → measure → tell → record, written once for every run.

Every run of a controller — :func:`cbf_tune.tune` on a plant, the machine tuner on
EPICS, the designer's probe and simulations, the teaching page, a sweep's cell — is
:class:`Loop` (or :func:`drive`, its one-call form) with its own three parts:

* a **source** (:class:`Source`): ``measure(θ, t, index) → Sample`` — J (B,), h (B, m),
  the signals, and whatever the source keeps of its own (a machine's written values,
  readbacks and readings). Plants: :class:`~cbf_tune.runs.sources.PlantSource`; the
  designer's clipped noise-free model: :class:`~cbf_tune.runs.sources.ModelSource`; a
  machine: :class:`~cbf_tune.epics.source.MachineSource` (check → write → settle →
  acquire with holds).
* a **sink** (:class:`Sink`): ``record(step)`` after every completed step — the
  in-memory arrays that become a :class:`~cbf_tune.RunResult`
  (:class:`~cbf_tune.runs.sinks.ArraySink`) or the crash-safe journal of a machine run.
* **hooks** (:class:`Hook`): progress bars, per-step printing, callbacks, trackers:
  ``on_step(step)`` after the sink, ``on_stop(stop)`` at the end. Nothing wraps or
  replaces the loop's methods.

One step (index i, :meth:`Loop.step`)
-------------------------------------
1. θ_i = ``controller.ask()`` (shape (B, n)); the controller's state before the step
   (``get_state()``) if the sink records it.
2. ``source.measure(θ_i, t_i, i)``.
   Before measuring, ``StopRules.outside`` (θ̂ left the knob bounds: a
   :class:`~cbf_tune.errors.BoundsError`, nothing measured).
3. **Hard floor** (:class:`StopRules`, ``h_floor``): if the smallest finite measured h
   is below it, the controller is **not told** (a measurement below the shutdown
   level is not a data point to learn from), the step is recorded (``info = None``),
   and the run stops with :attr:`StopReason.H_FLOOR`: θ̂ stays where it was measured.
4. Otherwise ``controller.tell(J_i, h_i)`` (batched shapes for a batched controller,
   a float J — and a float h when m = 1 — for one episode).
5. The sink records the step, then every hook sees it.
6. Stops, in this order: every episode's J or h NaN/inf (a
   :class:`~cbf_tune.errors.NonFiniteError`), the hard floor, the goal (every
   episode's J ≤ ``goal``: :attr:`StopReason.GOAL`).

Stopping (:meth:`Loop.run`)
---------------------------
* **Signals**: SIGINT and SIGTERM are owned by the loop while it runs
  (:class:`~cbf_tune.signals.SignalGuard`): one raises at once, the step in flight is
  abandoned (the sink has every completed step) and the run ends with
  :attr:`StopReason.INTERRUPTED` (``Stop.signum``); a signal whose raise Python
  swallowed is taken after the step (:meth:`~cbf_tune.signals.SignalGuard.check`),
  one that arrives after the last step is still reported.
* **Errors**: any exception of the source, the controller, the sink or a hook ends
  the run with :func:`~cbf_tune.runs.stop.reason_for` its reason (``on_error =
  "stop"``, the outcome keeps the exception) or is raised (``"raise"``).
* The outcome (:class:`Outcome`) holds the :class:`~cbf_tune.runs.stop.Stop`, the
  number of completed steps and θ̂ after the last completed step (the state saved
  before a step cut short inside ``tell``, so it is the θ̂ the record ends at).
"""

from __future__ import annotations

import logging
import math
import time
import traceback
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from ..errors import BoundsError, CBFTuneError, NonFiniteError, ParameterError
from ..signals import RunInterrupted, SignalGuard, signal_name
from ..validation import integer, number
from .stop import Stop, StopReason, reason_for

__all__ = [
    "Hook",
    "Loop",
    "Outcome",
    "Sample",
    "Sink",
    "Source",
    "Step",
    "StopRules",
    "drive",
    "finite_min",
]

log = logging.getLogger(__name__)


@dataclass(slots=True)
class Sample:
    """What a source measured at one step.

    Attributes
    ----------
    J : ndarray (B,)
    h : ndarray (B, m)
    signals : mapping
        Name → value(s) (B,) of the plant's or machine's other signals.
    extra : any
        The source's own (a machine: written values, readbacks, readings, timing).
    """

    J: np.ndarray
    h: np.ndarray
    signals: Mapping[str, Any] = field(default_factory=dict)
    extra: Any = None


@dataclass(slots=True)
class Step:
    """One completed step, as the sink and the hooks see it.

    ``state`` is the controller's state before ``tell`` (None if not taken); ``info``
    the :class:`~cbf_tune.core.state.StepInfo` of ``tell`` (None if it was not told: the
    hard floor, or a controller whose ``tell`` returns no StepInfo); ``floor`` says the
    step's h fell below the hard floor.
    """

    index: int
    t: float
    theta: np.ndarray
    state: Any
    sample: Sample
    info: Any
    floor: bool = False
    stop: Stop | None = None


class Source(Protocol):
    """Measures the plant or machine at a proposed setting."""

    def measure(self, theta: np.ndarray, t: float, index: int) -> Sample: ...


class Sink(Protocol):
    """Keeps every completed step (``wants_state``: the loop takes ``get_state()``)."""

    wants_state: bool

    def record(self, step: Step) -> None: ...


class Hook:
    """Sees the run (subclass and override what you need; each does nothing here)."""

    def on_start(self, steps: int | None) -> None:
        """Before the first step (``steps``: how many the run will do, if known)."""

    def on_step(self, step: Step) -> None:
        """After each completed step (after the sink)."""

    def on_stop(self, stop: Stop, done: int) -> None:
        """When the run ends (also on an error or a signal)."""


class _NoSink:
    wants_state = False

    def record(self, step: Step) -> None:
        pass


def finite_min(x: np.ndarray) -> float:
    """The smallest finite value of ``x`` (inf if none: held episodes measure NaN)."""
    low = float(np.min(x)) if np.size(x) else math.inf
    return low if math.isfinite(low) else float(np.min(x, initial=np.inf, where=np.isfinite(x)))


@dataclass(frozen=True)
class StopRules:
    """The loop's stop conditions besides the end: the hard floor and the goal.

    Attributes
    ----------
    h_floor : float, optional
        Stop when any measured h < h_floor (the controller is not told that step).
    goal : float, optional
        Stop when every episode's measured J ≤ goal.
    outside : callable(theta_hat (B, n), step) -> str or None, optional
        Checked before measuring: a message (θ̂ has left where it may be, e.g. the knob
        bounds) stops the run with a :class:`~cbf_tune.errors.BoundsError` of that message,
        nothing measured at that step.
    """

    h_floor: float | None = None
    goal: float | None = None
    outside: Callable[[np.ndarray, int], str | None] | None = None

    def __post_init__(self) -> None:
        if self.h_floor is not None:
            object.__setattr__(self, "h_floor", number("h_floor", self.h_floor))
        if self.goal is not None:
            object.__setattr__(self, "goal", number("goal", self.goal))

    def below_floor(self, h: np.ndarray) -> bool:
        return self.h_floor is not None and finite_min(h) < self.h_floor

    def after(self, step: Step) -> Stop | None:
        """The stop this completed step calls for, if any."""
        i, s = step.index, step.sample
        if _all_held(step):
            B = s.J.shape[0]
            raise NonFiniteError(
                f"step {i}: the J or h of every episode was NaN/inf (all {B} held); "
                f"the plant gives no usable measurement"
            )
        if step.floor:
            low = finite_min(s.h)
            return Stop(
                StopReason.H_FLOOR,
                f"step {i}: h = {low:.6g} below the hard floor h_floor = {self.h_floor:g}",
                step=i,
            )
        if self.goal is not None and float(s.J.max()) <= self.goal:
            return Stop(StopReason.GOAL, f"J <= {self.goal:g} reached at step {i}", step=i)
        return None


def _all_held(step: Step) -> bool:
    s = step.sample
    bad = ~np.isfinite(s.J) | ~np.isfinite(s.h).all(axis=1)
    return bool(bad.all())


@dataclass
class Outcome:
    """How a :meth:`Loop.run` ended.

    Attributes
    ----------
    stop : Stop
    done : int
        Completed steps.
    theta_hat : ndarray (B, n)
        θ̂ after the last completed step.
    error : str or None
        The exception that stopped the run (``"TypeName: message"`` for
        :attr:`StopReason.ERROR`, the message for a machine's own reasons), or the signal.
    exception : BaseException or None
    traceback : str or None
        Of an exception that is not a cbf_tune error (a bug in a plant or hook).
    wall_s : float
    """

    stop: Stop
    done: int = 0
    theta_hat: np.ndarray | None = None
    error: str | None = None
    exception: BaseException | None = None
    traceback: str | None = None
    wall_s: float = 0.0


class Loop:
    """Drive ``controller`` with measurements from ``source`` (module docstring).

    Parameters
    ----------
    controller : object
        ``ask()``, ``tell(J, h)``; optionally ``get_state()``, ``t``, ``batched``,
        ``theta_hat`` (every cbf_tune controller has them).
    source : Source
    sink : Sink, optional
    rules : StopRules, optional
    hooks : iterable of Hook
    dt : float, optional
        t_i = i·dt for a controller without ``t``.
    """

    def __init__(
        self,
        controller: Any,
        source: Source,
        sink: Sink | None = None,
        *,
        rules: StopRules | None = None,
        hooks: Iterable[Hook] = (),
        dt: float = 1.0,
    ) -> None:
        self.controller = controller
        self.source = source
        self.sink: Sink = _NoSink() if sink is None else sink
        self.rules = StopRules() if rules is None else rules
        self.hooks = list(hooks)
        self.dt = dt
        self.index = 0
        self.guard: SignalGuard | None = None
        self._state: Any = None  # state before the last step begun, and its index
        self._state_step = -1
        self._batched = bool(getattr(controller, "batched", False))
        self._wants_state = bool(getattr(self.sink, "wants_state", False)) and hasattr(
            controller, "get_state"
        )

    # ------------------------------------------------------------------ step
    def step(self) -> Step:
        """One step (module docstring); raises what the source, controller or sink raise.

        The returned step's ``stop`` is set when a rule ends the run here (the hard
        floor, the goal).
        """
        ctrl, i = self.controller, self.index
        t = float(getattr(ctrl, "t", i * self.dt))
        theta = np.asarray(ctrl.ask(), dtype=float)
        theta = theta.reshape(1, -1) if theta.ndim == 1 else theta
        state = None
        if self._wants_state:
            state = ctrl.get_state()
            self._state, self._state_step = state, i
        if self.rules.outside is not None:
            th_hat = state.theta_hat if state is not None else self.theta_hat_now()
            why = self.rules.outside(th_hat, i)
            if why is not None:
                raise BoundsError(why)  # stops (on_error="stop") with the record so far
        sample = self.source.measure(theta, t, i)
        floor = self.rules.below_floor(sample.h)
        info = None if floor else self._tell(sample)
        if info is not None and not hasattr(info, "status"):
            info = None  # a custom controller's tell returned no StepInfo
        step = Step(i, t, theta, state, sample, info, floor)
        self.sink.record(step)
        self.index = i + 1
        for hook in self.hooks:
            hook.on_step(step)
        step.stop = self.rules.after(step)
        return step

    def _tell(self, s: Sample) -> Any:
        if self._batched:
            return self.controller.tell(s.J, s.h)
        h = float(s.h[0, 0]) if s.h.shape[1] == 1 else s.h[0]
        return self.controller.tell(float(s.J[0]), h)

    # ------------------------------------------------------------------- run
    def run(
        self,
        steps: int,
        *,
        on_error: Literal["stop", "raise"] = "stop",
        once: bool = True,
        signals: bool = True,
    ) -> Outcome:
        """Run up to ``steps`` steps and stop (module docstring, "Stopping").

        ``once``: the :class:`~cbf_tune.signals.SignalGuard` policy (True: a second
        signal while the run stops is only remembered). ``signals = False``: a
        computation inside a larger one (the designer's simulations, a study's
        estimator), not a run with a record: no guard, and ``KeyboardInterrupt``
        propagates to the caller.
        """
        steps = integer("steps", steps, minimum=1)
        if on_error not in ("stop", "raise"):
            raise ParameterError(f"on_error must be 'stop' or 'raise', got {on_error!r}")
        for hook in self.hooks:
            hook.on_start(steps)
        t0 = time.perf_counter()
        if not signals:
            out = self._steps(steps, on_error, None)
        else:
            guard = self.guard = SignalGuard(armed=False, once=once)
            try:
                with guard:
                    guard.armed = True
                    out = self._steps(steps, on_error, guard)
                    guard.armed = False
            except KeyboardInterrupt as exc:  # SIGINT/SIGTERM (RunInterrupted), or Ctrl-C
                out = self._interrupted(exc)
            if out.stop.signum is None and guard.received is not None:  # after the last step
                name = signal_name(guard.received)
                out.stop = Stop(StopReason.INTERRUPTED, f"{name} after the last step",
                                signum=guard.received)  # fmt: skip
                out.error = f"interrupted by {name} after the last step"
        out.done, out.theta_hat = self.index, self.theta_hat_now()
        out.wall_s = time.perf_counter() - t0
        self._stopped(out.stop)
        return out

    def _steps(self, steps: int, on_error: str, guard: SignalGuard | None) -> Outcome:
        """The steps of :meth:`run`: stop at a rule's stop, or on an error (``on_error``)."""
        try:
            for _ in range(steps):
                st = self.step()
                if st.stop is not None:
                    return Outcome(st.stop)
                if guard is not None:
                    guard.check()  # a signal whose raise was swallowed (signals module)
        except Exception as exc:
            if guard is not None:
                guard.armed = False
            if on_error == "raise":
                self._stopped(Stop(reason_for(exc), str(exc), step=self.index))
                raise
            return self._failed(exc)
        return Outcome(Stop(StopReason.STEPS))

    def _interrupted(self, exc: KeyboardInterrupt) -> Outcome:
        signum = exc.signum if isinstance(exc, RunInterrupted) else 2
        name = signal_name(signum)
        done = self.index
        stop = Stop(StopReason.INTERRUPTED, f"{name} at step {done}", signum=signum, step=done)
        log.warning("run interrupted (%s) after %d completed step(s)", name, done)
        return Outcome(stop, error=f"interrupted by {name} at step {done}", exception=exc)

    def _failed(self, exc: Exception) -> Outcome:
        reason = reason_for(exc)
        msg = f"{type(exc).__name__}: {exc}" if reason is StopReason.ERROR else str(exc)
        trace = None
        if not isinstance(exc, CBFTuneError):  # a bug in a plant or hook: keep where
            trace = traceback.format_exc()
            log.debug("run stopped after %d completed step(s):\n%s", self.index, trace)
        log.error("run stopped after %d completed step(s): %s", self.index, msg)
        stop = Stop(reason, msg, step=self.index)
        return Outcome(stop, error=msg, exception=exc, traceback=trace)

    def _stopped(self, stop: Stop) -> None:
        for hook in self.hooks:
            try:
                hook.on_stop(stop, self.index)
            except Exception as exc:  # a hook's trouble at the end must not hide the stop
                log.error("hook %s failed at the stop: %s", type(hook).__name__, exc)

    def theta_hat_now(self) -> np.ndarray:
        """θ̂ after the last completed step, shape (B, n).

        A step cut short (a signal inside ``tell``) may have moved the controller, so
        the state saved before that step is used.
        """
        ctrl = self.controller
        if self._state is not None and self._state_step == self.index:
            th = self._state.theta_hat
        else:
            th = getattr(ctrl, "theta_hat", None)
            if th is None:
                return np.full((1, 0), np.nan)
        th = np.asarray(th, dtype=float)
        return (th.reshape(1, -1) if th.ndim == 1 else th).copy()


def drive(
    controller: Any,
    source: Source,
    sink: Sink | None = None,
    *,
    steps: int,
    rules: StopRules | None = None,
    hooks: Iterable[Hook] = (),
    on_error: Literal["stop", "raise"] = "stop",
    dt: float = 1.0,
) -> Outcome:
    """Run ``controller`` on ``source`` for up to ``steps`` steps: :meth:`Loop.run`."""
    loop = Loop(controller, source, sink, rules=rules, hooks=hooks, dt=dt)
    return loop.run(steps, on_error=on_error)

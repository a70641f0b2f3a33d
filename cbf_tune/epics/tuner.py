r"""Safe ES on a real machine over EPICS Channel Access, with an operator's safety layer.

:class:`MachineTuner` runs Safe ES (the config's algorithm, ``[es] algo``: the paper's
:class:`~cbf_tune.SafeES`, Γ-compensated or Newton-based, in the config's scaled
coordinates if any, with a :class:`~cbf_tune.filters.QPFilter` that keeps θ̂ inside the
bounds shrunk by the dither and within the step limit: :mod:`cbf_tune.epics.setup`) on a
:class:`~cbf_tune.epics.client.Machine`, one step every
``dt`` seconds, every step appended to a crash-safe journal
(:class:`~cbf_tune.runs.journal.JournalWriter`), and a rollback when it stops.

One step of :class:`MachineTuner`
---------------------------------
1. θ_i = ``es.ask()`` (the proposal, dither included).
2. The checker: finite, inside [lower, upper], |θ_i − θ_{i−1}| ≤ max_step. This is
   independent of the filter: a controller proposing anything else is refused before
   any write; the refusal is journaled, nothing is written, and the run stops (the
   controller would propose the same setting again) with the usual rollback.
3. Write every setpoint (put with completion, ``write_timeout``), then wait until every
   readback agrees within its ``tolerance`` (``readback_timeout``), else
   :class:`~cbf_tune.errors.ReadbackError`.
4. Wait ``settle`` seconds.
5. Collect ``n_average`` new readings of every measurement: monitor updates received
   after the settle time, each with a timestamp later than the previous reading used.
   A reading is **bad** if it is NaN/inf, has INVALID severity, is stale (its timestamp
   has not advanced for ``max_age`` seconds), or its PV is disconnected; then the step
   **holds** (nothing new is written, the controller is not told) and collects again
   after a fresh update (or ``max_age``), up to ``max_retries`` times, after which the
   run stops (:class:`~cbf_tune.errors.BadReadingError`). MAJOR severity on a *safety*
   measurement (one used in h) is a **violation**: the run stops.
6. J and h from the averaged values; ``es.tell(J, h)``. If any h < ``h_floor`` the step
   is recorded and the run stops.

Stopping (the end, the hard floor, a violation, repeated bad readings, a refusal, a
readback failure, Ctrl-C, any exception) puts the parameters back to the values they
had at the start, ramped in increments within ``max_step`` at the step period (unless
``rollback = false``): a run undoes its own tuning, and says so at its start
(:meth:`MachineTuner.rollback_note`). It journals what was done — or that it failed
(e.g. the IOC is gone), with the values to set by hand. SIGINT and SIGTERM raise
``KeyboardInterrupt`` (hence the rollback) inside
:class:`~cbf_tune.signals.SignalGuard` (``once=False``), which ``cbf-tune tune`` uses.

Journal (``.jsonl``, :mod:`cbf_tune.runs.journal`): the header (config, knob and
constraint names, measurement names, θ₀, units, meta), one ``step`` line per completed
step with the schema variables of :func:`~cbf_tune.runs.schema.step_row` (``t, theta,
theta_hat, J, h, G_J, eta_J, G_h, eta_h, correction, safety_active, filter_status``), the
signals and the machine fields (``proposal``, ``written``, ``readback``, ``readings`` —
every reading with pv, value, severity, status, timestamp —, ``action``, ``reason``,
``timing``), ``event`` lines for holds, refusals, violations and the rollback, an
``intent`` event before every write is sent (``values``, ``previous``, ``purpose``
``step``/``rollback``, fsync'ed first: after a ``kill -9`` the setpoints are at the last
intent or the one before, and ``cbf-tune restore --journal J`` ramps them back, see
:mod:`cbf_tune.epics.restore`), and a ``footer`` (with ``theta_hat_final``).
:func:`cbf_tune.load_record` reads it back (up to the last complete step if the tuner
was killed).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CBFTuneError, ConfigError, EPICSError, HardFloorError
from ..runs.loop import Hook, Loop, Step, StopRules
from ..runs.stop import Stop, StopReason
from ..validation import integer
from .client import Machine
from .config import MachineConfig
from .readings import Reading, RollbackReport
from .report import stats
from .setup import build_controller, journal_header, now_iso
from .source import JournalSink, MachineSource

__all__ = ["MachineTuner", "StepOutcome"]

log = logging.getLogger(__name__)


@dataclass
class StepOutcome:
    """One completed :meth:`MachineTuner.step`."""

    index: int
    t: float
    action: str
    theta: np.ndarray
    J: float
    h: np.ndarray
    values: dict[str, float]
    readings: list[Reading]
    holds: int
    timing: dict[str, float] = field(default_factory=dict)


def _outcome(st: Step) -> StepOutcome:
    x = st.sample.extra
    meas = x.measured
    return StepOutcome(
        st.index, st.t, x.action, x.theta, float(st.sample.J[0]), st.sample.h[0].copy(),
        dict(meas.values), list(meas.readings), x.holds, x.timing,
    )  # fmt: skip


class MachineTuner:
    """Safe ES on a machine over Channel Access (module docstring: the step, stopping).

    Parameters
    ----------
    config : MachineConfig
        From :func:`cbf_tune.epics.load_config`.
    journal : path-like
        The run journal (``.jsonl``) to create.
    dry_run : bool
        Read everything, write nothing (the controller runs on readings of the
        unchanged machine, so the loop, the checker and the readings are exercised; each
        proposal's step limit is checked against the previous proposal, as in a real run).
    rollback : bool, optional
        Restore the start setpoints when the run stops (default: the config's).
    controller : object, optional
        Anything with ``ask() -> θ`` and ``tell(J, h)`` (and, to record the estimator
        state, ``get_state()``); default: the config's algorithm (``[es] algo``: Safe ES,
        compensated or Newton-based) with a :class:`~cbf_tune.filters.QPFilter` built from
        the config, in its scaled coordinates if it has any
        (:func:`cbf_tune.epics.setup.build_controller`).
    overwrite : bool
        Replace an existing journal.
    purpose : {"tune", "probe"}
        Recorded in the journal (``meta["purpose"]``): a probe (``cbf-tune design
        --probe``, k = 0) is journaled, checked and rolled back exactly like a tuning run.
    hooks : iterable of :class:`~cbf_tune.runs.loop.Hook`
        See every completed step (e.g. ``cbf-tune tune``'s line per step).

    Examples
    --------
    >>> cfg = load_config("steering.toml")                      # doctest: +SKIP
    >>> with MachineTuner(cfg, "runs/lebt.jsonl") as tuner:     # doctest: +SKIP
    ...     result = tuner.run(steps=100)
    >>> print(result.summary())                                 # doctest: +SKIP

    or step by step (a control-room script)::

        tuner = MachineTuner(cfg, "runs/lebt.jsonl")
        tuner.start()
        try:
            for _ in range(100):
                out = tuner.step()
        finally:
            tuner.close()          # rolls back (unless rollback=False) and writes the footer
    """

    def __init__(
        self,
        config: MachineConfig,
        journal: str | Path,
        *,
        dry_run: bool = False,
        rollback: bool | None = None,
        controller: Any = None,
        overwrite: bool = False,
        purpose: str = "tune",
        hooks: Iterable[Hook] = (),
    ) -> None:
        if purpose not in ("tune", "probe"):
            raise ConfigError(f"purpose must be 'tune' or 'probe', got {purpose!r}")
        self.purpose = purpose
        if not isinstance(config, MachineConfig):
            raise TypeError(
                f"config must be a MachineConfig (cbf_tune.epics.load_config), got "
                f"{type(config).__name__}"
            )
        self.config = config
        self.journal_path = Path(journal)
        self.dry_run = bool(dry_run)
        self.rollback_enabled = config.machine.rollback if rollback is None else bool(rollback)
        self.machine = Machine(config, dry_run=dry_run, on_intent=self._intent)
        self._purpose = "step"
        self._intent_s = 0.0
        self.controller = controller
        self._custom_controller = controller is not None
        self._overwrite = overwrite
        self._journal: Any = None
        self.hooks = list(hooks)
        self._loop: Loop | None = None
        self._source: MachineSource | None = None
        self._sink: JournalSink | None = None
        self._started = False
        self._closed = False
        self._t_start = 0.0
        self._last_setpoint: np.ndarray | None = None  # after a rollback
        self.stop_step: int | None = None
        self._requested: int | None = None
        self.rollback_report: RollbackReport | None = None
        self.stop_reason: StopReason | None = None
        self.stop: Stop | None = None  # how run() ended (with the signal, for exit codes)
        self.error: str | None = None

    @property
    def holds(self) -> int:
        """Held attempts so far (bad readings retried)."""
        return 0 if self._source is None else self._source.holds

    @property
    def overruns(self) -> int:
        """Steps that started late (the step before took longer than dt)."""
        return 0 if self._source is None else self._source.overruns

    @property
    def _wrote(self) -> bool:
        return self._source is not None and self._source.wrote

    # ---------------------------------------------------------------- start
    def start(self) -> None:
        """Connect, read the start setpoints, build the controller, open the journal.

        Nothing is written. Raises the errors of :meth:`Machine.connect`, and
        :class:`~cbf_tune.errors.MachineSafetyError` if the start is within the dither
        amplitude of a bound.
        """
        if self._started:
            return
        from ..runs.journal import JournalWriter

        self.machine.connect()
        try:
            theta0 = self.machine.initial
            assert theta0 is not None
            if not self._custom_controller:
                self.controller = build_controller(self.config, theta0)
            self.journal_path.parent.mkdir(parents=True, exist_ok=True)
            self._journal = JournalWriter(
                self.journal_path, journal_header(self), overwrite=self._overwrite
            )
        except BaseException:
            self.machine.close()
            raise
        self._loop = self._make_loop()
        self._started = True
        self._t_start = time.monotonic()
        self._event("start", theta0=theta0.tolist(), dry_run=self.dry_run)
        log.info(
            "started%s: %s at %s; %s",
            " (dry run)" if self.dry_run else "",
            self.config.knob_names,
            theta0.tolist(),
            self.rollback_note(),
        )

    def rollback_note(self) -> str:
        """What happens to the parameters when this run stops (said at its start)."""
        if self.dry_run:
            return "a dry run writes nothing, so there is nothing to roll back"
        if self.rollback_enabled:
            return (
                "when the run stops, the parameters are ramped back to these start values "
                "(rollback): the tuning is undone; to keep the tuned result, run with "
                "--no-rollback or set [machine] rollback = false (rollback=False in Python)"
            )
        return (
            "rollback disabled: the parameters stay where the run ends; cbf-tune restore "
            f"--journal {self.journal_path} ramps them back to these start values"
        )

    def _intent(self, values: np.ndarray, previous: np.ndarray | None) -> None:
        """Journal a write before it is sent (:class:`Machine` ``on_intent``).

        A step's write that cannot be journaled is not sent (the error propagates); a
        rollback's write is sent anyway (logged): it goes back to the known start.
        """
        t0 = time.perf_counter()
        step = self.steps_done if self._purpose == "step" else None
        prev = None if previous is None else previous.tolist()
        try:
            self._event(
                "intent", purpose=self._purpose, step=step, values=values.tolist(), previous=prev
            )
        except (OSError, CBFTuneError) as exc:
            if self._purpose == "step":
                raise
            log.error("cannot journal the %s write (%s); writing it anyway", self._purpose, exc)
        self._intent_s = time.perf_counter() - t0

    def _event(self, what: str, **fields: Any) -> None:
        if self._journal is not None:
            self._journal.event(what, time=now_iso(), **fields)

    # ----------------------------------------------------------------- step
    def _make_loop(self) -> Loop:
        """The run loop: this machine's source, the journal as sink, the hard floor."""
        self._source = MachineSource(
            self.machine,
            self.config,
            dry_run=self.dry_run,
            event=self._event,
            intent_seconds=lambda: self._intent_s,
        )
        self._sink = JournalSink(self._journal, self.config.h_floor)
        rules = StopRules(h_floor=self.config.h_floor)
        return Loop(
            self.controller, self._source, self._sink, rules=rules, hooks=self.hooks,
            dt=self.config.es.dt,
        )  # fmt: skip

    def step(self) -> StepOutcome:
        """One Safe ES step on the machine (module docstring); paced at ``dt``.

        Raises
        ------
        MachineSafetyError
            A refused proposal (nothing written), a violation
            (:class:`SafetyViolationError`) or the hard floor (:class:`HardFloorError`,
            the step is recorded first).
        BadReadingError, ReadbackError, EPICSError
            The run cannot go on; call :meth:`close` (which rolls back).
        """
        if not self._started:
            self.start()
        if self._closed:
            raise EPICSError(f"this run has stopped ({self.stop_reason}); start a new tuner")
        self.stop_step = self._loop.index  # the step in flight, if it does not complete
        st = self._loop.step()
        if st.stop is not None and st.stop.reason is StopReason.H_FLOOR:
            raise HardFloorError(st.stop.detail)
        self.stop_step = None
        return _outcome(st)

    # ------------------------------------------------------------ run, stop
    def run(self, steps: int | None = None, *, on_error: str = "stop") -> Any:
        """Run ``steps`` steps (default the config's ``[run] steps``), stop, roll back.

        The steps are the run loop's (:class:`~cbf_tune.runs.loop.Loop`: its signal and
        hard-floor policies); the tuner adds the connection, the journal and the rollback.

        Parameters
        ----------
        steps : int, optional
        on_error : {"stop", "raise"}
            On a stop condition or error: record it and return (default), or raise it
            after the rollback and the footer.

        Returns
        -------
        cbf_tune.RunResult
            The journal read back (``result.stop_reason``, ``result.meta["rollback"]``).
        """
        n_steps = steps if steps is not None else self.config.steps
        n_steps = integer(
            "the number of steps",
            n_steps,
            minimum=1,
            fix="give it as run(steps=N), --steps N or [run] steps",
            error=ConfigError,
        )
        if on_error not in ("stop", "raise"):
            raise ConfigError(f"on_error must be 'stop' or 'raise', got {on_error!r}")
        self._requested = n_steps
        self.start()
        out = self._loop.run(n_steps, on_error="stop")
        stop, exc = out.stop, out.exception
        self.stop, self.stop_step = stop, stop.step
        error = out.error or (None if stop.reason.finished else stop.detail)
        if exc is not None and not isinstance(exc, CBFTuneError | KeyboardInterrupt):
            # a bug or an unexpected library error: stop safely, re-raise
            self.close(stop_reason=StopReason.EXCEPTION, error=error, detail=stop.detail)
            raise exc
        if error:
            log.error("run stopped: %s (%d step(s) recorded)", error, self.steps_done)
        self.close(stop_reason=stop.reason, error=error, detail=stop.detail)
        if on_error == "raise":
            if exc is not None:
                raise exc
            if stop.reason is StopReason.H_FLOOR:
                raise HardFloorError(stop.detail)
        return self.result()

    def rollback(self) -> RollbackReport:
        """Ramp the parameters back to their start values now (journaled)."""
        if self.dry_run or not self._wrote:
            init = self.machine.initial
            target = [] if init is None else init.tolist()
            rep = RollbackReport(True, target, None, None, 0, note="nothing was written")
        else:
            self._purpose = "rollback"
            rep = self.machine.restore(pause=self.config.es.dt)
            self._last_setpoint = None if rep.final is None else np.array(rep.final)
            if self._source is not None:
                self._source.last_setpoint = self._last_setpoint
        self.rollback_report = rep
        self._event("rollback", **asdict(rep))
        if rep.note:
            return rep
        if rep.ok:
            log.warning(
                "rolled back to the start values %s in %d increment(s)", rep.target, rep.increments
            )
        else:
            log.error(
                "ROLLBACK FAILED (%s): the parameters may not be at their start values; set by "
                "hand: %s, or once the machine answers: cbf-tune restore --journal %s",
                rep.error,
                self._by_hand(),
                self.journal_path,
            )
        return rep

    def _by_hand(self) -> str:
        init = self.machine.initial
        if init is None:
            return "(unknown)"
        return ", ".join(f"{p.setpoint} = {v:.6g}" for p, v in zip(self.config.parameters, init))

    def close(
        self,
        stop_reason: StopReason | str = StopReason.CLOSED,
        error: str | None = None,
        detail: str = "",
    ) -> None:
        """Stop: roll back (unless disabled), write the footer, disconnect. Idempotent.

        ``stop_reason``: a :class:`~cbf_tune.runs.stop.StopReason` (or its value);
        ``detail``: where and why (the footer's ``stop_detail``).
        """
        if self._closed:
            return
        self._closed = True
        stop_reason = StopReason.parse(stop_reason)
        self.stop_reason, self.error = stop_reason, error
        try:
            if self._started:
                if self.rollback_enabled:
                    self.rollback()
                elif self._wrote:
                    self._event("no_rollback", reason="rollback disabled")
                    left = None if self._source is None else self._source.last_setpoint
                    log.warning(
                        "not rolled back (rollback disabled): parameters left at %s",
                        None if left is None else left.tolist(),
                    )
                rep = self.rollback_report
                if rep is None:
                    rb = "disabled" if self._wrote else "disabled (nothing was written)"
                elif rep.note:
                    rb = f"ok ({rep.note})"
                else:
                    rb = "ok" if rep.ok else f"FAILED: {rep.error}"
                if self._journal is not None:
                    footer = {"stop_detail": detail} if detail else {}
                    self._journal.close(
                        stop_reason=str(stop_reason),
                        **footer,
                        error=error,
                        steps=self.steps_done,
                        holds=self.holds,
                        overruns=self.overruns,
                        steps_requested=self._requested,
                        stop_step=self.stop_step,
                        step_work_s=stats([] if self._sink is None else self._sink.work),
                        rollback=rb,
                        rollback_report=None if rep is None else rep.__dict__,
                        set_by_hand=None if rep is None or rep.ok else self._by_hand(),
                        wall_time_s=time.monotonic() - self._t_start,
                        ended=now_iso(),
                        theta_hat_final=self._theta_hat_now(),
                    )
        finally:
            self.machine.close()

    def _theta_hat_now(self) -> list[float] | None:
        th = getattr(self.controller, "theta_hat", None)
        return None if th is None else np.asarray(th, dtype=float).reshape(-1).tolist()

    def result(self) -> Any:
        """The journal read back as a :class:`cbf_tune.RunResult`."""
        from ..runs.records import load_record

        return load_record(self.journal_path)

    @property
    def steps_done(self) -> int:
        """Completed (recorded) steps."""
        return 0 if self._loop is None else self._loop.index

    def __enter__(self) -> MachineTuner:
        self.start()
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc is None:
            self.close(stop_reason=self.stop_reason or StopReason.CLOSED)
        elif isinstance(exc, KeyboardInterrupt):
            name = str(exc) or "Ctrl-C"
            self.close(StopReason.INTERRUPTED, f"interrupted ({name})", detail=name)
        else:
            self.close(stop_reason=StopReason.EXCEPTION, error=f"{exc_type.__name__}: {exc}")

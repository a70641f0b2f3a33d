r"""Safe ES on a real machine over EPICS Channel Access, with an operator's safety layer.

Two layers:

:class:`Machine`
    The Channel Access side (``caproto.threading.client``): connects every PV of a
    :class:`~cbf_tune.epics.config.MachineConfig` before anything is written, checks a
    setting (finite, inside the bounds, change within the step limit) *before* any write
    (:meth:`Machine.check`), writes with put-completion and verifies the readbacks
    within a tolerance and a timeout (:meth:`Machine.write`), reads the measurements
    with their severity and timestamp (:meth:`Machine.measure`), and ramps the
    parameters back (:meth:`Machine.restore`). A control-room script or an optimizer
    other than Safe ES (Xopt, Badger) can drive the machine through it directly.
:class:`MachineTuner`
    Safe ES (:class:`~cbf_tune.SafeES` with a :class:`~cbf_tune.filters.QPFilter` that
    keeps θ̂ inside the bounds shrunk by the dither and within the step limit) on a
    :class:`Machine`, one step every ``dt`` seconds, every step appended to a crash-safe
    journal (:class:`~cbf_tune.records.JournalWriter`), and a rollback when it stops.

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
   **holds** (nothing new is written, the controller is not told) and collects again,
   up to ``max_retries`` times, after which the run stops
   (:class:`~cbf_tune.errors.BadReadingError`). MAJOR severity on a *safety*
   measurement (one used in h) is a **violation**: the run stops.
6. J and h from the averaged values; ``es.tell(J, h)``. If any h < ``h_floor`` the step
   is recorded and the run stops.

Stopping (the end, the hard floor, a violation, repeated bad readings, a refusal, a
readback failure, Ctrl-C, any exception) puts the parameters back to the values they
had at the start, ramped in increments within ``max_step`` at the step period (unless
``rollback = false``), and journals what was done — or that it failed (e.g. the IOC is
gone), with the values to set by hand.

Journal (``.jsonl``, :mod:`cbf_tune.records`): the header (config, knob and constraint
names, measurement names, θ₀, units, meta), one ``step`` line per completed step with
the schema variables (``t, theta, theta_hat, J, h, G_J, eta_J, G_h, eta_h, correction,
safety_active, filter_status, theta_hat_next, signals``) and the machine fields
(``proposal``, ``filtered`` = θ̂_{i+1}, ``written``, ``readback``, ``readings`` — every
reading with pv, value, severity, status, timestamp —, ``action``, ``reason``,
``timing``), ``event`` lines for holds, refusals, violations and the rollback, and a
``footer``. :func:`cbf_tune.load_record` reads it back (up to the last complete step if
the tuner was killed).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import (
    BadReadingError,
    CBFTuneError,
    ConfigError,
    EPICSError,
    MachineSafetyError,
    ReadbackError,
)
from .config import MachineConfig

__all__ = [
    "HardFloorError",
    "Machine",
    "MachineTuner",
    "Measured",
    "Reading",
    "RollbackReport",
    "SafetyViolationError",
    "StepOutcome",
    "UnknownPVError",
]

log = logging.getLogger(__name__)

#: CA alarm severities.
NO_ALARM, MINOR, MAJOR, INVALID = 0, 1, 2, 3
SEVERITY_NAMES = {NO_ALARM: "NO_ALARM", MINOR: "MINOR", MAJOR: "MAJOR", INVALID: "INVALID"}
#: Relative margin by which the QP's bounds and step limit sit inside the checker's: far
#: above the QP's verified feasibility tolerance (1e-9·(1 + |bound|)), far below a step.
_QP_MARGIN = 1e-6


class UnknownPVError(ConfigError, EPICSError):
    """A PV of the config did not connect (wrong name, or its IOC is not reachable)."""


class SafetyViolationError(MachineSafetyError):
    """A safety measurement reported MAJOR severity: counted as a violation, the run stops."""


class HardFloorError(MachineSafetyError):
    """A measured h fell below the config's hard floor: the run stops."""


@dataclass(frozen=True, slots=True)
class Reading:
    """One monitor update of a measurement PV.

    Attributes
    ----------
    pv, name : str
        PV name and measurement name.
    value : float
        Value [the measurement's unit].
    severity, status : int
        CA alarm severity (0 NO_ALARM, 1 MINOR, 2 MAJOR, 3 INVALID) and status.
    timestamp : float
        The IOC's timestamp (POSIX seconds).
    received : float
        Client time (``time.time()``) when it arrived.
    """

    pv: str
    name: str
    value: float
    severity: int
    status: int
    timestamp: float
    received: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "pv": self.pv,
            "name": self.name,
            "value": self.value,
            "severity": self.severity,
            "status": self.status,
            "timestamp": self.timestamp,
            "received": self.received,
        }


@dataclass
class Measured:
    """What :meth:`Machine.measure` collected.

    Attributes
    ----------
    readings : list of Reading
        Every reading collected, in arrival order per PV.
    values : dict
        Mean value per measurement name (NaN where incomplete).
    J : float
    h : ndarray, shape (m,)
    problem : str or None
        Why the readings are bad (``nan``, ``invalid``, ``stale``, ``disconnected``,
        ``not finite``), None if good.
    violation : str or None
        MAJOR severity on a safety measurement (the run must stop).
    wait_s : float
        Time spent collecting [s].
    """

    readings: list[Reading]
    values: dict[str, float]
    J: float
    h: np.ndarray
    problem: str | None = None
    violation: str | None = None
    wait_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.problem is None and self.violation is None


@dataclass
class RollbackReport:
    """Result of putting the parameters back.

    Attributes
    ----------
    ok : bool
        Every setpoint is back within its tolerance of the target (read back from the
        machine after the ramp).
    target, start, final : list of float
        Values aimed at, found before, and read after the ramp (final None if unread).
    increments : int
        Writes made (each within max_step).
    error : str or None
    note : str
        E.g. "nothing was written" (then there was nothing to restore).
    """

    ok: bool
    target: list[float]
    start: list[float] | None
    final: list[float] | None
    increments: int
    error: str | None = None
    note: str = ""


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


class _Monitor:
    """Samples of one PV from a CA subscription, guarded by the machine's condition."""

    def __init__(self, name: str, pv: str, cond: threading.Condition) -> None:
        self.name = name
        self.pv = pv
        self.cond = cond
        self.connected = False
        self.latest: Reading | None = None
        self.max_ts = -math.inf
        self.last_advance = time.monotonic()
        self.used_ts = -math.inf
        self.collect: list[Reading] | None = None
        self.collect_after = 0.0
        self.want = 0

    def on_connection(self, pv: Any, state: str) -> None:
        with self.cond:
            self.connected = state == "connected"
            if self.connected:
                self.last_advance = time.monotonic()
            self.cond.notify_all()

    def on_sample(self, sub: Any, resp: Any) -> None:
        now_wall, now = time.time(), time.monotonic()
        md = resp.metadata
        try:
            value = float(resp.data[0])
        except (TypeError, ValueError, IndexError):
            value = math.nan
        r = Reading(
            self.pv,
            self.name,
            value,
            int(md.severity),
            int(md.status),
            float(md.timestamp),
            now_wall,
        )
        with self.cond:
            self.latest = r
            if r.timestamp > self.max_ts:
                self.max_ts = r.timestamp
                self.last_advance = now
            c = self.collect
            if (
                c is not None
                and now >= self.collect_after
                and len(c) < self.want
                and r.timestamp > (c[-1].timestamp if c else self.used_ts)
            ):
                c.append(r)
            self.cond.notify_all()


class Machine:
    """The Channel Access side of a machine run (see the module docstring).

    Parameters
    ----------
    config : MachineConfig
    dry_run : bool
        Never write (:meth:`write` and :meth:`restore` refuse).

    Notes
    -----
    Uses ``caproto.threading.client`` with its own broadcaster, configured like any CA
    client by ``EPICS_CA_ADDR_LIST``, ``EPICS_CA_AUTO_ADDR_LIST`` and
    ``EPICS_CA_SERVER_PORT`` (read when :meth:`connect` is called). A measurement PV
    must post every sample (an ai record with ``MDEL = -1``, or a value that changes
    each scan): an update with an old timestamp does not count as new.
    """

    def __init__(self, config: MachineConfig, *, dry_run: bool = False) -> None:
        self.config = config
        self.dry_run = bool(dry_run)
        self._cond = threading.Condition()
        self._ctx: Any = None
        self._sp: list[Any] = []
        self._rb_mon: list[_Monitor] = []
        self._meas_mon: list[_Monitor] = []
        self._subs: list[Any] = []
        self.initial: np.ndarray | None = None
        self.last_written: np.ndarray | None = None
        self.writes = 0
        self.ioc_limits: list[tuple[float, float] | None] = []

    # ---------------------------------------------------------------- connect
    @property
    def connected(self) -> bool:
        return self._ctx is not None

    def connect(self) -> None:
        """Connect every PV, subscribe, read the start setpoints; write nothing.

        Raises
        ------
        UnknownPVError
            A PV did not connect within ``connect_timeout`` (all of them are named).
        ConfigError
            The config's bounds exceed a setpoint's drive limits on the IOC.
        MachineSafetyError
            A start setpoint lies outside the config's bounds.
        """
        if self._ctx is not None:
            return
        from caproto.threading.client import Context, SharedBroadcaster

        cfg = self.config
        ms = cfg.machine
        self._ctx = Context(SharedBroadcaster(), timeout=ms.write_timeout)
        try:
            self._connect()
        except BaseException:
            self.close()
            raise

    def _connect(self) -> None:
        cfg = self.config
        ms = cfg.machine
        rb_mons = [_Monitor(p.name, p.readback, self._cond) for p in cfg.parameters]
        meas_mons = [_Monitor(m.name, m.pv, self._cond) for m in cfg.measurements]
        sp_names = [p.setpoint for p in cfg.parameters]
        self._sp = self._ctx.get_pvs(*sp_names, timeout=ms.connect_timeout)
        rb_pvs = []
        for mon in rb_mons:
            (pv,) = self._ctx.get_pvs(
                mon.pv, connection_state_callback=mon.on_connection, timeout=ms.connect_timeout
            )
            rb_pvs.append(pv)
        meas_pvs = []
        for mon in meas_mons:
            (pv,) = self._ctx.get_pvs(
                mon.pv, connection_state_callback=mon.on_connection, timeout=ms.connect_timeout
            )
            meas_pvs.append(pv)
        missing = []
        deadline = time.monotonic() + ms.connect_timeout
        keys = dict(cfg.pv_names())
        seen = set()
        for pv in [*self._sp, *rb_pvs, *meas_pvs]:
            if pv.name in seen:
                continue
            seen.add(pv.name)
            try:
                pv.wait_for_connection(timeout=max(deadline - time.monotonic(), 0.01))
            except Exception:
                missing.append(f"{pv.name} ({keys.get(pv.name, '?')})")
        if missing:
            raise UnknownPVError(
                f"{len(missing)} PV(s) did not connect within {ms.connect_timeout:g} s: "
                f"{', '.join(missing)}. Check the names (and [machine] prefix) and that the "
                f"IOC is reachable (EPICS_CA_ADDR_LIST, EPICS_CA_SERVER_PORT). Nothing was "
                f"written"
            )
        # drive limits on the IOC must contain the config's bounds
        self.ioc_limits = []
        for p, pv in zip(cfg.parameters, self._sp):
            try:
                md = pv.read(data_type="control", timeout=ms.connect_timeout).metadata
                lo, hi = float(md.lower_ctrl_limit), float(md.upper_ctrl_limit)
            except Exception as exc:
                raise EPICSError(f"cannot read the limits of {pv.name}: {exc}") from exc
            if lo == hi:  # no drive limits set on the IOC
                self.ioc_limits.append(None)
                continue
            self.ioc_limits.append((lo, hi))
            if p.lower < lo or p.upper > hi:
                raise ConfigError(
                    f"[[parameter]] {p.name}: bounds [{p.lower:g}, {p.upper:g}] exceed the drive "
                    f"limits of {pv.name} on the IOC [{lo:g}, {hi:g}]; narrow the bounds. "
                    f"Nothing was written"
                )
        for mon, pv in zip([*rb_mons, *meas_mons], [*rb_pvs, *meas_pvs]):
            sub = pv.subscribe(data_type="time")
            sub.add_callback(mon.on_sample)
            self._subs.append(sub)
        self._rb_mon, self._meas_mon = rb_mons, meas_mons
        self.initial = self.read_setpoints()
        self.last_written = None
        lo, hi = cfg.lower, cfg.upper
        out = (self.initial < lo) | (self.initial > hi)
        if out.any():
            bad = ", ".join(
                f"{p.setpoint} = {v:g} (bounds [{p.lower:g}, {p.upper:g}])"
                for p, v, o in zip(cfg.parameters, self.initial, out)
                if o
            )
            raise MachineSafetyError(
                f"the machine starts outside the config's bounds: {bad}; move it inside, or "
                f"widen the bounds. Nothing was written"
            )
        # wait for the first readback of each parameter (the verification needs it)
        with self._cond:
            self._cond.wait_for(
                lambda: all(m.latest is not None for m in self._rb_mon), timeout=ms.connect_timeout
            )

    def close(self) -> None:
        """Drop the subscriptions and disconnect (idempotent)."""
        ctx, self._ctx = self._ctx, None
        for sub in self._subs:
            try:
                sub.clear()
            except Exception as exc:  # shutting down: nothing else to do with it
                log.debug("clearing a subscription: %s", exc)
        self._subs = []
        if ctx is not None:
            try:
                ctx.disconnect(wait=False)
                ctx.broadcaster.disconnect(wait=False)
            except Exception as exc:
                log.debug("disconnecting: %s", exc)

    def __enter__(self) -> Machine:
        self.connect()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _require(self) -> None:
        if self._ctx is None:
            raise EPICSError("not connected: call Machine.connect() first")

    # ---------------------------------------------------------------- checks
    def check(self, theta: Any, *, previous: Any = None) -> np.ndarray:
        """The safety check before any write; returns θ as a float array.

        Parameters
        ----------
        theta : array_like, shape (n,)
            Proposed setpoints [PV units].
        previous : array_like, shape (n,), optional
            The setpoints now (for the step limit); none: the limit is not checked.

        Raises
        ------
        MachineSafetyError
            Wrong shape, not finite, outside the bounds, or a change above max_step
            (every failing parameter is named).
        """
        cfg = self.config
        try:
            arr = np.array(theta, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise MachineSafetyError(f"refused: the proposal {theta!r} is not numeric") from exc
        if arr.shape != (cfg.n,):
            raise MachineSafetyError(
                f"refused: the proposal has {arr.size} values, the config has {cfg.n} parameters"
            )
        problems = []
        prev = None if previous is None else np.asarray(previous, dtype=float).reshape(-1)
        for i, p in enumerate(cfg.parameters):
            v = arr[i]
            if not math.isfinite(v):
                problems.append(f"{p.name} = {v} is not finite")
            elif not p.lower <= v <= p.upper:
                problems.append(f"{p.name} = {v:.6g} is outside [{p.lower:g}, {p.upper:g}]")
            elif prev is not None and abs(v - prev[i]) > p.max_step:
                problems.append(
                    f"{p.name} would change by {v - prev[i]:+.6g}, more than max_step "
                    f"{p.max_step:g} (from {prev[i]:.6g} to {v:.6g})"
                )
        if problems:
            raise MachineSafetyError("refused before writing: " + "; ".join(problems))
        return arr

    # ---------------------------------------------------------------- reads
    def read_setpoints(self) -> np.ndarray:
        """The setpoint PVs' values now (CA get) [PV units]."""
        self._require()
        out = []
        for pv in self._sp:
            try:
                out.append(float(pv.read(timeout=self.config.machine.write_timeout).data[0]))
            except Exception as exc:
                raise EPICSError(f"cannot read {pv.name}: {exc}") from exc
        return np.array(out)

    def readbacks(self) -> np.ndarray:
        """The latest monitored readbacks (NaN where none arrived) [PV units]."""
        with self._cond:
            return np.array(
                [math.nan if m.latest is None else m.latest.value for m in self._rb_mon]
            )

    # ---------------------------------------------------------------- write
    def write(self, theta: Any, *, previous: Any = None) -> dict[str, float]:
        """Check, write every setpoint with put-completion, and verify the readbacks.

        Parameters
        ----------
        theta : array_like, shape (n,)
            Setpoints [PV units].
        previous : array_like, optional
            Current setpoints for the step-limit check (default: the last written values).

        Returns
        -------
        dict
            ``readback`` (list), ``write_s`` and ``readback_s`` (seconds spent).

        Raises
        ------
        MachineSafetyError
            The check failed: nothing was written.
        EPICSError
            A put was not confirmed within ``write_timeout`` (rejected or no answer).
        ReadbackError
            A readback did not agree within ``tolerance`` in ``readback_timeout``.
        """
        self._require()
        if self.dry_run:
            raise EPICSError("dry run: refusing to write")
        prev = self.last_written if previous is None else previous
        arr = self.check(theta, previous=prev)
        ms = self.config.machine
        t0 = time.perf_counter()
        # from here on the machine may have changed: the rollback starts from a read
        self.last_written = arr.copy()
        # All puts in flight at once, each with put-completion; one event when all have
        # answered (on loopback: ~2 ms for three, p95 ~3 ms, against ~5 ms p95 one by one).
        n = len(self._sp)
        resp: list[Any] = [None] * n
        lock = threading.Lock()
        all_done = threading.Event()
        left = [n]

        def make_callback(i: int):
            def cb(response: Any) -> None:
                resp[i] = response
                with lock:
                    left[0] -= 1
                    if left[0] == 0:
                        all_done.set()

            return cb

        callbacks = [make_callback(i) for i in range(n)]  # strong refs until answered
        sent = 0
        try:
            for i, pv in enumerate(self._sp):
                pv.write(
                    [float(arr[i])], wait=False, callback=callbacks[i], timeout=ms.write_timeout
                )
                sent += 1
        except Exception as exc:
            self.writes += 1
            raise EPICSError(
                f"cannot write {self._sp[sent].name} ({type(exc).__name__}: {exc}); "
                f"{sent} of {n} puts were sent before it"
            ) from exc
        all_done.wait(timeout=ms.write_timeout)
        self.writes += 1
        failed = []
        for i, pv in enumerate(self._sp):
            r = resp[i]
            if r is None:
                failed.append(
                    f"{pv.name} = {arr[i]:.6g} (no put completion within {ms.write_timeout:g} s: "
                    f"rejected by the IOC, or no answer)"
                )
            elif getattr(r, "status", None) is not None and not r.status.success:
                failed.append(f"{pv.name} = {arr[i]:.6g} ({r.status.name})")
        if failed:
            raise EPICSError("put failed: " + "; ".join(failed))
        t1 = time.perf_counter()
        rb = self.verify_readback(arr)
        return {"readback": rb.tolist(), "write_s": t1 - t0, "readback_s": time.perf_counter() - t1}

    def verify_readback(self, target: np.ndarray) -> np.ndarray:
        """Wait until every readback is within tolerance of ``target``; return them.

        Raises
        ------
        ReadbackError
            Not within ``readback_timeout`` (the disagreeing PVs are named).
        """
        cfg = self.config
        tol = cfg.tolerance

        def agree() -> bool:
            return all(
                m.connected and m.latest is not None and abs(m.latest.value - t) <= e
                for m, t, e in zip(self._rb_mon, target, tol)
            )

        with self._cond:
            ok = self._cond.wait_for(agree, timeout=cfg.machine.readback_timeout)
            values = np.array(
                [math.nan if m.latest is None else m.latest.value for m in self._rb_mon]
            )
            conn = [m.connected for m in self._rb_mon]
        if not ok:
            bad = ", ".join(
                f"{m.pv} = {v:.6g} (wrote {t:.6g}, tolerance {e:g}"
                + ("" if c else ", disconnected")
                + ")"
                for m, v, t, e, c in zip(self._rb_mon, values, target, tol, conn)
                if not (c and abs(v - t) <= e)
            )
            raise ReadbackError(
                f"readback did not agree within {cfg.machine.readback_timeout:g} s: {bad}"
            )
        return values

    # -------------------------------------------------------------- measure
    def measure(self, *, n: int | None = None) -> Measured:
        """Collect ``n`` (default ``n_average``) new readings of every measurement.

        Only monitor updates received after this call, each with a timestamp later than
        the previous reading used, count. Returns early on a bad reading or a violation;
        a PV without a new timestamp for ``max_age`` seconds is stale (or disconnected,
        if its channel is down: a reconnection within ``max_age`` is waited for).
        """
        self._require()
        cfg = self.config
        ms = cfg.machine
        want = int(n or ms.n_average)
        t0 = time.monotonic()
        mons = self._meas_mon
        safety = {m.name for m in cfg.measurements if m.safety}
        problem = violation = None
        with self._cond:
            for mon in mons:
                mon.collect, mon.collect_after, mon.want = [], t0, want
            try:
                while True:
                    problem, violation = self._inspect(mons, safety)
                    if problem or violation:
                        break
                    if all(len(mon.collect) >= want for mon in mons):  # type: ignore[arg-type]
                        break
                    now = time.monotonic()
                    waits = []
                    for mon in mons:
                        if len(mon.collect) >= want:  # type: ignore[arg-type]
                            continue
                        left = mon.last_advance + ms.max_age - now
                        if left <= 0:
                            since = now - mon.last_advance
                            problem = (
                                f"disconnected: {mon.pv} (no update for {since:.3g} s)"
                                if not mon.connected
                                else f"stale: {mon.pv} timestamp has not advanced for "
                                f"{since:.3g} s (max_age {ms.max_age:g} s)"
                            )
                            break
                        waits.append(left)
                    if problem:
                        break
                    self._cond.wait(timeout=min(waits))
            finally:
                collected = {mon.name: list(mon.collect or []) for mon in mons}
                for mon in mons:
                    mon.collect = None
        readings = [r for mon in mons for r in collected[mon.name]]
        values = {
            name: (float(np.mean([r.value for r in rs])) if len(rs) >= want else math.nan)
            for name, rs in collected.items()
        }
        J = math.nan
        h = np.full(len(cfg.h), math.nan)
        if problem is None and violation is None:
            J = cfg.J(values)
            h = np.array([e(values) for e in cfg.h])
            if not (math.isfinite(J) and np.isfinite(h).all()):
                problem = f"not finite: J = {J}, h = {h.tolist()} from {values}"
            else:
                with self._cond:
                    for mon in mons:
                        mon.used_ts = collected[mon.name][want - 1].timestamp
        return Measured(readings, values, J, h, problem, violation, wait_s=time.monotonic() - t0)

    @staticmethod
    def _inspect(mons: Sequence[_Monitor], safety: set[str]) -> tuple[str | None, str | None]:
        for mon in mons:
            for r in mon.collect or ():
                if not math.isfinite(r.value):
                    return f"nan: {mon.pv} read {r.value}", None
                if r.severity >= INVALID:
                    return f"invalid: {mon.pv} has INVALID severity (status {r.status})", None
                if r.severity == MAJOR and mon.name in safety:
                    return None, (
                        f"{mon.pv} ({mon.name}, a safety measurement) has MAJOR severity "
                        f"(status {r.status}), value {r.value:.6g}"
                    )
        return None, None

    def acquire(self, *, on_hold: Any = None) -> Measured:
        """:meth:`measure`, holding and retrying on bad readings (``max_retries`` times).

        Parameters
        ----------
        on_hold : callable(attempt, Measured), optional
            Called for every held attempt (the bad readings and why).

        Returns
        -------
        Measured
            Good readings (``wait_s`` is the total time, holds included).

        Raises
        ------
        SafetyViolationError
            MAJOR severity on a safety measurement (``exc.measured`` has the readings).
        BadReadingError
            ``max_retries + 1`` bad attempts in a row (``exc.measured``: the last).
        """
        retries = self.config.machine.max_retries
        total = 0.0
        attempt = 0
        while True:
            meas = self.measure()
            total += meas.wait_s
            if meas.violation:
                exc: EPICSError = SafetyViolationError(meas.violation)
                exc.measured = meas  # type: ignore[attr-defined]
                raise exc
            if meas.problem is None:
                meas.wait_s = total
                return meas
            attempt += 1
            if on_hold is not None:
                on_hold(attempt, meas)
            if attempt > retries:
                exc = BadReadingError(
                    f"{attempt} bad readings in a row (max_retries = {retries}); last: "
                    f"{meas.problem}"
                )
                exc.measured = meas  # type: ignore[attr-defined]
                raise exc

    def evaluate(self, theta: Any, *, previous: Any = None) -> Measured:
        """One safe evaluation for any optimizer: check, write, verify, settle, measure.

        The same safety layer as :class:`MachineTuner` (the check before any write, put
        completion, readback, hold-and-retry, violations) for a script or an optimizer
        other than Safe ES (Xopt, Badger). The step limit is checked against
        ``previous`` (default: the last written setting; the start setting at first).

        Returns
        -------
        Measured
            ``J``, ``h``, the averaged ``values`` and every reading.

        Raises
        ------
        MachineSafetyError, EPICSError, ReadbackError, BadReadingError,
        SafetyViolationError
            As :meth:`write` and :meth:`acquire`.
        """
        prev = previous
        if prev is None:
            prev = self.last_written if self.last_written is not None else self.initial
        self.write(theta, previous=prev)
        if self.config.machine.settle > 0:
            time.sleep(self.config.machine.settle)
        return self.acquire()

    # --------------------------------------------------------------- restore
    def restore(self, target: Any = None, *, pause: float = 0.0) -> RollbackReport:
        """Ramp the setpoints to ``target`` (default: their start values).

        Increments of at most ``max_step`` each, every one checked, written, read back;
        ``pause`` seconds between them. Never raises for a machine failure: the report
        says what happened.
        """
        cfg = self.config
        tgt = self.initial if target is None else np.asarray(target, dtype=float)
        if tgt is None:
            return RollbackReport(False, [], None, None, 0, "never connected")
        report = RollbackReport(False, tgt.tolist(), None, None, 0)
        if self.dry_run:
            report.error = "dry run: nothing to restore"
            return report
        try:
            self._require()
            cur = self.read_setpoints()
            report.start = cur.tolist()
            delta = tgt - cur
            ratio = float(np.max(np.abs(delta) / cfg.max_step))
            within = np.all(np.abs(delta) <= cfg.tolerance)
            # floor(ratio) + 1 increments: each strictly below max_step despite rounding
            steps = 0 if within else math.floor(ratio) + 1
            prev = cur
            for j in range(1, steps + 1):
                v = tgt if j == steps else cur + delta * (j / steps)
                self.write(v, previous=prev)
                prev = v
                report.increments = j
                if pause > 0 and j < steps:
                    time.sleep(pause)
            final = self.read_setpoints()
            report.final = final.tolist()
            report.ok = bool(np.all(np.abs(final - tgt) <= cfg.tolerance))
            if not report.ok:
                report.error = f"setpoints read {final.tolist()} after the ramp"
        except (CBFTuneError, OSError) as exc:
            report.error = f"{type(exc).__name__}: {exc}"
        except KeyboardInterrupt:
            report.error = "interrupted (Ctrl-C during the rollback)"
        return report


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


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
        unchanged machine, so the loop, the checker and the readings are exercised).
    rollback : bool, optional
        Restore the start setpoints when the run stops (default: the config's).
    controller : object, optional
        Anything with ``ask() -> θ`` and ``tell(J, h)`` (and, to record the estimator
        state, ``get_state()``); default: :class:`~cbf_tune.SafeES` with a
        :class:`~cbf_tune.filters.QPFilter` built from the config.
    overwrite : bool
        Replace an existing journal.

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
    ) -> None:
        if not isinstance(config, MachineConfig):
            raise TypeError(
                f"config must be a MachineConfig (cbf_tune.epics.load_config), got "
                f"{type(config).__name__}"
            )
        self.config = config
        self.journal_path = Path(journal)
        self.dry_run = bool(dry_run)
        self.rollback_enabled = config.machine.rollback if rollback is None else bool(rollback)
        self.machine = Machine(config, dry_run=dry_run)
        self.controller = controller
        self._custom_controller = controller is not None
        self._overwrite = overwrite
        self._journal: Any = None
        self._i = 0
        self._started = False
        self._closed = False
        self._next_start = 0.0
        self._t_start = 0.0
        self._last_setpoint: np.ndarray | None = None
        self._wrote = False
        self.holds = 0
        self.overruns = 0
        self.rollback_report: RollbackReport | None = None
        self.stop_reason: str | None = None
        self.error: str | None = None

    # ---------------------------------------------------------------- start
    def _build_controller(self, theta0: np.ndarray) -> Any:
        from ..es import SafeES
        from ..filters import QPFilter

        cfg = self.config
        a = cfg.es.amplitudes(cfg.n)
        lo, hi = cfg.lower, cfg.upper
        margin = _QP_MARGIN * (hi - lo)
        inner_lo, inner_hi = lo + a + margin, hi - a - margin
        outside = (theta0 < inner_lo) | (theta0 > inner_hi)
        if outside.any():
            bad = ", ".join(
                f"{p.name} = {v:g} (needs [{lo_:g}, {hi_:g}])"
                for p, v, lo_, hi_, o in zip(cfg.parameters, theta0, inner_lo, inner_hi, outside)
                if o
            )
            raise MachineSafetyError(
                f"the machine starts within the dither amplitude a of a bound, so the dithered "
                f"setpoint would leave the bounds: {bad}; move it inside or lower [es] a. "
                f"Nothing was written"
            )
        max_step_hat = cfg.max_step - cfg.dither_step() - margin
        filt = QPFilter(
            cfg.filter.get("solver", "osqp"),
            lower=inner_lo,
            upper=inner_hi,
            max_step=max_step_hat,
            on_infeasible=cfg.filter.get("on_infeasible", "slack"),
            **{k: cfg.filter[k] for k in ("slack_weight",) if k in cfg.filter},
        )
        return SafeES(cfg.es, theta0, safety_filter=filt, n_constraints=len(cfg.h))

    def _header(self) -> dict[str, Any]:
        from .._version import __version__
        from ..records import SIGNAL_PREFIX, versions

        cfg = self.config
        units_k = {p.unit for p in cfg.parameters}
        theta_unit = units_k.pop() if len(units_k) == 1 else "see knob_units"
        units = {
            "theta": theta_unit,
            "theta_hat": theta_unit,
            "J": cfg.J_unit,
            "h": cfg.h_unit,
            "knob_units": ",".join(p.unit for p in cfg.parameters),
        }
        for m in cfg.measurements:
            units[SIGNAL_PREFIX + m.name] = m.unit
        filt = getattr(self.controller, "safety_filter", None)
        conf = cfg.to_dict()
        conf.update(plant=f"epics:{Path(cfg.source).name}", algo="safe")
        return {
            "config": conf,
            "knob": cfg.knob_names,
            "constraint": list(cfg.h_names),
            "signals": [m.name for m in cfg.measurements],
            "theta0": self.machine.initial.tolist(),
            "units": units,
            "meta": {
                "cbf_tune_version": __version__,
                "versions": versions(),
                "created": _now_iso(),
                "dry_run": self.dry_run,
                "rollback_enabled": self.rollback_enabled,
                "controller": type(self.controller).__name__,
                "filter": None if filt is None else filt.describe(),
                "es_params": cfg.es.to_dict(),
                "ioc_limits": self.machine.ioc_limits,
                "readbacks0": self.machine.readbacks().tolist(),
                "pvs": [pv for pv, _ in cfg.pv_names()],
            },
        }

    def start(self) -> None:
        """Connect, read the start setpoints, build the controller, open the journal.

        Nothing is written. Raises the errors of :meth:`Machine.connect`, and
        :class:`~cbf_tune.errors.MachineSafetyError` if the start is within the dither
        amplitude of a bound.
        """
        if self._started:
            return
        from ..records import JournalWriter

        self.machine.connect()
        try:
            theta0 = self.machine.initial
            assert theta0 is not None
            if not self._custom_controller:
                self.controller = self._build_controller(theta0)
            self.journal_path.parent.mkdir(parents=True, exist_ok=True)
            self._journal = JournalWriter(
                self.journal_path, self._header(), overwrite=self._overwrite
            )
        except BaseException:
            self.machine.close()
            raise
        self._last_setpoint = theta0.copy()
        self._started = True
        self._t_start = self._next_start = time.monotonic()
        self._event("start", theta0=theta0.tolist(), dry_run=self.dry_run)
        log.info(
            "started%s: %s at %s",
            " (dry run)" if self.dry_run else "",
            self.config.knob_names,
            theta0.tolist(),
        )

    def _event(self, what: str, **fields: Any) -> None:
        if self._journal is not None:
            self._journal.event(what, time=_now_iso(), **fields)

    # ----------------------------------------------------------------- step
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
        cfg = self.config
        ms = cfg.machine
        dt = cfg.es.dt
        # steps on a fixed grid of period dt; a step that starts late (the previous one
        # took longer than dt, e.g. held) is an overrun and restarts the grid
        now = time.monotonic()
        if now <= self._next_start:
            time.sleep(self._next_start - now)
            t_begin = self._next_start
        else:
            if self._i > 0:
                self.overruns += 1
            t_begin = now
        self._next_start = t_begin + dt
        i = self._i
        ctrl = self.controller
        t_i = float(getattr(ctrl, "t", i * dt))
        theta = np.array(ctrl.ask(), dtype=float).reshape(-1)
        state = ctrl.get_state() if hasattr(ctrl, "get_state") else None
        base = {"step": i, "t": t_i, "proposal": theta.tolist()}
        try:
            theta = self.machine.check(theta, previous=self._last_setpoint)
        except MachineSafetyError as exc:
            self._event("refused", **base, action="refused", reason=str(exc), written=None)
            raise
        timing: dict[str, float] = {}
        if self.dry_run:
            written = None
            readback = self.machine.readbacks().tolist()
            action = "dry_run"
        else:
            # set first: an interrupt during the puts must still lead to the rollback
            self._wrote = True
            try:
                w = self.machine.write(theta, previous=self._last_setpoint)
            except ReadbackError as exc:
                self._event(
                    "readback_failed",
                    **base,
                    action="stopped",
                    reason=str(exc),
                    written=theta.tolist(),
                    readback=self.machine.readbacks().tolist(),
                )
                raise
            except EPICSError as exc:
                self._event(
                    "write_failed",
                    **base,
                    action="stopped",
                    reason=str(exc),
                    written=theta.tolist(),
                )
                raise
            self._last_setpoint = theta.copy()
            written = theta.tolist()
            readback = w["readback"]
            timing.update(write=w["write_s"], readback=w["readback_s"])
            action = "applied"
        if ms.settle > 0:
            time.sleep(ms.settle)
        timing["settle"] = ms.settle
        holds = 0

        def on_hold(attempt: int, bad: Measured) -> None:
            nonlocal holds
            holds = attempt
            self.holds += 1
            self._event(
                "hold",
                **base,
                attempt=attempt,
                action="held",
                reason=bad.problem,
                written=written,
                readback=readback,
                readings=[r.to_dict() for r in bad.readings],
            )
            log.warning("step %d held (%d/%d): %s", i, attempt, ms.max_retries, bad.problem)

        try:
            meas = self.machine.acquire(on_hold=on_hold)
        except SafetyViolationError as exc:
            bad = exc.measured
            self._event(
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
        read_s = meas.wait_s
        timing["read"] = read_s
        J, h = meas.J, meas.h
        floor_hit = bool(np.min(h) < cfg.h_floor)
        info = None
        if not floor_hit:
            m = len(cfg.h)
            info = ctrl.tell(J, h if m > 1 else float(h[0]))
        timing["total"] = time.monotonic() - t_begin
        line = self._step_line(i, t_i, theta, state, info, J, h, meas, written, readback)
        reason = ""
        if floor_hit:
            reason = f"h = {h.tolist()} below the hard floor {cfg.h_floor:g}: the run stops"
        elif holds:
            reason = f"applied after {holds} held attempt(s)"
        line.update(action=action, reason=reason, holds=holds, timing=timing)
        self._journal.append(line)
        self._i += 1
        if floor_hit:
            raise HardFloorError(f"step {i}: {reason}")
        return StepOutcome(
            i, t_i, action, theta, J, h, dict(meas.values), list(meas.readings), holds, timing
        )

    def _step_line(
        self,
        i: int,
        t_i: float,
        theta: np.ndarray,
        state: Any,
        info: Any,
        J: float,
        h: np.ndarray,
        meas: Measured,
        written: list[float] | None,
        readback: list[float],
    ) -> dict[str, Any]:
        n, m = self.config.n, len(self.config.h)
        ctrl = self.controller
        line: dict[str, Any] = {
            "step": i,
            "t": t_i,
            "time": _now_iso(),
            "theta": theta.tolist(),
            "J": J,
            "h": h.tolist(),
            "signals": dict(meas.values),
        }
        if state is not None:
            init = bool(state.initialized)
            line.update(
                theta_hat=state.theta_hat[0].tolist(),
                G_J=state.G_J[0].tolist(),
                eta_J=float(state.eta_J[0]) if init else J,
                G_h=state.G_h[0].tolist() if state.G_h.shape[1] == m else None,
                eta_h=(state.eta_h[0].tolist() if init else h.tolist())
                if state.eta_h.shape[1] == m
                else None,
            )
        if info is not None:
            line.update(
                correction=np.asarray(getattr(info, "correction", np.zeros(n))).tolist(),
                safety_active=bool(np.asarray(getattr(info, "safety_active", False))),
                filter_status=int(np.asarray(getattr(info, "status", 3))),
            )
        else:
            line.update(correction=[0.0] * n, safety_active=False, filter_status=3)
        th_next = getattr(ctrl, "theta_hat", None)
        if th_next is not None:
            line["theta_hat_next"] = np.asarray(th_next, dtype=float).reshape(-1).tolist()
            line["filtered"] = line["theta_hat_next"]
        line.update(
            proposal=theta.tolist(),
            written=written,
            readback=readback,
            readings=[r.to_dict() for r in meas.readings],
        )
        return line

    # ------------------------------------------------------------ run, stop
    def run(self, steps: int | None = None, *, on_error: str = "stop") -> Any:
        """Run ``steps`` steps (default the config's ``[run] steps``), stop, roll back.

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
        if n_steps is None or isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 1:
            raise ConfigError(
                f"give the number of steps (run(steps=N), --steps N or [run] steps), got "
                f"{n_steps!r}"
            )
        if on_error not in ("stop", "raise"):
            raise ConfigError(f"on_error must be 'stop' or 'raise', got {on_error!r}")
        self.start()
        reason, err, pending = "steps", None, None
        try:
            for _ in range(int(n_steps)):
                self.step()
        except HardFloorError as exc:
            reason, err, pending = "h_floor", str(exc), exc
        except SafetyViolationError as exc:
            reason, err, pending = "safety_violation", str(exc), exc
        except BadReadingError as exc:
            reason, err, pending = "bad_readings", str(exc), exc
        except ReadbackError as exc:
            reason, err, pending = "readback", str(exc), exc
        except MachineSafetyError as exc:
            reason, err, pending = "refused", str(exc), exc
        except EPICSError as exc:
            reason, err, pending = "epics_error", str(exc), exc
        except CBFTuneError as exc:
            reason, err, pending = "error", f"{type(exc).__name__}: {exc}", exc
        except KeyboardInterrupt as exc:
            reason, err, pending = "interrupted", "interrupted (Ctrl-C or SIGTERM)", exc
        except Exception as exc:  # a bug or an unexpected library error: stop safely, re-raise
            self.close(stop_reason="exception", error=f"{type(exc).__name__}: {exc}")
            raise
        if err:
            log.error("run stopped at step %d: %s", self._i, err)
        self.close(stop_reason=reason, error=err)
        if pending is not None and on_error == "raise":
            raise pending
        return self.result()

    def rollback(self) -> RollbackReport:
        """Ramp the parameters back to their start values now (journaled)."""
        if self.dry_run or not self._wrote:
            init = self.machine.initial
            rep = RollbackReport(
                True,
                [] if init is None else init.tolist(),
                None,
                None,
                0,
                None,
                note="nothing was written",
            )
            self._event("rollback", ok=True, increments=0, note=rep.note)
            self.rollback_report = rep
            return rep
        rep = self.machine.restore(pause=self.config.es.dt)
        self.rollback_report = rep
        self._last_setpoint = None if rep.final is None else np.array(rep.final)
        self._event(
            "rollback",
            ok=rep.ok,
            target=rep.target,
            start=rep.start,
            final=rep.final,
            increments=rep.increments,
            error=rep.error,
        )
        if rep.ok:
            log.warning(
                "rolled back to the start values %s in %d increment(s)", rep.target, rep.increments
            )
        else:
            log.error(
                "ROLLBACK FAILED (%s): the parameters may not be at their start values; set by "
                "hand: %s",
                rep.error,
                self._by_hand(),
            )
        return rep

    def _by_hand(self) -> str:
        init = self.machine.initial
        if init is None:
            return "(unknown)"
        return ", ".join(f"{p.setpoint} = {v:.6g}" for p, v in zip(self.config.parameters, init))

    def close(self, stop_reason: str = "closed", error: str | None = None) -> None:
        """Stop: roll back (unless disabled), write the footer, disconnect. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.stop_reason, self.error = stop_reason, error
        try:
            if self._started:
                if self.rollback_enabled:
                    self.rollback()
                elif self._wrote:
                    self._event("no_rollback", reason="rollback disabled")
                    log.warning(
                        "not rolled back (rollback disabled): parameters left at %s",
                        None if self._last_setpoint is None else self._last_setpoint.tolist(),
                    )
                rep = self.rollback_report
                if rep is None:
                    rb = "disabled" if self._wrote else "disabled (nothing was written)"
                elif rep.note:
                    rb = f"ok ({rep.note})"
                else:
                    rb = "ok" if rep.ok else f"FAILED: {rep.error}"
                if self._journal is not None:
                    self._journal.close(
                        stop_reason=stop_reason,
                        error=error,
                        steps=self._i,
                        holds=self.holds,
                        overruns=self.overruns,
                        rollback=rb,
                        rollback_report=None if rep is None else rep.__dict__,
                        set_by_hand=None if rep is None or rep.ok else self._by_hand(),
                        wall_time_s=time.monotonic() - self._t_start,
                        ended=_now_iso(),
                    )
        finally:
            self.machine.close()

    def result(self) -> Any:
        """The journal read back as a :class:`cbf_tune.RunResult`."""
        from ..records import load_record

        return load_record(self.journal_path)

    @property
    def steps_done(self) -> int:
        return self._i

    def __enter__(self) -> MachineTuner:
        self.start()
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc is None:
            self.close(stop_reason=self.stop_reason or "closed")
        elif isinstance(exc, KeyboardInterrupt):
            self.close(stop_reason="interrupted", error="interrupted (Ctrl-C or SIGTERM)")
        else:
            self.close(stop_reason="exception", error=f"{exc_type.__name__}: {exc}")


def summarize(result: Any) -> str:
    """A short human summary of a machine run's record."""
    meta: Mapping[str, Any] = result.meta
    lines = [
        f"steps: {result.n_steps} · stop: {result.stop_reason}"
        + (f" ({meta.get('error')})" if meta.get("error") else "")
    ]
    if result.n_steps:
        J, h = result.J[:, 0], result.h[:, 0]
        lines.append(
            f"J: {J[0]:.4g} -> {J[-1]:.4g} · min h {np.nanmin(h):.4g} · last h "
            f"{np.round(h[-1], 4).tolist()}"
        )
    rb = meta.get("rollback", "unknown")
    lines.append(f"rollback: {rb}")
    if meta.get("set_by_hand"):
        lines.append(f"SET BY HAND: {meta['set_by_hand']}")
    lines.append(f"held attempts: {meta.get('holds', 0)} · overruns: {meta.get('overruns', 0)}")
    return "\n".join(lines)

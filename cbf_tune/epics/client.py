r"""The machine client: a machine's parameters and measurements, checked and verified.

:class:`Machine` (over Channel Access, ``caproto.threading.client``, or PVAccess, p4p:
each PV by its config's ``protocol``, :mod:`cbf_tune.epics.channels`) connects every PV of a
:class:`~cbf_tune.epics.config.MachineConfig` before anything is written, checks a
setting (finite, inside the bounds, change within the step limit) *before* any write
(:meth:`Machine.check`), writes with put-completion and verifies the readbacks within a
tolerance and a timeout (:meth:`Machine.write`), reads the measurements with their
severity and timestamp (:meth:`Machine.measure`, :meth:`Machine.acquire`), and ramps the
parameters back (:meth:`Machine.restore`). A control-room script or an optimizer other
than Safe ES (Xopt, Badger) can drive the machine through it directly;
:class:`~cbf_tune.epics.tuner.MachineTuner` runs Safe ES on it.

A reading is **bad** if it is NaN/inf, has INVALID severity, is stale (its timestamp has
not advanced for ``max_age`` seconds), or its PV is disconnected. MAJOR severity on a
*safety* measurement (one used in h) is a **violation**.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..errors import (
    BadReadingError,
    CBFTuneError,
    ConfigError,
    EPICSError,
    MachineSafetyError,
    ReadbackError,
    SafetyViolationError,
    UnknownPVError,
)
from .config import MachineConfig
from .readings import INVALID, MAJOR, Measured, RollbackReport, _Monitor

__all__ = ["Machine"]

log = logging.getLogger(__name__)


class Machine:
    """The machine side of a run, over CA or PVA (see the module docstring).

    Parameters
    ----------
    config : MachineConfig
    dry_run : bool
        Never write (:meth:`write` and :meth:`restore` refuse).
    on_intent : callable(values, previous), optional
        Called by every :meth:`write` after the check and before the first put is sent,
        with the checked setpoints and the previous ones (None if unknown): the place to
        journal a write before it can happen, so that after a ``kill -9`` the journal
        names the values that may be on the machine. If it raises, nothing is written.

    Notes
    -----
    Uses ``caproto.threading.client`` with its own broadcaster, configured like any CA
    client by ``EPICS_CA_ADDR_LIST``, ``EPICS_CA_AUTO_ADDR_LIST`` and
    ``EPICS_CA_SERVER_PORT``, and for PVs with ``protocol = "pva"`` a p4p context
    configured by ``EPICS_PVA_ADDR_LIST``, ``EPICS_PVA_AUTO_ADDR_LIST`` and
    ``EPICS_PVA_BROADCAST_PORT`` (read when :meth:`connect` is called). A measurement PV
    must post every sample (an ai record with ``MDEL = -1``, or a value that changes
    each scan): an update with an old timestamp does not count as new.
    """

    def __init__(
        self,
        config: MachineConfig,
        *,
        dry_run: bool = False,
        on_intent: Callable[[np.ndarray, np.ndarray | None], None] | None = None,
    ) -> None:
        self.config = config
        self.dry_run = bool(dry_run)
        self.on_intent = on_intent
        self._cond = threading.Condition()
        self._ctx: Any = None
        self._sp: list[Any] = []
        self._rb_mon: list[_Monitor] = []
        self._meas_mon: list[_Monitor] = []
        self._subs: list[Any] = []
        #: IOC timestamp of the readback update that confirmed the last write: readings
        #: must be newer (``[machine] after_readback``).
        self._not_before = -math.inf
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
        from .channels import open_context

        cfg = self.config
        ms = cfg.machine
        self._ctx = open_context(cfg.pv_protocols(), timeout=ms.write_timeout)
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
                f"IOC is reachable (EPICS_CA_ADDR_LIST, EPICS_CA_SERVER_PORT; over PVA "
                f"EPICS_PVA_ADDR_LIST, EPICS_PVA_BROADCAST_PORT). Nothing was written"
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
            from .channels import close_context

            close_context(ctx)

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
        """The setpoint PVs' values now (a CA or PVA get) [PV units]."""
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
        if self.on_intent is not None:
            self.on_intent(arr.copy(), None if prev is None else np.asarray(prev, dtype=float))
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
            if ok and cfg.machine.after_readback:  # readings must be newer (MachineSettings)
                self._not_before = max(
                    [self._not_before, *(m.latest.timestamp for m in self._rb_mon if m.latest)]
                )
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
        the previous reading used (and, with ``[machine] after_readback``, than the
        readback update that confirmed the last write), count. Returns early on a bad
        reading or a violation; a PV without a new timestamp for ``max_age`` seconds is
        stale (or disconnected, if its channel is down: a reconnection within ``max_age``
        is waited for).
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
                # a reading taken before the readback confirmed the last write is not used
                mon.used_ts = max(mon.used_ts, self._not_before)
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

        Between two attempts it waits until every measurement has posted a fresh update
        (a later timestamp), or ``max_age`` seconds (:meth:`wait_fresh`). So a stale or
        disconnected signal, which posts nothing new, is held through for about
        ``(max_retries + 1)·max_age`` seconds; NaN or INVALID readings, which keep
        arriving, for ``max_retries + 1`` fresh readings.

        Parameters
        ----------
        on_hold : callable(attempt, Measured), optional
            Called for every held attempt (1, 2, ..., ``max_retries + 1``; the bad
            readings and why), before the wait.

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
                exc: EPICSError = SafetyViolationError(meas.violation, meas)
                raise exc
            if meas.problem is None:
                meas.wait_s = total
                return meas
            attempt += 1
            if on_hold is not None:
                on_hold(attempt, meas)
            if attempt > retries:
                exc = BadReadingError(
                    f"{attempt} bad attempts in a row (the first and max_retries = {retries} "
                    f"retries); last: {meas.problem}"
                )
                exc.measured = meas  # type: ignore[attr-defined]
                raise exc
            total += self.wait_fresh()

    def wait_fresh(self, timeout: float | None = None) -> float:
        """Wait until every measurement PV has a later timestamp than now, or ``timeout``.

        Parameters
        ----------
        timeout : float, optional
            At most this long [s] (default ``max_age``).

        Returns
        -------
        float
            The time waited [s].
        """
        self._require()
        wait = self.config.machine.max_age if timeout is None else float(timeout)
        t0 = time.monotonic()
        with self._cond:
            seen = [mon.max_ts for mon in self._meas_mon]
            self._cond.wait_for(
                lambda: all(
                    mon.connected and mon.max_ts > ts for mon, ts in zip(self._meas_mon, seen)
                ),
                timeout=wait,
            )
        return time.monotonic() - t0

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
    def ramp(self, start: Any, target: Any) -> list[np.ndarray]:
        """The settings of a ramp from ``start`` to ``target`` (``target`` last).

        ``floor(max_i |Δ_i|/max_step_i) + 1`` equal increments, so each is strictly below
        every step limit despite rounding; none if every parameter is already within its
        tolerance of the target.
        """
        cfg = self.config
        cur = np.asarray(start, dtype=float)
        tgt = np.asarray(target, dtype=float)
        delta = tgt - cur
        if np.all(np.abs(delta) <= cfg.tolerance):
            return []
        steps = math.floor(float(np.max(np.abs(delta) / cfg.max_step))) + 1
        return [tgt if j == steps else cur + delta * (j / steps) for j in range(1, steps + 1)]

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
            path = self.ramp(cur, tgt)
            prev = cur
            for j, v in enumerate(path, start=1):
                self.write(v, previous=prev)
                prev = v
                report.increments = j
                if pause > 0 and j < len(path):
                    time.sleep(pause)
            final = self.read_setpoints()
            report.final = final.tolist()
            report.ok = bool(np.all(np.abs(final - tgt) <= cfg.tolerance))
            if not report.ok:
                report.error = f"setpoints read {final.tolist()} after the ramp"
        except (CBFTuneError, OSError) as exc:
            report.error = f"{type(exc).__name__}: {exc}"
        except KeyboardInterrupt:
            report.error = "interrupted during the ramp (a second signal or Ctrl-C)"
        return report

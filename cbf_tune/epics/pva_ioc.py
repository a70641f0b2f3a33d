r"""The soft IOC over PVAccess: the same plant and PVs as :mod:`.ioc`, as NTScalars (p4p).

``cbf-tune ioc PLANT --protocol pva`` serves :class:`PVAPlantIOC`: the PV names, the
plant, the scan, the noise, the write log and the fault injection of
:class:`~cbf_tune.epics.ioc.PlantIOC` (whose docstring lists them), served by p4p's
PVAccess server (PVXS) instead of caproto:

* setpoints: ``NTScalar`` double with ``display`` (units, precision 6, limits) and
  ``control.limitLow``/``limitHigh`` = the knob's bounds. A put of NaN or outside the
  limits is rejected (the client's put completes with an error, the value stays, the PV
  goes to MAJOR with message ``WRITE``), as the CA IOC does;
* readbacks and measured signals: read-only ``NTScalar`` doubles; a measurement's
  ``alarm.severity`` (INVALID for ``invalid``, MAJOR for ``beam_off``, with the CA
  status name, ``READ`` or ``LOLO``, as ``alarm.message``) and ``timeStamp`` (the scan's
  time; frozen for ``stale``) come from the same scan as over CA;
* ``FAULT`` an ``NTEnum`` (the choices :data:`~cbf_tune.epics.ioc.FAULTS`), ``RESET``,
  ``WRITES``, ``REJECTS``, ``SCANS`` ``NTScalar`` integers.

Networking: the server binds ``--interface`` (default 127.0.0.1 only) with TCP port and
UDP search port ``--port`` (default ``EPICS_PVAS_SERVER_PORT``, else 5075; the search
port ``EPICS_PVAS_BROADCAST_PORT``, else 5076), beacons to the served interfaces only.
Clients need ``EPICS_PVA_ADDR_LIST=127.0.0.1``, ``EPICS_PVA_AUTO_ADDR_LIST=NO`` and
``EPICS_PVA_BROADCAST_PORT`` = the search port
(:func:`cbf_tune.epics.testing.pva_env`).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Sequence
from typing import Any

from ..errors import EPICSError
from .ioc import FAULTS, READBACK_SUFFIX, PlantIOC

__all__ = ["PVAPlantIOC", "run_pva_ioc", "server_conf"]

log = logging.getLogger(__name__)

#: Severities of the PVA alarm structure (the same numbers as CA's).
_MAJOR, _INVALID = 2, 3


class PVAPlantIOC(PlantIOC):
    """:class:`~cbf_tune.epics.ioc.PlantIOC` served over PVAccess (module docstring).

    The parameters are those of :class:`~cbf_tune.epics.ioc.PlantIOC`. The puts are
    handled on p4p's worker threads and the scan runs in its own thread
    (:meth:`start_scan`); a lock guards the applied setting they share.
    """

    def _build_pvdb(self) -> dict[str, Any]:
        from p4p.nt import NTEnum, NTScalar
        from p4p.server.thread import SharedPV

        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._timers: set[threading.Timer] = set()
        now = time.time()
        ioc = self

        class ReadOnly:
            def put(self, pv: Any, op: Any) -> None:
                op.done(error=f"{op.name()} is read-only")

        class Setpoint:
            def __init__(self, i: int, name: str, lo: float, hi: float) -> None:
                self.i, self.name, self.lo, self.hi = i, name, lo, hi

            def put(self, pv: Any, op: Any) -> None:
                ioc._put_setpoint(self, pv, op)

        class Fault:
            def put(self, pv: Any, op: Any) -> None:
                ioc._put_fault(pv, op)

        class Reset:
            def put(self, pv: Any, op: Any) -> None:
                ioc._reset_now()
                op.done()

        db: dict[str, Any] = {}
        self._setpoints, self._readbacks = [], []
        for i, k in enumerate(self.plant.knobs):
            lo, hi = float(k.lower), float(k.upper)
            meta = {
                "display.units": k.unit,
                "display.precision": 6,
                "display.limitLow": lo,
                "display.limitHigh": hi,
            }
            v0 = float(self.start[k.name])
            sp = SharedPV(
                nt=NTScalar("d", display=True, control=True, form=True),
                initial={"value": v0, **meta, "control.limitLow": lo, "control.limitHigh": hi},
                timestamp=now,
                handler=Setpoint(i, self.pv(k.name), lo, hi),
            )
            rb = SharedPV(
                nt=NTScalar("d", display=True, form=True),
                initial={"value": v0, **meta},
                timestamp=now,
                handler=ReadOnly(),
            )
            db[self.pv(k.name)] = sp
            db[self.pv(k.name + READBACK_SUFFIX)] = rb
            self._setpoints.append(sp)
            self._readbacks.append(rb)
        self._measured = {}
        for sig, ch in self.channels.items():
            chan = SharedPV(
                nt=NTScalar("d", display=True, form=True),
                initial={"value": 0.0, "display.units": self._units.get(sig, "")},
                timestamp=now,
                handler=ReadOnly(),
            )
            db[self.pv(ch)] = chan
            self._measured[sig] = chan
        self._fault_pv = SharedPV(
            nt=NTEnum(), initial={"index": 0, "choices": list(FAULTS)}, handler=Fault()
        )
        db[self.pv("FAULT")] = self._fault_pv
        db[self.pv("RESET")] = SharedPV(nt=NTScalar("i"), initial=0, handler=Reset())
        self._writes_pv = SharedPV(nt=NTScalar("i"), initial=0, handler=ReadOnly())
        self._rejects_pv = SharedPV(nt=NTScalar("i"), initial=0, handler=ReadOnly())
        self._scans_pv = SharedPV(nt=NTScalar("i"), initial=0, handler=ReadOnly())
        db[self.pv("WRITES")] = self._writes_pv
        db[self.pv("REJECTS")] = self._rejects_pv
        db[self.pv("SCANS")] = self._scans_pv
        return db

    # ------------------------------------------------------------- the puts
    def _post_counts(self) -> None:
        """Publish WRITES and REJECTS after a put (PVAccess: posted to the shared PVs)."""
        self._writes_pv.post(self.writes, timestamp=time.time())
        self._rejects_pv.post(self.rejects, timestamp=time.time())

    def _put_setpoint(self, sp: Any, pv: Any, op: Any) -> None:
        raw = op.value()
        try:
            value = float(raw)
        except (TypeError, ValueError):
            value = math.nan
        with self._lock:
            if not math.isfinite(value):
                reason = "not a finite number"
            elif not sp.lo <= value <= sp.hi:
                reason = f"{value!r} outside the drive limits [{sp.lo:g}, {sp.hi:g}]"
            else:
                reason = ""
            if reason:
                self._log_write(sp.name, value, False, reason)
                pv.post(float(pv.current()), severity=_MAJOR, message="WRITE",
                        timestamp=time.time())  # fmt: skip
                op.done(error=f"cannot write {sp.name} = {raw!r}: {reason}")
                return
            self._log_write(sp.name, value, True, "")
            pv.post(value, severity=0, message="", timestamp=time.time())
            self._follow_now(sp.i, value)
        op.done()

    def _follow_now(self, i: int, value: float) -> None:
        """Readback ``i`` follows an accepted setpoint (at once, or after the delay)."""
        if self.fault == "readback_stuck":
            return

        def follow() -> None:
            with self._lock:
                if self.fault == "readback_stuck" or self._stop.is_set():
                    return
                self.applied[i] = value
                self._readbacks[i].post(value, timestamp=time.time())

        if self.readback_delay == 0:
            follow()
            return
        timer = threading.Timer(self.readback_delay, follow)
        timer.daemon = True
        self._timers = {t for t in self._timers if t.is_alive()} | {timer}
        timer.start()

    def _put_fault(self, pv: Any, op: Any) -> None:
        val = op.value().raw["value"]
        idx = int(val["index"])
        if not 0 <= idx < len(FAULTS):
            op.done(error=f"unknown fault index {idx}; choose from {FAULTS}")
            return
        with self._lock:
            self.fault = FAULTS[idx]
        pv.post({"index": idx, "choices": list(FAULTS)}, timestamp=time.time())
        log.info("fault set to %s", self.fault)
        op.done()

    def _reset_now(self) -> None:
        """Setpoints and readbacks back to the start values (alarms cleared), fault none."""
        with self._lock:
            self.fault = "none"
            now = time.time()
            for i, k in enumerate(self.plant.knobs):
                v = float(self.start[k.name])
                self.applied[i] = v
                self._setpoints[i].post(v, severity=0, message="", timestamp=now)
                self._readbacks[i].post(v, timestamp=now)
            self._fault_pv.post({"index": 0, "choices": list(FAULTS)}, timestamp=now)
            self._log_line({"t": now, "event": "reset", "values": dict(self.start)})
        log.info("reset to %s", self.start)

    # ------------------------------------------------------------- the scan
    def scan_once(self) -> None:
        """Measure at the applied setting and post every reading (one scan)."""
        with self._lock:  # the puts change the applied setting and the fault
            fault = self.fault
            try:
                sample = self._sample(time.monotonic() - self._t0)
            except Exception:  # a plant error must not kill the IOC: report, keep scanning
                log.exception("plant evaluation failed")
                sample = {}
        now = time.time()  # the record's processing time: when the sample was taken
        for sig, (v, sev, st) in sample.items():
            chan = self._measured[sig]
            if fault == "stale" and sig in self._last:
                v_old, ts_old = self._last[sig]
                chan.post(v_old, timestamp=ts_old)
                continue
            chan.post(float(v), timestamp=now, severity=int(sev),
                      message="" if int(sev) == 0 else st.name)  # fmt: skip
            self._last[sig] = (float(v), now)
        self.scans += 1
        self._scans_pv.post(self.scans, timestamp=time.time())

    def scan_forever(self) -> None:
        """:meth:`scan_once` every ``scan`` seconds until :meth:`stop`."""
        period = self.scan
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.scan_once()
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:  # overran: skip missed ticks instead of bursting
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    def stop(self) -> None:
        self._stop.set()
        for t in list(self._timers):
            t.cancel()


def server_conf(interfaces: Sequence[str], port: int | None) -> dict[str, str]:
    """The PVXS server configuration: bound to ``interfaces``, TCP and UDP on ``port``."""
    if port is None:
        tcp = os.environ.get("EPICS_PVAS_SERVER_PORT", "5075")
        udp = os.environ.get("EPICS_PVAS_BROADCAST_PORT", "5076")
    else:
        tcp = udp = str(int(port))
    addrs = " ".join(interfaces)
    conf = {
        "EPICS_PVAS_INTF_ADDR_LIST": addrs,
        "EPICS_PVAS_SERVER_PORT": tcp,
        "EPICS_PVAS_BROADCAST_PORT": udp,
    }
    if list(interfaces) != ["0.0.0.0"]:  # beacons only where we serve
        conf["EPICS_PVAS_BEACON_ADDR_LIST"] = addrs
        conf["EPICS_PVAS_AUTO_BEACON_ADDR_LIST"] = "NO"
    return conf


def run_pva_ioc(
    ioc: PVAPlantIOC, *, interfaces: Sequence[str] = ("127.0.0.1",), port: int | None = None
) -> None:
    """Serve ``ioc`` over PVAccess until interrupted (blocks; SIGINT/SIGTERM stop it)."""
    try:
        from p4p.server import Server
    except ImportError as exc:  # pragma: no cover - p4p is the [pva] extra
        raise EPICSError("--protocol pva needs p4p: pip install 'cbf-tune[pva]'") from exc
    conf = server_conf(interfaces, port)
    scanner = threading.Thread(target=ioc.scan_forever, name="scan", daemon=True)
    server = Server(providers=[ioc.pvdb], conf=conf, useenv=False)
    try:
        scanner.start()
        log.info("PVA server: %s", server.conf())
        while scanner.is_alive():
            scanner.join(0.5)  # the main thread stays free for signal handlers
    finally:
        ioc.stop()
        server.stop()
        ioc.close()

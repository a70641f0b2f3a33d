r"""A soft IOC (caproto's pure-Python Channel Access server) serving a simulated plant.

``cbf-tune ioc PLANT`` (or ``python -m cbf_tune.epics.ioc PLANT``) serves any registered
plant (:func:`cbf_tune.make_plant`) as an EPICS soft IOC, so the machine side of
cbf_tune (:mod:`cbf_tune.epics.tuner`) can be run and tested against a real Channel
Access server instead of a mock.

PVs (``P`` is ``--prefix``)
---------------------------
``P<knob>``
    One writable setpoint per knob (double), with the knob's unit, precision 6 and
    drive limits DRVL/DRVH = the knob's bounds (served as the control limits). A put
    outside the limits, or of NaN, is **rejected** (the client gets a put failure, the
    value is unchanged, the PV goes to WRITE/MAJOR alarm until the next good put). A
    real ao record *clips* to DRVL/DRVH instead; this IOC rejects so that an
    out-of-range write is loud and shows in the write log. cbf_tune never sends one (it
    refuses before writing), and would catch a clipped value by its readback check.
``P<knob>:RBV``
    Read-only readback: the value the (simulated) supply applies. It follows the
    setpoint ``--readback-delay`` seconds after a put (0: at once). The plant is
    evaluated at the readbacks.
``P<channel>``
    Read-only measured signals, updated every ``--scan`` seconds like an ai record, each
    with its own timestamp and alarm severity. For ``steering`` these are the two
    currents under the paper's channel names: ``TDCM001102`` (I_b) and ``TDBA001101``
    (I_c), in mA, with the plant's noise. Other plants serve every signal of
    ``plant.measure`` under its own name, plus ``J`` and the safety metric(s) ``h``
    (``h0``, ``h1``, ... for several). ``--alias SIGNAL=CHANNEL`` renames one.
``PFAULT``
    Fault injection (enum, writable): ``none``; ``nan`` (readings are NaN, severity
    NO_ALARM); ``stale`` (the scan re-posts the last value with its old timestamp: the
    timestamp stops advancing); ``invalid`` (severity INVALID, status READ);
    ``beam_off`` (currents near zero — only the plant's measurement noise — with
    MAJOR/LOLO); ``readback_stuck`` (readbacks stop following the setpoints).
``PRESET``
    Put any value: setpoints and readbacks back to the start values, FAULT back to
    ``none`` (logged as a ``reset`` line in the write log, not as a write).
``PWRITES``, ``PREJECTS``
    Read-only counts of accepted and rejected setpoint puts.
``PSCANS``
    Read-only count of completed scans (posted after each scan's readings), so a client
    can wait for "k more scans" instead of sleeping against the scan period.

The write log (``--write-log FILE``) gets one JSON line per setpoint put, accepted or
rejected (``{"t", "pv", "value", "accepted", "reason"}``), and one per reset; each line
is flushed, so a test can check from outside that nothing out of bounds was written.

Noise: the plant's own ``measure`` is used at every scan. A plant whose constructor
takes ``n_average`` is built with ``n_average=1`` unless ``--option n_average=N`` is
given, so each scan is one raw sample (the tuner averages ``n_average`` of them, like
the paper's 10-point average).

Networking: the IOC binds to ``--interface`` (default 127.0.0.1, loopback only) on UDP
and TCP port ``--port`` (default ``EPICS_CA_SERVER_PORT``, else 5064); beacons go to
that interface only. Clients need ``EPICS_CA_ADDR_LIST=127.0.0.1``,
``EPICS_CA_AUTO_ADDR_LIST=NO`` and the same ``EPICS_CA_SERVER_PORT``.

Two adjustments make caproto's server answer like an EPICS IOC (both measured on
loopback, see ``comparisons/bench_epics.py``): TCP_NODELAY on its sockets (caproto
creates them with ``proto=0``, which makes asyncio skip it; a put completion queued behind
a monitor update then waited ~40 ms for a delayed ACK), and monitor updates sent as soon
as they are queued (``CAPROTO_SERVER_HIGH_LOAD_TIMEOUT_SEC=0`` unless set; caproto's
batching wait otherwise costs >= 1 ms per update).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import inspect
import json
import logging
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..errors import CBFTuneError, ConfigError
from ..validation import number, parse_pairs

__all__ = [
    "FAULTS",
    "MACHINE_SIGNALS",
    "READBACK_SUFFIX",
    "PlantIOC",
    "add_ioc_arguments",
    "main",
    "run_ioc",
]

log = logging.getLogger(__name__)

#: Values of the FAULT PV, in enum order.
FAULTS = ("none", "nan", "stale", "invalid", "beam_off", "readback_stuck")
#: Suffix of the readback PV of each knob.
READBACK_SUFFIX = ":RBV"
#: Plants whose machine measures only some signals, under its own channel names.
MACHINE_SIGNALS: dict[str, dict[str, str]] = {
    "steering": {"I_b": "TDCM001102", "I_c": "TDBA001101"},
}


class PlantIOC:
    """The PV database and scan loop of a soft IOC for one plant.

    Parameters
    ----------
    plant : str
        Registered plant name (``cbf-tune plants``).
    prefix : str
        Prepended to every PV name.
    scan : float
        Scan period of the measured PVs [s].
    plant_options : mapping, optional
        Keyword options of the plant's constructor (``noise``, ``n_average``, ...).
    initial : mapping, optional
        Start value of some knobs {knob name: value} [knob units] (default: the plant's
        default setting); must lie inside the knob bounds.
    seed : int, optional
        Seed of the measurement noise (None: unseeded, new noise at every start).
    write_log : path-like, optional
        JSON-lines log of every setpoint put and reset (appended, flushed per line).
    readback_delay : float
        Delay between an accepted put and the readback following it [s].
    aliases : mapping, optional
        {signal name: channel name} for the served measurements.

    Raises
    ------
    ConfigError
        Unknown knob or signal name, an initial value out of bounds, or a bad number.
    """

    def __init__(
        self,
        plant: str,
        *,
        prefix: str = "",
        scan: float = 0.1,
        plant_options: Mapping[str, Any] | None = None,
        initial: Mapping[str, float] | None = None,
        seed: int | None = None,
        write_log: str | os.PathLike | None = None,
        readback_delay: float = 0.0,
        aliases: Mapping[str, str] | None = None,
    ) -> None:
        from ..plant_api.registry import get_plant_class, make_plant

        scan = number("scan (the scan period, s)", scan, positive=True, error=ConfigError)
        readback_delay = number(
            "readback_delay (s)", readback_delay, nonneg=True, error=ConfigError
        )
        opts = dict(plant_options or {})
        factory = get_plant_class(plant)
        try:
            accepts_n = "n_average" in inspect.signature(factory).parameters
        except (TypeError, ValueError):
            accepts_n = False
        if accepts_n:
            opts.setdefault("n_average", 1)
        opts.setdefault("seed", seed)
        self.seed = opts["seed"]
        self.plant = make_plant(plant, **opts)
        self.plant_name = plant
        self.prefix = prefix
        self.scan = float(scan)
        self.readback_delay = float(readback_delay)
        self.fault = "none"
        self._tasks: set[asyncio.Task] = set()  # keep references until they finish
        self.writes = 0
        self.rejects = 0
        self.scans = 0
        self._t0 = time.monotonic()
        self._log_path = None if write_log is None else Path(write_log)
        self._log: IO[str] | None = None
        if self._log_path is not None:
            self._log = open(self._log_path, "a", encoding="utf-8")  # noqa: SIM115

        names = self.plant.knob_names
        start = dict(zip(names, self.plant.default.tolist()))
        for k, v in (initial or {}).items():
            if k not in start:
                raise ConfigError(f"unknown knob {k!r} in initial values; knobs: {names}")
            start[k] = float(v)
        self.plant.check_theta(np.array([start[k] for k in names]), name="initial setting")
        self.start = start
        self.applied = np.array([start[k] for k in names], dtype=float)

        table = dict(MACHINE_SIGNALS.get(plant, {}))
        if not table:
            table = {s.name: s.name for s in self.plant.signal_info}
            table["J"] = "J"
            if self.plant.m == 1:
                table["h"] = "h"
            else:
                table.update({f"h{i}": f"h{i}" for i in range(self.plant.m)})
        for sig, ch in (aliases or {}).items():
            if sig not in table:
                raise ConfigError(
                    f"--alias {sig}={ch}: {sig!r} is not a served signal; served: {list(table)}"
                )
            table[sig] = ch
        self.channels = table  # signal name -> channel name (without prefix)
        units = {s.name: s.unit for s in self.plant.signal_info}
        units["J"] = self.plant.cost.unit
        self._units = units
        self._last: dict[str, tuple[float, float]] = {}  # signal -> (value, timestamp)
        self.pvdb = self._build_pvdb()

    # ------------------------------------------------------------- the database
    def pv(self, name: str) -> str:
        """Full PV name of ``name`` (prefix added)."""
        return f"{self.prefix}{name}"

    def _build_pvdb(self) -> dict[str, Any]:
        import caproto
        from caproto import AccessRights, ChannelDouble, ChannelEnum, ChannelInteger

        ioc = self

        class ReadOnlyDouble(ChannelDouble):
            def check_access(self, hostname: str, username: str) -> AccessRights:
                return AccessRights.READ

        class ReadOnlyInteger(ChannelInteger):
            def check_access(self, hostname: str, username: str) -> AccessRights:
                return AccessRights.READ

        class Setpoint(ChannelDouble):
            def __init__(self, *, knob_index: int, pvname: str, **kwargs: Any) -> None:
                super().__init__(**kwargs)
                self.knob_index = knob_index
                self.pvname = pvname

            async def verify_value(self, data: Any) -> Any:
                raw = data[0] if isinstance(data, list | tuple | np.ndarray) else data
                try:
                    value = float(raw)
                except (TypeError, ValueError):
                    value = math.nan
                if not math.isfinite(value):
                    ioc._log_write(self.pvname, value, False, "not a finite number")
                    raise caproto.CannotExceedLimits(f"cannot write {raw!r}: not finite")
                try:
                    out = await super().verify_value(data)
                except Exception as exc:
                    ioc._log_write(self.pvname, value, False, str(exc))
                    raise
                ioc._log_write(self.pvname, value, True, "")
                await ioc._follow(self.knob_index, value)
                return out

        class Fault(ChannelEnum):
            async def verify_value(self, data: Any) -> Any:
                value = await super().verify_value(data)
                v = value[0] if isinstance(value, list | tuple) else value
                if isinstance(v, bytes):
                    v = v.decode()
                if isinstance(v, int | np.integer):
                    v = FAULTS[int(v)]
                if v not in FAULTS:
                    raise caproto.CaprotoValueError(f"unknown fault {v!r}; choose from {FAULTS}")
                ioc.fault = str(v)
                log.info("fault set to %s", v)
                return value

        class Reset(ChannelInteger):
            async def verify_value(self, data: Any) -> Any:
                await ioc.reset()
                return data

        now = time.time()
        db: dict[str, Any] = {}
        self._setpoints: list[Any] = []
        self._readbacks: list[Any] = []
        for i, k in enumerate(self.plant.knobs):
            sp = Setpoint(
                knob_index=i,
                pvname=self.pv(k.name),
                value=float(self.start[k.name]),
                units=k.unit,
                precision=6,
                lower_ctrl_limit=float(k.lower),
                upper_ctrl_limit=float(k.upper),
                lower_disp_limit=float(k.lower),
                upper_disp_limit=float(k.upper),
                timestamp=now,
            )
            rb = ReadOnlyDouble(
                value=float(self.start[k.name]),
                units=k.unit,
                precision=6,
                lower_disp_limit=float(k.lower),
                upper_disp_limit=float(k.upper),
                timestamp=now,
            )
            db[self.pv(k.name)] = sp
            db[self.pv(k.name + READBACK_SUFFIX)] = rb
            self._setpoints.append(sp)
            self._readbacks.append(rb)
        self._measured: dict[str, Any] = {}
        for sig, ch in self.channels.items():
            chan = ReadOnlyDouble(
                value=0.0, units=self._units.get(sig, ""), precision=6, timestamp=now
            )
            db[self.pv(ch)] = chan
            self._measured[sig] = chan
        db[self.pv("FAULT")] = Fault(value="none", enum_strings=FAULTS)
        db[self.pv("RESET")] = Reset(value=0)
        self._writes_pv = ReadOnlyInteger(value=0)
        self._rejects_pv = ReadOnlyInteger(value=0)
        self._scans_pv = ReadOnlyInteger(value=0)
        db[self.pv("WRITES")] = self._writes_pv
        db[self.pv("REJECTS")] = self._rejects_pv
        db[self.pv("SCANS")] = self._scans_pv
        self._fault_pv = db[self.pv("FAULT")]
        return db

    # -------------------------------------------------------------- behaviour
    def _log_line(self, obj: Mapping[str, Any]) -> None:
        if self._log is not None:
            self._log.write(json.dumps(obj) + "\n")
            self._log.flush()

    def _log_write(self, pv: str, value: float, accepted: bool, reason: str) -> None:
        if accepted:
            self.writes += 1
        else:
            self.rejects += 1
            log.warning("rejected put %s = %r: %s", pv, value, reason)
        v = value if math.isfinite(value) else str(value)
        self._log_line(
            {"t": time.time(), "pv": pv, "value": v, "accepted": accepted, "reason": reason}
        )
        self._post_counts()

    def _post_counts(self) -> None:
        """Publish WRITES and REJECTS after a put (Channel Access: as an asyncio task)."""
        task = asyncio.get_running_loop().create_task(self._publish_counts())
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _publish_counts(self) -> None:
        await self._writes_pv.write(self.writes, verify_value=False)
        await self._rejects_pv.write(self.rejects, verify_value=False)

    async def _follow(self, i: int, value: float) -> None:
        """Make readback ``i`` follow an accepted setpoint (after the readback delay)."""
        if self.fault == "readback_stuck":
            return

        async def later() -> None:
            await asyncio.sleep(self.readback_delay)
            if self.fault == "readback_stuck":
                return
            self.applied[i] = value
            await self._readbacks[i].write(value, verify_value=False)

        if self.readback_delay == 0:
            self.applied[i] = value
            await self._readbacks[i].write(value, verify_value=False)
        else:
            task = asyncio.get_running_loop().create_task(later())
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    async def reset(self) -> None:
        """Setpoints and readbacks back to the start values (alarms cleared), fault none."""
        from caproto import AlarmSeverity, AlarmStatus

        self.fault = "none"
        for i, k in enumerate(self.plant.knobs):
            v = float(self.start[k.name])
            self.applied[i] = v
            await self._setpoints[i].write(
                v, verify_value=False, status=AlarmStatus.NO_ALARM, severity=AlarmSeverity.NO_ALARM
            )
            await self._readbacks[i].write(v, verify_value=False)
        await self._fault_pv.write("none", verify_value=False)
        self._log_line({"t": time.time(), "event": "reset", "values": dict(self.start)})
        log.info("reset to %s", self.start)

    def _sample(self, t: float) -> dict[str, tuple[float, Any, Any]]:
        """One scan: {signal: (value, severity, status)} at the applied setting."""
        from caproto import AlarmSeverity, AlarmStatus

        meas = self.plant.measure(self.applied, t=t)
        vals = {k: float(v) for k, v in meas.signals.items()}
        vals["J"] = float(meas.J)
        h = np.atleast_1d(meas.h)
        if h.shape[0] == 1:
            vals["h"] = float(h[0])
        for i, hv in enumerate(h):
            vals[f"h{i}"] = float(hv)
        out: dict[str, tuple[float, Any, Any]] = {}
        fault = self.fault
        exact: dict[str, float] | None = None
        if fault == "beam_off" and hasattr(self.plant, "values"):
            J0, h0, sig0 = self.plant.values(self.applied, t=t)
            exact = {k: float(v) for k, v in sig0.items()}
            exact["J"] = float(J0)
            h0 = np.atleast_1d(h0)
            if h0.shape[0] == 1:
                exact["h"] = float(h0[0])
            for i, hv in enumerate(h0):
                exact[f"h{i}"] = float(hv)
        ok = (AlarmSeverity.NO_ALARM, AlarmStatus.NO_ALARM)
        for sig in self.channels:
            v = vals[sig]
            sev, st = ok
            if fault == "nan":
                v = math.nan
            elif fault == "invalid":
                sev, st = AlarmSeverity.INVALID_ALARM, AlarmStatus.READ
            elif fault == "beam_off":
                # no beam: the monitor reads its own noise around zero
                v = v - exact[sig] if exact is not None else 0.0
                sev, st = AlarmSeverity.MAJOR_ALARM, AlarmStatus.LOLO
            out[sig] = (v, sev, st)
        return out

    async def scan_loop(self, async_lib: Any = None) -> None:
        """Measure at the applied setting every ``scan`` seconds and post the readings."""
        period = self.scan
        next_t = time.monotonic()
        while True:
            try:
                sample = self._sample(time.monotonic() - self._t0)
            except Exception:  # a plant error must not kill the IOC: report, keep scanning
                log.exception("plant evaluation failed")
                sample = {}
            now = time.time()  # the record's processing time: when the sample was taken
            for sig, (v, sev, st) in sample.items():
                chan = self._measured[sig]
                if self.fault == "stale" and sig in self._last:
                    v_old, ts_old = self._last[sig]
                    await chan.write(v_old, timestamp=ts_old, verify_value=False)
                    continue
                # verify_value=False: caproto's alarm-limit check would override sev/st
                await chan.write(v, timestamp=now, severity=sev, status=st, verify_value=False)
                self._last[sig] = (v, now)
            self.scans += 1
            await self._scans_pv.write(self.scans, verify_value=False)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:  # overran: skip missed ticks instead of bursting
                next_t = time.monotonic()
                delay = 0.0
            await asyncio.sleep(delay)

    def describe(self) -> str:
        """The PVs served, one per line."""
        noise = "unseeded" if self.seed is None else f"seed {self.seed}"
        lines = [f"soft IOC for plant {self.plant_name!r}, scan {self.scan:g} s, noise {noise}"]
        for k in self.plant.knobs:
            lines.append(
                f"  {self.pv(k.name):<24} setpoint [{k.unit}], limits [{k.lower:g}, {k.upper:g}]"
                f"; readback {self.pv(k.name + READBACK_SUFFIX)}"
            )
        for sig, ch in self.channels.items():
            lines.append(f"  {self.pv(ch):<24} measured {sig} [{self._units.get(sig, '')}]")
        lines.append(f"  {self.pv('FAULT'):<24} fault injection: {', '.join(FAULTS)}")
        lines.append(f"  {self.pv('RESET'):<24} put anything: back to the start values")
        lines.append(f"  {self.pv('SCANS'):<24} completed scans")
        return "\n".join(lines)

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


class _NoRepeaterBeacons(logging.Filter):
    """Drop caproto's error for beacons refused because no CA repeater listens (loopback)."""

    def __init__(self) -> None:
        super().__init__()
        self.dropped = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if str(record.msg).startswith("Failed to send beacon"):
            if self.dropped == 0:
                log.info("no CA repeater is listening for beacons; clients still connect")
            self.dropped += 1
            return False
        return True


def _nodelay_server_sockets() -> None:
    """Set TCP_NODELAY on the IOC's listening sockets (accepted circuits inherit it).

    caproto's asyncio server creates its TCP sockets with ``proto=0``, so asyncio's own
    TCP_NODELAY (applied only when ``proto == IPPROTO_TCP``) is skipped; then a put
    response queued behind a monitor update waits for the client's delayed ACK (~40 ms on
    Linux). EPICS's own server sets TCP_NODELAY; this makes the soft IOC do the same.
    """
    import socket

    import caproto.asyncio.server as aserver

    make = aserver._create_bound_tcp_socket
    if getattr(make, "_cbf_tune_nodelay", False):
        return

    async def make_nodelay(addr: str, port: int) -> socket.socket:
        sock = await make(addr, port)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return sock

    make_nodelay._cbf_tune_nodelay = True  # type: ignore[attr-defined]
    aserver._create_bound_tcp_socket = make_nodelay


def run_ioc(
    ioc: PlantIOC, *, interfaces: Sequence[str] = ("127.0.0.1",), port: int | None = None
) -> None:
    """Serve ``ioc`` until interrupted (blocks).

    Parameters
    ----------
    ioc : PlantIOC
    interfaces : sequence of str
        Addresses to bind (default loopback only).
    port : int, optional
        CA server port (UDP search and first TCP port tried); default
        ``EPICS_CA_SERVER_PORT`` or 5064.
    """
    if port is not None:
        os.environ["EPICS_CA_SERVER_PORT"] = str(int(port))
    # caproto's server holds a monitor update for up to 10 ms when another follows within
    # that time, to batch them (CAPROTO_SERVER_HIGH_LOAD_TIMEOUT_SEC, read when
    # caproto.server is first imported; any wait > 0 costs >= 1 ms, epoll's resolution).
    # A real IOC posts at once; 0 makes this one do the same (each update sent as queued).
    if "caproto.server.common" not in sys.modules:
        os.environ.setdefault("CAPROTO_SERVER_HIGH_LOAD_TIMEOUT_SEC", "0")
    if list(interfaces) != ["0.0.0.0"]:
        # beacons only where we serve (no broadcast out of a loopback-only IOC)
        os.environ.setdefault("EPICS_CAS_BEACON_ADDR_LIST", " ".join(interfaces))
        os.environ.setdefault("EPICS_CAS_AUTO_BEACON_ADDR_LIST", "NO")
    from caproto.server import run

    _nodelay_server_sockets()
    logging.getLogger("caproto.ctx").addFilter(_NoRepeaterBeacons())

    async def startup(async_lib: Any) -> None:
        await ioc.scan_loop(async_lib)

    try:
        run(ioc.pvdb, interfaces=list(interfaces), startup_hook=startup)
    finally:
        ioc.close()


IOC_EPILOG = """examples:
  cbf-tune ioc steering                               (loopback, port 5064, scan 0.1 s)
  cbf-tune ioc steering --port 5070 --scan 0.02 --write-log ioc-writes.jsonl
  cbf-tune ioc steering --set TBSM502P01=0.3 --option noise=false
  cbf-tune ioc quadratic --prefix SIM: --alias J=SIM_COST
  cbf-tune ioc steering --protocol pva --port 5080     (PVAccess: NTScalar PVs, p4p)

then, from another shell (same port):
  export EPICS_CA_ADDR_LIST=127.0.0.1 EPICS_CA_AUTO_ADDR_LIST=NO EPICS_CA_SERVER_PORT=5070
  caproto-get TDCM001102 TBSM402P01
  caproto-put FAULT beam_off        (none, nan, stale, invalid, beam_off, readback_stuck)
  caproto-put RESET 1
  cbf-tune tune --config steering.toml --dry-run
over PVA (--protocol pva --port 5080):
  export EPICS_PVA_ADDR_LIST=127.0.0.1 EPICS_PVA_AUTO_ADDR_LIST=NO EPICS_PVA_BROADCAST_PORT=5080
  python -m p4p.client.cli get TDCM001102; python -m p4p.client.cli put FAULT=nan
  cbf-tune tune --config my-steering.toml --dry-run   (a copy with [machine] protocol = "pva")

PVs: one setpoint per knob (drive limits = the knob bounds; out-of-range puts are
rejected), KNOB:RBV readbacks, the measured signals (steering: TDCM001102 = I_b,
TDBA001101 = I_c [mA]), FAULT, RESET, WRITES, REJECTS, SCANS. Stop it with Ctrl-C or
SIGTERM."""


def add_ioc_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``cbf-tune ioc`` (shared with ``python -m cbf_tune.epics.ioc``)."""
    p.add_argument("plant", help="registered plant to serve (cbf-tune plants)")
    p.add_argument(
        "--protocol",
        choices=("ca", "pva"),
        default="ca",
        help="serve over Channel Access (caproto, default) or PVAccess (p4p: NTScalar PVs, "
        "the same names, plant and faults; cbf_tune.epics.pva_ioc)",
    )
    p.add_argument("--prefix", default="", help="prefix of every PV name")
    p.add_argument(
        "--port",
        type=int,
        default=None,
        help="CA server port (default: $EPICS_CA_SERVER_PORT, else 5064); with --protocol "
        "pva the PVA TCP and UDP search port (default 5075 and 5076)",
    )
    p.add_argument(
        "--interface",
        action="append",
        help="address to serve on (repeatable; default 127.0.0.1 only; 0.0.0.0 for all)",
    )
    p.add_argument("--scan", type=float, default=0.1, help="scan period of the readings [s]")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of the measurement noise (default: unseeded, new noise each start)",
    )
    p.add_argument(
        "--option", action="append", metavar="KEY=VALUE", help="plant constructor option"
    )
    p.add_argument("--set", action="append", metavar="KNOB=VALUE", help="start value of a knob")
    p.add_argument(
        "--alias", action="append", metavar="SIGNAL=CHANNEL", help="serve SIGNAL as CHANNEL"
    )
    p.add_argument(
        "--readback-delay",
        dest="readback_delay",
        type=float,
        default=0.0,
        help="seconds until a readback follows its setpoint",
    )
    p.add_argument(
        "--write-log", dest="write_log", help="JSON-lines log of every setpoint put and reset"
    )
    p.add_argument(
        "--drift",
        metavar="SPEC",
        help="a drifting plant: drift law(s) of its drift parameters in time since the IOC "
        "started [s], e.g. 'linear:y0=0.001;ou:yp0=0.02@tau=30,seed=1' for steering "
        "(kinds linear, sine, step, ou: cbf_tune.plant_api.drift)",
    )


def _with_drift(options: dict[str, Any], drift: str | None) -> dict[str, Any]:
    """The plant options with ``--drift SPEC`` as the plant's ``drift`` option."""
    if drift is not None:
        if "drift" in options:
            raise ConfigError("give the drift once: --drift SPEC or --option drift=SPEC")
        options = {**options, "drift": drift}
    return options


def ioc_from_args(args: argparse.Namespace) -> PlantIOC:
    """Build the IOC from parsed ``cbf-tune ioc`` arguments."""
    cls = PlantIOC
    if getattr(args, "protocol", "ca") == "pva":
        from .pva_ioc import PVAPlantIOC as cls
    return cls(
        args.plant,
        prefix=args.prefix,
        scan=args.scan,
        plant_options=_with_drift(parse_pairs(args.option, "--option"), args.drift),
        initial={
            k: number(f"--set {k}", v, fix="give KNOB=<number>", error=ConfigError)
            for k, v in parse_pairs(args.set, "--set").items()
        },
        seed=args.seed,
        write_log=args.write_log,
        readback_delay=args.readback_delay,
        aliases={k: str(v) for k, v in parse_pairs(args.alias, "--alias").items()},
    )


def cmd_ioc(args: argparse.Namespace) -> int:
    """``cbf-tune ioc``: build and serve (blocks until SIGINT or SIGTERM)."""
    from ..cli.checks import check_ioc_aliases, check_ioc_args
    from ..signals import SignalGuard

    interfaces, port = check_ioc_args(args)  # before anything is built or "serving" printed
    ioc = ioc_from_args(args)
    check_ioc_aliases(args, ioc)
    pva = getattr(args, "protocol", "ca") == "pva"
    default = os.environ.get("EPICS_PVAS_SERVER_PORT", "5075") if pva else None
    shown = port if port is not None else default or os.environ.get("EPICS_CA_SERVER_PORT", "5064")
    print(ioc.describe(), flush=True)
    print(
        f"serving {'PVAccess' if pva else 'Channel Access'} on {', '.join(interfaces)} port "
        f"{shown} (Ctrl-C to stop)",
        flush=True,
    )

    with contextlib.suppress(KeyboardInterrupt), SignalGuard(once=False):
        if pva:
            from .pva_ioc import run_pva_ioc

            run_pva_ioc(ioc, interfaces=interfaces, port=port)  # type: ignore[arg-type]
        else:
            run_ioc(ioc, interfaces=interfaces, port=port)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cbf_tune.epics.ioc PLANT [options]``."""
    p = argparse.ArgumentParser(
        prog="python -m cbf_tune.epics.ioc",
        description="Serve a simulated plant as an EPICS soft IOC (caproto).",
        epilog=IOC_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_ioc_arguments(p)
    p.add_argument("-v", "--verbose", action="count", default=0)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2))
    try:
        return cmd_ioc(args)
    except CBFTuneError as exc:
        print(f"ioc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

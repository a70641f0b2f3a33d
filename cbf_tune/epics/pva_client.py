r"""PVAccess channels (p4p) with the calls the Machine makes of a PV (:mod:`.channels`).

EPICS 7 IOCs publish normative types: an ``NTScalar`` carries ``value``, ``alarm``
(``severity``, ``status``, ``message``) and ``timeStamp`` in one structure, and the
control limits in ``control.limitLow``/``limitHigh``. :class:`PVAChannel` maps them onto
the response of a CA read (``data``, ``metadata.severity``, ``metadata.timestamp``,
``metadata.lower_ctrl_limit``, ...; the alarm condition named in ``alarm.message``
becomes CA's status code), so :class:`~cbf_tune.epics.client.Machine` applies
the same checks to both: freshness by the IOC's timestamp, INVALID and MAJOR severities,
the drive limits against the config's bounds.

Puts are sent with completion (pvRequest ``record[block=true]``: the server answers once
it has processed the put, and an IOC that rejects it answers with an error), all of a
write's puts in flight at once, as over CA. p4p is `the maintained Python binding
<https://epics-base.github.io/p4p/>`_ of PVXS, EPICS 7's own PVAccess implementation.

Configuration is PVAccess's usual environment, read when the Machine connects:
``EPICS_PVA_ADDR_LIST``, ``EPICS_PVA_AUTO_ADDR_LIST``, ``EPICS_PVA_BROADCAST_PORT``
(UDP searches), ``EPICS_PVA_NAME_SERVERS`` (TCP name servers).
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from ..errors import EPICSError

__all__ = ["PVAChannel", "PVAContext", "PVAResponse", "pva_response"]

log = logging.getLogger(__name__)

#: pvRequest of a put with completion (the server answers after processing it).
PUT_REQUEST = "field()record[block=true,process=passive]"


@dataclass(frozen=True, slots=True)
class PVAMetadata:
    """The CA-like metadata of one NTScalar update."""

    severity: int
    status: int
    timestamp: float
    lower_ctrl_limit: float = 0.0
    upper_ctrl_limit: float = 0.0
    message: str = ""


@dataclass(frozen=True, slots=True)
class PVAResponse:
    """A read or monitor update: ``data`` (the value first) and its ``metadata``."""

    data: tuple[Any, ...]
    metadata: PVAMetadata


@dataclass(frozen=True, slots=True)
class PutStatus:
    success: bool
    name: str


@dataclass(frozen=True, slots=True)
class PutResponse:
    """The answer to a put: ``status.success`` and, if not, why (``status.name``)."""

    status: PutStatus


def _get(value: Any, key: str, default: Any) -> Any:
    try:
        return value.get(key, default)
    except (KeyError, AttributeError, TypeError):
        return default


def pva_response(value: Any) -> PVAResponse:
    """A p4p ``Value`` (an NTScalar, or an NTEnum) as a CA-like response."""
    v = _get(value, "value", math.nan)
    if hasattr(v, "get") and _get(v, "index", None) is not None:  # NTEnum: the choice
        idx = int(v["index"])
        choices = list(_get(v, "choices", []))
        v = choices[idx] if 0 <= idx < len(choices) else idx
    sec = _get(value, "timeStamp.secondsPastEpoch", 0)
    ns = _get(value, "timeStamp.nanoseconds", 0)
    message = str(_get(value, "alarm.message", ""))
    md = PVAMetadata(
        severity=int(_get(value, "alarm.severity", 0)),
        status=_ca_status(message, int(_get(value, "alarm.status", 0))),
        timestamp=float(sec) + float(ns) * 1e-9,
        lower_ctrl_limit=float(_get(value, "control.limitLow", 0.0)),
        upper_ctrl_limit=float(_get(value, "control.limitHigh", 0.0)),
        message=message,
    )
    return PVAResponse((v,), md)


def _ca_status(message: str, status: int) -> int:
    """The CA alarm status of an NTScalar alarm: the condition named by ``alarm.message``
    (``LOLO``, ``READ``, ...: what an EPICS 7 IOC's QSRV puts there), else PVA's own
    ``alarm.status`` (its source: DEVICE, DRIVER, RECORD, ...)."""
    from caproto import AlarmStatus

    try:
        return int(AlarmStatus[message.strip().upper()].value) if message else status
    except KeyError:
        return status


class PVASubscription:
    """A monitor of one PV: ``add_callback(cb)`` starts it, ``clear()`` ends it."""

    def __init__(self, channel: PVAChannel) -> None:
        self.channel = channel
        self._callbacks: list[Callable[[Any, PVAResponse], None]] = []
        self._sub: Any = None
        self._updated = False

    def add_callback(self, cb: Callable[[Any, PVAResponse], None]) -> None:
        self._callbacks.append(cb)
        if self._sub is None:
            ch = self.channel
            self._sub = ch.context.ctx.monitor(ch.name, self._on_event, notify_disconnect=True)

    def _on_event(self, value: Any) -> None:
        from p4p.client.thread import Disconnected

        if isinstance(value, Exception):
            # p4p reports every subscription as disconnected before its first update:
            # only a disconnect after an update is one
            if isinstance(value, Disconnected) and self._updated:
                self.channel._set_state("disconnected")
            else:
                log.debug("%s: %r", self.channel.name, value)
            return
        self._updated = True
        if self.channel.state != "connected":
            self.channel._set_state("connected")
        resp = pva_response(value)
        for cb in list(self._callbacks):
            cb(self, resp)

    def clear(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            sub.close()


class PVAChannel:
    """One PV over PVAccess (module docstring); searched for as soon as it is made."""

    def __init__(
        self, context: PVAContext, name: str, connection_state_callback: Any = None
    ) -> None:
        import p4p.client.raw as raw

        self.context = context
        self.name = name
        self.state = "disconnected"
        self._callbacks = [] if connection_state_callback is None else [connection_state_callback]
        self._connected = threading.Event()
        self._lock = threading.Lock()
        # operations in flight; a finished one is dropped by the next call from a client
        # thread (PVXS must not destroy an operation on its own worker thread)
        self._ops: dict[int, Any] = {}
        self._finished: set[int] = set()
        self._tokens = itertools.count()
        self._error: BaseException | None = None
        token = next(self._tokens)

        def on_first(value: Any) -> None:  # the first get: the channel is there
            with self._lock:
                self._finished.add(token)
            if isinstance(value, Exception):
                self._error = value
            else:
                self._set_state("connected")
            self._connected.set()

        op = raw.Context.get(context.ctx, name, on_first)
        with self._lock:
            self._ops[token] = op

    def _set_state(self, state: str) -> None:
        self.state = state
        for cb in list(self._callbacks):
            cb(self, state)

    def wait_for_connection(self, timeout: float) -> None:
        """Block until the PV answered its first get; TimeoutError after ``timeout``."""
        if not self._connected.wait(timeout):
            raise TimeoutError(f"{self.name} did not connect over PVA within {timeout:g} s")
        if self._error is not None:
            raise EPICSError(f"{self.name}: {self._error}")

    def read(self, *, data_type: str | None = None, timeout: float | None = None) -> PVAResponse:
        """The PV's value now with its metadata (``data_type`` is CA's; PVA sends all)."""
        value = self.context.ctx.get(self.name, timeout=5.0 if timeout is None else timeout)
        return pva_response(value)

    def subscribe(self, *, data_type: str = "time") -> PVASubscription:
        return PVASubscription(self)

    def write(
        self,
        values: Sequence[float],
        *,
        wait: bool = False,
        callback: Callable[[PutResponse], None] | None = None,
        timeout: float | None = None,
    ) -> None:
        """Send a put with completion of ``values[0]``; ``callback`` gets the answer.

        Only asynchronous puts (``wait=False``), as the Machine sends them; a put that
        never answers is cancelled when the channel's context closes.
        """
        import p4p.client.raw as raw

        if wait:
            raise EPICSError("PVAChannel.write sends asynchronous puts only (wait=False)")
        value = float(values[0])
        token = next(self._tokens)

        def done(result: Any) -> None:
            try:
                if callback is None:
                    pass
                elif result is None:
                    callback(PutResponse(PutStatus(True, "NORMAL")))
                else:
                    name = f"{type(result).__name__}: {result}"
                    callback(PutResponse(PutStatus(False, name)))
            finally:
                with self._lock:
                    self._finished.add(token)

        op = raw.Context.put(
            self.context.ctx,
            self.name,
            done,
            builder={"value": value},
            request=PUT_REQUEST,
            get=False,
        )
        with self._lock:
            self._ops[token] = op
            drop = [self._ops.pop(t) for t in self._finished if t != token and t in self._ops]
            self._finished &= {token}
        # released outside the lock: PVXS cancels an operation synchronously (it waits for
        # a callback still running, and that may need the lock)
        del drop

    def close(self) -> None:
        with self._lock:
            ops, self._ops = list(self._ops.values()), {}
        for op in ops:
            try:
                op.close()
            except Exception as exc:  # shutting down
                log.debug("cancelling an operation on %s: %s", self.name, exc)


class PVAContext:
    """A p4p client context (``nt=False``: raw normative-type structures) for channels.

    Reads ``EPICS_PVA_*`` from the environment when made.
    """

    def __init__(self) -> None:
        try:
            from p4p.client.thread import Context
        except ImportError as exc:  # pragma: no cover - p4p is the [pva] extra
            raise EPICSError("protocol 'pva' needs p4p: pip install 'cbf-tune[pva]'") from exc
        self.ctx = Context("pva", nt=False)
        self._channels: list[PVAChannel] = []

    def get_pvs(
        self, *names: str, connection_state_callback: Any = None, timeout: float | None = None
    ) -> list[PVAChannel]:
        out = [PVAChannel(self, n, connection_state_callback) for n in names]
        self._channels += out
        return out

    def close(self) -> None:
        for ch in self._channels:
            ch.close()
        self._channels = []
        self.ctx.close()

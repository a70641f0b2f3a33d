r"""The protocol factory: one context for a machine's PVs, each over CA or PVA.

:class:`~cbf_tune.epics.client.Machine` holds its safety layer (the check before any
write, put completion, readback verification, freshness by the IOC's timestamps, alarm
severities, rollback) once, above the protocol. Below it, every PV is a *channel* with
the few calls the Machine makes of it, which are those of a PV of
``caproto.threading.client``:

``name``
    The PV name.
``wait_for_connection(timeout)``
    Block until connected; raise on timeout.
``read(data_type=None | "time" | "control", timeout)``
    A response with ``data`` (a sequence, the value first) and ``metadata``
    (``severity``, ``status``, ``timestamp`` [POSIX s] and, for ``"control"``,
    ``lower_ctrl_limit``, ``upper_ctrl_limit``; equal limits mean "none set").
``subscribe(data_type="time")``
    A subscription with ``add_callback(cb)`` (``cb(sub, response)`` for every update,
    the response as for ``read``) and ``clear()``.
``write(values, wait=False, callback=cb, timeout=...)``
    Send a put with completion; ``cb(response)`` once the server has processed it,
    ``response.status.success`` true if it was accepted (``status.name`` says why not).

The connection state reaches the ``connection_state_callback(pv, state)`` given to
``get_pvs`` (``state`` ``"connected"`` or ``"disconnected"``).

Channel Access PVs are caproto's own (no wrapper: a config that is all CA gets a
caproto ``Context`` exactly as before). PVAccess PVs are
:class:`~cbf_tune.epics.pva_client.PVAChannel` (p4p). A config that mixes both gets a
:class:`MixedContext` that hands each name to its protocol's context.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from ..errors import EPICSError

__all__ = ["MixedContext", "close_context", "open_context"]

log = logging.getLogger(__name__)


def _ca_context(timeout: float) -> Any:
    from caproto.threading.client import Context, SharedBroadcaster

    return Context(SharedBroadcaster(), timeout=timeout)


def _close_ca(ctx: Any) -> None:
    try:
        ctx.disconnect(wait=False)
        ctx.broadcaster.disconnect(wait=False)
    except Exception as exc:  # shutting down: nothing else to do with it
        log.debug("disconnecting CA: %s", exc)


class MixedContext:
    """Channels of several protocols behind one ``get_pvs`` (module docstring).

    Parameters
    ----------
    protocols : mapping
        {PV name: "ca" | "pva"}; a name not in it is an error.
    timeout : float
        Default timeout of the CA context [s].
    """

    def __init__(self, protocols: Mapping[str, str], *, timeout: float) -> None:
        self.protocols = dict(protocols)
        self._timeout = float(timeout)
        self.contexts: dict[str, Any] = {}

    def _context(self, protocol: str) -> Any:
        ctx = self.contexts.get(protocol)
        if ctx is None:
            if protocol == "ca":
                ctx = _ca_context(self._timeout)
            elif protocol == "pva":
                from .pva_client import PVAContext

                ctx = PVAContext()
            else:
                raise EPICSError(f"unknown protocol {protocol!r}; use 'ca' or 'pva'")
            self.contexts[protocol] = ctx
        return ctx

    def get_pvs(
        self, *names: str, connection_state_callback: Any = None, timeout: float | None = None
    ) -> list[Any]:
        """The channels of ``names`` (each from its protocol's context), in order."""
        out = []
        for name in names:
            proto = self.protocols.get(name)
            if proto is None:
                raise EPICSError(f"no protocol known for PV {name!r}")
            kw: dict[str, Any] = {"timeout": timeout}
            if connection_state_callback is not None:
                kw["connection_state_callback"] = connection_state_callback
            (pv,) = self._context(proto).get_pvs(name, **kw)
            out.append(pv)
        return out

    def close(self) -> None:
        """Close every protocol's context (idempotent)."""
        contexts, self.contexts = self.contexts, {}
        for ctx in contexts.values():
            close_context(ctx)


def open_context(protocols: Mapping[str, str], *, timeout: float) -> Any:
    """The context of a machine whose PVs go over ``protocols`` ({pv: "ca" | "pva"}).

    All CA: a caproto ``Context`` with its own broadcaster (configured by
    ``EPICS_CA_ADDR_LIST``, ``EPICS_CA_AUTO_ADDR_LIST``, ``EPICS_CA_SERVER_PORT``).
    Any PVA: a :class:`MixedContext` (PVA configured by ``EPICS_PVA_ADDR_LIST``,
    ``EPICS_PVA_AUTO_ADDR_LIST``, ``EPICS_PVA_BROADCAST_PORT``, read now).
    """
    kinds = set(protocols.values())
    if kinds <= {"ca"}:
        return _ca_context(timeout)
    return MixedContext(protocols, timeout=timeout)


def close_context(ctx: Any) -> None:
    """Disconnect a context of :func:`open_context` (idempotent, never raises)."""
    if ctx is None:
        return
    if hasattr(ctx, "broadcaster"):  # caproto's
        _close_ca(ctx)
        return
    try:
        ctx.close()
    except Exception as exc:
        log.debug("closing a context: %s", exc)

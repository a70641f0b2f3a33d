r"""What the Channel Access client reads: monitor samples, collected measurements, reports.

:class:`Reading` is one monitor update of a measurement PV (value, severity, the IOC's
timestamp, the client's receipt time); :class:`Measured` is what one collection of
``n_average`` fresh readings of every measurement gave (J, h, or why it is bad);
:class:`RollbackReport` says what a ramp back to the start did. ``_Monitor`` keeps the
samples of one subscribed PV for :class:`~cbf_tune.epics.client.Machine`.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["INVALID", "MAJOR", "MINOR", "NO_ALARM", "Measured", "Reading", "RollbackReport"]

#: CA alarm severities.
NO_ALARM, MINOR, MAJOR, INVALID = 0, 1, 2, 3
SEVERITY_NAMES = {NO_ALARM: "NO_ALARM", MINOR: "MINOR", MAJOR: "MAJOR", INVALID: "INVALID"}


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

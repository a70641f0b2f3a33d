"""The machine config's parts, as parsed (:func:`cbf_tune.epics.config.parse_config`).

:class:`ParameterSpec` (a tuned parameter: PVs, bounds, step limit, tolerance),
:class:`MeasurementSpec` (a measured PV), :class:`MachineSettings` (the ``[machine]``
table) and :class:`MachineConfig` (all of it, with the objective and the gains).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..core.params import ESParams
from ..core.scaling import Scaling
from .expression import Expression
from .gains import raw_amplitudes

__all__ = ["MachineConfig", "MachineSettings", "MeasurementSpec", "ParameterSpec"]


@dataclass(frozen=True)
class ParameterSpec:
    """One tuned parameter: its PVs, bounds, step limit and readback tolerance.

    Attributes
    ----------
    name : str
        Label in the record (``knob`` coordinate).
    setpoint, readback : str
        Full PV names (prefix included); ``readback`` is ``setpoint`` when not given.
    lower, upper : float
        Bounds [PV units].
    max_step : float
        Largest change of the written value from one step to the next [PV units].
    tolerance : float
        Accepted |readback − written value| [PV units].
    unit : str
    scale : float or None
        PV units per scaled unit (None: the default, half the bound range, if scaled
        coordinates are on at all; :mod:`cbf_tune.epics.gains`).
    protocol : {"ca", "pva"}
        How its setpoint and readback are reached (default ``[machine] protocol``).
    """

    name: str
    setpoint: str
    readback: str
    lower: float
    upper: float
    max_step: float
    tolerance: float
    unit: str = ""
    scale: float | None = None
    protocol: str = "ca"


@dataclass(frozen=True)
class MeasurementSpec:
    """One measured PV: the name used in the expressions, the PV, unit, safety role, and
    the protocol it is read over (``"ca"`` or ``"pva"``)."""

    name: str
    pv: str
    unit: str = ""
    safety: bool = False
    protocol: str = "ca"


@dataclass(frozen=True)
class MachineSettings:
    """How to talk to the machine (section ``[machine]``); times in seconds.

    ``settle``, ``n_average`` and ``max_age`` depend on the machine and have no default.
    The others default to: ``max_retries = 3`` (each retry waits for a fresh update or
    ``max_age``: a stale or disconnected signal is held through for about
    ``(max_retries + 1)·max_age``, NaN or INVALID readings for ``max_retries + 1`` fresh
    readings; then the run stops);
    ``write_timeout = readback_timeout = 2`` (the usual Channel Access timeout, caproto's
    default); ``connect_timeout = 5`` (searches on a busy control network); ``rollback =
    true``; ``after_readback = true``: a reading counts only if its IOC timestamp is later
    than the timestamp of the readback update that confirmed the step's write, so a sample
    the IOC took at the old setting (but delivered after the readback) is never
    attributed to the new one. It compares the timestamps of two PVs, so the IOCs' clocks
    must agree to better than a scan period (EPICS time synchronization); set it false
    where they do not, and cover the latency with ``settle``. ``protocol = "ca"``: every
    PV over Channel Access unless its table says ``protocol = "pva"`` (PVAccess,
    :mod:`cbf_tune.epics.channels`); the safety layer is the same for both.
    """

    settle: float
    n_average: int
    max_age: float
    prefix: str = ""
    max_retries: int = 3
    connect_timeout: float = 5.0
    write_timeout: float = 2.0
    readback_timeout: float = 2.0
    rollback: bool = True
    after_readback: bool = True
    protocol: str = "ca"


@dataclass(frozen=True)
class MachineConfig:
    """A validated machine run (see the module docstring for the file format).

    Attributes
    ----------
    machine : MachineSettings
    parameters : tuple of ParameterSpec
        In the order of θ.
    measurements : tuple of MeasurementSpec
    J : Expression
    h : tuple of Expression
    h_names : tuple of str
    h_floor : float
        The run stops when any measured h falls below it.
    es : ESParams
        The gains of ``algo`` (NewtonParams for ``"newton"``), in scaled units when
        ``scaling`` is set; ``es.dt`` is also the wall-clock step period.
    filter : dict
        Options of :class:`~cbf_tune.filters.QPFilter` (``solver``, ``on_infeasible``,
        ``slack_weight``); bounds and step limits come from the parameters.
    steps : int or None
        Default number of steps.
    J_unit, h_unit : str
    source : str
        Where the config came from.
    raw : dict
        The mapping it was parsed from (stored in the run record).
    algo : str
        ``"safe"``, ``"compensated"`` or ``"newton"`` (``[es] algo``).
    scaling : Scaling or None
        Scaled coordinates of the controller (None: the PVs' units).
    """

    machine: MachineSettings
    parameters: tuple[ParameterSpec, ...]
    measurements: tuple[MeasurementSpec, ...]
    J: Expression
    h: tuple[Expression, ...]
    h_names: tuple[str, ...]
    h_floor: float
    es: ESParams
    filter: dict[str, Any]
    steps: int | None = None
    J_unit: str = ""
    h_unit: str = ""
    source: str = "<mapping>"
    raw: dict[str, Any] = field(default_factory=dict, repr=False)
    algo: str = "safe"
    scaling: Scaling | None = None

    @property
    def n(self) -> int:
        """Number of tuned parameters."""
        return len(self.parameters)

    @property
    def knob_names(self) -> list[str]:
        return [p.name for p in self.parameters]

    @property
    def lower(self) -> np.ndarray:
        return np.array([p.lower for p in self.parameters], dtype=float)

    @property
    def upper(self) -> np.ndarray:
        return np.array([p.upper for p in self.parameters], dtype=float)

    @property
    def max_step(self) -> np.ndarray:
        return np.array([p.max_step for p in self.parameters], dtype=float)

    @property
    def tolerance(self) -> np.ndarray:
        return np.array([p.tolerance for p in self.parameters], dtype=float)

    def dither_amplitude(self) -> np.ndarray:
        """The dither amplitude of each parameter [PV units]: scale ⊙ a, or a unscaled."""
        return raw_amplitudes(self.es, self.scaling, self.n)

    def dither_step(self) -> np.ndarray:
        """Largest change of the dither a⊙sin(ωt) between two steps: 2a|sin(ω dt/2)| [PV units]."""
        a = self.dither_amplitude()
        w = self.es.frequencies(self.n)
        return 2.0 * a * np.abs(np.sin(w * self.es.dt / 2.0))

    def pv_names(self) -> list[tuple[str, str]]:
        """Every PV with the config key it comes from: [(pv, key), ...]."""
        out = []
        for i, p in enumerate(self.parameters):
            out.append((p.setpoint, f"parameter[{i}].setpoint"))
            if p.readback != p.setpoint:
                out.append((p.readback, f"parameter[{i}].readback"))
        for i, m in enumerate(self.measurements):
            out.append((m.pv, f"measurement[{i}].pv"))
        return out

    def pv_protocols(self) -> dict[str, str]:
        """Every PV with the protocol it is reached over: {pv: "ca" | "pva"}."""
        out = {}
        for p in self.parameters:
            out[p.setpoint] = out[p.readback] = p.protocol
        for m in self.measurements:
            out[m.pv] = m.protocol
        return out

    def to_dict(self) -> dict[str, Any]:
        """A plain, JSON-able summary (for the run record's header)."""
        return {
            "source": self.source,
            "machine": asdict(self.machine),
            "parameters": [asdict(p) for p in self.parameters],
            "measurements": [asdict(m) for m in self.measurements],
            "objective": {
                "J": self.J.source,
                "h": [e.source for e in self.h],
                "h_names": list(self.h_names),
                "h_floor": self.h_floor,
                "J_unit": self.J_unit,
                "h_unit": self.h_unit,
            },
            "es": {"algo": self.algo, **self.es.to_dict()},
            "scaling": None if self.scaling is None else self.scaling.to_dict(),
            "filter": dict(self.filter),
            "steps": self.steps,
        }

"""Value types of the plant interface: knobs, signal descriptions, what a plant returns.

:class:`Knob` and :class:`SignalInfo` describe a plant; :class:`Measurement`,
:class:`Exact`, :class:`Envelope` and :class:`Optimum` are what its methods return;
:class:`LinearDrift` and :class:`SineDrift` are drift laws for
:class:`~cbf_tune.plant_api.CasadiPlant`.
Import them from :mod:`cbf_tune.plant_api` (or :mod:`cbf_tune`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ParameterError

__all__ = [
    "Composable",
    "DriftFn",
    "Envelope",
    "Exact",
    "Knob",
    "LinearDrift",
    "Measurement",
    "Optimum",
    "SignalInfo",
    "SineDrift",
    "SumDrift",
]

DriftFn = Callable[[float], Any]


@dataclass(frozen=True)
class Knob:
    """One tuning parameter (a machine channel).

    Attributes
    ----------
    name : str
        Channel name, e.g. ``"AQM1"`` or ``"TBSM402P01"``.
    unit : str
        Unit of θ for this knob (``"1"`` for a dimensionless fraction).
    default : float
        Default (nominal) setting, in ``unit``.
    lower, upper : float
        Allowed range of the setting, in ``unit``.
    description : str
        What the knob is.
    scale : float
        Physical value = θ · ``scale`` in ``physical_unit`` (1 if θ is already physical).
    physical_unit : str
        Unit of the physical value (e.g. ``"T/m"``).
    """

    name: str
    unit: str
    default: float
    lower: float
    upper: float
    description: str = ""
    scale: float = 1.0
    physical_unit: str = ""

    def __post_init__(self) -> None:
        vals = (self.default, self.lower, self.upper, self.scale)
        if not all(np.isfinite(v) for v in vals):
            raise ParameterError(f"knob {self.name!r}: default, bounds and scale must be finite")
        if not self.lower < self.upper:
            raise ParameterError(
                f"knob {self.name!r}: lower bound {self.lower} must be below upper {self.upper}"
            )
        if not self.lower <= self.default <= self.upper:
            raise ParameterError(
                f"knob {self.name!r}: default {self.default} outside [{self.lower}, {self.upper}]"
            )


@dataclass(frozen=True)
class SignalInfo:
    """Name, unit and meaning of a measured signal (J, an h row, or a diagnostic)."""

    name: str
    unit: str
    description: str = ""


@dataclass(frozen=True)
class Measurement:
    """What a plant reports for a setting.

    Attributes
    ----------
    J : ndarray, shape () or (B,)
        Cost.
    h : ndarray, shape (m,) or (B, m)
        Safety metrics (safe where ≥ 0).
    signals : dict[str, float or ndarray]
        Raw measured signals (a float each for one setting, shape (B,) for a batch),
        e.g. ``b``, ``I_c``.
    t : float
        Time of the measurement [s].
    """

    J: np.ndarray
    h: np.ndarray
    signals: dict[str, np.ndarray]
    t: float = 0.0


@dataclass(frozen=True)
class Exact:
    """Noise-free values and exact gradients from the model.

    Attributes
    ----------
    J, h : ndarray
        Cost and safety metrics as in :class:`Measurement`, without noise.
    grad_J : ndarray, shape (n,) or (B, n)
        ∂J/∂θ in units of J per knob unit.
    grad_h : ndarray, shape (m, n) or (B, m, n)
        ∂hᵢ/∂θⱼ.
    signals : dict[str, ndarray]
        Noise-free diagnostics.
    t : float
        Time [s] at which the (possibly drifting) model was evaluated.
    """

    J: np.ndarray
    h: np.ndarray
    grad_J: np.ndarray
    grad_h: np.ndarray
    signals: dict[str, np.ndarray]
    t: float = 0.0


@dataclass(frozen=True)
class Envelope:
    """RMS beam sizes along the line.

    Attributes
    ----------
    s : ndarray, shape (N,)
        Longitudinal position [m].
    sigma_x, sigma_y : ndarray, shape (N,) or (B, N)
        RMS beam sizes [m].
    aperture : ndarray, shape (N,) or None
        Aperture radius [m] along s, where the model has one.
    elements : list of (name, s_start, s_end, kind)
        Lattice elements for drawing (kind: ``"quad"``, ``"steerer"``, ``"aperture"``, ...).
    """

    s: np.ndarray
    sigma_x: np.ndarray
    sigma_y: np.ndarray
    aperture: np.ndarray | None = None
    elements: list[tuple[str, float, float, str]] = field(default_factory=list)


@dataclass(frozen=True)
class Optimum:
    """A true optimum found by IPOPT.

    Attributes
    ----------
    theta : ndarray, shape (n,)
    J : float
    h : ndarray, shape (m,)
    constrained : bool
        Whether h ≥ 0 was imposed.
    success : bool
        IPOPT's own success flag.
    status : str
        IPOPT's return status.
    iterations : int
    """

    theta: np.ndarray
    J: float
    h: np.ndarray
    constrained: bool
    success: bool
    status: str
    iterations: int = 0


class Composable:
    """A drift law that adds to another: ``law_a + law_b`` is their :class:`SumDrift`."""

    def __add__(self, other: Any) -> SumDrift:
        if not callable(other):
            return NotImplemented
        a = self.laws if isinstance(self, SumDrift) else (self,)
        b = other.laws if isinstance(other, SumDrift) else (other,)
        return SumDrift((*a, *b))


@dataclass(frozen=True)
class SumDrift(Composable):
    """The sum of drift laws: ``offset(t) = Σ law(t)`` (each of shape (n_p,)).

    Parameters
    ----------
    laws : tuple of callables t -> array (n_p,)
    """

    laws: tuple[DriftFn, ...]

    def __call__(self, t: float) -> np.ndarray:
        return sum((np.asarray(f(t), dtype=float) for f in self.laws), np.float64(0.0))


@dataclass(frozen=True)
class LinearDrift(Composable):
    """Drift offsets growing linearly in time: ``offset(t) = rate · t``.

    Parameters
    ----------
    rate : array_like, shape (n_p,)
        Rate of change of each drift parameter [parameter unit / s].
    """

    rate: Sequence[float]

    def __call__(self, t: float) -> np.ndarray:
        return np.asarray(self.rate, dtype=float) * float(t)


@dataclass(frozen=True)
class SineDrift(Composable):
    """Drift offsets oscillating slowly: ``offset(t) = amplitude · sin(2π t / period + phase)``.

    Parameters
    ----------
    amplitude : array_like, shape (n_p,)
        Peak offset of each drift parameter.
    period : float
        Period [s].
    phase : float
        Phase [rad].
    """

    amplitude: Sequence[float]
    period: float
    phase: float = 0.0

    def __call__(self, t: float) -> np.ndarray:
        return np.asarray(self.amplitude, dtype=float) * np.sin(
            2 * np.pi * float(t) / self.period + self.phase
        )

r"""Composable, seeded drift laws for time-varying plants, and the moving optimum θ*(t).

A :class:`~cbf_tune.plant_api.CasadiPlant` evaluates its model at the drift parameters
``p(t) = p_nominal + drift(t)`` (each plant lists its ``p`` in ``drift_info``, with units:
pRad the relative gradient calibration of each quad and the beam size/emittance scale at
the entrance; the LEBT the beam current, space-charge neutralization and the calibration
offset of each quad channel; steering the orbit error, centroid position y₀ [mm] and angle
y₀' [mrad] at the entrance). ``drift`` is any callable ``t -> offsets (n_p,)``; the laws here
are such callables, and they add: ``LinearDrift(...) + OUDrift(...)`` is one law.

Laws (offsets, in the parameters' own units)

* :class:`~cbf_tune.plant_api.datatypes.LinearDrift`: ``rate · t``;
* :class:`~cbf_tune.plant_api.datatypes.SineDrift`: ``amplitude · sin(2π t / period + phase)``;
* :class:`StepDrift`: ``size · [t ≥ at]`` (a source retune);
* :class:`OUDrift`: an Ornstein–Uhlenbeck random walk ``dx = −x/τ dt + σ √(2/τ) dW``,
  x(0) = 0, stationary standard deviation σ, drawn on a grid of spacing ``dt`` by its exact
  discretization ``x_{k+1} = e^{−dt/τ} x_k + σ √(1 − e^{−2dt/τ}) ξ_k`` from a seeded
  generator and linearly interpolated between grid points. The path is a pure function of
  (σ, τ, dt, seed) and t: evaluating it at any times, in any order, gives the same values
  (so the exact model at a recorded t_i is the model the run measured).

Text form (a plant's ``drift=`` option, ``cbf-tune ioc --drift``, a sweep's plant options):
terms joined by ``;``, each ``KIND:NAME=VALUE[,NAME=VALUE…][@KEY=VALUE,…]``, with NAME a drift
parameter of the plant and KIND one of ``linear`` (VALUE a rate per s), ``sine`` (amplitude;
``@period=`` s, ``phase=`` rad), ``step`` (size; ``@at=`` s), ``ou`` (σ; ``@tau=`` s,
``dt=`` s, ``seed=``). Example for steering:
``linear:y0=0.001;ou:yp0=0.02@tau=30,seed=1``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ParameterError, SolverError
from .datatypes import Composable, LinearDrift, SineDrift, SumDrift

__all__ = [
    "MovingOptimum",
    "OUDrift",
    "StepDrift",
    "SumDrift",
    "moving_optimum",
    "parse_drift",
]


@dataclass(frozen=True)
class StepDrift(Composable):
    """A step change of the drift parameters at time ``at``: ``size · [t ≥ at]``.

    Parameters
    ----------
    size : array_like, shape (n_p,)
        The change of each drift parameter [its unit].
    at : float
        Time of the step [s].
    """

    size: Sequence[float]
    at: float

    def __call__(self, t: float) -> np.ndarray:
        s = np.asarray(self.size, dtype=float)
        return s if float(t) >= self.at else np.zeros_like(s)


@dataclass(frozen=True, eq=False)
class OUDrift(Composable):
    """An Ornstein–Uhlenbeck random walk on the drift parameters (module docstring).

    Parameters
    ----------
    sigma : array_like, shape (n_p,)
        Stationary standard deviation of each parameter's walk [its unit] (0: no walk).
    tau : float
        Correlation time [s].
    seed : int
        Seed of the walk (``numpy.random.default_rng(seed)``).
    dt : float, optional
        Grid spacing [s] (default τ/50: the interpolation error is then about 1/50 of σ
        over one grid step, well below the walk itself).
    """

    sigma: Sequence[float]
    tau: float
    seed: int = 0
    dt: float | None = None
    _path: list[np.ndarray] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tau) and self.tau > 0):
            raise ParameterError(f"OUDrift: tau must be a positive time [s], got {self.tau!r}")
        s = np.asarray(self.sigma, dtype=float)
        if s.ndim != 1 or not np.all(np.isfinite(s)) or np.any(s < 0):
            raise ParameterError(f"OUDrift: sigma must be n_p values >= 0, got {self.sigma!r}")
        if self.dt is not None and not (math.isfinite(self.dt) and self.dt > 0):
            raise ParameterError(f"OUDrift: dt must be a positive time [s], got {self.dt!r}")
        object.__setattr__(self, "_rng", np.random.default_rng(self.seed))
        self._path.append(np.zeros_like(s))

    @property
    def grid(self) -> float:
        """The grid spacing [s]."""
        return self.tau / 50 if self.dt is None else float(self.dt)

    def _extend(self, k: int) -> None:
        s = np.asarray(self.sigma, dtype=float)
        rho = math.exp(-self.grid / self.tau)
        q = math.sqrt(1.0 - rho * rho)
        while len(self._path) <= k:
            self._path.append(rho * self._path[-1] + q * s * self._rng.standard_normal(s.size))

    def __call__(self, t: float) -> np.ndarray:
        t = float(t)
        if t <= 0:
            return self._path[0].copy()
        u = t / self.grid
        k = math.floor(u)
        self._extend(k + 1)
        a, b = self._path[k], self._path[k + 1]
        return a + (u - k) * (b - a)


_KINDS = {
    "linear": ("rate", {}),
    "sine": ("amplitude", {"period": None, "phase": 0.0}),
    "step": ("size", {"at": None}),
    "ou": ("sigma", {"tau": None, "dt": None, "seed": 0}),
}


def _term(text: str, names: Sequence[str]) -> Composable:
    kind, sep, rest = text.partition(":")
    kind = kind.strip().lower()
    if not sep or kind not in _KINDS:
        raise ParameterError(
            f"drift term {text!r}: expected KIND:NAME=VALUE[,…][@KEY=VALUE,…] with KIND one of "
            f"{', '.join(_KINDS)}"
        )
    values, _, opts = rest.partition("@")
    vec = np.zeros(len(names))
    for pair in filter(None, (s.strip() for s in values.split(","))):
        nm, eq, val = pair.partition("=")
        if not eq or nm.strip() not in names:
            raise ParameterError(
                f"drift term {text!r}: {pair!r} must be NAME=VALUE with NAME a drift parameter "
                f"of the plant ({', '.join(names) or 'none'})"
            )
        vec[list(names).index(nm.strip())] = _num(text, val)
    first, defaults = _KINDS[kind]
    kw: dict[str, Any] = dict(defaults)
    for pair in filter(None, (s.strip() for s in opts.split(","))):
        key, eq, val = pair.partition("=")
        if not eq or key.strip() not in defaults:
            raise ParameterError(
                f"drift term {text!r}: option {pair!r} unknown; {kind} takes "
                f"{', '.join(f'@{k}=' for k in defaults) or 'no options'}"
            )
        kw[key.strip()] = int(val) if key.strip() == "seed" else _num(text, val)
    missing = [k for k, v in kw.items() if v is None and k != "dt"]
    if missing:
        raise ParameterError(f"drift term {text!r} needs @{'=, @'.join(missing)}= (in s)")
    kw[first] = vec.tolist()
    cls = {"linear": LinearDrift, "sine": SineDrift, "step": StepDrift, "ou": OUDrift}[kind]
    return cls(**kw)


def _num(text: str, val: str) -> float:
    try:
        x = float(val)
    except ValueError:
        x = math.nan
    if not math.isfinite(x):
        raise ParameterError(f"drift term {text!r}: {val!r} is not a finite number")
    return x


def parse_drift(spec: str, names: Sequence[str]) -> Composable:
    """The drift law written as text (module docstring) for a plant whose drift parameters
    are ``names`` (its ``drift_info`` names, in order).

    Raises
    ------
    ParameterError
        On an unknown kind, parameter or option, or a value that is not a finite number.
    """
    terms = [s for s in (p.strip() for p in str(spec).split(";")) if s]
    if not terms:
        raise ParameterError(f"drift spec {spec!r} is empty; e.g. 'linear:{names[0]}=0.001'")
    laws = [_term(s, list(names)) for s in terms]
    return laws[0] if len(laws) == 1 else SumDrift(tuple(laws))


@dataclass(frozen=True)
class MovingOptimum:
    """θ*(t) and J*(t) of a drifting plant at the given times (IPOPT, constrained).

    Attributes
    ----------
    t : ndarray, shape (T,)
    theta : ndarray, shape (T, n)
    J : ndarray, shape (T,)
    success : ndarray of bool, shape (T,)
    """

    t: np.ndarray
    theta: np.ndarray
    J: np.ndarray
    success: np.ndarray

    def at(self, t: Any) -> tuple[np.ndarray, np.ndarray]:
        """θ*(t), J*(t) linearly interpolated at times ``t`` (within the grid)."""
        tt = np.asarray(t, dtype=float)
        th = np.stack([np.interp(tt, self.t, self.theta[:, j]) for j in range(self.theta.shape[1])])
        return np.moveaxis(th, 0, -1), np.interp(tt, self.t, self.J)


def moving_optimum(
    plant: Any, times: Any, *, start: Any = None, margin: float = 0.0
) -> MovingOptimum:
    """The constrained optimum θ*(t) (h ≥ ``margin``) at each time, by the plant's IPOPT
    :meth:`optimum`, each solve warm-started at the previous optimum (so the path follows
    one local optimum).

    Raises
    ------
    SolverError
        If IPOPT fails at the first time (there is no optimum to follow).
    """
    times = np.asarray(times, dtype=float)
    th, J, ok = [], [], []
    x = start
    for t in times:
        o = plant.optimum(x, constrained=True, t=float(t), margin=margin)
        if not o.success and not th:
            raise SolverError(f"IPOPT found no constrained optimum at t = {t:g} s: {o.status}")
        th.append(o.theta)
        J.append(o.J)
        ok.append(o.success)
        x = o.theta
    return MovingOptimum(t=times, theta=np.array(th), J=np.array(J), success=np.array(ok))

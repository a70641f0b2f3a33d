"""One episode of each peer on a plant, with an evaluation budget, through a counting meter.

Every method sees the plant only through :class:`Meter`: one call is one evaluation (J and
h measured together at one setting, with the plant's noise), counted, timed, and its h
recorded. Times are the process's CPU time (``time.process_time``: on this shared
machine wall time mostly measures the other users' load); the time inside the plant is
subtracted to give the method's own cost per evaluation.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cbf_tune import ClassicalES, ESParams, SafeES
from cbf_tune.plant_api import Plant

from .gains import BOX_HALF, PeerGains

__all__ = ["METHODS", "Episode", "Meter", "run_episode"]

#: Method keys and labels, in table order.
METHODS = {
    "safe": "cbf_tune Safe ES",
    "designed": "cbf_tune Safe ES, designed gains (cbf-tune design)",
    "classical": "cbf_tune Classical ES",
    "cernml": "cernml-extremum-seeking",
    "xopt-es": "Xopt ExtremumSeekingGenerator (Xopt.step)",
    "xopt-safe": "cbf_tune SafeESGenerator (Xopt.step)",
    "nelder-mead": "scipy Nelder–Mead on J (bounds)",
    "cobyla": "scipy COBYLA, h ≥ 0 constraint",
}


class BudgetExhausted(Exception):
    """Raised by the meter when a scipy method asks for more than the budget."""


class Meter:
    """Counts, times and records the evaluations of one episode."""

    def __init__(self, plant: Plant, budget: int, *, h_margin: float = -0.02) -> None:
        self.plant = plant
        self.budget = budget
        self.h_margin = h_margin
        self.n = 0
        self.n_below = 0
        self.t_plant = 0.0
        self.h_min = np.inf
        self._last: tuple[bytes, float, float] | None = None

    def __call__(self, theta: np.ndarray) -> tuple[float, float]:
        """J and h measured at ``theta`` (one evaluation)."""
        if self.n >= self.budget:
            raise BudgetExhausted
        t0 = time.process_time()
        m = self.plant.measure(np.asarray(theta, dtype=float))
        self.t_plant += time.process_time() - t0
        self.n += 1
        J, h = float(m.J), float(np.min(m.h))
        self.h_min = min(self.h_min, h)
        self.n_below += h < self.h_margin
        return J, h

    def cached(self, theta: np.ndarray) -> tuple[float, float]:
        """Like a call, but the same setting twice in a row is one evaluation (scipy asks
        for J and h at the same point in two calls)."""
        key = np.asarray(theta, dtype=float).tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last[1], self._last[2]
        J, h = self(theta)
        self._last = (key, J, h)
        return J, h


@dataclass(frozen=True)
class Episode:
    """What one episode did: where it ended, its evaluations and its own time."""

    theta_end: np.ndarray
    n_evals: int
    h_meas_min: float
    t_total: float
    t_plant: float
    #: Evaluations that measured h below the practical margin (−0.02).
    n_below: int = 0


def _es_loop(ctrl: SafeES | ClassicalES, meter: Meter) -> np.ndarray:
    for _ in range(meter.budget):
        J, h = meter(ctrl.ask())
        ctrl.tell(J, h)
    return np.asarray(ctrl.theta_hat)


def _cernml(theta0: np.ndarray, plant: Plant, meter: Meter, g: PeerGains) -> np.ndarray:
    from cernml.extremum_seeking import ExtremumSeeker, Step

    seeker = ExtremumSeeker(gain=g.cernml_gain, oscillation_size=g.cernml_amplitude)
    step = Step(theta0.copy(), bounds=(plant.lower, plant.upper))
    for _ in range(meter.budget - 1):
        J, _h = meter(step.params)
        step = seeker.calc_next_step(step, cost=J)
    meter(step.params)
    return np.asarray(step.params)


def _xopt_vocs(plant: Plant, *, constrained: bool):
    from xopt import VOCS

    kw = {"constraints": {"h": ["GREATER_THAN", 0.0]}} if constrained else {"observables": ["h"]}
    return VOCS(
        variables={k: [-BOX_HALF, BOX_HALF] for k in plant.knob_names},
        objectives={"J": "MINIMIZE"},
        **kw,
    )


def _xopt_evaluator(plant: Plant, meter: Meter):
    from xopt import Evaluator

    names = plant.knob_names

    def evaluate(inputs: dict) -> dict:
        J, h = meter(np.array([inputs[k] for k in names], dtype=float))
        return {"J": J, "h": h}

    return Evaluator(function=evaluate)


def _xopt_es(theta0: np.ndarray, plant: Plant, meter: Meter, g: PeerGains) -> np.ndarray:
    from xopt import Xopt
    from xopt.generators.sequential.extremumseeking import ExtremumSeekingGenerator

    gen = ExtremumSeekingGenerator(
        vocs=_xopt_vocs(plant, constrained=False),
        k=g.xopt_k,
        oscillation_size=g.xopt_oscillation_size,
    )
    X = Xopt(generator=gen, evaluator=_xopt_evaluator(plant, meter))
    X.evaluate_data(dict(zip(plant.knob_names, theta0.tolist())))  # its start: one evaluation
    for _ in range(meter.budget - 1):
        X.step()
    return X.data[plant.knob_names].to_numpy(dtype=float)[-1]


def _xopt_safe(theta0: np.ndarray, plant: Plant, meter: Meter, g: PeerGains) -> np.ndarray:
    from xopt import Xopt

    from cbf_tune.xopt import SafeESGenerator

    gen = SafeESGenerator(
        vocs=_xopt_vocs(plant, constrained=True),
        params=g.safe_params,
        initial_point=dict(zip(plant.knob_names, theta0.tolist())),
    )
    X = Xopt(generator=gen, evaluator=_xopt_evaluator(plant, meter))
    for _ in range(meter.budget):
        X.step()
    th = X.generator.theta_hat
    return np.array([th[k] for k in plant.knob_names])


def _scipy(
    method: str, theta0: np.ndarray, plant: Plant, meter: Meter, options: dict
) -> np.ndarray:
    from scipy.optimize import Bounds, minimize

    # Where the method stands if the meter stops it: its best point so far (lowest J;
    # for COBYLA among the points measured with h >= 0, when there are any).
    best = {"x": theta0.copy(), "key": (1, np.inf)}

    def J(x: np.ndarray) -> float:
        f, h = meter.cached(x)
        key = (0 if (method != "COBYLA" or h >= 0) else 1, f)
        if key < best["key"]:
            best["x"], best["key"] = np.asarray(x, dtype=float).copy(), key
        return f

    kw: dict = {"bounds": Bounds(plant.lower, plant.upper), "options": options}
    if method == "COBYLA":
        kw["constraints"] = [{"type": "ineq", "fun": lambda x: meter.cached(x)[1]}]
    try:
        res = minimize(J, theta0.copy(), method=method, **kw)
        return np.asarray(res.x, dtype=float)
    except BudgetExhausted:  # the method wanted more: report where it was
        return best["x"]


#: scipy settings (see the report): Nelder–Mead's default 5 % initial simplex, xatol 1e-4
#: and fatol 1e-10 (its default fatol 1e-4 m² exceeds J itself); COBYLA's trust region from
#: 0.05 (5 % of θ = 1, like the simplex) down to its default 1e-4.
SCIPY_OPTIONS = {
    "nelder-mead": {"xatol": 1e-4, "fatol": 1e-10},
    "cobyla": {"rhobeg": 0.05, "tol": 1e-4},
}


def designed_controller(gain_file: str | Path, theta0: np.ndarray, plant: Plant) -> Any:
    """The controller ``cbf-tune run prad --config GAIN_FILE`` builds from a gain file of
    ``cbf-tune design`` (its ``[es]`` algorithm and gains, its ``[scaling]``), at ``theta0``."""
    import tomllib

    from cbf_tune.runs.build import build
    from cbf_tune.runs.config import RunConfig

    with open(gain_file, "rb") as f:
        table = tomllib.load(f)
    es = dict(table["es"])
    algo = es.pop("algo")
    cfg = RunConfig(
        plant=plant.name, algo=algo, params=es, scaling=table["scaling"],
        theta0=np.asarray(theta0, dtype=float).tolist(), steps=1,
    )  # fmt: skip
    return build(cfg)[1]


def run_episode(
    method: str,
    plant: Plant,
    theta0: np.ndarray,
    budget: int,
    params: ESParams,
    gains: PeerGains,
    *,
    gain_file: str | Path | None = None,
) -> Episode:
    """Run ``method`` from ``theta0`` for at most ``budget`` evaluations of ``plant``
    (``"designed"``: the gains of ``gain_file``, written by ``cbf-tune design``)."""
    if method == "designed" and gain_file is None:
        raise ValueError("method 'designed' needs gain_file (cbf-tune design ... --out FILE)")
    meter = Meter(plant, budget)
    t0 = time.process_time()
    runners: dict[str, Callable[[], np.ndarray]] = {
        "safe": lambda: _es_loop(SafeES(params, theta0, n_constraints=plant.m), meter),
        "designed": lambda: _es_loop(designed_controller(gain_file, theta0, plant), meter),
        "classical": lambda: _es_loop(ClassicalES(params, theta0), meter),
        "cernml": lambda: _cernml(theta0, plant, meter, gains),
        "xopt-es": lambda: _xopt_es(theta0, plant, meter, gains),
        "xopt-safe": lambda: _xopt_safe(theta0, plant, meter, gains),
        "nelder-mead": lambda: _scipy(
            "Nelder-Mead",
            theta0,
            plant,
            meter,
            {"maxfev": budget, **SCIPY_OPTIONS["nelder-mead"]},
        ),
        "cobyla": lambda: _scipy(
            "COBYLA", theta0, plant, meter, {"maxiter": budget, **SCIPY_OPTIONS["cobyla"]}
        ),
    }
    theta_end = runners[method]()
    total = time.process_time() - t0
    return Episode(
        theta_end=np.asarray(theta_end, dtype=float),
        n_evals=meter.n,
        h_meas_min=float(meter.h_min),
        t_total=total,
        t_plant=meter.t_plant,
        n_below=int(meter.n_below),
    )

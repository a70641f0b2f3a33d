"""The tracking methods of the ``drift`` study, each driven one plant step at a time.

Every method sees the drifting plant only through :class:`Clock`: one call measures J and h
at one setting at the step's time t_i = i·dt and advances the step. What the clock records
per step is the *applied* setting (after the knob bounds clip it) and the method's current
estimate θ̂_i (for ES: the dither centre; for the others the applied setting itself); the
study evaluates the exact model at both afterwards. The method's own time is the process
time of the run minus the time inside the plant.

Time-dependent BO takes fewer evaluations: ``bo_evals`` per run, evenly spaced, each
setting held on the machine until the next one (what an operator does between BO
iterations), so its applied setting is still defined at every step.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.peers.gains import match_gains

from cbf_tune import ClassicalES, ESParams, SafeES

log = logging.getLogger(__name__)

__all__ = ["METHODS", "Clock", "Trace", "run_method", "xopt_missing"]

#: Method key → label, in table order.
METHODS = {
    "safe-paper": "Safe ES, paper's gains",
    "safe-designed": "Safe ES, drift-designed gains",
    "classical": "Classical ES (paper's gains)",
    "cobyla": "COBYLA h ≥ 0, restarted every N steps",
    "xopt-tdbo": "Xopt time-dependent UCB, h ≥ 0",
    "xopt-es": "Xopt ExtremumSeekingGenerator",
}
XOPT = ("xopt-tdbo", "xopt-es")
#: Xopt TDUpperConfidenceBoundGenerator settings changed from its defaults (for run time).
BO_SETTINGS = (
    "beta 2, L-BFGS 2 restarts × 50 iterations, 32 Monte Carlo samples, Matérn time kernel, "
    "no forgetting"
)


def xopt_missing() -> str | None:
    """Why the Xopt methods cannot run here (None if they can)."""
    try:
        import xopt  # noqa: F401
        from xopt.generators.bayesian.upper_confidence_bound import (  # noqa: F401
            TDUpperConfidenceBoundGenerator,
        )
    except ImportError as exc:  # the [xopt] extra is absent
        return f"Xopt not installed ({exc}); install cbf_tune[xopt] to run these rows"
    return None


class BudgetExhausted(Exception):
    """The run's steps are used up."""


@dataclass
class Trace:
    """Per step: applied setting, estimate θ̂, time; and the method's own time [s]."""

    applied: np.ndarray
    theta_hat: np.ndarray
    t: np.ndarray
    own_time: float


class Clock:
    """One measurement per step at t_i = i·dt (module docstring)."""

    def __init__(self, plant: Any, steps: int, dt: float) -> None:
        self.plant, self.steps, self.dt = plant, steps, dt
        self.i = 0
        self.applied = np.full((steps, plant.n), np.nan)
        self.theta_hat = np.full((steps, plant.n), np.nan)
        self.t_plant = 0.0

    @property
    def t(self) -> float:
        return self.i * self.dt

    def measure(self, theta: Any, theta_hat: Any = None) -> tuple[float, np.ndarray]:
        if self.i >= self.steps:
            raise BudgetExhausted
        th = np.clip(np.asarray(theta, dtype=float), self.plant.lower, self.plant.upper)
        t0 = time.process_time()
        m = self.plant.measure(th, t=self.t)
        self.t_plant += time.process_time() - t0
        self.applied[self.i] = th
        self.theta_hat[self.i] = th if theta_hat is None else theta_hat
        self.i += 1
        return float(m.J), np.atleast_1d(np.asarray(m.h, dtype=float))

    def hold(self, theta: np.ndarray, until: int) -> None:
        """Keep ``theta`` applied (no measurement) up to step ``until`` (exclusive)."""
        until = min(until, self.steps)
        self.applied[self.i : until] = theta
        self.theta_hat[self.i : until] = theta
        self.i = max(self.i, until)


def _es(ctrl: SafeES | ClassicalES, clock: Clock, margin: float) -> None:
    while clock.i < clock.steps:
        th_hat = np.array(ctrl.theta_hat)
        J, h = clock.measure(ctrl.ask(), th_hat)
        ctrl.tell(J, h - margin) if isinstance(ctrl, SafeES) else ctrl.tell(J)


def _cobyla(plant: Any, clock: Clock, theta0: np.ndarray, restart: int, rhobeg: float) -> None:
    """COBYLA on u = (θ − θ₀)/range with h ≥ 0, restarted every ``restart`` steps from the
    best setting measured safe in the last segment (else where it stood)."""
    from scipy.optimize import minimize

    rng = plant.upper - plant.lower
    x = np.zeros(plant.n)
    while clock.i < clock.steps:
        best: dict[str, Any] = {"u": x, "J": np.inf}
        last: dict[str, Any] = {}

        def ev(u: np.ndarray, best=best, last=last) -> tuple[float, float]:
            key = u.tobytes()
            if last.get("key") != key:
                J, h = clock.measure(theta0 + rng * u)
                last.update(key=key, J=J, h=float(h.min()), u=u.copy())
                if last["h"] >= 0 and best["J"] > J:
                    best.update(u=u.copy(), J=J)
            return last["J"], last["h"]

        n_seg = min(restart, clock.steps - clock.i)
        try:
            minimize(
                lambda u: ev(u)[0],
                x,
                method="COBYLA",
                constraints=[{"type": "ineq", "fun": lambda u: ev(u)[1]}],
                options={"maxiter": n_seg, "rhobeg": rhobeg, "tol": 1e-6},
            )
        except BudgetExhausted:
            return
        x = best["u"] if np.isfinite(best["J"]) else last.get("u", x)


def _vocs(plant: Any, lo: np.ndarray, hi: np.ndarray, *, constrained: bool) -> Any:
    from xopt import VOCS

    kw = {"constraints": {"h": ["GREATER_THAN", 0.0]}} if constrained else {"observables": ["h"]}
    return VOCS(
        variables={k: [float(a), float(b)] for k, a, b in zip(plant.knob_names, lo, hi)},
        objectives={"J": "MINIMIZE"},
        **kw,
    )


def _xopt_es(plant: Any, clock: Clock, theta0: np.ndarray, params: ESParams) -> None:
    """Xopt's bounded-update ES on the knob box, gains matched to the paper's mean descent
    speed (:func:`cbf_tune.comparisons.peers.gains.match_gains`; oscillation size a over
    the box half-range, its normalized unit)."""
    from xopt import Evaluator, Xopt
    from xopt.generators.sequential.extremumseeking import ExtremumSeekingGenerator

    g = match_gains(params, plant.n)
    half = float(np.mean((plant.upper - plant.lower) / 2))
    names = plant.knob_names

    def f(inp: dict) -> dict:
        J, h = clock.measure(np.array([inp[k] for k in names], dtype=float))
        return {"J": J, "h": float(h.min())}

    gen = ExtremumSeekingGenerator(
        vocs=_vocs(plant, plant.lower, plant.upper, constrained=False),
        k=g.xopt_k,
        oscillation_size=float(params.amplitudes(plant.n).mean()) / half,
    )
    X = Xopt(generator=gen, evaluator=Evaluator(function=f))
    try:
        X.evaluate_data(dict(zip(names, theta0.tolist())))
        while clock.i < clock.steps:
            X.step()
    except BudgetExhausted:
        return


def _sim_clock_tdbo(vocs: Any, clock: Clock, forgetting: float) -> Any:
    """Xopt's TDUpperConfidenceBoundGenerator on the simulated clock (its own reads
    ``time.time()`` and sleeps until the prediction time; here the plant's t is the time)."""
    from xopt.generators.bayesian.time_dependent import TimeDependentBayesianGenerator
    from xopt.generators.bayesian.upper_confidence_bound import TDUpperConfidenceBoundGenerator

    class SimClockTDUCB(TDUpperConfidenceBoundGenerator):
        def generate(self, n_candidates: int) -> list[dict]:
            self.target_prediction_time = clock.t + self.added_time
            return super(TimeDependentBayesianGenerator, self).generate(n_candidates)

        def get_training_data(self, data: Any) -> Any:
            return data[data["time"] > clock.t - forgetting]

    from xopt.generators.bayesian.models.time_dependent import TimeDependentModelConstructor
    from xopt.numerical_optimizer import LBFGSOptimizer

    # Cheaper than Xopt's defaults (20 restarts of 2,000 iterations, 128 Monte Carlo samples,
    # a spectral-mixture time kernel), so that the study fits its time budget: 2 restarts of
    # 50 iterations, 32 samples, a Matérn kernel on time (:data:`BO_SETTINGS`, in the report).
    return SimClockTDUCB(
        vocs=vocs,
        added_time=clock.dt,
        beta=2.0,
        gp_constructor=TimeDependentModelConstructor(use_spectral_mixture_kernel=False),
        numerical_optimizer=LBFGSOptimizer(n_restarts=2, max_iter=50),
        n_monte_carlo_samples=32,
    )


def _xopt_tdbo(
    plant: Any, clock: Clock, theta0: np.ndarray, evals: int, box: float, seed: int
) -> None:
    """Time-dependent UCB with h ≥ 0 on θ₀ ± ``box``·range, ``evals`` evaluations spread over
    the run (the first three: θ₀ and two points 1 % of the range from it), each held."""
    import torch
    from xopt import Evaluator, Xopt

    torch.manual_seed(seed)
    rng = plant.upper - plant.lower
    lo = np.maximum(plant.lower, theta0 - box * rng)
    hi = np.minimum(plant.upper, theta0 + box * rng)
    names = plant.knob_names
    every = max(1, clock.steps // evals)

    def f(inp: dict) -> dict:
        th = np.array([inp[k] for k in names], dtype=float)
        t = clock.t
        J, h = clock.measure(th)
        clock.hold(th, clock.i - 1 + every)
        return {"J": J, "h": float(h.min()), "time": t}

    gen = _sim_clock_tdbo(_vocs(plant, lo, hi, constrained=True), clock, forgetting=np.inf)
    X = Xopt(generator=gen, evaluator=Evaluator(function=f))
    rs = np.random.default_rng(seed)
    try:
        for j in range(3):
            d = 0 if j == 0 else 0.01 * rng * rs.choice([-1.0, 1.0], plant.n)
            X.evaluate_data(dict(zip(names, np.clip(theta0 + d, lo, hi).tolist())))
        while clock.i < clock.steps:
            X.step()
    except BudgetExhausted:
        return


def run_method(
    method: str,
    plant: Any,
    *,
    theta0: np.ndarray,
    steps: int,
    params: ESParams,
    designed: tuple[ESParams, float] | None = None,
    cobyla_restart: int = 200,
    bo_evals: int = 20,
    bo_box: float = 0.1,
    seed: int = 0,
) -> Trace:
    """Run ``method`` (a key of :data:`METHODS`) for ``steps`` steps of ``params.dt``."""
    clock = Clock(plant, steps, params.dt)
    t0 = time.process_time()
    runners: dict[str, Callable[[], None]] = {
        "safe-paper": lambda: _es(SafeES(params, theta0, n_constraints=plant.m), clock, 0.0),
        "safe-designed": lambda: _es(
            SafeES(designed[0], theta0, n_constraints=plant.m), clock, designed[1]
        ),
        "classical": lambda: _es(ClassicalES(params, theta0), clock, 0.0),
        "cobyla": lambda: _cobyla(plant, clock, theta0, cobyla_restart, 0.02),
        "xopt-es": lambda: _xopt_es(plant, clock, theta0, params),
        "xopt-tdbo": lambda: _xopt_tdbo(plant, clock, theta0, bo_evals, bo_box, seed),
    }
    runners[method]()
    if clock.i < steps:  # a method that stopped early holds its last setting
        last = clock.applied[clock.i - 1] if clock.i else theta0
        clock.hold(last, steps)
    own = time.process_time() - t0 - clock.t_plant
    t = np.arange(steps) * params.dt
    return Trace(applied=clock.applied, theta_hat=clock.theta_hat, t=t, own_time=own)

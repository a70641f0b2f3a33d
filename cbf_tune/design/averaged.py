r"""The averaged ES loop on a model: where the design's path and predicted step counts come from.

It is the controller's own discretization (:mod:`cbf_tune.core.es`,
:mod:`cbf_tune.core.fast_es`) with every demodulated product replaced by its average
over the dither — what the estimators converge to at a frozen θ̂
(:mod:`cbf_tune.core.demod`): per step, with β = dt·ω_f and exact model values at θ̂,

.. math::

    G_J &\leftarrow G_J + \beta(\Gamma\odot\nabla J(\hat u) - G_J), \qquad
    G_h \leftarrow G_h + \beta(\Gamma\odot\nabla h(\hat u) - G_h), \\
    \eta_h &\leftarrow \eta_h + \beta(h(\hat u) - \eta_h), \qquad
    \hat H \leftarrow \hat H + dt\,\omega_H(\Gamma_H\odot\nabla^2 J(\hat u) - \hat H),

then the nominal direction d (``"safe"``: G_J, the paper's; ``"compensated"``:
G_J ⊘ Γ; ``"newton"``: P·(G_J ⊘ Γ) with the same regularization, Riccati step and
trust-region cap as :class:`~cbf_tune.core.fast_es.NewtonSafeES`, whatever its estimator:
both average to ∇J), the same safety filter (for Newton in its metric), and
û ← û + dt·k·ω_f(−d + v). Warm-up (k = 0) as in the controllers. No dither ripple, no
noise, no O(a²) bias: it predicts the mean motion, and the rules add margins for the rest.
All episodes (B starts) advance together.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.demod import demod_gain, hessian_gain, lowpass
from ..core.fast_es import NewtonParams, regularize_curvature, riccati_step, spd_inverse
from ..core.newton import metric_filter, trust_scale
from ..core.params import ESParams
from ..core.scaling import Scaling
from ..core.trust import cap_step, dither_margin
from ..errors import NonFiniteError, ParameterError
from ..filters.base import SafetyFilter
from ..filters.closed_form import ClosedFormFilter
from ..plant_api.base import Plant
from ..runs.loop import Hook, Step
from .quantities import hessians

__all__ = ["ALGOS", "AveragedRun", "averaged_run", "es_run"]

#: Controllers the designer knows: the paper's Safe ES, Γ-compensated, Newton-based.
ALGOS = ("safe", "compensated", "newton")


@dataclass(frozen=True)
class AveragedRun:
    """Trajectory of the averaged loop (scaled units; index 0 is the start).

    Attributes
    ----------
    u : (N+1, B, n)
        θ̂ in scaled units at each step.
    J, h : (N+1, B), (N+1, B, m)
        Model values at θ̂ (raw units of the plant).
    active : (N, B)
        The filter changed the step.
    steps_to_target : (B,)
        First step with J(θ̂) ≤ goal (−1: never within the horizon).
    """

    u: np.ndarray
    J: np.ndarray
    h: np.ndarray
    active: np.ndarray
    steps_to_target: np.ndarray


def averaged_run(
    plant: Plant,
    scaling: Scaling,
    algo: str,
    params: ESParams,
    u0: Any,
    steps: int,
    *,
    J_goal: Any = None,
    safety_filter: SafetyFilter | None = None,
    stop_when_reached: bool = False,
    initial_hessian: Any = None,
) -> AveragedRun:
    """Run the averaged loop (module docstring) for ``steps`` steps from scaled starts ``u0``.

    Parameters
    ----------
    plant : Plant
        A model plant (``exact``).
    scaling : Scaling
        Coordinates the controller works in.
    algo : {"safe", "compensated", "newton"}
    params : ESParams or NewtonParams
        In scaled units.
    u0 : (B, n) or (n,)
    steps : int
    J_goal : float or (B,), optional
        Raw J to reach (for ``steps_to_target``).
    safety_filter : SafetyFilter, optional
        Default the closed form.
    stop_when_reached : bool
        Stop as soon as every episode reached ``J_goal``.
    initial_hessian : (n, n) or (B, n, n), optional
        Newton: start Hessian(s) in place of ``params.hessian0``.
    """
    _check_algo(algo, params)
    filt = safety_filter or ClosedFormFilter()
    u = np.atleast_2d(np.asarray(u0, dtype=float)).copy()
    B, n = u.shape
    p = params
    gam = demod_gain(p.frequencies(n), p.omega_f, p.dt)
    a_n, w_min = p.amplitudes(n), float(p.frequencies(n).min())
    lo_b, hi_b = scaling.bounds_to_scaled(plant.lower, plant.upper)

    th, J, h, gJ, gh = _exact_model(plant, scaling, u)
    hu = scaling.h_to_scaled(h)
    GJ, Gh, eta = np.zeros((B, n)), np.zeros((B, h.shape[1], n)), hu.copy()
    newton = _NewtonPart(p, B, n, steps, initial_hessian) if algo == "newton" else None
    goal = _Goal(J_goal, J)
    trace, act = [(u.copy(), J.copy(), h.copy())], []
    mw = a_n / gam if algo == "safe" else a_n  # the controllers' dither-margin weights
    filt.reset()
    for i in range(steps):
        k = 0.0 if i < p.warmup_steps else p.k
        step, a_i = np.zeros((B, n)), np.zeros(B, dtype=bool)
        if k > 0.0:
            d, ghc = (GJ, Gh) if algo == "safe" else (GJ / gam, Gh / gam)
            if newton is not None:
                d = newton.direction(d, a_n, w_min)
            eta_t = eta - dither_margin(ghc, mw, p.dither_margin, p.dip_allowance)
            step, a_i = _filtered_step(filt, p, newton, d, ghc, eta_t, u, k)
        if newton is not None:
            newton.track(i, plant, scaling, th)
        # the estimators with every demodulated product replaced by its average
        GJ, Gh, eta = (
            lowpass(x, y, p.dt, p.omega_f) for x, y in ((GJ, gam * gJ), (Gh, gam * gh), (eta, hu))
        )
        u = np.clip(u + step, lo_b, hi_b)
        th, J, h, gJ, gh = _exact_model(plant, scaling, u)
        hu = scaling.h_to_scaled(h)
        trace.append((u.copy(), J.copy(), h.copy()))
        act.append(a_i)
        if goal.update(J, i + 1) and stop_when_reached:
            break
    us, Js, hs = (np.array(x) for x in zip(*trace))
    active = np.array(act) if act else np.zeros((0, B), dtype=bool)
    return AveragedRun(u=us, J=Js, h=hs, active=active, steps_to_target=goal.reached)


def _check_algo(algo: str, params: ESParams) -> None:
    if algo not in ALGOS:
        raise ParameterError(f"algo must be one of {ALGOS}, got {algo!r}")
    if algo == "newton" and not isinstance(params, NewtonParams):
        raise ParameterError("algo 'newton' needs NewtonParams")


class _Goal:
    """The first step at which each episode's J(θ̂) ≤ goal (−1: not yet; no goal: never)."""

    def __init__(self, J_goal: Any, J0: np.ndarray) -> None:
        B = J0.shape[0]
        self.goal = None if J_goal is None else np.broadcast_to(np.asarray(J_goal, float), (B,))
        self.reached = np.full(B, -1)
        if self.goal is not None:
            self.reached[np.less_equal(J0, self.goal)] = 0

    def update(self, J: np.ndarray, step: int) -> bool:
        """Mark the episodes reaching the goal at ``step``; True once every one has."""
        if self.goal is None:
            return False
        self.reached[(self.reached < 0) & np.less_equal(J, self.goal)] = step
        return bool((self.reached >= 0).all())


def _exact_model(plant: Plant, scaling: Scaling, u: np.ndarray) -> tuple[np.ndarray, ...]:
    """θ (raw, clipped), J (B,), h (B, m), ∇J (B, n), ∇h (B, m, n) (gradients scaled) at u."""
    B, n = u.shape
    th = np.clip(scaling.to_raw(u), plant.lower, plant.upper)
    ex = plant.exact(th)
    J = np.asarray(ex.J, dtype=float).reshape(B)
    h = np.asarray(ex.h, dtype=float).reshape(B, -1)
    gJ = scaling.grad_J_to_scaled(np.asarray(ex.grad_J).reshape(B, n))
    gh = scaling.grad_h_to_scaled(np.asarray(ex.grad_h).reshape(B, h.shape[1], n))
    return th, J, h, gJ, gh


def _filtered_step(filt, p, newton, d, ghc, eta, u, k) -> tuple[np.ndarray, np.ndarray]:
    """The step g·(v − d) of direction ``d`` through the filter (Newton: in its metric, then
    the Riccati update of P), capped at the trust radius, and which episodes the filter
    changed (``eta``: the tightened η_h the controllers' filter sees)."""
    g = p.dt * k * p.omega_f
    th_f = u if filt.uses_theta else None
    m_plus = filt.effective_m_plus(p.m_plus)
    if newton is not None and p.filter_metric == "newton":  # the controller's metric
        res = metric_filter(filt, newton.P, d, ghc, eta, p.c, m_plus=m_plus, gain=g, theta_hat=th_f)
    else:
        res = filt.solve(d, ghc, eta, p.c, m_plus=m_plus, theta_hat=th_f, gain=g)
    if newton is not None:
        newton.riccati()
    return cap_step(g * (res.v - d), p.trust_radius)[0], res.active


class _NewtonPart:
    """The averaged loop's Newton state: Ĥ (averaged), P (Riccati) and the trust cap."""

    def __init__(self, p: NewtonParams, B: int, n: int, steps: int, initial_hessian: Any) -> None:
        self.p, self.B, self.n = p, B, n
        self.gam_h = hessian_gain(p.frequencies(n), p.omega_f, p.dt)
        H0 = p.hessian0 if initial_hessian is None else initial_hessian
        if H0 is not None:
            H0 = np.broadcast_to(np.asarray(H0, dtype=float), (B, n, n))
            self.Hh = self.gam_h * H0
        else:
            self.Hh = np.zeros((B, n, n))
        self.H0 = H0
        self.P: np.ndarray | None = None
        self.Hu: np.ndarray | None = None
        # Ĥ is a slow filter: the exact Hessian is refreshed every `every` steps (≤ 10 % of
        # its time constant), and not at all when P is frozen (the Riccati filter moves P
        # less than 5 % over the horizon, so Ĥ cannot matter)
        self.every = max(1, int(0.1 / (p.dt * p.rate_h)))
        self.tracking = p.dt * p.rate_r * steps > 0.05 or H0 is None

    def direction(self, d: np.ndarray, a_n: np.ndarray, w_min: float) -> np.ndarray:
        """σ·P·d, P started at the first adapting step (designed P₀ or the warm-up's)."""
        p = self.p
        if self.P is None:
            Hs = self.Hh / self.gam_h if self.H0 is None else self.H0
            self.P = np.broadcast_to(spd_inverse(_reg(Hs, p)[0]), (self.B, self.n, self.n)).copy()
        d = np.einsum("bij,bj->bi", self.P, d)
        cap = p.max_speed * w_min / max(p.k * p.omega_f, 1e-300)
        return d * trust_scale(d, a_n, cap)[:, None]

    def riccati(self) -> None:
        p = self.p
        if p.rate_r > 0:
            Hr, lo = _reg(self.Hh / self.gam_h, p)
            self.P = riccati_step(self.P, Hr, lo, p.dt * p.rate_r, p.curvature_cap)

    def track(self, i: int, plant: Plant, scaling: Scaling, th: np.ndarray) -> None:
        """Ĥ ← its averaged update, the exact Hessian held for ``every`` steps."""
        if not self.tracking:
            return
        if i % self.every == 0:
            HJ, _ = hessians(plant, th)
            self.Hu = scaling.hessian_to_scaled(HJ)
        self.Hh = lowpass(self.Hh, self.gam_h * self.Hu, self.p.dt, self.p.rate_h)


def _reg(Hc: np.ndarray, p: NewtonParams) -> tuple[np.ndarray, np.ndarray]:
    return regularize_curvature(Hc, p.curvature_floor, p.max_condition, p.curvature_cap)


def es_run(
    plant: Plant,
    scaling: Scaling,
    algo: str,
    params: ESParams,
    u0: np.ndarray,
    steps: int,
    goal: np.ndarray,
    initial_hessian: Any = None,
    *,
    h_min: Any = -np.inf,
) -> np.ndarray:
    """Steps to J(θ̂) ≤ goal of the real controller on the noise-free model (−1: failed).

    The dither, estimators, filter and Euler step are the controller's own; the plant is
    evaluated by ``plant.values`` (no noise) at the dithered setting, clipped to the bounds.
    The whole horizon is run: an episode counts as failed (−1) unless J(θ̂) is still ≤ goal
    at the end and the measured h never fell below ``h_min`` (per start, raw units; e.g.
    −dip for safe starts) — a run that touches the goal and then loses it does not count.
    """
    from ..core.es import SafeES
    from ..core.fast_es import CompensatedSafeES, NewtonSafeES
    from ..runs.loop import Loop
    from ..runs.sources import ModelSource

    B = u0.shape[0]
    if algo == "safe":
        ctrl: Any = SafeES(params, u0)
    elif algo == "compensated":
        ctrl = CompensatedSafeES(params, u0)
    else:
        ctrl = NewtonSafeES(params, u0, initial_hessian=initial_hessian)
    source = ModelSource(plant, scaling)
    track = _Reach(source, ctrl, goal, h_min, B)
    try:
        with np.errstate(all="ignore"):
            Loop(ctrl, source, hooks=[track]).run(steps, on_error="raise", signals=False)
    except NonFiniteError:  # a NaN/inf value of the model: the simulation failed
        return np.full(B, -1)
    return np.where(track.ok & np.less_equal(track.Jh, goal), track.reached, -1)


class _Reach(Hook):
    """es_run's bookkeeping: the first step with J(θ̂) ≤ goal, and whether h stayed ≥ h_min."""

    def __init__(self, source: Any, ctrl: Any, goal: np.ndarray, h_min: Any, B: int) -> None:
        self.source, self.ctrl, self.goal, self.B = source, ctrl, goal, B
        self.hmin = np.broadcast_to(np.asarray(h_min, dtype=float), (B,))
        self.reached = np.full(B, -1)
        self.ok = np.ones(B, dtype=bool)
        self.Jh = np.full(B, np.inf)

    def on_step(self, step: Step) -> None:
        _, hv = step.sample.extra  # raw units
        self.ok &= hv.min(axis=1) >= self.hmin
        Jh = self.source.plant.values(self.source.raw(self.ctrl.theta_hat))[0]
        self.Jh = np.asarray(Jh).reshape(self.B)
        new = (self.reached < 0) & np.less_equal(self.Jh, self.goal)
        self.reached[new] = step.index + 1

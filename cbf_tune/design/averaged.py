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

from ..core.demod import demod_gain, hessian_gain
from ..core.fast_es import NewtonParams, regularize_curvature, riccati_step, spd_inverse
from ..core.newton import metric_filter, trust_scale
from ..core.params import ESParams
from ..core.scaling import Scaling
from ..core.trust import cap_step, dither_margin
from ..errors import ParameterError
from ..filters.base import SafetyFilter
from ..filters.closed_form import ClosedFormFilter
from ..plant_api.base import Plant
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
    if algo not in ALGOS:
        raise ParameterError(f"algo must be one of {ALGOS}, got {algo!r}")
    if algo == "newton" and not isinstance(params, NewtonParams):
        raise ParameterError("algo 'newton' needs NewtonParams")
    filt = safety_filter or ClosedFormFilter()
    u = np.atleast_2d(np.asarray(u0, dtype=float)).copy()
    B, n = u.shape
    p = params
    gam = demod_gain(p.frequencies(n), p.omega_f, p.dt)
    a_n, w_min = p.amplitudes(n), float(p.frequencies(n).min())
    beta = p.dt * p.omega_f
    lo_b, hi_b = scaling.bounds_to_scaled(plant.lower, plant.upper)

    def model(uu: np.ndarray) -> tuple[np.ndarray, ...]:
        th = np.clip(scaling.to_raw(uu), plant.lower, plant.upper)
        ex = plant.exact(th)
        J = np.asarray(ex.J, dtype=float).reshape(B)
        h = np.asarray(ex.h, dtype=float).reshape(B, -1)
        gJ = scaling.grad_J_to_scaled(np.asarray(ex.grad_J).reshape(B, n))
        gh = scaling.grad_h_to_scaled(np.asarray(ex.grad_h).reshape(B, h.shape[1], n))
        return th, J, h, gJ, gh

    th, J, h, gJ, gh = model(u)
    m = h.shape[1]
    hu = scaling.h_to_scaled(h)
    GJ = np.zeros((B, n))
    Gh = np.zeros((B, m, n))
    eta = hu.copy()
    newton = algo == "newton"
    if newton:
        gam_h = hessian_gain(p.frequencies(n), p.omega_f, p.dt)
        H0 = p.hessian0 if initial_hessian is None else initial_hessian
        if H0 is not None:
            H0 = np.broadcast_to(np.asarray(H0, dtype=float), (B, n, n))
            Hh = gam_h * H0
        else:
            Hh = np.zeros((B, n, n))
        P = None
        # Ĥ is a slow filter: the exact Hessian is refreshed every `every` steps (≤ 10 % of
        # its time constant), and not at all when P is frozen (the Riccati filter moves P
        # less than 5 % over the horizon, so Ĥ cannot matter)
        every = max(1, int(0.1 / (p.dt * p.rate_h)))
        track = p.dt * p.rate_r * steps > 0.05 or H0 is None
    goal = None if J_goal is None else np.broadcast_to(np.asarray(J_goal, float), (B,))
    us = [u.copy()]
    Js = [J.copy()]
    hs = [h.copy()]
    act = []
    reached = np.full(B, -1)
    if goal is not None:
        reached[np.less_equal(J, goal)] = 0
    filt.reset()
    for i in range(steps):
        k = 0.0 if i < p.warmup_steps else p.k
        step = np.zeros((B, n))
        a_i = np.zeros(B, dtype=bool)
        if k > 0.0:
            if algo == "safe":
                d, ghc = GJ, Gh
            else:
                d, ghc = GJ / gam, Gh / gam
            if newton:
                if P is None:  # first adapting step: designed P₀ or the warm-up's estimate
                    Hs = Hh / gam_h if H0 is None else H0
                    P = np.broadcast_to(spd_inverse(_reg(Hs, p)[0]), (B, n, n)).copy()
                d = np.einsum("bij,bj->bi", P, d)
                cap = p.max_speed * w_min / max(p.k * p.omega_f, 1e-300)
                d = d * trust_scale(d, a_n, cap)[:, None]
            g = p.dt * k * p.omega_f
            th_f = u if filt.uses_theta else None
            m_plus = filt.effective_m_plus(p.m_plus)
            mw = a_n / gam if algo == "safe" else a_n  # the controllers' margin weights
            eta_t = eta - dither_margin(ghc, mw, p.dither_margin, p.dip_allowance)
            if newton and p.filter_metric == "newton":  # the controller's Newton metric
                res = metric_filter(
                    filt, P, d, ghc, eta_t, p.c, m_plus=m_plus, gain=g, theta_hat=th_f
                )
            else:
                res = filt.solve(d, ghc, eta_t, p.c, m_plus=m_plus, theta_hat=th_f, gain=g)
            step = cap_step(g * (res.v - d), p.trust_radius)[0]
            a_i = res.active
            if newton and p.rate_r > 0:
                Hr, lo = _reg(Hh / gam_h, p)
                P = riccati_step(P, Hr, lo, p.dt * p.rate_r, p.curvature_cap)
        if newton and track and i % every == 0:  # exact Hessian held for `every` steps
            HJ, _ = hessians(plant, th)
            Hu = scaling.hessian_to_scaled(HJ)
        if newton and track:
            Hh = Hh + p.dt * p.rate_h * (gam_h * Hu - Hh)
        GJ = GJ + beta * (gam * gJ - GJ)
        Gh = Gh + beta * (gam * gh - Gh)
        eta = eta + beta * (hu - eta)
        u = np.clip(u + step, lo_b, hi_b)
        th, J, h, gJ, gh = model(u)
        hu = scaling.h_to_scaled(h)
        us.append(u.copy())
        Js.append(J.copy())
        hs.append(h.copy())
        act.append(a_i)
        if goal is not None:
            new = (reached < 0) & np.less_equal(J, goal)
            reached[new] = i + 1
            if stop_when_reached and (reached >= 0).all():
                break
    return AveragedRun(
        u=np.array(us),
        J=np.array(Js),
        h=np.array(hs),
        active=np.array(act) if act else np.zeros((0, B), dtype=bool),
        steps_to_target=reached,
    )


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

    B = u0.shape[0]
    if algo == "safe":
        ctrl: Any = SafeES(params, u0)
    elif algo == "compensated":
        ctrl = CompensatedSafeES(params, u0)
    else:
        ctrl = NewtonSafeES(params, u0, initial_hessian=initial_hessian)
    lo, hi = plant.lower, plant.upper
    hmin = np.broadcast_to(np.asarray(h_min, dtype=float), (B,))
    reached = np.full(B, -1)
    ok = np.ones(B, dtype=bool)
    Jh = np.full(B, np.inf)
    with np.errstate(all="ignore"):
        for i in range(steps):
            th = np.clip(scaling.to_raw(ctrl.ask()), lo, hi)
            J, h, _ = plant.values(th)
            Jv = np.asarray(J, dtype=float).reshape(B)
            hv = np.asarray(h, dtype=float).reshape(B, -1)
            if not (np.isfinite(Jv).all() and np.isfinite(hv).all()):
                return np.full(B, -1)
            ok &= hv.min(axis=1) >= hmin
            ctrl.tell(scaling.J_to_scaled(Jv), scaling.h_to_scaled(hv))
            Jh = np.asarray(plant.values(np.clip(scaling.to_raw(ctrl.theta_hat), lo, hi))[0])
            Jh = Jh.reshape(B)
            new = (reached < 0) & np.less_equal(Jh, goal)
            reached[new] = i + 1
    return np.where(ok & np.less_equal(Jh, goal), reached, -1)

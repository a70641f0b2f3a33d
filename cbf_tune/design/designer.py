r"""The gain designer: rules (:mod:`cbf_tune.design.rules`) + the averaged loop on a model.

:func:`design_gains` is the common core: given the local quantities along a path (from a
model, :func:`design_from_model`, or from a probe, :mod:`cbf_tune.design.probe`), it
tries the ω_f candidates, sets (a, k, c, M⁺, W) by the rules for each, predicts the
number of steps with the averaged loop, keeps the fastest and reports every margin.

From a model (:func:`design_from_model`): the path starts as the straight segments from
the starts to IPOPT's constrained optimum (``plant.optimum``), then is replaced by the
averaged loop's own trajectory with the first design and the rules are applied again
(one refinement), so the margins hold along the path the loop actually takes.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from ..core.demod import check_frequencies, demod_gain
from ..core.fast_es import NewtonParams
from ..core.params import ESParams
from ..core.scaling import Scaling
from ..errors import ParameterError
from ..plant_api.base import Plant
from .averaged import ALGOS, AveragedRun, averaged_run, es_run
from .quantities import LocalData, evaluate
from .report import GainDesign
from .rules import (
    DesignLimits,
    Margin,
    choose_frequencies,
    direction_norm,
    dither_margin_weight,
    hessian_ripple,
    local_rates,
    margins_table,
    max_amplitude,
    min_beat,
    signal_to_noise,
    spread_amplitude,
    start_inverse,
    trust_region,
    warmup_steps,
)

__all__ = ["GainDesign", "design_from_model", "design_gains", "es_run"]

log = logging.getLogger(__name__)

Simulator = Callable[[ESParams, Any], AveragedRun]


def design_gains(
    *,
    algo: str,
    dt: float,
    path: LocalData,
    scaling: Scaling,
    limits: DesignLimits,
    noise_J: float = 0.0,
    simulate: Simulator | None = None,
    horizon: int = 0,
    omegas: Any = None,
    hessian0: np.ndarray | None = None,
    source: str = "model",
    goal: np.ndarray | None = None,
    start: LocalData | None = None,
    noise_h: Any = 0.0,
    safe_origin: np.ndarray | None = None,
    origin: np.ndarray | None = None,
    mu_floor: float = 0.0,
    verify: Simulator | None = None,
    search_frequencies: bool = True,
    spread: LocalData | None = None,
) -> GainDesign:
    """The rules of :mod:`cbf_tune.design.rules` on the path quantities; the fastest ω_f wins.

    Parameters
    ----------
    algo : {"safe", "compensated", "newton"}
    dt : float
        Step [s] (the machine's).
    path : LocalData
        Quantities at the path points (scaled units).
    scaling : Scaling
    limits : DesignLimits
    noise_J : float
        σ of one measurement of J, scaled units (0: noise-free).
    simulate : callable(params) -> AveragedRun, optional
        Predicts the run (model designs); without it the candidates are ranked by the
        Euler gain k·ω_f·dt minus the warm-up (probe designs without a local model).
    horizon : int
        Steps of the prediction (for ranking unreached candidates last).
    omegas : array_like, optional
        Frequencies whose ratios to keep.
    hessian0 : (n, n) or (B, n, n), optional
        Newton's designed start Hessian(s) (scaled), one for all or one per start.
    source : str
    goal : ndarray, optional
        Raw J goal per start (for the report).
    start : LocalData, optional
        Quantities at the starts, for the signal-to-noise margins (default: path point 0).
    noise_h : float or (m,)
        σ of one measurement of each h, scaled units.
    safe_origin : (P,) bool, optional
        Whether each path point lies on the path of a safe start (default all).
    origin : (P,) int, optional
        Index of the start whose path each point is on (for per-start ``hessian0``).
    mu_floor : float
        Lower bound on μ_max for the k rules (a probe's curvature bound).
    verify : callable(params, initial_hessian) -> steps (B,), optional
        Runs the real controller (dither, estimators, filter) on the noise-free model and
        returns the steps to the goal per start; when given, candidates are ranked by it
        (it sees the ripple and the estimator transients the averaged loop leaves out).
    search_frequencies : bool
        Try other frequency ratios besides the given ones (False: the given ratios only,
        when collision-free; cheaper for slow models).
    spread : LocalData, optional
        Quantities at a sample of other starts from the same spread as the design's
        (:func:`~cbf_tune.design.rules.spread_amplitude`): a also keeps the dither dip of
        the safe ones within ``dip``, but for a fraction ``spread_quantile``.
    """
    if algo not in ALGOS:
        raise ParameterError(f"algo must be one of {ALGOS}, got {algo!r}")
    n = path.u.shape[1]
    newton = algo == "newton"
    a = max_amplitude(path.h, path.grad_h, path.H_h, limits, safe_origin)
    if spread is not None:
        a = min(a, spread_amplitude(spread, limits))
    if not a > 0:
        raise ParameterError(
            "no dither amplitude meets the dip limit on this path (some point has h below the "
            "floor or at the barrier with dip = 0); raise DesignLimits.dip or start safer"
        )
    cands = []
    families = [
        (w, nt, newton)
        for w, nt in choose_frequencies(
            n, dt, limits, omegas=omegas, hessian=newton, search=search_frequencies
        )
    ]
    if newton and hessian0 is not None:  # fixed P₀ (ω_r = 0) needs only first-order sets
        families += [
            (w, nt + ", P fixed", False)
            for w, nt in choose_frequencies(n, dt, limits, omegas=omegas, search=search_frequencies)
        ]
    for w, w_note, track in families:
        fc = check_frequencies(w, dt)
        d1 = min_beat(w)
        w_min = float(w.min())
        kappas = (10.0, 100.0) if newton else (None,)
        for frac, kappa in itertools.product((1.0, 0.5, 0.25), kappas):
            wf = min(d1 * limits.ripple, w_min) * frac
            gam = demod_gain(w, wf, dt)
            if algo != "safe" and gam.min() < limits.min_gamma:
                continue
            P0 = start_inverse(hessian0, kappa, origin, path.size)
            try:
                cand = _candidate(
                    algo, dt, w, wf, a, path, limits, noise_J, P0, hessian0, fc,
                    kappa=kappa, horizon=horizon, mu_floor=mu_floor, track=track,
                )  # fmt: skip
            except ParameterError as exc:  # e.g. a Hessian the Riccati filter cannot follow
                log.info("candidate ω_f = %.4g skipped: %s", wf, exc)
                continue
            cand.update(w=w, w_note=w_note, fc=fc)
            st_d = path.take([0]) if start is None else start
            cand["snr"] = signal_to_noise(w, wf, dt, a, st_d, noise_J, noise_h)
            cand["snr_ok"] = cand["snr"][1] >= limits.snr_h
            if simulate is not None:
                run = simulate(cand["params"], cand["initial_hessian"])
                st = run.steps_to_target
                cand["run"] = run
                cand["score"] = float(np.median(np.where(st >= 0, st, horizon + 1)))
            if verify is not None:
                vs = verify(cand["params"], cand["initial_hessian"])
                cand["verified"] = vs
                cand["score"] = float(np.median(np.where(vs >= 0, vs, horizon + 1)))
            else:
                cand["score"] = cand["params"].warmup_steps + 1.0 / (dt * cand["k"] * wf)
            cands.append(cand)
    if not cands:
        raise ParameterError(
            f"no candidate passes: Γ < {limits.min_gamma} for every ω_f (use algo 'safe' or lower "
            f"DesignLimits.min_gamma), or (Newton) the Hessian cannot be tracked and no start "
            f"Hessian was given"
        )
    # fewest steps; ties (e.g. no candidate verified) go to the gentlest gain k·ω_f
    best = min(cands, key=lambda c: (not c["snr_ok"], c["score"], c["k"] * c["omega_f"]))
    w, fc = best["w"], best["fc"]
    margins = margins_table(algo, dt, w, best, a, path, limits, noise_J, fc, safe_origin)
    vs = best.get("verified")
    if vs is not None:
        hit = int((vs >= 0).sum())
        margins.append(
            Margin("verified: starts at the goal", hit, vs.size, hit == vs.size, kind="≥")
        )
    run = best.get("run")
    notes = [f"frequencies: {best['w_note']}", *best.get("notes", [])]
    if algo == "safe":
        notes.append("the paper's SafeES: estimates not compensated (Γ enters μ and c_eff)")
    return GainDesign(
        algo=algo,
        params=best["params"],
        scaling=scaling,
        margins=tuple(margins),
        predicted_steps=None if run is None else run.steps_to_target,
        initial_hessian=best["initial_hessian"],
        verified_steps=best.get("verified"),
        speed_factor=best["d_max"] if algo == "newton" else None,
        goal=goal,
        source=source,
        notes=tuple(notes),
        candidates=tuple(
            {
                "omegas": c["w"].round(4).tolist(),
                "omega_f": c["omega_f"],
                "k": c["k"],
                "max_condition": c["kappa"],
                "score": c["score"],
            }
            for c in cands
        ),
    )


def _candidate(
    algo,
    dt,
    w,
    wf,
    a,
    path,
    limits,
    noise_J,
    P0,
    hessian0,
    fc,
    kappa=None,
    horizon=0,
    mu_floor=0.0,
    track=True,
) -> dict[str, Any]:
    gam = demod_gain(w, wf, dt)
    mu, rho = local_rates(algo, path.H_J, path.grad_h, gam, P0=P0)
    mu_max = max(float(mu.max()), mu_floor if algo != "newton" else 0.0, 1e-300)
    rho_max = float(rho.max())
    w_min = float(w.min())
    n = w.size
    limits_k = {
        "Euler k·ω_f·dt·μ_max": limits.euler / (dt * wf * mu_max),
        "separation ω_min/ω_n": (w_min / (limits.separation * wf)) ** 2 / mu_max,
    }
    dn = direction_norm(algo, path, gam, P0, kappa)
    limits_k["speed k·ω_f·∇Jᵀd/(‖∇J‖·a·ω_min)"] = limits.speed * a * w_min / (wf * max(dn, 1e-300))
    if noise_J > 0 and limits.J_noise is not None and algo != "newton":
        limits_k["noise excess of J"] = 2 * a * a * limits.J_noise / (n * noise_J**2 * dt * wf)
    bind = min(limits_k, key=limits_k.get)
    k = limits_k[bind]
    # barrier loop: k·c_eff = damping, within the separation limit of the barrier loop
    kc = min(limits.barrier_damping, (w_min / (limits.separation * wf)) ** 2)
    c = kc / (k * rho_max)
    gh = path.grad_h[:, 0, :] * gam
    ghn = np.einsum("pi,pi->p", gh, gh)
    m_plus = limits.m_plus_factor / max(
        float(ghn[ghn > 0].min()) if (ghn > 0).any() else 1.0, 1e-300
    )
    W = warmup_steps(wf, dt, w, limits.settle)
    notes: list[str] = []
    margin_k = dither_margin_weight(algo, path, gam, a, limits)
    rho, m_plus, note = trust_region(
        algo, dt, k, wf, c, a, w, path, gam, P0, m_plus, kappa, limits, margin_k
    )
    if note:
        notes.append(note)
    base = dict(
        dt=dt, a=a, k=k, omega_f=wf, omegas=tuple(float(x) for x in w), c=c, m_plus=m_plus,
        trust_radius=rho, dither_margin=margin_k, dip_allowance=limits.dip if margin_k else 0.0,
    )  # fmt: skip
    init_h = None
    if algo == "newton":
        # ω_H matters only while P tracks the estimate (a fixed P₀ needs no Hessian filter)
        wh = min(wf, fc.min_gap / 2) if track else wf
        wr = wh
        floor = 0.0
        if noise_J > 0 and limits.J_noise is not None:
            floor = dt * k * wf * n * noise_J**2 / (2 * a * a * limits.J_noise)
        if not track:  # a fixed designed P₀: no Hessian estimate to follow
            wr = 0.0
            notes.append("P fixed at the designed start (ω_r = 0): first-order frequencies")
        else:
            ripple = hessian_ripple(path, a, w, wh, fc)
            if ripple > limits.hessian_ripple:
                raise ParameterError(
                    f"the Hessian is not resolvable by demodulation on this path (ripple/signal "
                    f"{ripple:.3g} > {limits.hessian_ripple}); give a start Hessian (a model or a "
                    f"probe) to keep P fixed, or use algo 'compensated'"
                )
        if hessian0 is None:
            W = max(W, math.ceil(math.log(1.0 / limits.settle) / (dt * wh)))
        H0 = None if hessian0 is None else np.asarray(hessian0, dtype=float)
        single = H0 is not None and H0.ndim == 2
        init_h = None if H0 is None or single else H0
        params: ESParams = NewtonParams(
            **base,
            warmup_steps=W,
            omega_h=wh,
            omega_r=wr,
            curvature_floor=floor,
            max_condition=kappa,
            hessian0=tuple(map(tuple, H0)) if single else None,
        )
    else:
        params = ESParams(**base, warmup_steps=W)
    return {
        "params": params,
        "omega_f": wf,
        "k": k,
        "bind": bind,
        "k_limits": limits_k,
        "mu_max": mu_max,
        "rho_max": rho_max,
        "kc": kc,
        "d_max": dn,
        "kappa": kappa,
        "notes": notes,
        "initial_hessian": init_h,
    }


def _line_path(u0: np.ndarray, u_opt: np.ndarray, points: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, points)
    return (u0[:, None, :] + s[None, :, None] * (u_opt - u0)[:, None, :]).reshape(-1, u0.shape[1])


def design_from_model(
    plant: Plant,
    starts: Any,
    *,
    algo: str = "compensated",
    dt: float | None = None,
    scaling: Scaling | None = None,
    limits: DesignLimits | None = None,
    omegas: Any = None,
    horizon: int | None = None,
    J_goal: Any = None,
    goal_fraction: float = 0.05,
    noise_J: float | None = None,
    noise_h: Any = None,
    newton_hessian0: str | None = "per-start",
    path_points: int = 12,
    mu_floor: float = 0.0,
    hessian_method: str = "auto",
    verify: bool = True,
    search_frequencies: bool = True,
    spread_starts: Any = None,
) -> GainDesign:
    """Design gains for ``plant`` (a model with ``exact``) from ``starts`` (raw units).

    Parameters
    ----------
    plant : Plant
    starts : (n,) or (B, n)
        Where runs will start [raw knob units].
    algo : {"safe", "compensated", "newton"}
    dt : float, optional
        Step [s] (default: the plant's ``es_defaults``).
    scaling : Scaling, optional
        Default :meth:`Scaling.for_plant` (half the bound range, box centre).
    limits : DesignLimits, optional
    omegas : array_like, optional
        Frequencies whose ratios to keep (default: the plant's ``es_defaults``).
    horizon : int, optional
        Prediction horizon [steps] (default: the plant's episode length).
    J_goal : float or (B,), optional
        Raw J the prediction counts steps to; default J* + goal_fraction·(J₀ − J*) with J*
        IPOPT's constrained optimum from each start.
    noise_J : float, optional
        σ of one measurement of J [raw units] (default: the plant's noise_J/√n_average).
    noise_h : float or (m,), optional
        σ of one measurement of h [raw units] (default: the plant's noise_h/√n_average).
    newton_hessian0 : {"per-start", "mean", None}
        Newton: the start Hessian from the model at each start (passed per episode as
        ``GainDesign.initial_hessian``; one start: ``params.hessian0``), their mean, or
        none (P from the warm-up's estimate).
    path_points : int
        Points per straight start-to-optimum segment of the first path.
    mu_floor : float
        Lower bound on the loop curvature μ_max the k rules use (scaled units).
    hessian_method : {"auto", "casadi", "fd"}
        How Hessians are computed (:func:`cbf_tune.design.quantities.hessians`).
    verify : bool
        Rank the final candidates by the real controller on the noise-free model
        (:func:`es_run`: goal reached and held to the end of the horizon, and no safe
        start measuring h < −dip) rather than by the averaged loop.
    search_frequencies : bool
        See :func:`design_gains`.
    spread_starts : (M, n), optional
        Other starts from the spread the runs will start from [raw units]: the dither
        amplitude also suits their safe ones (:func:`design_gains`, ``spread``).
    """
    lim = limits or DesignLimits()
    sc = scaling or Scaling.for_plant(plant)
    th0 = np.atleast_2d(np.asarray(starts, dtype=float))
    defaults = dict(plant.es_defaults)
    dt = float(dt if dt is not None else defaults["dt"])
    om = omegas if omegas is not None else defaults.get("omegas")
    horizon = int(horizon if horizon is not None else defaults.get("steps", 1000))
    if noise_J is None:
        nJ = float(getattr(plant, "noise_J", 0.0)) / math.sqrt(getattr(plant, "n_average", 1))
    else:
        nJ = float(noise_J)
    nJ_u = nJ / sc.J_scale
    if noise_h is None:
        nh = np.asarray(getattr(plant, "noise_h", 0.0), dtype=float) / math.sqrt(
            getattr(plant, "n_average", 1)
        )
    else:
        nh = np.asarray(noise_h, dtype=float)
    nh_u = np.asarray(sc.h_to_scaled(np.atleast_1d(nh)))
    u0 = sc.to_scaled(th0)
    opts = [plant.optimum(t) for t in th0]
    u_opt = sc.to_scaled(np.array([o.theta for o in opts]))
    J0 = np.asarray(plant.exact(th0).J, dtype=float).reshape(-1)
    Jstar = np.array([o.J for o in opts])
    goal = (
        Jstar + goal_fraction * (J0 - Jstar)
        if J_goal is None
        else np.broadcast_to(np.asarray(J_goal, float), J0.shape)
    )
    start_data = evaluate(plant, sc, u0, method=hessian_method)
    spread = None
    if spread_starts is not None:
        su = sc.to_scaled(np.atleast_2d(np.asarray(spread_starts, dtype=float)))
        spread = evaluate(plant, sc, su, method=hessian_method)
    H0 = None
    if algo == "newton" and newton_hessian0 is not None:
        if newton_hessian0 not in ("per-start", "mean"):
            raise ParameterError(
                f"newton_hessian0 must be 'per-start', 'mean' or None, got {newton_hessian0!r}"
            )
        H0 = start_data.H_J.mean(axis=0) if newton_hessian0 == "mean" else start_data.H_J
        if H0.ndim == 3 and H0.shape[0] == 1:
            H0 = H0[0]

    def simulate(par: ESParams, init_h: Any = None) -> AveragedRun:
        return averaged_run(
            plant, sc, algo, par, u0, horizon, J_goal=goal, stop_when_reached=True,
            initial_hessian=init_h,
        )  # fmt: skip

    safe0 = (np.asarray(plant.exact(th0).h).reshape(len(th0), -1) >= 0).all(axis=1)
    path = evaluate(plant, sc, _line_path(u0, u_opt, path_points), method=hessian_method)
    origin = np.repeat(np.arange(len(th0)), path_points)
    design = design_gains(
        algo=algo, dt=dt, path=path, scaling=sc, limits=lim, noise_J=nJ_u, simulate=simulate,
        horizon=horizon, omegas=om, hessian0=H0, goal=goal, start=start_data, noise_h=nh_u,
        safe_origin=safe0[origin], origin=origin, mu_floor=mu_floor,
        search_frequencies=search_frequencies, spread=spread,
    )  # fmt: skip
    run = simulate(design.params, design.initial_hessian)
    idx = np.unique(np.linspace(0, run.u.shape[0] - 1, path_points * 4).astype(int))
    path2 = evaluate(
        plant,
        sc,
        np.concatenate([run.u[idx].reshape(-1, u0.shape[1]), u_opt]),
        method=hessian_method,
    )
    ids = np.arange(len(th0))
    origin2 = np.concatenate([np.tile(ids, idx.size), ids])

    h_min = np.where(safe0, -lim.dip, -np.inf)  # a safe start must not measure h < −dip

    def check(par: ESParams, init_h: Any = None) -> np.ndarray:
        return es_run(plant, sc, algo, par, u0, horizon, goal, init_h, h_min=h_min)

    return design_gains(
        algo=algo, dt=dt, path=path2, scaling=sc, limits=lim, noise_J=nJ_u, simulate=simulate,
        horizon=horizon, omegas=om, hessian0=H0, goal=goal, start=start_data, noise_h=nh_u,
        safe_origin=safe0[origin2], origin=origin2, mu_floor=mu_floor,
        verify=check if verify else None, search_frequencies=search_frequencies, spread=spread,
    )  # fmt: skip

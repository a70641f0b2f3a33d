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
from dataclasses import dataclass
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
    return _Design(**locals()).run()  # the parameters, as given


@dataclass
class _Design:
    """One :func:`design_gains` call: its inputs, the candidates and the winner."""

    algo: str
    dt: float
    path: LocalData
    scaling: Scaling
    limits: DesignLimits
    noise_J: float
    simulate: Simulator | None
    horizon: int
    omegas: Any
    hessian0: np.ndarray | None
    source: str
    goal: np.ndarray | None
    start: LocalData | None
    noise_h: Any
    safe_origin: np.ndarray | None
    origin: np.ndarray | None
    mu_floor: float
    verify: Simulator | None
    search_frequencies: bool
    spread: LocalData | None

    def run(self) -> GainDesign:
        if self.algo not in ALGOS:
            raise ParameterError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        lim, path = self.limits, self.path
        a = max_amplitude(path.h, path.grad_h, path.H_h, lim, self.safe_origin)
        if self.spread is not None:
            a = min(a, spread_amplitude(self.spread, lim))
        if not a > 0:
            raise ParameterError(
                "no dither amplitude meets the dip limit on this path (some point has h below "
                "the floor or at the barrier with dip = 0); raise DesignLimits.dip or start "
                "safer"
            )
        cands = [c for fam in self._families() for c in self._candidates(*fam, a)]
        if not cands:
            raise ParameterError(
                f"no candidate passes: Γ < {lim.min_gamma} for every ω_f (use algo 'safe' or "
                f"lower DesignLimits.min_gamma), or (Newton) the Hessian cannot be tracked and "
                f"no start Hessian was given"
            )
        # fewest steps; ties (e.g. no candidate verified) go to the gentlest gain k·ω_f
        best = min(cands, key=lambda c: (not c["snr_ok"], c["score"], c["k"] * c["omega_f"]))
        return self._result(best, cands, a)

    def _families(self) -> list[tuple[np.ndarray, str, bool]]:
        """(ω, note, track the Hessian) of every frequency set to try."""
        n, newton = self.path.u.shape[1], self.algo == "newton"
        opts = {"omegas": self.omegas, "search": self.search_frequencies}
        families = [
            (w, nt, newton)
            for w, nt in choose_frequencies(n, self.dt, self.limits, hessian=newton, **opts)
        ]
        if newton and self.hessian0 is not None:  # fixed P₀ (ω_r = 0) needs only first order
            families += [
                (w, nt + ", P fixed", False)
                for w, nt in choose_frequencies(n, self.dt, self.limits, **opts)
            ]
        return families

    def _candidates(self, w: np.ndarray, w_note: str, track: bool, a: float) -> list[dict]:
        """The candidates of one frequency set (ω_f fractions × Newton's condition caps)."""
        dt, lim, path, algo = self.dt, self.limits, self.path, self.algo
        fc = check_frequencies(w, dt)
        d1, w_min = min_beat(w), float(w.min())
        kappas = (10.0, 100.0) if algo == "newton" else (None,)
        out = []
        for frac, kappa in itertools.product((1.0, 0.5, 0.25), kappas):
            wf = min(d1 * lim.ripple, w_min) * frac
            if algo != "safe" and demod_gain(w, wf, dt).min() < lim.min_gamma:
                continue
            P0 = start_inverse(self.hessian0, kappa, self.origin, path.size)
            try:
                cand = _candidate(
                    algo, dt, w, wf, a, path, lim, self.noise_J, P0, self.hessian0, fc,
                    kappa=kappa, horizon=self.horizon, mu_floor=self.mu_floor, track=track,
                )  # fmt: skip
            except ParameterError as exc:  # e.g. a Hessian the Riccati filter cannot follow
                log.info("candidate ω_f = %.4g skipped: %s", wf, exc)
                continue
            cand.update(w=w, w_note=w_note, fc=fc)
            st_d = path.take([0]) if self.start is None else self.start
            cand["snr"] = signal_to_noise(w, wf, dt, a, st_d, self.noise_J, self.noise_h)
            cand["snr_ok"] = cand["snr"][1] >= lim.snr_h
            self._score(cand, wf)
            out.append(cand)
        return out

    def _score(self, cand: dict, wf: float) -> None:
        """Steps to the goal: verified on the model, else predicted, else the Euler gain."""
        h = self.horizon
        if self.simulate is not None:
            run = self.simulate(cand["params"], cand["initial_hessian"])
            st = run.steps_to_target
            cand["run"] = run
            cand["score"] = float(np.median(np.where(st >= 0, st, h + 1)))
        if self.verify is not None:
            vs = self.verify(cand["params"], cand["initial_hessian"])
            cand["verified"] = vs
            cand["score"] = float(np.median(np.where(vs >= 0, vs, h + 1)))
        else:
            cand["score"] = cand["params"].warmup_steps + 1.0 / (self.dt * cand["k"] * wf)

    def _result(self, best: dict, cands: list[dict], a: float) -> GainDesign:
        algo, w, fc = self.algo, best["w"], best["fc"]
        margins = margins_table(
            algo, self.dt, w, best, a, self.path, self.limits, self.noise_J, fc, self.safe_origin
        )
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
            scaling=self.scaling,
            margins=tuple(margins),
            predicted_steps=None if run is None else run.steps_to_target,
            initial_hessian=best["initial_hessian"],
            verified_steps=best.get("verified"),
            speed_factor=best["d_max"] if algo == "newton" else None,
            goal=self.goal,
            source=self.source,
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
        params, init_h = _newton_params(
            base, W, dt, w, wf, a, k, path, limits, noise_J, hessian0, fc, kappa, track, notes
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


def _newton_params(base, W, dt, w, wf, a, k, path, limits, noise_J, hessian0, fc, kappa, track,
                   notes) -> tuple[ESParams, Any]:  # fmt: skip
    """Newton's parameters of a candidate (ω_H, ω_r, the curvature floor, P's start) and the
    per-start initial Hessians, if any; appends to ``notes``."""
    # ω_H matters only while P tracks the estimate (a fixed P₀ needs no Hessian filter)
    wh = min(wf, fc.min_gap / 2) if track else wf
    wr = wh
    floor = 0.0
    if noise_J > 0 and limits.J_noise is not None:
        floor = dt * k * wf * w.size * noise_J**2 / (2 * a * a * limits.J_noise)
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
    params = NewtonParams(
        **base,
        warmup_steps=W,
        omega_h=wh,
        omega_r=wr,
        curvature_floor=floor,
        max_condition=kappa,
        hessian0=tuple(map(tuple, H0)) if single else None,
    )
    return params, None if H0 is None or single else H0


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
    return _ModelDesign(**locals()).run()  # the parameters, as given


@dataclass
class _ModelDesign:
    """One :func:`design_from_model` call: the model's starts, path, noise and goal."""

    plant: Plant
    starts: Any
    algo: str
    dt: float | None
    scaling: Scaling | None
    limits: DesignLimits | None
    omegas: Any
    horizon: int | None
    J_goal: Any
    goal_fraction: float
    noise_J: float | None
    noise_h: Any
    newton_hessian0: str | None
    path_points: int
    mu_floor: float
    hessian_method: str
    verify: bool
    search_frequencies: bool
    spread_starts: Any

    def run(self) -> GainDesign:
        plant, algo = self.plant, self.algo
        lim = self.limits or DesignLimits()
        sc = self.sc = self.scaling or Scaling.for_plant(plant)
        th0 = np.atleast_2d(np.asarray(self.starts, dtype=float))
        defaults = dict(plant.es_defaults)
        dt = float(self.dt if self.dt is not None else defaults["dt"])
        om = self.omegas if self.omegas is not None else defaults.get("omegas")
        horizon = int(self.horizon if self.horizon is not None else defaults.get("steps", 1000))
        nJ_u, nh_u = self._noise()
        u0, u_opt, goal = self._goal(th0)
        start_data = evaluate(plant, sc, u0, method=self.hessian_method)
        spread = None
        if self.spread_starts is not None:
            su = sc.to_scaled(np.atleast_2d(np.asarray(self.spread_starts, dtype=float)))
            spread = evaluate(plant, sc, su, method=self.hessian_method)
        H0 = self._start_hessian(start_data)

        def simulate(par: ESParams, init_h: Any = None) -> AveragedRun:
            return averaged_run(
                plant, sc, algo, par, u0, horizon, J_goal=goal, stop_when_reached=True,
                initial_hessian=init_h,
            )  # fmt: skip

        safe0 = (np.asarray(plant.exact(th0).h).reshape(len(th0), -1) >= 0).all(axis=1)
        common = dict(
            algo=algo, dt=dt, scaling=sc, limits=lim, noise_J=nJ_u, simulate=simulate,
            horizon=horizon, omegas=om, hessian0=H0, goal=goal, start=start_data, noise_h=nh_u,
            mu_floor=self.mu_floor, search_frequencies=self.search_frequencies, spread=spread,
        )  # fmt: skip
        pts = self.path_points
        path = evaluate(plant, sc, _line_path(u0, u_opt, pts), method=self.hessian_method)
        origin = np.repeat(np.arange(len(th0)), pts)
        design = design_gains(path=path, safe_origin=safe0[origin], origin=origin, **common)
        # again on the path the first design predicts, each start's optimum included
        run = simulate(design.params, design.initial_hessian)
        idx = np.unique(np.linspace(0, run.u.shape[0] - 1, pts * 4).astype(int))
        at = np.concatenate([run.u[idx].reshape(-1, u0.shape[1]), u_opt])
        path2 = evaluate(plant, sc, at, method=self.hessian_method)
        ids = np.arange(len(th0))
        origin2 = np.concatenate([np.tile(ids, idx.size), ids])
        h_min = np.where(safe0, -lim.dip, -np.inf)  # a safe start must not measure h < −dip

        def check(par: ESParams, init_h: Any = None) -> np.ndarray:
            return es_run(plant, sc, algo, par, u0, horizon, goal, init_h, h_min=h_min)

        return design_gains(
            path=path2, safe_origin=safe0[origin2], origin=origin2,
            verify=check if self.verify else None, **common,
        )  # fmt: skip

    def _noise(self) -> tuple[float, np.ndarray]:
        """σ of one measurement of J and of each h, scaled (default: the plant's, averaged)."""
        plant, sc = self.plant, self.sc
        avg = math.sqrt(getattr(plant, "n_average", 1))
        if self.noise_J is None:
            nJ = float(getattr(plant, "noise_J", 0.0)) / avg
        else:
            nJ = float(self.noise_J)
        if self.noise_h is None:
            nh = np.asarray(getattr(plant, "noise_h", 0.0), dtype=float) / avg
        else:
            nh = np.asarray(self.noise_h, dtype=float)
        return nJ / sc.J_scale, np.asarray(sc.h_to_scaled(np.atleast_1d(nh)))

    def _goal(self, th0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scaled starts, scaled constrained optima, and the raw J goal of each start."""
        plant, sc = self.plant, self.sc
        u0 = sc.to_scaled(th0)
        opts = [plant.optimum(t) for t in th0]
        u_opt = sc.to_scaled(np.array([o.theta for o in opts]))
        J0 = np.asarray(plant.exact(th0).J, dtype=float).reshape(-1)
        Jstar = np.array([o.J for o in opts])
        goal = (
            Jstar + self.goal_fraction * (J0 - Jstar)
            if self.J_goal is None
            else np.broadcast_to(np.asarray(self.J_goal, float), J0.shape)
        )
        return u0, u_opt, goal

    def _start_hessian(self, start_data: LocalData) -> np.ndarray | None:
        """Newton's designed start Hessian(s): per start, their mean, or none."""
        how = self.newton_hessian0
        if self.algo != "newton" or how is None:
            return None
        if how not in ("per-start", "mean"):
            raise ParameterError(
                f"newton_hessian0 must be 'per-start', 'mean' or None, got {how!r}"
            )
        H0 = start_data.H_J.mean(axis=0) if how == "mean" else start_data.H_J
        return H0[0] if H0.ndim == 3 and H0.shape[0] == 1 else H0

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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.demod import check_frequencies, demod_gain
from ..core.fast_es import NewtonParams, regularize_curvature, spd_inverse
from ..core.params import ESParams
from ..core.scaling import Scaling
from ..errors import ParameterError
from ..plant_api.base import Plant
from .averaged import ALGOS, AveragedRun, averaged_run
from .quantities import LocalData, evaluate
from .rules import (
    DesignLimits,
    Margin,
    choose_frequencies,
    dip_room,
    dither_dip,
    local_rates,
    max_amplitude,
    min_beat,
    warmup_steps,
)

__all__ = ["GainDesign", "design_from_model", "design_gains", "es_run"]

log = logging.getLogger(__name__)

Simulator = Callable[[ESParams, Any], AveragedRun]


@dataclass(frozen=True)
class GainDesign:
    """A recommended gain set, in the controller's scaled units, and why.

    Attributes
    ----------
    algo : str
        ``"safe"`` (the paper's SafeES), ``"compensated"`` or ``"newton"``.
    params : ESParams or NewtonParams
        The gains (scaled units; ``hessian0`` for Newton when designed from one start).
    scaling : Scaling
    margins : tuple of Margin
        Every margin with value, limit and pass/fail; ``binding`` marks the one that set k.
    predicted_steps : ndarray or None
        Averaged-loop steps to the goal per design start (−1: not within the horizon).
    goal : ndarray or None
        The J (raw units) the prediction counts to, per start.
    source : str
        ``"model"`` or ``"probe"``.
    notes : tuple of str
    candidates : tuple of dict
        Each (ω, ω_f, max_condition) tried, its k and predicted median steps.
    verified_steps : ndarray or None
        Steps to the goal per design start of the real controller on the noise-free model
        (−1: not within the horizon); candidates were ranked by it.
    initial_hessian : ndarray (B, n, n) or None
        Newton designed per start: the start Hessians (scaled) to pass to
        ``NewtonSafeES(..., initial_hessian=...)`` (one start: in ``params.hessian0``).
    """

    algo: str
    params: ESParams
    scaling: Scaling
    margins: tuple[Margin, ...]
    predicted_steps: np.ndarray | None = None
    goal: np.ndarray | None = None
    source: str = "model"
    notes: tuple[str, ...] = ()
    candidates: tuple[dict[str, Any], ...] = field(default=(), repr=False)
    initial_hessian: np.ndarray | None = field(default=None, repr=False)
    verified_steps: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        """Every margin holds."""
        return all(m.ok for m in self.margins)

    @property
    def binding(self) -> str:
        """The margin that set k (or ``""``)."""
        return next((m.name for m in self.margins if m.binding), "")

    def table(self) -> str:
        """A readable table: margin, value, limit, pass/fail."""
        rows = [("margin", "value", "limit", "")]
        for m in self.margins:
            tag = "pass" if m.ok else "FAIL"
            if m.binding:
                tag += " (binds)"
            rows.append((m.name, _fmt(m.value), f"{m.kind} {_fmt(m.limit)}", tag))
        w = [max(len(r[i]) for r in rows) for i in range(4)]
        lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows]
        lines.insert(1, "  ".join("-" * x for x in w))
        p = self.params
        head = [
            f"design ({self.source}, {self.algo}): a = {_fmt(p.a)}, k = {_fmt(p.k)}, "
            f"ω = {[round(w, 4) for w in p.omegas]} rad/s, ω_f = {_fmt(p.omega_f)} rad/s, "
            f"c = {_fmt(p.c)}, M⁺ = {_fmt(p.m_plus)}, warm-up {p.warmup_steps} steps",
        ]
        if self.predicted_steps is not None:
            ps = self.predicted_steps
            hit = ps[ps >= 0]
            med = f"{np.median(hit):.0f}" if hit.size else "-"
            head.append(
                f"predicted (averaged loop): goal reached from {hit.size}/{ps.size} starts, "
                f"median {med} steps (warm-up included)"
            )
        if self.verified_steps is not None:
            vs = self.verified_steps
            hit = vs[vs >= 0]
            med = f"{np.median(hit):.0f}" if hit.size else "-"
            head.append(
                f"verified (the controller on the noise-free model): goal reached from "
                f"{hit.size}/{vs.size} starts, median {med} steps"
            )
        return "\n".join(head + lines + [f"note: {n}" for n in self.notes])

    def to_toml(self) -> str:
        """An ``[es]`` block (and ``[scaling]``) that a run or machine config can read."""
        d = self.params.to_dict()
        d["algo"] = self.algo
        lines = [f"# designed by cbf_tune.design ({self.source}); gains in scaled units", "[es]"]
        for key in ("algo", *[k for k in d if k != "algo"]):
            v = d[key]
            if v is None or (key == "penalty" and not v):
                continue
            lines.append(f"{key} = {_toml(v)}")
        lines += ["", "[scaling]"]
        for key, v in self.scaling.to_dict().items():
            lines.append(f"{key} = {_toml(v)}")
        return "\n".join(lines) + "\n"


def _fmt(x: Any) -> str:
    if isinstance(x, tuple | list):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    if isinstance(x, bool | np.bool_):
        return str(bool(x))
    x = float(x)
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.4g}"


def _toml(v: Any) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    x = float(v)
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)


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
    """
    if algo not in ALGOS:
        raise ParameterError(f"algo must be one of {ALGOS}, got {algo!r}")
    n = path.u.shape[1]
    newton = algo == "newton"
    a = max_amplitude(path.h, path.grad_h, path.H_h, limits, safe_origin)
    if not a > 0:
        raise ParameterError(
            "no dither amplitude meets the dip limit on this path (some point has h below the "
            "floor or at the barrier with dip = 0); raise DesignLimits.dip or start safer"
        )
    cands = []
    families = [
        (w, nt, newton)
        for w, nt in choose_frequencies(n, dt, limits, omegas=omegas, hessian=newton)
    ]
    if newton and hessian0 is not None:  # fixed P₀ (ω_r = 0) needs only first-order sets
        families += [
            (w, nt + ", P fixed", False)
            for w, nt in choose_frequencies(n, dt, limits, omegas=omegas)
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
            P0 = _start_inverse(hessian0, kappa, origin, path.size)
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
            cand["snr"] = _snr(w, wf, dt, a, st_d, noise_J, noise_h)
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
    best = min(cands, key=lambda c: (not c["snr_ok"], c["score"]))
    w, fc = best["w"], best["fc"]
    margins = _margins(algo, dt, w, best, a, path, limits, noise_J, fc, safe_origin)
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


def _start_inverse(hessian0, kappa, origin, n_points) -> np.ndarray | None:
    """P₀ = H_r⁻¹ of the start Hessian(s) at each path point (P, n, n), or None."""
    if hessian0 is None or kappa is None:
        return None
    H = np.asarray(hessian0, dtype=float)
    H = H[None] if H.ndim == 2 else H
    P = spd_inverse(regularize_curvature(H, 0.0, kappa, math.inf)[0])
    if P.shape[0] == 1:
        return np.broadcast_to(P[0], (n_points, *P.shape[1:]))
    if origin is None:
        raise ParameterError("per-start hessian0 needs the origin of each path point")
    return P[np.asarray(origin)]


def _hessian_ripple(path, a, w, wh, fc) -> float:
    """Ripple-to-signal of the demodulated Hessian: 8‖∇J‖/(a‖∇²J‖)·|LPF_H(Δ)| (path max).

    The first-order term a·∂_kJ·sin ω_k t times N_ii ~ (8/a²)cos 2ω_i t is a ripple of
    amplitude (8/a)|∂J| in Ĥ at beats as slow as the smallest gap Δ of the frequency set,
    attenuated by the Hessian filter to ω_H/√(ω_H² + Δ²).
    """
    gn = np.linalg.norm(path.grad_J, axis=1)
    hn = np.abs(np.linalg.eigvalsh(path.H_J)).max(axis=1)
    att = wh / math.hypot(wh, fc.min_gap)
    return float(np.max(8 * gn / (a * np.maximum(hn, 1e-300))) * att)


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
    dn = _direction_norm(algo, path, gam, P0, kappa)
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
    base = dict(dt=dt, a=a, k=k, omega_f=wf, omegas=tuple(float(x) for x in w), c=c, m_plus=m_plus)
    notes: list[str] = []
    init_h = None
    if algo == "newton":
        wh = min(wf, fc.min_gap / 2)
        wr = wh
        floor = 0.0
        if noise_J > 0 and limits.J_noise is not None:
            floor = dt * k * wf * n * noise_J**2 / (2 * a * a * limits.J_noise)
        if not track:  # a fixed designed P₀: no Hessian estimate to follow
            wr = 0.0
            notes.append("P fixed at the designed start (ω_r = 0): first-order frequencies")
        else:
            ripple = _hessian_ripple(path, a, w, wh, fc)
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


def _direction_norm(algo, path, gam, P0, kappa=None) -> float:
    """max over the path of ∇Jᵀd/‖∇J‖: the speed of θ̂ along the gradient per unit k·ω_f.

    d = Γ⊙∇J (safe), ∇J (compensated), P∇J (Newton; without a designed P₀, P = H_r⁻¹ of
    the local Hessian, as it would track the estimate). J̇ = k·ω_f·∇Jᵀd is what leaks
    through J − η into the demodulated gradient, so motion along directions where J does
    not change (the null directions of P's large eigenvalues) does not count.
    """
    g = path.grad_J
    if algo == "safe":
        d = g * gam
    elif algo == "newton":
        if P0 is None:
            Hr, _ = regularize_curvature(path.H_J, 0.0, kappa or 1e3, math.inf)
            P0 = spd_inverse(Hr)
        d = np.einsum("pij,pj->pi", P0, g)
    else:
        d = g
    gn = np.linalg.norm(g, axis=1)
    proj = np.einsum("pi,pi->p", g, d) / np.where(gn > 0, gn, 1.0)
    return float(np.max(np.abs(proj)))


def _snr(w, wf, dt, a, start: LocalData, noise_J, noise_h) -> tuple[float, float]:
    """Signal-to-noise of the demodulated gradients at the starts (worst start).

    ‖Γ⊙∇q‖/(σ_G·√n) with σ_G = (σ_q/a)·√(2β/(2 − β)) (white noise through M and G's filter);
    inf without noise.
    """
    beta = dt * wf
    gam = demod_gain(w, wf, dt)
    fac = math.sqrt(2 * beta / (2 - beta)) * math.sqrt(w.size) / a
    sJ = float(noise_J)
    snr_J = math.inf
    if sJ > 0:
        snr_J = float(np.min(np.linalg.norm(gam * start.grad_J, axis=-1)) / (sJ * fac))
    sh = np.broadcast_to(np.asarray(noise_h, dtype=float), (start.grad_h.shape[1],))
    snr_h = math.inf
    if (sh > 0).any():
        num = np.linalg.norm(gam * start.grad_h, axis=-1)  # (B, m)
        with np.errstate(divide="ignore"):
            snr_h = float(np.min(np.where(sh > 0, num / (sh * fac), math.inf)))
    return snr_J, snr_h


def _margins(algo, dt, w, cand, a, path, limits, noise_J, fc, safe_origin) -> list[Margin]:
    p = cand["params"]
    wf, k, c = p.omega_f, p.k, p.c
    gam = demod_gain(w, wf, dt)
    mu, rho = cand["mu_max"], cand["rho_max"]
    beta = dt * wf
    out = [
        Margin(
            "frequency collisions (first order)",
            len(fc.first_order) + len(fc.aliased),
            0,
            not (fc.first_order or fc.aliased),
        ),
    ]
    if algo == "newton":
        out.append(
            Margin("frequency collisions (Hessian)", len(fc.second_order), 0, not fc.second_order)
        )
    out.append(Margin("ω_max·dt", float(w.max() * dt), limits.omega_dt * (1 + 1e-12), True))
    out.append(
        Margin(
            "Γ_min (demodulation gain)",
            float(gam.min()),
            limits.min_gamma if algo != "safe" else 0.0,
            algo == "safe" or gam.min() >= limits.min_gamma,
            kind="≥",
        )
    )
    d1 = min_beat(w)
    out.append(
        Margin(
            "ripple ω_f/Δ₁",
            wf / d1 if math.isfinite(d1) else 0.0,
            limits.ripple,
            wf <= limits.ripple * d1 * (1 + 1e-12),
        )
    )
    eul = dt * k * wf * mu
    out.append(
        Margin(
            "Euler k·ω_f·dt·μ_max (path)",
            eul,
            limits.euler,
            eul <= limits.euler * (1 + 1e-9),
            binding=cand["bind"].startswith("Euler"),
        )
    )
    wn = wf * math.sqrt(k * mu)
    out.append(
        Margin(
            "separation ω_min/ω_n (path)",
            float(w.min()) / wn,
            limits.separation,
            float(w.min()) / wn >= limits.separation * (1 - 1e-9),
            kind="≥",
            binding=cand["bind"].startswith("separation"),
        )
    )
    sp = k * wf * cand["d_max"] / (a * float(w.min()))
    out.append(
        Margin(
            "speed k·ω_f·∇Jᵀd/(‖∇J‖·a·ω_min) (path)",
            sp,
            limits.speed,
            sp <= limits.speed * (1 + 1e-9),
            binding=cand["bind"].startswith("speed"),
        )
    )
    kce = k * c * rho
    out.append(
        Margin(
            "barrier loop k·c_eff",
            kce,
            limits.barrier_damping,
            kce <= limits.barrier_damping * (1 + 1e-9),
        )
    )
    out.append(
        Margin(
            "barrier loop Euler k·ω_f·dt·c_eff",
            beta * kce,
            limits.euler,
            beta * kce <= limits.euler,
        )
    )
    dip = dither_dip(a, path.grad_h, path.H_h)
    room = dip_room(path.h, limits, safe_origin)
    worst = float((dip - room).max())
    out.append(
        Margin(
            "dither dip − room (path, h units)",
            worst,
            0.0,
            worst <= 1e-12,
            note=f"dip limit {limits.dip:g}",
        )
    )
    snr_J, snr_h = cand["snr"]
    if math.isfinite(snr_J):
        out.append(Margin("SNR of G_J at the start", snr_J, 1.0, snr_J >= 1.0, kind="≥"))
    if math.isfinite(snr_h):
        out.append(
            Margin("SNR of G_h at the start", snr_h, limits.snr_h, snr_h >= limits.snr_h, kind="≥")
        )
    if noise_J > 0:
        if limits.J_noise is not None:
            gp = dt * k * wf * (1.0 if algo != "newton" else 1.0 / max(p.curvature_floor, 1e-300))
            exc = w.size * gp * noise_J**2 / (2 * a * a)
            out.append(
                Margin(
                    "noise excess of J (scaled)",
                    exc,
                    limits.J_noise,
                    exc <= limits.J_noise * (1 + 1e-9),
                    binding=cand["bind"].startswith("noise"),
                )
            )
    out.append(
        Margin(
            "warm-up settle (1−β)^W",
            (1 - beta) ** p.warmup_steps,
            limits.settle,
            (1 - beta) ** p.warmup_steps <= limits.settle,
        )
    )
    return out


def es_run(
    plant: Plant,
    scaling: Scaling,
    algo: str,
    params: ESParams,
    u0: np.ndarray,
    steps: int,
    goal: np.ndarray,
    initial_hessian: Any = None,
) -> np.ndarray:
    """Steps to J(θ̂) ≤ goal of the real controller on the noise-free model (−1: never).

    The dither, estimators, filter and Euler step are the controller's own; the plant is
    evaluated by ``plant.values`` (no noise) at the dithered setting, clipped to the bounds.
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
    reached = np.full(B, -1)
    with np.errstate(all="ignore"):
        for i in range(steps):
            th = np.clip(scaling.to_raw(ctrl.ask()), lo, hi)
            J, h, _ = plant.values(th)
            Jv = np.asarray(J, dtype=float).reshape(B)
            hv = np.asarray(h, dtype=float).reshape(B, -1)
            if not (np.isfinite(Jv).all() and np.isfinite(hv).all()):
                break
            ctrl.tell(scaling.J_to_scaled(Jv), scaling.h_to_scaled(hv))
            Jh = np.asarray(plant.values(np.clip(scaling.to_raw(ctrl.theta_hat), lo, hi))[0])
            new = (reached < 0) & np.less_equal(Jh.reshape(B), goal)
            reached[new] = i + 1
            if (reached >= 0).all():
                break
    return reached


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
        (:func:`es_run`) rather than by the averaged loop.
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

    def check(par: ESParams, init_h: Any = None) -> np.ndarray:
        return es_run(plant, sc, algo, par, u0, horizon, goal, init_h)

    return design_gains(
        algo=algo, dt=dt, path=path2, scaling=sc, limits=lim, noise_J=nJ_u, simulate=simulate,
        horizon=horizon, omegas=om, hessian0=H0, goal=goal, start=start_data, noise_h=nh_u,
        safe_origin=safe0[origin2], origin=origin2, mu_floor=mu_floor,
        verify=check if verify else None,
    )  # fmt: skip

r"""Γ compensation and Theorem 2's rate: the measured decay rate of h and what sets it.

Theorem 2 bounds h(θ̂(t)) ≥ h(θ̂(t₀))·e^{−c k ω_f (t − t₀)} + O(δ); while the filter is
active the paper's law makes Ĝ_hᵀθ̂' = −c·k·ω_f·η̂_h, so h decays at c·k·ω_f if the estimates
are exact. The experiments here separate what the paper's estimates add:

* **Averaged loop** (:func:`controlled_loop` with every :class:`Effects` off): the estimates
  replaced by their averages Γ⊙∇J(θ̂), Γ⊙∇h(θ̂), h(θ̂). Uncompensated, the c-term of
  ∇hᵀθ̂' is c·(∇hᵀΓ∇h)/(∇hᵀΓ²∇h) and a tilt −∇hᵀΓ∇J + (∇hᵀΓ∇h)(∇JᵀΓ²∇h)/(∇hᵀΓ²∇h) (zero
  for uniform Γ) is added: the issue's premise. Compensated, both are exact: c·k·ω_f.
* **Demodulation ripple** at a frozen θ̂: for y = y₀ + gᵀS the estimator gives exactly
  G_i = R_i·g (:func:`~cbf_tune.core.decoding.unit_response`), the same matrix R_i for J and
  for h, so their ripples are coherent. With P_i = R_i ⊘ Γ (row-wise) the filter's law gives
  ∇hᵀθ̂' = −c k ω_f ρ_i h + (a tilt linear in the tangential part of ∇J), with
  ρ_i = (uᵀP_i u)/‖P_i u‖², u = ∇h/‖∇h‖. To second order in E = P − I,
  ⟨ρ⟩ ≈ 1 + ⟨(uᵀEu)²⟩ − ⟨‖(I − uuᵀ)Eu‖²⟩: ripple along ∇h speeds the decay, ripple that turns
  Ĝ_h aside slows it (:func:`ripple_rate`, exact mean of ρ over the dither). It does not
  vanish with k; it grows with ω_f against 2ω_i and |ω_i − ω_j|.
* **Motion ripple**: as θ̂ moves, η lags y(θ̂) by about ẏ/ω_f, and (y(θ̂) − η)·M is a
  ripple at ω_i common to G_J and G_h; relative to ∇h in the compensated estimate its
  amplitude is about 2ck·(h/a_i)·ω_f√(ω_i² + ω_f²)/ω_i² / ‖∇h‖ (continuous-time estimate,
  :func:`motion_ripple`), O(k/a) and proportional to the distance h from the barrier.

The fixes (opt-in options of :class:`~cbf_tune.core.fast_es.CompensatedSafeES`) remove
one each: ``decoding="instantaneous"`` solves R_i·ĝ = G (the demodulation ripple),
``track_reference=True`` moves η with the step (the motion ripple).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from cbf_tune import ESParams, SafeES, default_params, make_plant, tune
from cbf_tune.core.decoding import min_response, unit_response
from cbf_tune.core.demod import demod_gain, estimator_step, lowpass
from cbf_tune.core.fast_es import CompensatedSafeES
from cbf_tune.core.scaling import ScaledController, Scaling
from cbf_tune.design import DesignLimits, design_from_model
from cbf_tune.errors import ParameterError
from cbf_tune.filters import law

__all__ = [
    "VARIANTS",
    "Effects",
    "LoopRun",
    "controlled_loop",
    "decay_rate",
    "fit_rate",
    "gamma_rates",
    "motion_ripple",
    "ripple_rate",
]

#: The controller variants measured, label → (class, options).
VARIANTS: dict[str, tuple[type, dict[str, Any]]] = {
    "Safe ES (paper)": (SafeES, {}),
    "compensated": (CompensatedSafeES, {}),
    "+ instantaneous decoding": (CompensatedSafeES, {"decoding": "instantaneous"}),
    "+ moving reference": (CompensatedSafeES, {"track_reference": True}),
    "+ both": (CompensatedSafeES, {"decoding": "instantaneous", "track_reference": True}),
}
#: k of the small-gain runs, as fractions of the case's k (the motion ripple is O(k)).
K_FRACTIONS = (1 / 3, 1 / 10)
#: Noise of the robustness runs (σ_J = σ_h, per measurement): a twelfth of the dither's
#: signal in h (a·|∂_i h| = 0.035 per knob at a = 0.05), so the estimates stay usable.
NOISE_SIGMA = 3e-3
#: Episodes (noise seeds) of the robustness runs, and the variants run with noise.
NOISE_EPISODES = 10
NOISY_VARIANTS = ("compensated", "+ moving reference", "+ both")


@dataclass(frozen=True)
class Effects:
    """Which parts of the paper's estimates :func:`controlled_loop` keeps.

    Each estimate q̂ ∈ {G_J, G_h, η_h} is split as q̂ = q̄ + (q̂ − q̄) with q̄ the low-pass
    (rate ω_f, the estimator's own) of its average (Γ⊙∇J(θ̂), Γ⊙∇h(θ̂), h(θ̂)). ``lag``
    False uses the average itself for q̄; a ripple False drops q̂ − q̄. All True is the
    paper's estimate exactly; all False the averaged system.
    """

    lag: bool = True
    ripple_J: bool = True
    ripple_h: bool = True
    ripple_eta: bool = True

    @property
    def label(self) -> str:
        names = (
            ("lag", self.lag),
            ("ripple G_J", self.ripple_J),
            ("ripple G_h", self.ripple_h),
            ("ripple η_h", self.ripple_eta),
        )
        on = [n for n, v in names if v]
        return ", ".join(on) if on else "averaged"


AVERAGED = Effects(False, False, False, False)


@dataclass
class LoopRun:
    """A run of :func:`controlled_loop`: per step, h(θ̂) [raw units], filter active, θ̂ [raw]."""

    t: np.ndarray  # (steps,)
    h: np.ndarray  # (steps, B)
    active: np.ndarray  # (steps, B)
    theta_hat: np.ndarray  # (steps, B, n)


def controlled_loop(
    plant: Any,
    params: ESParams,
    theta0: Any,
    steps: int,
    effects: Sequence[Effects],
    compensate: Sequence[bool],
    *,
    scaling: Scaling | None = None,
) -> LoopRun:
    """The paper's Safe ES loop with its estimates rebuilt from parts (:class:`Effects`).

    Column b of the batch runs ``effects[b]``, dividing the estimates by Γ if
    ``compensate[b]``. Discretization as :mod:`cbf_tune.core.fast_es` (explicit Euler, every
    right-hand side at the old state; the paper's estimators run on the measured J, h as
    always, the averages q̄ beside them: q̄ ← q̄ + β(Γ⊙∇q(θ̂_i) − q̄) from q̄ = 0, η̄ from
    h_0). With every effect on it is SafeES / CompensatedSafeES to rounding (tested).
    Works in the scaled coordinates of ``scaling`` (identity by default); one safety metric;
    the closed-form law.
    """
    B = len(effects)
    sc = scaling if scaling is not None else Scaling.identity(plant.n)
    p, n = params, plant.n
    w = p.frequencies(n)
    a = np.broadcast_to(np.asarray(p.a, dtype=float), (n,))
    gam = demod_gain(w, p.omega_f, p.dt)
    div = np.where(np.asarray(compensate, dtype=bool)[:, None], gam, 1.0)
    on = {
        k: np.array([getattr(e, k) for e in effects], dtype=bool)
        for k in ("lag", "ripple_J", "ripple_h", "ripple_eta")
    }
    u = np.repeat(sc.to_scaled(np.asarray(theta0, dtype=float))[None], B, axis=0)
    hs, acts = np.empty((steps, B)), np.zeros((steps, B), dtype=bool)
    ths = np.empty((steps, B, n))
    st: dict[str, np.ndarray] = {}
    for i in range(steps):
        t = i * p.dt
        S = a * np.sin(w * t)
        ex = plant.exact(sc.to_raw(u))
        Jm, hm, _ = plant.values(sc.to_raw(u + S))
        Jm, hm = sc.J_to_scaled(Jm), sc.h_to_scaled(hm)[:, 0]
        mean = {
            "J": gam * sc.grad_J_to_scaled(ex.grad_J),
            "h": gam * sc.grad_h_to_scaled(ex.grad_h)[:, 0],
            "e": sc.h_to_scaled(ex.h)[:, 0],
        }
        hs[i], ths[i] = ex.h[:, 0], sc.to_raw(u)
        if not st:
            st = {"J": np.zeros((B, n)), "eJ": Jm.copy(), "h": np.zeros((B, n)), "e": hm.copy()}
            st |= {"mJ": np.zeros((B, n)), "mh": np.zeros((B, n)), "me": hm.copy()}
        step = None
        if i >= p.warmup_steps:
            est = {}
            for q, rip in (("J", "ripple_J"), ("h", "ripple_h"), ("e", "ripple_eta")):
                lag, keep = on["lag"], on[rip]
                if q != "e":
                    lag, keep = lag[:, None], keep[:, None]
                base = np.where(lag, st["m" + q], mean[q])
                est[q] = base + np.where(keep, st[q] - st["m" + q], 0.0)
            gJ, gh = est["J"] / div, est["h"] / div
            v, A = law.correction(gJ, gh, est["e"], p.c, p.m_plus)
            acts[i] = A > 0
            step = p.dt * p.k * p.omega_f * (v - gJ)
        M = (2.0 / a) * np.sin(w * t)
        st["J"], st["eJ"] = estimator_step(st["J"], st["eJ"], Jm, M, p.dt, p.omega_f)
        st["h"], st["e"] = estimator_step(st["h"], st["e"], hm, M, p.dt, p.omega_f)
        for q in ("J", "h", "e"):
            st["m" + q] = lowpass(st["m" + q], mean[q], p.dt, p.omega_f)
        if step is not None:
            u = u + step
    return LoopRun(t=np.arange(steps) * p.dt, h=hs, active=acts, theta_hat=ths)


def fit_rate(t: np.ndarray, h: np.ndarray, active: np.ndarray) -> tuple[float, int]:
    """Slope of −ln h against t (least squares) over the steps where the filter is active
    and h lies between 5 % and 80 % of its value when the filter first switched on (the
    switch's transient and the O(a²) floor at the barrier left out); and the count of steps
    fitted (nan, count if fewer than 2)."""
    i0 = int(np.argmax(active))
    sel = active & (h > 0.05 * h[i0]) & (h < 0.8 * h[i0])
    sel[:i0] = False
    if sel.sum() < 2:
        return float("nan"), int(sel.sum())
    return -float(np.polyfit(t[sel], np.log(h[sel]), 1)[0]), int(sel.sum())


def decay_rate(res) -> tuple[float, int]:
    """:func:`fit_rate` of a ``tune`` result (episode 0, first safety metric, h at θ̂)."""
    return fit_rate(res.t, res.h_exact[:, 0, 0], res.safety_active[:, 0])


def ripple_rate(params: ESParams, grad_h: Any, *, steps: int | None = None) -> float:
    """⟨ρ⟩ = mean over the dither of (uᵀP_i u)/‖P_i u‖², P_i = R_i ⊘ Γ (module docstring):
    the decay rate, in units of c·k·ω_f, that the demodulation ripple alone gives the
    compensated law when the filter stays active and ∇J ∥ ∇h. Averaged over the steps from
    the warm-up (at least 5/ω_f) to ``steps`` (default: 20 periods of the slowest beat)."""
    g = np.asarray(grad_h, dtype=float)
    n = g.size
    w = params.frequencies(n)
    gam = demod_gain(w, params.omega_f, params.dt)
    start = max(params.warmup_steps, int(np.ceil(5 / (params.omega_f * params.dt))))
    if steps is None:
        gaps = np.abs(np.subtract.outer(np.r_[w, 2 * w], w))
        slow = gaps[gaps > 1e-9].min()
        steps = start + int(np.ceil(20 * 2 * np.pi / slow / params.dt))
    R = np.array([r for r, _ in unit_response(params, n, steps)[start:]])
    u = g / np.linalg.norm(g)
    Pu = (R / gam[None, :, None]) @ u
    return float(np.mean((Pu @ u) / np.einsum("ti,ti->t", Pu, Pu)))


def motion_ripple(params: ESParams, h: float, grad_h: Any) -> np.ndarray:
    """Amplitude of the motion ripple in each compensated ∂̂_i h relative to ‖∇h‖ at a
    distance h from the barrier while h decays at c·k·ω_f (continuous-time estimate of the
    module docstring): 2ck·(h/a_i)·ω_f√(ω_i² + ω_f²)/ω_i² / ‖∇h‖."""
    g = np.asarray(grad_h, dtype=float)
    w = params.frequencies(g.size)
    a = np.broadcast_to(np.asarray(params.a, dtype=float), w.shape)
    wf = params.omega_f
    return 2 * params.c * params.k * h / a * wf * np.sqrt(w**2 + wf**2) / w**2 / np.linalg.norm(g)


def _run(plant, cls, par, th0, steps, sc, kw) -> dict[str, Any]:
    try:
        if sc is None:
            ctrl = cls(par, th0, **kw)
        else:
            ctrl = ScaledController(cls(par, sc.to_scaled(th0), **kw), sc)
    except ParameterError as e:
        return {"rate": float("nan"), "ratio": float("nan"), "fitted": 0, "refused": str(e)}
    res = tune(plant, ctrl, steps, progress=False, record_exact=True)
    r, n = decay_rate(res)
    theory = par.c * par.k * par.omega_f
    return {
        "rate": r,
        "ratio": r / theory,
        "fitted": n,
        "h": res.h_exact[:, 0, 0],
        "t": res.t,
        "i_on": int(np.argmax(res.safety_active[:, 0])),
        "completed": int(res.t.size),
        "steps": int(steps),
    }


def gamma_cases(plant, steps: int) -> dict[str, tuple[ESParams, Scaling | None]]:
    """The four gain sets: ω_f = ω₁ with a close and a far ω₂, the plant's defaults, and
    gains designed for compensated Safe ES (in the designer's scaled units)."""
    common = dict(dt=0.01, a=0.05, k=0.03, omega_f=7.0, c=1.0, warmup_steps=250)
    cases: dict[str, tuple[ESParams, Scaling | None]] = {
        "ω_f = ω₁ = 7, ω = 7, 11": (ESParams(**common, omegas=(7.0, 11.0)), None),
        "ω_f = 7, ω = 7, 40": (ESParams(**common, omegas=(7.0, 40.0)), None),
        "plant defaults (ω_f = 2)": (default_params(plant), None),
    }
    d = design_from_model(
        plant,
        plant.default,
        algo="compensated",
        limits=DesignLimits(dip=0.1, ripple=0.25),
        horizon=steps,
    )
    cases["designed"] = (d.params, d.scaling)
    return cases


def _noisy(plant, cls, par, th0, steps, sc, kw, episodes: int) -> dict[str, Any]:
    """A batch of noisy episodes: steps completed (the run stops at a non-finite θ̂), the
    lowest h(θ̂) after the warm-up and the median final h(θ̂)."""
    starts = np.repeat(np.asarray(th0, dtype=float)[None], episodes, axis=0)
    try:
        inner = cls(par, starts if sc is None else sc.to_scaled(starts), **kw)
    except ParameterError as e:
        return {"refused": str(e)}
    ctrl = inner if sc is None else ScaledController(inner, sc)
    with np.errstate(invalid="ignore", over="ignore"):  # a diverging run is the measurement
        res = tune(plant, ctrl, steps, progress=False, record_exact=True)
    he = res.h_exact[:, :, 0]
    after = he[min(par.warmup_steps, he.shape[0] - 1) :]
    return {
        "episodes": int(episodes),
        "completed": int(res.t.size),
        "steps": int(steps),
        "min_h": float(np.nanmin(after)),
        "end_h": float(np.median(he[-1])),
    }


def gamma_rates(
    *,
    steps: int,
    seed: int = 0,
    k_fractions: Sequence[float] = K_FRACTIONS,
    noise_episodes: int = NOISE_EPISODES,
) -> dict[str, Any]:
    """Teaching plant ``quadratic`` (J = ‖θ − (2, 2)‖², linear barrier), default start,
    noise-free: the decay rate of h while the filter is active, in units of c·k·ω_f, for
    four gain sets: the averaged loop, the paper's and the compensated Safe ES with and
    without the fixes (:data:`VARIANTS`), compensated Safe ES at smaller k, and the
    predictions ⟨ρ⟩ (:func:`ripple_rate`) and the motion ripple (:func:`motion_ripple`); and
    :data:`NOISY_VARIANTS` with noise σ = :data:`NOISE_SIGMA` on J and h
    (``noise_episodes`` episodes, noise seed ``seed``); the smaller k are ``k_fractions``
    of it (each run ``1/f`` times longer after the warm-up)."""
    plant = make_plant("quadratic")
    th0 = plant.default
    rows: dict[str, Any] = {}
    for label, (par, sc) in gamma_cases(plant, steps).items():
        gam = demod_gain(par.frequencies(plant.n), par.omega_f, par.dt)
        theory = par.c * par.k * par.omega_f
        ex = plant.exact(th0)
        gh = (sc or Scaling.identity(plant.n)).grad_h_to_scaled(ex.grad_h)[0]
        h0 = float((sc or Scaling.identity(plant.n)).h_to_scaled(ex.h)[0])
        avg = controlled_loop(plant, par, th0, steps, [AVERAGED, AVERAGED], [False, True],
                              scaling=sc)  # fmt: skip
        row: dict[str, Any] = {
            "gamma": gam,
            "theory": theory,
            "euler": -np.log1p(-par.dt * theory) / (par.dt * theory),
            "sigma_min": min_response(par, plant.n),
            "rho": ripple_rate(par, gh),
            "motion": motion_ripple(par, h0, gh),
            "averaged": {
                name: fit_rate(avg.t, avg.h[:, b], avg.active[:, b])[0] / theory
                for b, name in enumerate(("Safe ES (paper)", "compensated"))
            },
            "runs": {},
            "small_k": {},
            "noisy": {},
        }
        for name, (cls, kw) in VARIANTS.items():
            row["runs"][name] = _run(plant, cls, par, th0, steps, sc, kw)
        for f in k_fractions:
            pk = replace(par, k=par.k * f)
            n_k = par.warmup_steps + int(np.ceil((steps - par.warmup_steps) / f))
            row["small_k"][f] = _run(plant, CompensatedSafeES, pk, th0, n_k, sc, {})["ratio"]
        for name in NOISY_VARIANTS:
            noisy = make_plant("quadratic", noise_J=NOISE_SIGMA, noise_h=NOISE_SIGMA, seed=seed,
                               out_of_bounds="clip")  # fmt: skip
            cls, kw = VARIANTS[name]
            row["noisy"][name] = _noisy(noisy, cls, par, th0, steps, sc, kw, noise_episodes)
        rows[label] = row
    return rows

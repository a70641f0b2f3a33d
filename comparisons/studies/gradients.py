r"""Gradient-estimate accuracy of Safe ES: bias O(a²), demodulation gain, lag 1/ω_f, warm-up.

Safe ES never sees ∇J or ∇h: it estimates them by demodulating the dithered measurements,
G_J = LPF[(J(θ̂ + S) − η_J)·M], with first-order filters of rate ω_f for G and η (paper eqs.
gj_dyn–etah_dyn). The paper's theory states that the estimator states converge to
μ = (∇J, J, ∇h, h) + O(a) at the current θ̂ (its Theorem 1, with ω_f and k small enough). This
study measures how close they are, on the model plants where the exact values at θ̂ are
known (``record_exact``).

What the estimate is, exactly (derived here, checked by the study)
------------------------------------------------------------------
At frozen θ̂ (k = 0), averaged over the dither, component i of G_J is

    Ḡ_i = Γ_i·(∂_iJ + a²·c_i + O(a³)),   Γ_i = Re[1 − H(e^{jω_i dt})],
    H(z) = dt·ω_f / (z − 1 + dt·ω_f),

(O(a⁴) when no sum of four frequencies ±ω_j±ω_k±ω_l±ω_m equals ω_i, e.g. pRad's odd
integers 5, 7, 11, 13; the dither is a sum of sines, so every product of three sines is a
sum of sines and passes the same gain Γ_i),

* Γ_i is the **demodulation gain**: η_J, a low-pass of rate ω_f, also follows part of the
  dither's own oscillation at ω_i and subtracts it from J before demodulation; in continuous
  time Γ_i = ω_i²/(ω_i² + ω_f²). It does not depend on a, and it is far from 1 with the
  paper's choice "ω_f of the order of ω_i" (pRad: 0.19 to 0.64). The theory's O(a) claim is
  about the limit of a small ω_f.
* c_i = (1/3)·Σ_jkl ∂_jkl J · ⟨s_i s_j s_k s_l⟩ (s = sin ωt, ⟨⟩ the time average): the
  **O(a²) bias** from the third derivatives. It is close to, but not equal to, the gradient of
  J averaged over the dither orbit (that would weigh ∂_iii J by 1/4 instead of 1/8).
* A frequency set with ω_i = ω_j + ω_k (or ω_j − ω_k) adds an O(a) bias from the
  second derivatives (shown with pRad and ω = 5, 7, 12, 13).

So the like-with-like comparisons are: Ḡ against Γ⊙∇J(θ̂) (the error is then the O(a²)
bias: fitted exponent ≈ 2), and against Γ⊙(∇J + a²c) (the residual is higher order).
Along runs (k > 0) the instantaneous estimate also carries the ripple of the demodulated
products (at ω_i ± ω_j, 2ω_i, attenuated only by ω_f/√(ω_f² + ν²)) and lags the moving
gradient by the filter's time constant 1/ω_f (measured here on an open-loop ramp).

Parts
-----
1. Along Safe ES runs on each model plant (pRad, steering with noise off and on, quadratic,
   and the LEBT if registered): cosine and magnitude errors of G_J, G_h against ∇J, ∇h at θ̂,
   raw and gain-corrected, and the errors of η_J, η_h; quantile table; where the estimate is
   poor (warm-up, small ‖∇h‖).
2. Frozen θ̂ (k = 0): error against a on pRad (three frequency sets), steering and the
   quadratic; fitted exponents.
3. ω_f: closed-loop error against ω_f at a fixed adaptation rate k·ω_f (pRad, quadratic), and
   the lag on an open-loop ramp of θ (quadratic).
4. Warm-up: error at the end of a warm-up of W dither periods, and the first adapting period.

The steering plant is used in a knob unit of 1 mrad (:mod:`cbf_tune.comparisons.studies.steering`):
in the data sheet's 5 mrad unit the paper's gains are unstable on it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.steering import (
    SCALED_UNIT_MRAD,
    KnobUnitPlant,
    detuned_start,
    manual_optimum,
)
from cbf_tune.comparisons.study import (
    Check,
    StudyResult,
    markdown_table,
    reproduce_command,
    write_report,
)
from cbf_tune.plants.steering import COLL_OFFSET, SteeringPlant

from cbf_tune import ESParams, RunResult, SafeES, default_params, make_plant, plant_names, tune
from cbf_tune.plant_api import Exact, Measurement, Plant

__all__ = [
    "FULL",
    "NAME",
    "REDUCED",
    "TITLE",
    "Size",
    "demod_gain",
    "frozen_estimate",
    "fundamental",
    "run",
    "study_size",
    "third_derivatives",
]

log = logging.getLogger(__name__)

NAME = "gradients"
TITLE = "Gradient-estimate accuracy of Safe ES: O(a²) bias, demodulation gain, lag, warm-up"

#: Bound of the study's run time at full size [s] (the whole ``reproduce all`` fits in 10 min).
TIME_BUDGET_S = 150.0
#: Exponent of the O(a²) bias and the tolerance of the check. The fit uses a ≤ a_paper, where
#: the residual after the predicted a² term is at least ten times smaller than the a² term
#: itself (measured at a_paper/2 for pRad and steering, a check of this study): a higher-order
#: term that small moves the fitted slope by about 0.2 at most. ±0.5 also covers pRad's
#: contact term ((X − r_p)⁺)², summed on a grid: C¹ only, its third derivative jumps where a
#: grid point of the envelope crosses the pipe radius inside the dither orbit.
BIAS_EXPONENT = 2.0
BIAS_TOL = 0.5


@dataclass(frozen=True)
class Size:
    """Sizes of the parts (steps include warm-up unless stated)."""

    prad_episodes: int
    prad_steps: int
    steering_episodes: int
    steering_steps: int
    quadratic_steps: int
    lebt_episodes: int
    lebt_steps: int
    a_factors: tuple[float, ...]
    prad_points: int
    window_periods: int
    prad_sets: tuple[str, ...]
    omega_f_factors: tuple[float, ...]
    omega_f_adapt_steps: dict[str, int]
    ramp_factors: tuple[float, ...]
    warmup_periods: tuple[float, ...]


FULL = Size(
    prad_episodes=10,
    prad_steps=2500,
    steering_episodes=10,
    steering_steps=600,
    quadratic_steps=8000,
    lebt_episodes=4,
    lebt_steps=2000,
    a_factors=(0.125, 0.25, 0.5, 1.0, 2.0, 4.0),
    prad_points=6,
    window_periods=10,
    prad_sets=("paper", "double", "resonant"),
    omega_f_factors=(0.1, 0.25, 0.5, 1.0, 2.0, 4.0),
    omega_f_adapt_steps={"prad": 2500, "quadratic": 3000},
    ramp_factors=(0.125, 0.25, 0.5, 1.0, 2.0, 4.0),
    warmup_periods=(0.0, 0.25, 0.5, 1.0, 2.0, 3.0),
)
REDUCED = Size(
    prad_episodes=4,
    prad_steps=800,
    steering_episodes=4,
    steering_steps=300,
    quadratic_steps=3000,
    lebt_episodes=1,
    lebt_steps=800,
    a_factors=(0.125, 0.25, 0.5, 1.0, 2.0),
    prad_points=4,
    window_periods=5,
    prad_sets=("paper", "resonant"),
    omega_f_factors=(0.25, 1.0, 4.0),
    omega_f_adapt_steps={"prad": 500, "quadratic": 1000},
    ramp_factors=(0.25, 1.0, 4.0),
    warmup_periods=(0.0, 1.0, 3.0),
)


def study_size(reduced: bool) -> Size:
    """The size of the study (:data:`REDUCED` or :data:`FULL`)."""
    return REDUCED if reduced else FULL


#: pRad frequency sets [rad/s]: the paper's, doubled (Γ closer to 1, less ripple), and one with
#: a second-order resonance 12 = 5 + 7 (an O(a) bias).
PRAD_SETS = {
    "paper": (5.0, 7.0, 11.0, 13.0),
    "double": (10.0, 14.0, 22.0, 26.0),
    "resonant": (5.0, 7.0, 12.0, 13.0),
}
SET_LABEL = {
    "paper": "ω = 5, 7, 11, 13 (paper)",
    "double": "ω = 10, 14, 22, 26",
    "resonant": "ω = 5, 7, 12, 13 (12 = 5 + 7)",
}


# ------------------------------------------------------------------- theory
def demod_gain(omegas: Any, omega_f: float, dt: float) -> np.ndarray:
    """Demodulation gain Γ_i = Re[1 − H(e^{jω_i dt})] of the discrete estimator.

    η_{n+1} = η_n + dt·ω_f·(J_n − η_n) is the filter H(z) = dt·ω_f/(z − 1 + dt·ω_f); for
    J_n = g·a·sin(ω_i t_n) the demodulated mean of (J_n − η_n)·(2/a)·sin(ω_i t_n) is
    g·Re[1 − H(e^{jω_i dt})], and G's own filter passes the mean with gain 1.

    Parameters
    ----------
    omegas : array_like
        Dither frequencies [rad/s].
    omega_f : float
        Filter rate [rad/s].
    dt : float
        Step [s].
    """
    z = np.exp(1j * np.asarray(omegas, dtype=float) * dt)
    H = dt * omega_f / (z - 1.0 + dt * omega_f)
    return np.real(1.0 - H)


def fundamental(omegas: Any) -> float:
    """The largest ω₀ [rad/s] with every ωᵢ an integer multiple (rational frequencies).

    Every product of the dither signals is periodic with 2π/ω₀, so a window of whole
    periods of ω₀ averages every ripple term.
    """
    fr = [Fraction(float(w)).limit_denominator(1000) for w in omegas]
    # gcd of fractions p_i/q_i = gcd(p_i·L/q_i)/L with L = lcm(q_i)
    L = 1
    for f in fr:
        L = L * f.denominator // math.gcd(L, f.denominator)
    g = 0
    for f in fr:
        g = math.gcd(g, f.numerator * (L // f.denominator))
    return g / L


def third_derivatives(plant: Plant, theta: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """Third derivatives T[b, q, i, j, k] = ∂_i∂_j∂_k of q = (J, h) at each θ (B, n).

    Mixed central differences of the exact gradient over (j, k): the error is O(eps²·∂⁵) plus
    rounding ~1e-16·|∇|/eps² ≈ 1e-10·|∇| for eps = 1e-3 knob units, far below the a² terms
    compared with it.
    """
    B, n = theta.shape
    T = np.zeros((B, 2, n, n, n))
    E = np.eye(n) * eps
    for j in range(n):
        for k in range(j, n):
            ex = [
                plant.exact(theta + sj * E[j] + sk * E[k])
                for sj, sk in ((1, 1), (1, -1), (-1, 1), (-1, -1))
            ]
            for q in range(2):
                g = [e.grad_J if q == 0 else e.grad_h[:, 0, :] for e in ex]
                d = (g[0] - g[1] - g[2] + g[3]) / (4 * eps * eps)
                T[:, q, :, j, k] = d
                T[:, q, :, k, j] = d
    return T


# ------------------------------------------------------------- plant wrappers
class _Shifted(Plant):
    """``base`` seen through a moving setting: measure(θ, t) = base.measure(θ + offset(t), t).

    An open-loop ramp of θ̂ (no feedback), to measure the estimator's lag.
    """

    def __init__(self, base: Plant, offset: Callable[[float], np.ndarray]) -> None:
        super().__init__(out_of_bounds=base.out_of_bounds)
        self.base = base
        self.offset = offset
        self.name = base.name
        self.knobs = base.knobs
        self.cost = base.cost
        self.safety = base.safety

    def measure(self, theta: Any, *, t: float = 0.0) -> Measurement:
        return self.base.measure(np.asarray(theta) + self.offset(t), t=t)

    def exact(self, theta: Any, *, t: float = 0.0) -> Exact:
        return self.base.exact(np.asarray(theta) + self.offset(t), t=t)


def _steering(noise: bool, seed: int) -> KnobUnitPlant:
    return KnobUnitPlant(
        SteeringPlant(noise=noise, seed=seed, out_of_bounds="clip"), SCALED_UNIT_MRAD
    )


# --------------------------------------------------------------- estimators
@dataclass
class Frozen:
    """Estimates at frozen θ̂ (k = 0): Hann-window averages and the per-step G_J."""

    G_J: np.ndarray  # (B, n) window average
    G_h: np.ndarray  # (B, n)
    eta_J: np.ndarray  # (B,)
    eta_h: np.ndarray  # (B,)
    E4: np.ndarray  # (n, n, n, n) window average of s_i s_j s_k s_l
    G_J_steps: np.ndarray  # (N, B, n) per step (for the warm-up analysis)
    G_h_steps: np.ndarray  # (N, B, n)
    n_transient: int
    n_window: int


def frozen_estimate(plant: Plant, theta: np.ndarray, params: ESParams, n_periods: int) -> Frozen:
    """Run the estimator at frozen θ̂ (k = 0) and average it over whole dither periods.

    The first 30/ω_f s (the start-up transient decays as e^{−ω_f t}, to e^{−30} ≈ 1e-13) are
    skipped; then a Hann-weighted mean over ``n_periods`` periods of the fundamental
    (:func:`fundamental`) removes the ripple: its leakage falls as the cube of the window
    length in periods.

    Parameters
    ----------
    plant : Plant
    theta : ndarray, shape (B, n)
        The frozen settings.
    params : ESParams
        Estimator parameters (k and the warm-up are ignored: k = 0).
    n_periods : int
        Window length in periods of the fundamental.
    """
    par = params.replace(k=0.0, warmup_steps=0)
    es = SafeES(par, theta)
    B, n = theta.shape
    n_tr = math.ceil(30.0 / (par.omega_f * par.dt))
    n_win = math.ceil(n_periods * 2 * math.pi / fundamental(par.omegas) / par.dt)
    w = np.hanning(n_win)
    w /= w.sum()
    N = n_tr + n_win
    GJ = np.zeros((N, B, n))
    Gh = np.zeros((N, B, n))
    eJ = np.zeros((N, B))
    eh = np.zeros((N, B))
    for i in range(N):
        th = es.ask()
        st = es.get_state()
        GJ[i], Gh[i], eJ[i], eh[i] = st.G_J, st.G_h[:, 0, :], st.eta_J, st.eta_h[:, 0]
        m = plant.measure(th, t=es.t)
        es.tell(m.J, m.h)
    sl = slice(n_tr, N)
    tw = np.arange(n_tr, N) * par.dt
    S = np.sin(np.outer(tw, par.frequencies(n)))
    E4 = np.einsum("t,ti,tj,tk,tl->ijkl", w, S, S, S, S)
    return Frozen(
        G_J=np.einsum("t,tbi->bi", w, GJ[sl]),
        G_h=np.einsum("t,tbi->bi", w, Gh[sl]),
        eta_J=w @ eJ[sl],
        eta_h=w @ eh[sl],
        E4=E4,
        G_J_steps=GJ,
        G_h_steps=Gh,
        n_transient=n_tr,
        n_window=n_win,
    )


def _rel(G: np.ndarray, g: np.ndarray) -> np.ndarray:
    """‖G − g‖/‖g‖ along the last axis (NaN where g = 0)."""
    ng = np.linalg.norm(g, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.linalg.norm(G - g, axis=-1) / np.where(ng > 0, ng, np.nan)


def _cos_err(G: np.ndarray, g: np.ndarray) -> np.ndarray:
    """1 − cos(G, g) along the last axis (0: same direction, 1: orthogonal, 2: opposite)."""
    nG = np.linalg.norm(G, axis=-1)
    ng = np.linalg.norm(g, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.sum(G * g, axis=-1) / np.where((nG > 0) & (ng > 0), nG * ng, np.nan)
    return 1.0 - c


def _mag_err(G: np.ndarray, g: np.ndarray) -> np.ndarray:
    """|‖G‖ − ‖g‖|/‖g‖ along the last axis."""
    ng = np.linalg.norm(g, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.abs(np.linalg.norm(G, axis=-1) - ng) / np.where(ng > 0, ng, np.nan)


def _slope(a: np.ndarray, e: np.ndarray) -> float:
    """Least-squares slope of log e against log a."""
    ok = np.isfinite(e) & (e > 0)
    if ok.sum() < 2:
        return math.nan
    return float(np.polyfit(np.log(a[ok]), np.log(e[ok]), 1)[0])


# --------------------------------------------------------------- part 1: runs
@dataclass
class RunErrors:
    """Errors of one run after the warm-up, arrays (N_adapt, B)."""

    label: str
    res: RunResult
    warmup: int
    gain: np.ndarray
    cosJ: np.ndarray
    magJ: np.ndarray
    cosh: np.ndarray
    magh: np.ndarray
    cosJ_c: np.ndarray
    magJ_c: np.ndarray
    cosh_c: np.ndarray
    magh_c: np.ndarray
    etaJ: np.ndarray
    etah: np.ndarray
    normJ: np.ndarray
    normh: np.ndarray
    units: tuple[str, str]


def run_errors(label: str, res: RunResult, params: ESParams, units: tuple[str, str]) -> RunErrors:
    """Cosine and magnitude errors of G_J, G_h against ∇J, ∇h (raw and Γ-corrected)."""
    w = params.warmup_steps
    n = res.G_J.shape[2]
    gam = demod_gain(params.frequencies(n), params.omega_f, params.dt)
    GJ, gJ = res.G_J[w:], res.grad_J[w:]
    Gh, gh = res.G_h[w:, :, 0, :], res.grad_h[w:, :, 0, :]
    return RunErrors(
        label=label,
        res=res,
        warmup=w,
        gain=gam,
        cosJ=_cos_err(GJ, gJ),
        magJ=_mag_err(GJ, gJ),
        cosh=_cos_err(Gh, gh),
        magh=_mag_err(Gh, gh),
        cosJ_c=_cos_err(GJ, gam * gJ),
        magJ_c=_mag_err(GJ, gam * gJ),
        cosh_c=_cos_err(Gh, gam * gh),
        magh_c=_mag_err(Gh, gam * gh),
        etaJ=np.abs(res.eta_J[w:] - res.J_exact[w:]),
        etah=np.abs(res.eta_h[w:, :, 0] - res.h_exact[w:, :, 0]),
        normJ=np.linalg.norm(gJ, axis=-1),
        normh=np.linalg.norm(gh, axis=-1),
        units=units,
    )


def _tune(plant: Plant, params: ESParams, theta0: np.ndarray, steps: int) -> RunResult:
    """A recorded Safe ES run; a run that stops early (a setting out of bounds) raises."""
    return tune(
        plant, SafeES(params, theta0), steps, record_exact=True, progress=False, on_error="raise"
    )


def along_runs(size: Size, seed: int) -> tuple[dict[str, RunErrors], dict[str, str]]:
    """Safe ES runs with the paper's (plant's) parameters on each model plant."""
    out: dict[str, RunErrors] = {}
    notes: dict[str, str] = {}
    rng = np.random.default_rng(seed)
    prad = make_plant("prad", out_of_bounds="clip")
    par = default_params(prad)
    th = prad.random_starts(size.prad_episodes, rng=rng)
    t0 = time.perf_counter()
    out["prad"] = run_errors("pRad", _tune(prad, par, th, size.prad_steps), par, ("m²", "1"))
    notes["prad"] = (
        f"{size.prad_episodes} random starts (±20 %, b ≥ 0.2), {size.prad_steps} steps, "
        f"{time.perf_counter() - t0:.1f} s"
    )
    for noise in (False, True):
        key = f"steering_noise_{'on' if noise else 'off'}"
        st = _steering(noise, seed)
        par = default_params(st.base)
        th = np.repeat(st.from_base(detuned_start("unsafe"))[None], size.steering_episodes, 0)
        t0 = time.perf_counter()
        res = _tune(st, par, th, size.steering_steps)
        out[key] = run_errors(f"steering, noise {'on' if noise else 'off'}", res, par, ("mA", "1"))
        notes[key] = (
            f"1 mrad/unit, unsafe detuned start, {size.steering_episodes} episodes, "
            f"{size.steering_steps} steps, {time.perf_counter() - t0:.1f} s"
        )
    q = make_plant("quadratic")
    par = default_params(q)
    t0 = time.perf_counter()
    out["quadratic"] = run_errors(
        "quadratic", _tune(q, par, q.default, size.quadratic_steps), par, ("1", "1")
    )
    notes["quadratic"] = (
        f"default start, {size.quadratic_steps} steps, {time.perf_counter() - t0:.1f} s"
    )
    if "lebt" in plant_names():
        lebt = make_plant("lebt", out_of_bounds="clip")
        par = default_params(lebt)
        B = size.lebt_episodes
        th = (
            lebt.default
            if B == 1
            else np.vstack([lebt.default[None], lebt.random_starts(B - 1, rng=rng, spread=0.05)])
        )
        t0 = time.perf_counter()
        out["lebt"] = run_errors("LEBT", _tune(lebt, par, th, size.lebt_steps), par, ("1", "1"))
        notes["lebt"] = (
            f"default start{' and ' + str(B - 1) + ' random ±5 % starts' if B > 1 else ''}, "
            f"{size.lebt_steps} steps, {time.perf_counter() - t0:.1f} s"
        )
    else:
        notes["lebt"] = "not registered in this installation (cbf_tune.plant_names()): skipped"
    return out, notes


def _quant(x: np.ndarray) -> tuple[float, float, float]:
    v = x[np.isfinite(x)]
    if v.size == 0:
        return (math.nan, math.nan, math.nan)
    return float(np.median(v)), float(np.quantile(v, 0.9)), float(v.max())


# ---------------------------------------------------------------- part 2: a
@dataclass
class Sweep:
    """Errors of the window-averaged estimate at frozen θ̂ against a (median over points)."""

    label: str
    a: np.ndarray
    J: np.ndarray  # vs Γ∇J
    h: np.ndarray
    J2: np.ndarray | None  # vs Γ(∇J + a²c)
    h2: np.ndarray | None
    J_raw: np.ndarray  # vs ∇J (no gain correction)
    a_paper: float
    gain: np.ndarray
    frozen_paper: Frozen | None = None
    grad_paper: np.ndarray | None = None

    def exponent(self, which: str = "J") -> float:
        sel = self.a <= self.a_paper * (1 + 1e-9)
        return _slope(self.a[sel], getattr(self, which)[sel])


def a_sweep(
    label: str,
    plant: Plant,
    theta: np.ndarray,
    params: ESParams,
    factors: tuple[float, ...],
    n_periods: int,
    *,
    second_order: bool = True,
) -> Sweep:
    """Frozen-θ̂ estimates for a = factor·a_paper; errors against the theory's terms."""
    a0 = float(params.a)
    ex = plant.exact(theta)
    gJ, gh = ex.grad_J, ex.grad_h[:, 0, :]
    n = theta.shape[1]
    gam = demod_gain(params.frequencies(n), params.omega_f, params.dt)
    T = third_derivatives(plant, theta) if second_order else None
    rows: dict[str, list[float]] = {k: [] for k in ("J", "h", "J2", "h2", "J_raw")}
    a_list = []
    frozen_paper = None
    for f in factors:
        a = a0 * f
        fr = frozen_estimate(plant, theta, params.replace(a=a), n_periods)
        if f == 1.0:
            frozen_paper = fr
        a_list.append(a)
        rows["J"].append(float(np.nanmedian(_rel(fr.G_J, gam * gJ))))
        rows["h"].append(float(np.nanmedian(_rel(fr.G_h, gam * gh))))
        rows["J_raw"].append(float(np.nanmedian(_rel(fr.G_J, gJ))))
        if T is not None:
            cJ = np.einsum("bjkl,ijkl->bi", T[:, 0], fr.E4) / 3.0
            ch = np.einsum("bjkl,ijkl->bi", T[:, 1], fr.E4) / 3.0
            rows["J2"].append(float(np.nanmedian(_rel(fr.G_J, gam * (gJ + a * a * cJ)))))
            rows["h2"].append(float(np.nanmedian(_rel(fr.G_h, gam * (gh + a * a * ch)))))
    return Sweep(
        label=label,
        a=np.array(a_list),
        J=np.array(rows["J"]),
        h=np.array(rows["h"]),
        J2=np.array(rows["J2"]) if T is not None else None,
        h2=np.array(rows["h2"]) if T is not None else None,
        J_raw=np.array(rows["J_raw"]),
        a_paper=a0,
        gain=gam,
        frozen_paper=frozen_paper,
        grad_paper=gJ,
    )


# ------------------------------------------------------------- part 3: ω_f
def omega_f_sweep(
    plant: Plant, params: ESParams, theta0: np.ndarray, factors: tuple[float, ...], steps: int
) -> dict[str, np.ndarray]:
    """Closed-loop errors against ω_f at the paper's adaptation rate k·ω_f.

    The warm-up is max(paper's, 10/ω_f s) so the start-up transient (e^{−ω_f t}) is gone for
    every ω_f; ``steps`` adapting steps follow. A plant made with ``out_of_bounds="clip"``
    keeps running when a slow filter (large k) overshoots to the knob bounds; ``clipped``
    counts those settings (steps × episodes).
    """
    kw = params.k * params.omega_f
    keys = ("omega_f", "rel", "rel_c", "cos", "cos_c", "gain_min", "lag_pred", "clipped")
    out: dict[str, list[float]] = {k: [] for k in keys}
    n = theta0.shape[-1]
    for f in factors:
        wf = params.omega_f * f
        warm = max(params.warmup_steps, math.ceil(10.0 / (wf * params.dt)))
        par = params.replace(omega_f=wf, k=kw / wf, warmup_steps=warm)
        res = _tune(plant, par, theta0, warm + steps)
        gam = demod_gain(par.frequencies(n), wf, par.dt)
        G, g = res.G_J[warm:], res.grad_J[warm:]
        out["omega_f"].append(wf)
        out["rel"].append(float(np.nanmedian(_rel(G, g))))
        out["rel_c"].append(float(np.nanmedian(_rel(G, gam * g))))
        out["cos"].append(float(np.nanmedian(_cos_err(G, g))))
        out["cos_c"].append(float(np.nanmedian(_cos_err(G, gam * g))))
        out["gain_min"].append(float(gam.min()))
        # error a lag of 1/ω_f alone would cause: (1/ω_f)·‖d∇J/dt‖/‖∇J‖ along the run
        dg = np.diff(res.grad_J[warm:], axis=0) / par.dt
        out["lag_pred"].append(float(np.nanmedian(_rel(g[:-1] + dg / wf, g[:-1]))))
        outside = (res.theta < plant.lower) | (res.theta > plant.upper)
        out["clipped"].append(float(outside.any(axis=-1).sum()))
    return {k: np.array(v) for k, v in out.items()}


def ramp_lag(
    plant: Plant, params: ESParams, theta0: np.ndarray, rate: np.ndarray, factors: tuple[float, ...]
) -> dict[str, np.ndarray]:
    """Lag of G_J behind Γ⊙∇J on an open-loop ramp of θ (k = 0), against ω_f.

    The estimator starts at θ₀ − rate·t_mid and runs 16/ω_f s before a 20 s window (its
    start-up transient has decayed to e^{−16}); the setting ramps at ``rate`` from 8/ω_f s
    before the window (the ramp's own transient decays to e^{−8}) and passes θ₀ at the
    window's middle t_mid. The lag τ is the least-squares fit, Hann-weighted, of
    G_J − Γ⊙∇J = −τ·Γ⊙d∇J/dt (no intercept: exact for the quadratic, whose gradient is linear
    and has no a² bias).
    """
    out: dict[str, list[float]] = {"omega_f": [], "tau": []}
    window = 20.0
    n = theta0.shape[-1]
    for f in factors:
        wf = params.omega_f * f
        par = params.replace(omega_f=wf, k=0.0, warmup_steps=0)
        t_w0 = 16.0 / wf
        t_ramp = t_w0 - 8.0 / wf
        t_mid = t_w0 + 0.5 * window
        n_w0 = math.ceil(t_w0 / par.dt)
        N = n_w0 + math.ceil(window / par.dt)

        def offset(t: float, t_ramp: float = t_ramp, t_mid: float = t_mid) -> np.ndarray:
            return rate * (max(t, t_ramp) - t_mid)

        res = _tune(_Shifted(plant, offset), par, theta0, N)
        gam = demod_gain(par.frequencies(n), wf, par.dt)
        sl = slice(n_w0, N)
        G = res.G_J[sl, 0]
        g = gam * res.grad_J[sl, 0]
        eps = 1e-3
        th = theta0[None, :] + np.array([offset(t) for t in res.t[sl]])
        # d∇J/dt = (∇J(θ + ε·r) − ∇J(θ − ε·r)) / (2ε), exact for a linear gradient
        dg = (
            gam
            * (plant.exact(th + eps * rate).grad_J - plant.exact(th - eps * rate).grad_J)
            / (2 * eps)
        )
        w = np.hanning(G.shape[0])[:, None]
        y = (G - g) * np.sqrt(w)
        x = -dg * np.sqrt(w)
        out["omega_f"].append(wf)
        out["tau"].append(float(np.sum(x * y) / np.sum(x * x)))
    return {k: np.array(v) for k, v in out.items()}


# ----------------------------------------------------------- part 4: warm-up
def warmup_effect(
    plant: Plant, params: ESParams, theta0: np.ndarray, periods: tuple[float, ...]
) -> dict[str, np.ndarray]:
    """The first adapting dither period after a warm-up of W slowest periods (W in ``periods``).

    Measured over the first slowest period after the warm-up: median 1 − cos(G_J, ∇J), the
    largest single step of θ̂ (a poor G_h with h < 0 is amplified by min{‖G_h‖⁻², M⁺}), and the
    lowest h(θ̂) over two periods relative to the start.
    """
    T = round(2 * math.pi / min(params.omegas) / params.dt)
    h0 = np.asarray(plant.exact(theta0).h)[:, 0]
    out: dict[str, list[float]] = {k: [] for k in ("W", "cos", "step", "dh", "h0_min")}
    for W in periods:
        w = round(W * T)
        res = _tune(plant, params.replace(warmup_steps=w), theta0, w + 2 * T)
        s = slice(w, w + T)
        out["W"].append(W)
        out["cos"].append(float(np.nanmedian(_cos_err(res.G_J[s], res.grad_J[s]))))
        steps = np.linalg.norm(np.diff(res.theta_hat[w : w + T + 1], axis=0), axis=-1)
        out["step"].append(float(steps.max()))
        out["dh"].append(float((res.h_exact[w:, :, 0].min(axis=0) - h0).min()))
        out["h0_min"].append(float(h0.min()))
    return {k: np.array(v) for k, v in out.items()}


def small_gradient(noise: bool, seed: int, n_periods: int) -> dict[str, np.ndarray]:
    """G_h near a point where ∇h = 0 (steering, frozen θ̂, k = 0).

    h depends on the centroid y only, through the collimator loss F_c(y), which is smallest
    (h largest) with the beam centred in the collimator, y = d = 2.88 mm: there ∇h = 0. The
    settings put the centroid at y = d − δ, y' = 0, for δ from 0.01 mm to 2.2 mm (near the
    barrier, y* = 0.64 mm), so ‖∇h‖ spans two decades. Measured: the instantaneous error of
    G_h (median and 90 % over the window) and the error of its window average, against Γ⊙∇h.
    """
    st = _steering(noise, seed)
    par = default_params(st.base)
    deltas = np.logspace(-2.0, math.log10(2.2), 10)
    th = np.array([st.from_base(st.base.min_norm_setting(COLL_OFFSET - d, 0.0)) for d in deltas])
    fr = frozen_estimate(st, th, par, n_periods)
    gam = demod_gain(par.frequencies(3), par.omega_f, par.dt)
    gh = gam * st.exact(th).grad_h[:, 0, :]
    inst = _rel(fr.G_h_steps[fr.n_transient :], gh[None])
    return {
        "delta": deltas,
        "norm": np.linalg.norm(gh / gam, axis=1),
        "inst_med": np.nanmedian(inst, axis=0),
        "inst_q90": np.nanquantile(inst, 0.9, axis=0),
        "avg": _rel(fr.G_h, gh),
        "cos_med": np.nanmedian(_cos_err(fr.G_h_steps[fr.n_transient :], gh[None]), axis=0),
    }


# ------------------------------------------------------------------ figures
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _log_ticks(ax, axis: str, values: Any, fmt: Callable[[float], str] | None = None) -> None:
    """Major ticks at ``values`` with plain labels, no minor labels (log axes)."""
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    f = fmt or (lambda v: f"{v:g}")
    a = ax.xaxis if axis == "x" else ax.yaxis
    vals = sorted(set(float(v) for v in values))
    a.set_major_locator(FixedLocator(vals))
    a.set_major_formatter(lambda v, _pos: f(v))
    a.set_minor_locator(NullLocator())
    a.set_minor_formatter(NullFormatter())


def _blocks(x: np.ndarray, y: np.ndarray, n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    """Block medians of y (steps, episodes) over about ``n`` blocks of steps (NaN ignored)."""
    N = y.shape[0]
    size = max(1, N // n)
    m = N // size
    yb = y[: m * size].reshape(m, size * y.shape[1]) if y.ndim == 2 else y[: m * size]
    xb = x[: m * size].reshape(m, size).mean(axis=1)
    with np.errstate(all="ignore"):
        return xb, np.nanmedian(yb.reshape(m, -1), axis=1)


def _fig_along(errs: dict[str, RunErrors]):
    """Distributions over adapting steps and episodes: direction error and magnitude ratio.

    Boxes: quartiles and median; whiskers: 5 % and 95 %.
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    labels = [e.label.replace(", ", ",\n") for e in errs.values()]
    pos = np.arange(len(labels))
    kw = {"whis": (5, 95), "showfliers": False, "widths": 0.32, "patch_artist": True}
    for ax, kind in ((axes[0], "cos"), (axes[1], "ratio")):
        for q, col, off in (("J", "C0", -0.18), ("h", "C1", 0.18)):
            data = []
            for e in errs.values():
                if kind == "cos":
                    v = e.cosJ if q == "J" else e.cosh
                else:
                    G = e.res.G_J[e.warmup :] if q == "J" else e.res.G_h[e.warmup :, :, 0, :]
                    with np.errstate(all="ignore"):
                        v = np.linalg.norm(G, axis=-1) / (e.normJ if q == "J" else e.normh)
                v = v[np.isfinite(v) & (v > 0)]
                data.append(v)
            bp = ax.boxplot(data, positions=pos + off, **kw)
            for patch in bp["boxes"]:
                patch.set_facecolor(col)
                patch.set_alpha(0.45)
            for med in bp["medians"]:
                med.set_color("k")
            ax.plot([], [], "s", color=col, alpha=0.6, label=f"G_{q}")
        if kind == "ratio":
            for i, e in enumerate(errs.values()):
                ax.plot([i - 0.4, i + 0.4], [e.gain.min()] * 2, color="k", lw=1.0, ls=":")
                ax.plot([i - 0.4, i + 0.4], [e.gain.max()] * 2, color="k", lw=1.0, ls=":")
            ax.plot([], [], color="k", lw=1.0, ls=":", label="min and max of Γ")
            ax.set_ylabel("‖G‖ / ‖∇‖ at θ̂")
            ax.set_title("magnitude of the estimate", fontsize=10)
            ax.set_yscale("log")
            ax.set_ylim(0.1, 5)
            _log_ticks(ax, "y", (0.1, 0.2, 0.3, 0.5, 1, 2, 3, 5))
        else:
            ax.set_ylabel("1 − cos(G, ∇) at θ̂  (1: orthogonal)")
            ax.set_title("direction error of the estimate", fontsize=10)
        ax.axhline(1.0, color="0.4", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xticks(pos)
        ax.set_xticklabels(labels, fontsize=8)
        ax.grid(alpha=0.3, which="both", axis="y")
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle(
        "Estimates along Safe ES runs with each plant's paper parameters, after the warm-up "
        "(boxes: quartiles; whiskers: 5 % to 95 %)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def _fig_bias(sweeps: dict[str, Sweep], sg: dict[str, dict[str, np.ndarray]]):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.8), gridspec_kw={"width_ratios": [1, 1, 0.9]})
    factors = sorted({float(f) for s in sweeps.values() for f in s.a / s.a_paper})
    handles = {}
    for ax, which, title in ((axes[0], "J", "G_J"), (axes[1], "h", "G_h")):
        for i, (key, s) in enumerate(sweeps.items()):
            x = s.a / s.a_paper
            y = getattr(s, which)
            if key == "quadratic":
                lab = f"{s.label} vs Γ⊙∇: no third derivatives (averaging floor)"
            else:
                lab = f"{s.label} vs Γ⊙∇ (slope J {s.exponent('J'):.2f}, h {s.exponent('h'):.2f})"
            (ln,) = ax.plot(x, y, "o-", color=f"C{i}", ms=4, label=lab)
            handles.setdefault(lab, ln)
            y2 = getattr(s, which + "2")
            if y2 is not None and key != "quadratic":
                lab2 = f"{s.label} vs Γ⊙(∇ + a²c)"
                (ln2,) = ax.plot(x, y2, "x:", color=f"C{i}", ms=5, lw=0.9, label=lab2)
                handles.setdefault(lab2, ln2)
        xs = np.array([min(factors), 1.0])
        (lref,) = ax.plot(xs, 3e-6 * (xs / xs[0]) ** 2, color="k", lw=1.0, ls="--", label="slope 2")
        handles.setdefault("slope 2", lref)
        ax.set_xscale("log")
        ax.set_yscale("log")
        _log_ticks(ax, "x", factors, lambda v: f"{Fraction(v).limit_denominator(16)}")
        ax.set_xlabel("dither amplitude a / a_paper")
        ax.set_ylabel(f"‖Ḡ_{which} − reference‖ / ‖Γ⊙∇{which}‖ (median over θ̂)")
        ax.set_title(f"{title} at frozen θ̂ (k = 0), window-averaged", fontsize=10)
        ax.axvline(1.0, color="0.5", lw=0.8, ls=":")
        ax.grid(alpha=0.3, which="both")
    _small_panel(axes[2], sg)
    fig.legend(
        list(handles.values()),
        list(handles.keys()),
        loc="lower left",
        bbox_to_anchor=(0.02, 0.0),
        ncol=2,
        fontsize=7.5,
        frameon=False,
    )
    fig.suptitle(
        "Left: bias of the window-averaged estimate at frozen θ̂ against the dither amplitude "
        "(exponents fitted on a ≤ a_paper). Right: the estimate of ∇h near ∇h = 0",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.17, 1, 1))
    return fig


def _fig_omega_f(wf: dict[str, dict[str, np.ndarray]], paper_wf: dict[str, float], lag):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.0))
    ax = axes[0]
    names = {"prad": "pRad", "quadratic": "quadratic"}
    for i, (key, d) in enumerate(wf.items()):
        c = f"C{i}"
        ax.plot(d["omega_f"], d["rel"], "o-", color=c, ms=4, label=f"{names[key]}: ‖G_J − ∇J‖/‖∇J‖")
        ax.plot(
            d["omega_f"],
            d["rel_c"],
            "s--",
            color=c,
            ms=4,
            label=f"{names[key]}: ‖G_J − Γ⊙∇J‖/‖Γ⊙∇J‖",
        )
        ax.plot(
            d["omega_f"],
            1 - d["gain_min"],
            ":",
            color=c,
            lw=1.2,
            label=f"{names[key]}: 1 − min Γ (gain error)",
        )
        ax.plot(
            d["omega_f"],
            d["lag_pred"],
            "^-.",
            color=c,
            ms=4,
            lw=0.9,
            label=f"{names[key]}: (1/ω_f)·‖d∇J/dt‖/‖∇J‖ (lag)",
        )
        ax.axvline(paper_wf[key], color=c, lw=0.8, ls="-.", alpha=0.6)
    ax.set_xscale("log")
    ax.set_yscale("log")
    allw = np.concatenate([d["omega_f"] for d in wf.values()])
    _log_ticks(ax, "x", allw)
    ax.set_xlabel("ω_f [rad/s] (k·ω_f fixed at the paper's; vertical: the paper's ω_f)")
    ax.set_ylabel("median over adapting steps and episodes")
    ax.set_title("closed loop: error of G_J against ω_f", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, fontsize=7)
    ax = axes[1]
    inv = 1 / lag["omega_f"]
    ax.plot(inv, lag["tau"], "o", color="C1", label="fitted lag τ (quadratic)")
    xs = np.array([inv.min(), inv.max()])
    ax.plot(xs, xs, "k--", lw=1.0, label="τ = 1/ω_f")
    ax.set_xscale("log")
    ax.set_yscale("log")
    _log_ticks(ax, "x", inv)
    _log_ticks(ax, "y", inv)
    ax.set_xlabel("1/ω_f [s]")
    ax.set_ylabel("lag τ of G_J behind Γ⊙∇J [s]")
    ax.set_title("open-loop ramp θ = θ₀ + r·t (k = 0): the estimate lags by ≈ 1/ω_f", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return fig


def _fig_warmup(curves: dict[str, dict[str, Any]], eff: dict[str, dict[str, np.ndarray]]):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    ax = axes[0]
    for i, (key, c) in enumerate(curves.items()):
        ax.plot(c["x"], c["err"], color=f"C{i}", lw=0.9, label=f"{key}: measured")
        ax.plot(
            c["x"],
            np.exp(-c["rate"] * c["x"]),
            color=f"C{i}",
            lw=1.2,
            ls="--",
            label=f"{key}: start-up transient e^(−ω_f t)",
        )
        ax.axvline(c["warmup"], color=f"C{i}", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_ylim(1e-3, 5)
    ax.set_xlabel("time since start [periods of the slowest dither]")
    ax.set_ylabel("‖G_J − Γ⊙∇J‖/‖Γ⊙∇J‖ (median over θ̂)")
    ax.set_title("k = 0 from G = 0 (dotted: the plant's warm-up)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="lower left", fontsize=6.5)
    for ax, key, lab in (
        (axes[1], "cos", "median 1 − cos(G_J, ∇J)"),
        (axes[2], "step", "largest θ̂ step ‖Δθ̂‖ [knob units]"),
    ):
        for i, (name, d) in enumerate(eff.items()):
            ax.plot(d["W"], d[key], "o-", color=f"C{i}", ms=4, label=name)
        ax.set_yscale("log")
        ax.set_xlabel("warm-up length W [periods of the slowest dither]")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="best", fontsize=8)
    axes[1].set_title("first adapting period: direction error", fontsize=10)
    axes[2].set_title("first adapting period: largest single step", fontsize=10)
    fig.tight_layout()
    return fig


def _small_panel(ax, sg: dict[str, dict[str, np.ndarray]]) -> None:
    for i, (key, d) in enumerate(sg.items()):
        c = f"C{i + 5}"
        ax.plot(
            d["norm"], d["inst_med"], "o-", color=c, ms=4, label=f"{key}: instantaneous, median"
        )
        ax.plot(d["norm"], d["inst_q90"], "s:", color=c, ms=3, label=f"{key}: instantaneous, 90 %")
        ax.plot(d["norm"], d["avg"], "x--", color=c, ms=5, label=f"{key}: window average")
    ax.axhline(1.0, color="0.5", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("‖∇h(θ̂)‖ [per knob unit of 1 mrad]")
    ax.set_ylabel("‖G_h − Γ⊙∇h‖/‖Γ⊙∇h‖")
    ax.set_title(
        "steering, frozen θ̂ near the beam centred\nin the collimator (∇h = 0 there)", fontsize=10
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 0.12), fontsize=7)


# --------------------------------------------------------------------- study
def _paper_value(s: Sweep, which: str, factor: float = 1.0) -> float:
    """A sweep's error at a = factor·a_paper (NaN if that amplitude was not run)."""
    sel = np.isclose(s.a, factor * s.a_paper)
    arr = getattr(s, which)
    return float(arr[sel][0]) if arr is not None and sel.any() else math.nan


def run(out: Path, *, reduced: bool = False, seed: int = 0) -> StudyResult:
    """Run the four parts; write figures and the report.

    Parameters
    ----------
    out : Path
        Study folder (created).
    reduced : bool
        Fewer steps, episodes and sweep points (:data:`REDUCED`).
    seed : int
        Seed of the random starts and the noise.
    """
    from cbf_tune.runs import figures

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    size = study_size(reduced)
    timings: dict[str, float] = {}

    # ------------------------------------------------------ 1. along runs
    t0 = time.perf_counter()
    errs, notes = along_runs(size, seed)
    timings["1. along runs"] = time.perf_counter() - t0
    log.info("along runs: %.1f s", timings["1. along runs"])

    # ---------------------------------------------------- 2. frozen θ̂, a
    t0 = time.perf_counter()
    prad = make_plant("prad")
    rng = np.random.default_rng(seed + 1)
    th_p = np.vstack(
        [prad.default[None], prad.random_starts(size.prad_points - 1, rng=rng, spread=0.1)]
    )
    par_p = default_params(prad)
    sweeps: dict[str, Sweep] = {}
    for key in size.prad_sets:
        sweeps[f"prad_{key}"] = a_sweep(
            f"pRad {SET_LABEL[key]}",
            prad,
            th_p,
            par_p.replace(omegas=PRAD_SETS[key]),
            size.a_factors,
            size.window_periods,
            second_order=key != "resonant",
        )
    st = _steering(False, seed)
    par_s = default_params(st.base)
    u_star, _ = manual_optimum()
    # u* and 3 settings within ±0.2 unit (0.2 mrad per steerer) of it
    th_s = st.from_base(u_star)[None] + np.random.default_rng(seed + 2).uniform(-0.2, 0.2, (4, 3))
    th_s[0] = st.from_base(u_star)
    sweeps["steering"] = a_sweep(
        "steering (1 mrad/unit)", st, th_s, par_s, size.a_factors, size.window_periods
    )
    q = make_plant("quadratic")
    q_par = default_params(q)
    th_q = q.default[None] + np.random.default_rng(seed + 3).uniform(-1, 1, (4, 2))
    sweeps["quadratic"] = a_sweep(
        "quadratic", q, th_q, q_par, (0.25, 1.0, 4.0), size.window_periods
    )
    sg = {
        "noise off": small_gradient(False, seed, size.window_periods),
        "noise on": small_gradient(True, seed, size.window_periods),
    }
    timings["2. frozen θ̂: a sweep, small ∇h"] = time.perf_counter() - t0
    log.info("a sweep: %.1f s", timings["2. frozen θ̂: a sweep, small ∇h"])

    # ------------------------------------------- 3. ω_f and frequency sets
    t0 = time.perf_counter()
    prad_c = make_plant("prad", out_of_bounds="clip")
    th_w = prad_c.random_starts(size.prad_episodes, rng=np.random.default_rng(seed))
    wf = {
        "prad": omega_f_sweep(
            prad_c, par_p, th_w, size.omega_f_factors, size.omega_f_adapt_steps["prad"]
        ),
        "quadratic": omega_f_sweep(
            make_plant("quadratic", out_of_bounds="clip"),
            q_par,
            q.default,
            size.omega_f_factors,
            size.omega_f_adapt_steps["quadratic"],
        ),
    }
    set_rows = []
    set_errs: dict[str, RunErrors] = {}
    for key in size.prad_sets:
        par_k = par_p.replace(omegas=PRAD_SETS[key])
        if key == "paper":
            e = errs["prad"]
        else:
            e = run_errors(key, _tune(prad_c, par_k, th_w, size.prad_steps), par_k, ("m²", "1"))
        set_errs[key] = e
        set_rows.append(
            [
                SET_LABEL[key],
                np.array2string(e.gain, precision=2),
                *_quant(e.cosJ)[:2],
                *_quant(e.magJ)[:2],
                *_quant(e.cosJ_c)[:2],
            ]
        )
    # ramp 0.1 knob unit per s: ∇J = 2(θ − g) changes by 0.2 per s, well above the residual
    # ripple of a 20 s Hann-weighted fit
    lag = ramp_lag(q, q_par, np.zeros(2), np.full(2, 0.1), size.ramp_factors)
    timings["3. ω_f, frequency sets, ramp"] = time.perf_counter() - t0
    log.info("omega_f: %.1f s", timings["3. ω_f, frequency sets, ramp"])

    # ----------------------------------------------------------- 4. warm-up
    t0 = time.perf_counter()
    curves: dict[str, dict[str, Any]] = {}
    floors: dict[str, float] = {}
    for key, name, par_k, wsteps in (
        ("prad_paper", "pRad", par_p, par_p.warmup_steps),
        ("steering", "steering", par_s, par_s.warmup_steps),
        ("quadratic", "quadratic", q_par, q_par.warmup_steps),
    ):
        s = sweeps[key]
        fr = s.frozen_paper
        if fr is None or s.grad_paper is None:
            continue
        T = 2 * math.pi / min(par_k.omegas) / par_k.dt  # steps per slowest period
        n_max = min(fr.G_J_steps.shape[0], int(5 * T))
        err = np.nanmedian(_rel(fr.G_J_steps, s.gain * s.grad_paper[None]), axis=1)
        curves[name] = {
            "x": np.arange(n_max) / T,
            "err": err[:n_max],
            "rate": par_k.omega_f * T * par_k.dt,  # ω_f per period
            "warmup": wsteps / T,
        }
        floors[name] = float(np.median(err[fr.n_transient :]))
    B_s = size.steering_episodes
    eff = {
        "pRad": warmup_effect(prad_c, par_p, th_w, size.warmup_periods),
        "steering, noise on": warmup_effect(
            _steering(True, seed),
            par_s,
            np.repeat(st.from_base(detuned_start("unsafe"))[None], B_s, 0),
            size.warmup_periods,
        ),
        "quadratic": warmup_effect(q, q_par, q.default[None], size.warmup_periods),
    }
    timings["4. warm-up"] = time.perf_counter() - t0

    # ------------------------------------------------------------- figures
    t0 = time.perf_counter()
    plt = _plt()
    figs: list[Path] = []
    for name, make in (
        ("along_runs", lambda: _fig_along(errs)),
        ("bias_vs_a", lambda: _fig_bias(sweeps, sg)),
        (
            "omega_f",
            lambda: _fig_omega_f(wf, {"prad": par_p.omega_f, "quadratic": q_par.omega_f}, lag),
        ),
        ("warmup", lambda: _fig_warmup(curves, eff)),
    ):
        tf = time.perf_counter()
        fig = make()
        figs += figures.save(fig, out / name)
        plt.close(fig)
        log.info("figure %s: %.1f s", name, time.perf_counter() - tf)
    timings["figures"] = time.perf_counter() - t0

    # ------------------------------------------------------------- tables
    def qrow(label: str, arrs: list[np.ndarray]) -> list[Any]:
        vals: list[Any] = [label]
        for a in arrs:
            vals += list(_quant(a))
        return vals

    head = ["plant"] + [
        f"{m} {qn}"
        for m in ("1−cos G_J", "mag G_J", "1−cos G_h", "mag G_h")
        for qn in ("med", "90 %", "max")
    ]
    raw_rows = [qrow(e.label, [e.cosJ, e.magJ, e.cosh, e.magh]) for e in errs.values()]
    cor_rows = [qrow(e.label, [e.cosJ_c, e.magJ_c, e.cosh_c, e.magh_c]) for e in errs.values()]
    eta_rows = [[e.label, *_quant(e.etaJ), e.units[0], *_quant(e.etah)] for e in errs.values()]
    descent = {k: float(np.nanmean(e.cosJ[np.isfinite(e.cosJ)] < 1.0)) for k, e in errs.items()}
    rel_med = {
        k: float(np.nanmedian(_rel(e.res.G_J[e.warmup :], e.res.grad_J[e.warmup :])))
        for k, e in errs.items()
    }
    gain_rows = [
        [e.label, np.array2string(e.gain, precision=3), f"{descent[k]:.3f}", notes[k]]
        for k, e in errs.items()
    ]
    if "lebt" not in errs:
        gain_rows.append(["LEBT", "—", "—", notes["lebt"]])
    sweep_rows = []
    for key, s in sweeps.items():
        sweep_rows.append(
            [
                s.label,
                f"{s.a_paper:g}",
                np.array2string(s.gain, precision=3),
                s.exponent("J"),
                s.exponent("h"),
                _paper_value(s, "J", 0.5),
                _paper_value(s, "J2", 0.5) if s.J2 is not None and key != "quadratic" else "—",
                _paper_value(s, "J"),
                _paper_value(s, "J2") if s.J2 is not None and key != "quadratic" else "—",
                _paper_value(s, "J_raw"),
            ]
        )
    sg_rows = []
    for key, d in sg.items():
        for i in range(len(d["delta"])):
            sg_rows.append(
                [
                    key,
                    float(d["delta"][i]),
                    float(d["norm"][i]),
                    float(d["inst_med"][i]),
                    float(d["inst_q90"][i]),
                    float(d["avg"][i]),
                ]
            )
    wf_rows = []
    for key, d in wf.items():
        for i in range(len(d["omega_f"])):
            wf_rows.append(
                [
                    key,
                    float(d["omega_f"][i]),
                    float(d["gain_min"][i]),
                    float(d["rel"][i]),
                    float(d["rel_c"][i]),
                    float(d["lag_pred"][i]),
                    float(d["cos"][i]),
                    int(d["clipped"][i]),
                ]
            )
    lag_ratio = lag["tau"] * lag["omega_f"]
    lag_rows = [
        [float(w), 1 / float(w), float(t), float(r)]
        for w, t, r in zip(lag["omega_f"], lag["tau"], lag_ratio)
    ]
    warm_rows = []
    for key, c in curves.items():
        for W in size.warmup_periods:
            i = round(W * (len(c["x"]) - 1) / c["x"][-1])
            if W > 0 and i < len(c["err"]):
                warm_rows.append(
                    [key, W, float(c["err"][i]), float(np.exp(-c["rate"] * W)), floors[key]]
                )
    eff_rows = []
    for key, d in eff.items():
        for i in range(len(d["W"])):
            eff_rows.append(
                [key, float(d["W"][i]), float(d["cos"][i]), float(d["step"][i]), float(d["dh"][i])]
            )

    # ------------------------------------------------------------- checks
    pp, ss, qq = sweeps["prad_paper"], sweeps["steering"], sweeps["quadratic"]
    half_J, half_J2 = _paper_value(pp, "J", 0.5), _paper_value(pp, "J2", 0.5)
    checks = [
        Check(
            "Demodulation gain: on the quadratic (no third derivatives) the averaged estimate "
            "equals Γ⊙∇J, Γ = Re[1 − H(e^{jω dt})], to the averaging floor (relative error "
            "< 1e-6) for every a",
            bool(np.nanmax(qq.J) < 1e-6),
            f"largest error {np.nanmax(qq.J):.2e} (a = {', '.join(f'{x:g}' for x in qq.a)}); "
            f"against ∇J itself {np.nanmax(qq.J_raw):.3f} (Γ = "
            f"{np.array2string(qq.gain, precision=3)})",
        ),
        Check(
            f"O(a²) bias at frozen θ̂ (pRad, paper's frequencies): fitted exponent of "
            f"‖Ḡ_J − Γ⊙∇J‖ against a within {BIAS_EXPONENT:g} ± {BIAS_TOL:g}",
            abs(pp.exponent("J") - BIAS_EXPONENT) <= BIAS_TOL,
            f"exponent {pp.exponent('J'):.2f} for G_J, {pp.exponent('h'):.2f} for G_h "
            f"(a ≤ {pp.a_paper:g})",
        ),
        Check(
            f"O(a²) bias at frozen θ̂ (steering, 1 mrad/unit): exponent within "
            f"{BIAS_EXPONENT:g} ± {BIAS_TOL:g}",
            abs(ss.exponent("J") - BIAS_EXPONENT) <= BIAS_TOL,
            f"exponent {ss.exponent('J'):.2f} for G_J, {ss.exponent('h'):.2f} for G_h "
            f"(a ≤ {ss.a_paper:g})",
        ),
        Check(
            "The a² coefficient is the expansion's third-derivative term c: subtracting Γ⊙a²c "
            "lowers the error at a = a_paper/2 by at least 10× (pRad, paper's set)",
            bool(half_J >= 10 * half_J2),
            f"at a = {0.5 * pp.a_paper:g}: {half_J:.2e} → {half_J2:.2e} "
            f"({half_J / half_J2:.0f}×); steering {_paper_value(ss, 'J', 0.5):.2e} → "
            f"{_paper_value(ss, 'J2', 0.5):.2e}",
        ),
        Check(
            "With the paper's parameters the demodulation gain is far from 1 (the theory's "
            "μ = D + O(a) needs ω_f ≪ ω): against ∇J itself the averaged estimate is off by "
            "more than 10 % (pRad, steering)",
            bool(_paper_value(pp, "J_raw") > 0.1 and _paper_value(ss, "J_raw") > 0.1),
            f"pRad {_paper_value(pp, 'J_raw'):.2f} (Γ = {np.array2string(pp.gain, precision=2)}), "
            f"steering {_paper_value(ss, 'J_raw'):.2f} (Γ = "
            f"{np.array2string(ss.gain, precision=2)}); the bias proper is "
            f"{_paper_value(pp, 'J'):.1e} and {_paper_value(ss, 'J'):.1e}",
        ),
    ]
    if "prad_resonant" in sweeps:
        pr = sweeps["prad_resonant"]
        checks.append(
            Check(
                "A frequency set with ω₃ = ω₁ + ω₂ (5, 7, 12, 13) has an O(a) bias: exponent "
                "within 1 ± 0.5",
                abs(pr.exponent("J") - 1.0) <= 0.5,
                f"exponent {pr.exponent('J'):.2f} (G_J), {pr.exponent('h'):.2f} (G_h); error "
                f"at the paper's a {_paper_value(pr, 'J'):.2e} vs {_paper_value(pp, 'J'):.2e} "
                f"for the paper's set",
            )
        )
    ok_lag = lag["omega_f"] <= 4 * q_par.omega_f
    checks.append(
        Check(
            "The estimate lags a moving gradient by 1/ω_f (open-loop ramp, quadratic, ω_f up "
            "to 4× the plant's): τ·ω_f within 1 ± 0.25",
            bool(np.all(np.abs(lag_ratio[ok_lag] - 1.0) <= 0.25)),
            "τ·ω_f = "
            + ", ".join(f"{r:.2f} (ω_f {w:g})" for r, w in zip(lag_ratio, lag["omega_f"])),
        )
    )
    sg_on = sg["noise on"]
    checks.append(
        Check(
            "Near ∇h = 0 the estimate of ∇h is poor: with noise, the relative error of G_h at "
            "the smallest ‖∇h‖ is ≥ 10× that at the largest (steering, frozen θ̂)",
            bool(sg_on["inst_med"][0] >= 10 * sg_on["inst_med"][-1]),
            f"median instantaneous error {sg_on['inst_med'][0]:.2f} at ‖∇h‖ = "
            f"{sg_on['norm'][0]:.3g} vs {sg_on['inst_med'][-1]:.2f} at {sg_on['norm'][-1]:.3g}; "
            f"noise off {sg['noise off']['inst_med'][0]:.2f} vs "
            f"{sg['noise off']['inst_med'][-1]:.2f}",
        )
    )
    checks.append(
        Check(
            "Along the runs the estimate is a descent direction, cos(G_J, ∇J) > 0, in at least "
            "90 % of the adapting steps (what gradient descent needs)",
            bool(min(descent.values()) >= 0.9),
            ", ".join(f"{errs[k].label} {v:.1%}" for k, v in descent.items()),
        )
    )
    checks.append(
        Check(
            "Along the runs the estimate is within 10 % of ∇J (median ‖G_J − ∇J‖/‖∇J‖; the "
            "theory's regime of small ω_f, k)",
            bool(max(rel_med.values()) <= 0.1),
            ", ".join(f"{errs[k].label} {v:.2f}" for k, v in rel_med.items()),
        )
    )
    trans = {k: float(math.exp(-c["rate"] * c["warmup"])) for k, c in curves.items()}
    checks.append(
        Check(
            "Each plant's warm-up (es_defaults) lets the start-up transient e^(−ω_f t) fall "
            "below 10 % of the ripple floor of the instantaneous estimate",
            bool(all(trans[k] <= 0.1 * floors[k] for k in trans)),
            ", ".join(
                f"{k}: warm-up {curves[k]['warmup']:.2f} periods, transient {trans[k]:.1e}, "
                f"floor {floors[k]:.2f}"
                for k in trans
            ),
        )
    )
    big = {
        k: float(d["step"][0] / np.min(d["step"][1:]))
        for k, d in eff.items()
        if d["W"][0] == 0 and len(d["W"]) > 1 and d["h0_min"][0] < 0
    }
    q_big = float(eff["quadratic"]["step"][0] / np.min(eff["quadratic"]["step"][1:]))
    checks.append(
        Check(
            "Without a warm-up, runs that start unsafe (h < 0) take larger steps in the first "
            "adapting period than with any warm-up tried (G_h starts at 0 and ‖G_h‖⁻², capped "
            "at M⁺, amplifies it while −c·η_h > 0)",
            bool(big) and all(v > 1.0 for v in big.values()),
            ", ".join(
                f"{k}: {v:.1f}× the largest step with a warm-up (worst Δh over two periods "
                f"{eff[k]['dh'][0]:.3f} without, {np.min(eff[k]['dh'][1:]):.3f} at worst with)"
                for k, v in big.items()
            )
            + f"; the quadratic starts safe: {q_big:.1f}×",
        )
    )
    on, off = errs["steering_noise_on"], errs["steering_noise_off"]
    checks.append(
        Check(
            "Steering: measurement noise (10-point average) degrades the direction of G_J "
            "along the run (median and 90 % of 1 − cos)",
            bool(
                _quant(on.cosJ)[0] > _quant(off.cosJ)[0]
                and _quant(on.cosJ)[1] > _quant(off.cosJ)[1]
            ),
            f"median 1 − cos {_quant(off.cosJ)[0]:.3f} (noise off) → {_quant(on.cosJ)[0]:.3f} "
            f"(on); 90 %: {_quant(off.cosJ)[1]:.3f} → {_quant(on.cosJ)[1]:.3f}",
        )
    )
    elapsed = time.perf_counter() - t_start
    if not reduced:
        checks.append(
            Check(
                f"The full study runs in under {TIME_BUDGET_S:.0f} s",
                elapsed < TIME_BUDGET_S,
                f"{elapsed:.1f} s",
            )
        )

    # ------------------------------------------------------------- report
    def f4(x: Any) -> Any:
        return f"{x:.3g}" if isinstance(x, float) else x

    def tab(header: list[str], rows: list[list[Any]]) -> str:
        return markdown_table(header, [[f4(x) for x in r] for r in rows])

    pr_exp = sweeps["prad_resonant"].exponent("J") if "prad_resonant" in sweeps else math.nan
    summary = "\n".join(
        [
            "- Demodulation gain Γ = Re[1 − H(e^{jω dt})] (η's filter eats part of the dither "
            "signal): "
            + "; ".join(
                f"{e.label} {e.gain.min():.2f} to {e.gain.max():.2f}"
                for k, e in errs.items()
                if k != "steering_noise_on"
            )
            + f". On the quadratic the averaged estimate is Γ⊙∇J to {np.nanmax(qq.J):.0e}.",
            f"- Bias at frozen θ̂ relative to Γ⊙∇J: exponent in a {pp.exponent('J'):.2f} (pRad "
            f"G_J), {pp.exponent('h'):.2f} (pRad G_h), {ss.exponent('J'):.2f} / "
            f"{ss.exponent('h'):.2f} (steering); at the paper's a it is "
            f"{_paper_value(pp, 'J'):.1e} (pRad) and {_paper_value(ss, 'J'):.1e} (steering), "
            f"while the gain alone makes the estimate {_paper_value(pp, 'J_raw'):.0%} and "
            f"{_paper_value(ss, 'J_raw'):.0%} off ∇J. The predicted a² term (third "
            f"derivatives) removes {half_J / half_J2:.0f}× of the pRad bias at a_paper/2. A "
            f"resonant set (12 = 5 + 7) is first order: exponent {pr_exp:.2f}.",
            f"- Lag: on an open-loop ramp the estimate lags by τ·ω_f = "
            f"{lag_ratio.min():.2f} to {lag_ratio.max():.2f} (theory 1).",
            "- Along runs (after the warm-up), median 1 − cos(G_J, ∇J): "
            + ", ".join(f"{e.label} {_quant(e.cosJ)[0]:.3f}" for e in errs.values())
            + "; the estimate is a descent direction in "
            + ", ".join(f"{descent[k]:.0%}" for k in errs)
            + " of the steps. The ripple of the demodulated products, not the O(a²) bias, "
            "sets these errors.",
            f"- Near ∇h = 0 (steering) the relative error of G_h grows like 1/‖∇h‖ once the "
            f"absolute error (noise, second-order ripple) dominates: "
            f"{sg_on['inst_med'][0]:.0f} (noise on) and {sg['noise off']['inst_med'][0]:.1f} "
            f"(noise off) at ‖∇h‖ = {sg_on['norm'][0]:.3f}, against "
            f"{sg_on['inst_med'][-1]:.1f} at {sg_on['norm'][-1]:.1f}.",
            "- Warm-up: the start-up transient decays as e^(−ω_f t); after it the error is at "
            "the ripple floor, so longer warm-ups do not help. Without any warm-up, unsafe "
            "starts take "
            + ", ".join(f"{v:.0f}×" for v in big.values())
            + " larger first steps (pRad, steering).",
        ]
    )
    sections = [
        ("Summary", summary),
        (
            "Setup",
            "Each plant runs with its paper parameters (`es_defaults`); steering in a knob unit "
            "of 1 mrad (see the `steering` study). Errors after the warm-up, pooled over steps "
            "and episodes. Γ: demodulation gain per knob; descent: fraction of adapting steps "
            "with cos(G_J, ∇J) > 0.\n\n"
            + markdown_table(["plant", "Γ", "descent", "run"], gain_rows),
        ),
        (
            "1. Along Safe ES runs: error quantiles",
            "Against ∇J, ∇h at θ̂ (raw). 1 − cos: direction error (0 same, 1 orthogonal, 2 "
            "opposite); mag: |‖G‖ − ‖∇‖|/‖∇‖. Figure: `along_runs.png`.\n\n"
            + tab(head, raw_rows)
            + "\nAgainst Γ⊙∇J, Γ⊙∇h (what the estimator converges to at frozen θ̂):\n\n"
            + tab(head, cor_rows)
            + "\nErrors of η_J, η_h against J(θ̂), h(θ̂) (absolute; they include the O(a) "
            "ripple of the dither and, with noise, the filtered noise):\n\n"
            + tab(
                [
                    "plant",
                    "η_J med",
                    "η_J 90 %",
                    "η_J max",
                    "J unit",
                    "η_h med",
                    "η_h 90 %",
                    "η_h max",
                ],
                eta_rows,
            )
            + "\nThe ripple of the demodulated products (frequencies ωᵢ ± ωⱼ and 2ωᵢ, "
            "attenuated by the G filter only as ω_f/√(ω_f² + ν²)) dominates these numbers "
            "wherever ω_f is not small against the frequency differences (pRad: ω_f = 10 against "
            "differences of 2 rad/s; steering: 1 against 0.375; LEBT: 10 against 2); the "
            "magnitude error comes from the ripple and from Γ. The quadratic (ω_f = 2 against "
            "a difference of 4 rad/s, Γ ≈ 0.93 to 0.98) has the smallest errors.",
        ),
        (
            "2. Frozen θ̂: bias against the dither amplitude",
            f"k = 0; window of {size.window_periods} periods of the fundamental frequency, "
            "Hann-weighted, after a 30/ω_f transient; median over θ̂ (pRad: default and ±10 % "
            "starts; steering: u* and three settings within ±0.2 unit; quadratic: four random "
            "points). Exponent: least-squares slope on a ≤ a_paper. c: the predicted a² "
            "coefficient from finite-difference third derivatives. LEBT not swept (each "
            "exact Jacobian costs ~1 ms; the window needs ~10⁴ steps per amplitude). "
            "Figure: `bias_vs_a.png`.\n\n"
            + tab(
                [
                    "case",
                    "a_paper",
                    "Γ",
                    "exp. G_J",
                    "exp. G_h",
                    "err vs Γ⊙∇J, a_paper/2",
                    "after a²c",
                    "err vs Γ⊙∇J, a_paper",
                    "after a²c",
                    "err vs ∇J, a_paper",
                ],
                sweep_rows,
            )
            + "\nNear ∇h = 0 (steering, centroid y = d − δ, d = 2.88 mm the collimator's "
            "centre): relative error of G_h against ‖∇h‖. Figure: `bias_vs_a.png`, right.\n\n"
            + tab(
                [
                    "noise",
                    "δ [mm]",
                    "‖∇h‖",
                    "instantaneous med",
                    "instantaneous 90 %",
                    "window average",
                ],
                sg_rows,
            ),
        ),
        (
            "3. Filter rate ω_f and frequency set",
            "Closed loop at the paper's k·ω_f (warm-up ≥ 10/ω_f), medians over adapting steps; "
            "'lag' is the error a delay of 1/ω_f alone would cause, (1/ω_f)·‖d∇J/dt‖/‖∇J‖. "
            "Figure: `omega_f.png`.\n\n"
            + tab(
                [
                    "plant",
                    "ω_f",
                    "min Γ",
                    "rel. err vs ∇J",
                    "vs Γ⊙∇J",
                    "lag",
                    "1 − cos",
                    "settings clipped",
                ],
                wf_rows,
            )
            + "\nOpen-loop ramp (quadratic, θ = θ₀ + r·t with r = 0.1/s per knob, k = 0): "
            "fitted lag\n\n"
            + tab(["ω_f", "1/ω_f [s]", "τ [s]", "τ·ω_f"], lag_rows)
            + "\npRad along Safe ES runs by frequency set (paper's a, k, ω_f):\n\n"
            + tab(
                [
                    "set",
                    "Γ",
                    "1−cos G_J med",
                    "90 %",
                    "mag G_J med",
                    "90 %",
                    "1−cos vs Γ⊙∇J med",
                    "90 %",
                ],
                set_rows,
            ),
        ),
        (
            "4. Warm-up",
            "Error of G_J after W slowest dither periods of k = 0 from G = 0 (median over θ̂), "
            "the start-up transient e^(−ω_f t) it contains, and the ripple floor (median after "
            "30/ω_f). Then the first adapting period after a warm-up of W periods (largest θ̂ "
            "step; lowest h(θ̂) − h(θ̂₀) over two periods). Figure: `warmup.png`.\n\n"
            + tab(["plant", "W", "error", "e^(−ω_f t)", "ripple floor"], warm_rows)
            + "\n"
            + tab(["plant", "W", "1−cos(G_J, ∇J)", "largest θ̂ step", "worst Δh"], eff_rows),
        ),
        (
            "Run time",
            markdown_table(["part", "s"], [[k, f"{v:.1f}"] for k, v in timings.items()])
            + f"\nTotal {elapsed:.1f} s (wall clock, one run, 2-core machine shared with other "
            "jobs).",
        ),
    ]
    report = write_report(
        out / "report.md",
        TITLE,
        reduced=reduced,
        command=reproduce_command(NAME, reduced=reduced, seed=seed),
        sections=sections,
        checks=checks,
        elapsed_s=elapsed,
    )
    metrics: dict[str, Any] = {
        "elapsed_s": elapsed,
        "timings": timings,
        "exponents": {k: {"J": s.exponent("J"), "h": s.exponent("h")} for k, s in sweeps.items()},
        "quantiles": {
            k: {
                "cosJ": _quant(e.cosJ),
                "magJ": _quant(e.magJ),
                "cosh": _quant(e.cosh),
                "magh": _quant(e.magh),
            }
            for k, e in errs.items()
        },
        "descent_fraction": descent,
        "lag_ratio": lag_ratio.tolist(),
        "lag_omega_f": lag["omega_f"].tolist(),
        "quadratic_gain_error": float(np.nanmax(qq.J)),
        "small_gradient_noise_on": {k: v.tolist() for k, v in sg_on.items()},
    }
    return StudyResult(
        name=NAME,
        out=out,
        report=report,
        figures=figs,
        metrics=metrics,
        checks=checks,
        elapsed_s=elapsed,
        reduced=reduced,
    )

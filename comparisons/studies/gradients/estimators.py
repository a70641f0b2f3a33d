r"""What the Safe ES estimator converges to, and the errors the gradients study measures.

* :func:`demod_gain`: the demodulation gain Γ_i = Re[1 − H(e^{jω_i dt})] of the discrete
  estimator (:func:`cbf_tune.core.demod.demod_gain`, re-exported here);
  :func:`fundamental`: the common period of the dither; :func:`third_derivatives`: the
  derivatives of the O(a²) bias term (derivation in
  :mod:`cbf_tune.comparisons.studies.gradients`).
* :func:`frozen_estimate`: the estimator run at frozen θ̂ (k = 0) and averaged over whole
  dither periods.
* Error measures along the last axis: :func:`rel_err`, :func:`cos_err`, :func:`mag_err`;
  :func:`log_slope` (a fitted exponent) and :func:`quantiles`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from cbf_tune import ESParams, SafeES
from cbf_tune.core.demod import demod_gain
from cbf_tune.plant_api import Plant
from cbf_tune.runs.loop import Loop
from cbf_tune.runs.sinks import ArraySink
from cbf_tune.runs.sources import PlantSource

__all__ = [
    "Frozen",
    "cos_err",
    "demod_gain",
    "frozen_estimate",
    "fundamental",
    "log_slope",
    "mag_err",
    "quantiles",
    "rel_err",
    "third_derivatives",
]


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
    sink = ArraySink(N, B, n, plant.m)  # the state before each step's tell
    Loop(es, PlantSource(plant, B), sink).run(N, on_error="raise", signals=False)
    GJ, Gh = sink.arr["G_J"], sink.arr["G_h"][:, :, 0, :]
    eJ, eh = sink.arr["eta_J"], sink.arr["eta_h"][:, :, 0]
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


def rel_err(G: np.ndarray, g: np.ndarray) -> np.ndarray:
    """‖G − g‖/‖g‖ along the last axis (NaN where g = 0)."""
    ng = np.linalg.norm(g, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.linalg.norm(G - g, axis=-1) / np.where(ng > 0, ng, np.nan)


def cos_err(G: np.ndarray, g: np.ndarray) -> np.ndarray:
    """1 − cos(G, g) along the last axis (0: same direction, 1: orthogonal, 2: opposite)."""
    nG = np.linalg.norm(G, axis=-1)
    ng = np.linalg.norm(g, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.sum(G * g, axis=-1) / np.where((nG > 0) & (ng > 0), nG * ng, np.nan)
    return 1.0 - c


def mag_err(G: np.ndarray, g: np.ndarray) -> np.ndarray:
    """|‖G‖ − ‖g‖|/‖g‖ along the last axis."""
    ng = np.linalg.norm(g, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.abs(np.linalg.norm(G, axis=-1) - ng) / np.where(ng > 0, ng, np.nan)


def log_slope(a: np.ndarray, e: np.ndarray) -> float:
    """Least-squares slope of log e against log a."""
    ok = np.isfinite(e) & (e > 0)
    if ok.sum() < 2:
        return math.nan
    return float(np.polyfit(np.log(a[ok]), np.log(e[ok]), 1)[0])


def quantiles(x: np.ndarray) -> tuple[float, float, float]:
    """Median, 90 % quantile and maximum of the finite values of x (NaN if there are none)."""
    v = x[np.isfinite(x)]
    if v.size == 0:
        return (math.nan, math.nan, math.nan)
    return float(np.median(v)), float(np.quantile(v, 0.9)), float(v.max())

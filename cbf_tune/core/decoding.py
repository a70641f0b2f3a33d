r"""The exact response of the paper's discrete estimator to unit gradients (Γ's matrix form).

The estimator of eqs. gj_dyn–etah_dyn, discretized by explicit Euler (β = dt·ω_f),

.. math::  G_{i+1} = G_i + β((y_i − η_i)M_i − G_i), \qquad η_{i+1} = η_i + β(y_i − η_i),

is linear in y. Fed y = y₀ + gᵀS_i at a frozen θ̂ (from G_0 = 0, η_0 = y_0), it gives
exactly G_i = R_i·g, where column j of R_i is its output for y = S_j = a_j sin(ω_j t). The
mean of R_i over the dither is diag Γ (:func:`~cbf_tune.core.demod.demod_gain`);
R_i − diag Γ is the demodulation ripple, at 2ω_i and ω_i ± ω_j, and it is the same for every
signal, so the ripples of G_J and G_h are coherent. Used by
:class:`~cbf_tune.core.fast_es.CompensatedSafeES` (``decoding="instantaneous"``).
"""

from __future__ import annotations

import numpy as np

from .demod import check_frequencies, estimator_step
from .params import ESParams

__all__ = ["min_response", "response_step", "unit_response"]


def response_step(R, eta, params, a, w, i):
    """One step i of the estimator fed y_j = S_j for each column j: (R_{i+1}, η_{i+1})."""
    t = i * params.dt
    S = a * np.sin(w * t)
    M = (2.0 / a) * np.sin(w * t)
    Rt, eta = estimator_step(R.T, eta, S, M, params.dt, params.omega_f)  # row j: signal S_j
    return Rt.T, eta


def unit_response(params: ESParams, n: int, steps: int) -> list[tuple[np.ndarray, np.ndarray]]:
    r"""The estimator's exact response R_i (n, n) at steps 0…``steps`` to unit gradients.

    Column j of R_i is G_i of the paper's discrete estimator (G ← G + β((y − η)M − G),
    η ← η + β(y − η), from G = 0, η = y_0) fed y = S_j = a_j sin(ω_j t): by linearity a
    signal y = y₀ + gᵀS at a frozen θ̂ gives G_i = R_i·g exactly. Its mean over the dither
    is diag(Γ) (:func:`~cbf_tune.core.demod.demod_gain`); R_i − diag(Γ) is the ripple.
    Returns (R_i, η_i) for i = 0…steps (η the state of the η filter of each column).
    """
    a = np.broadcast_to(np.asarray(params.a, dtype=float), (n,))
    w = params.frequencies(n)
    R, eta = np.zeros((n, n)), np.zeros(n)
    out = [(R, eta)]
    for i in range(steps):
        R, eta = response_step(R, eta, params, a, w, i)
        out.append((R, eta))
    return out


def min_response(params: ESParams, n: int, *, periods: float = 3.0) -> float:
    """Smallest singular value of R_i (:func:`unit_response`) over the steps that decode:
    from the end of the warm-up (step ≥ 1) over ``periods`` periods of the slowest beat of
    the dither (2π over the smallest gap of :func:`~cbf_tune.core.demod.check_frequencies`)
    and at least 5/ω_f (R_i is quasi-periodic once its start-up transient has decayed)."""
    w = params.frequencies(n)
    gap = check_frequencies(w, params.dt).min_gap_first
    span = periods * 2 * np.pi / gap if np.isfinite(gap) else 0.0
    start = max(params.warmup_steps, 1)
    span = max(span, 5.0 / params.omega_f) + max(0.0, 5.0 / params.omega_f - start * params.dt)
    resp = unit_response(params, n, start + int(np.ceil(span / params.dt)))[start:]
    return float(min(np.linalg.svd(R, compute_uv=False).min() for R, _ in resp))

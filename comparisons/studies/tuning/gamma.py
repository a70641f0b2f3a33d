r"""Γ compensation and Theorem 2's rate: controlled experiments (prototype)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cbf_tune.core.demod import demod_gain
from cbf_tune.core.params import ESParams
from cbf_tune.core.scaling import Scaling
from cbf_tune.filters import law


@dataclass(frozen=True)
class Effects:
    """Which parts of the paper's estimates the loop keeps (True: as the estimator has them).

    The estimate of each quantity q ∈ {∇J, ∇h, h} is split as q̂ = mean + lag error +
    ripple: mean = Γ⊙∇q(θ̂) (h(θ̂) for η_h), lag error = q̄ − mean with q̄ the estimator's
    low-pass (rate ω_f) of the mean, ripple = q̂ − q̄ (what the dither adds).
    """

    lag: bool = True
    ripple_J: bool = True
    ripple_h: bool = True
    ripple_eta: bool = True

    @property
    def label(self) -> str:
        on = [n for n, v in (("lag", self.lag), ("ripple G_J", self.ripple_J),
                             ("ripple G_h", self.ripple_h), ("ripple η_h", self.ripple_eta)) if v]
        return ", ".join(on) if on else "averaged"


@dataclass
class LoopRun:
    t: np.ndarray  # (steps,)
    h: np.ndarray  # (steps, B) h(θ̂) at the start of each step, raw units
    active: np.ndarray  # (steps, B)
    theta_hat: np.ndarray  # (steps, B, n) raw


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
    """The paper's Safe ES loop (explicit Euler, ``fast_es`` order) with estimates rebuilt."""
    B = len(effects)
    sc = scaling if scaling is not None else Scaling.identity(plant.n)
    p = params
    n = plant.n
    w = p.frequencies(n)
    a = np.broadcast_to(np.asarray(p.a, dtype=float), (n,))
    gam = demod_gain(w, p.omega_f, p.dt)
    beta = p.dt * p.omega_f
    comp = np.asarray(compensate, dtype=bool)[:, None]
    div = np.where(comp, gam, 1.0)
    f = {k: np.array([getattr(e, k) for e in effects], dtype=float)[:, None]
         for k in ("lag", "ripple_J", "ripple_h", "ripple_eta")}
    u = np.repeat(sc.to_scaled(np.asarray(theta0, dtype=float))[None], B, axis=0)
    hs, acts, ths = np.empty((steps, B)), np.zeros((steps, B), bool), np.empty((steps, B, n))
    st = None
    for i in range(steps):
        t = i * p.dt
        S = a * np.sin(w * t)
        raw_hat = sc.to_raw(u)
        ex = plant.exact(raw_hat)
        J_m, h_m, _ = plant.values(sc.to_raw(u + S))
        J_m = sc.J_to_scaled(J_m)
        h_m = sc.h_to_scaled(h_m)[:, 0]
        gJ_true = sc.grad_J_to_scaled(ex.grad_J)
        gh_true = sc.grad_h_to_scaled(ex.grad_h)[:, 0]
        h_true = sc.h_to_scaled(ex.h)[:, 0]
        hs[i], ths[i] = ex.h[:, 0], raw_hat
        if st is None:
            st = {"GJ": np.zeros((B, n)), "eJ": J_m.copy(), "Gh": np.zeros((B, n)),
                  "eh": h_m.copy(), "mJ": np.zeros((B, n)), "mh": np.zeros((B, n)),
                  "me": h_m.copy()}
        step = None
        if i >= p.warmup_steps:
            mean_J, mean_h, mean_e = gam * gJ_true, gam * gh_true, h_true
            base_J = np.where(f["lag"] > 0, st["mJ"], mean_J)
            base_h = np.where(f["lag"] > 0, st["mh"], mean_h)
            base_e = np.where(f["lag"][:, 0] > 0, st["me"], mean_e)
            GJ = base_J + f["ripple_J"] * (st["GJ"] - st["mJ"])
            Gh = base_h + f["ripple_h"] * (st["Gh"] - st["mh"])
            eh = base_e + f["ripple_eta"][:, 0] * (st["eh"] - st["me"])
            gJ, gh = GJ / div, Gh / div
            v, A = law.correction(gJ, gh, eh, p.c, p.m_plus)
            acts[i] = A > 0
            step = p.dt * p.k * p.omega_f * (v - gJ)
        M = (2.0 / a) * np.sin(w * t)
        dJ, dh = J_m - st["eJ"], h_m - st["eh"]
        st["GJ"] = st["GJ"] + beta * (dJ[:, None] * M - st["GJ"])
        st["eJ"] = st["eJ"] + beta * dJ
        st["Gh"] = st["Gh"] + beta * (dh[:, None] * M - st["Gh"])
        st["eh"] = st["eh"] + beta * dh
        st["mJ"] = st["mJ"] + beta * (gam * gJ_true - st["mJ"])
        st["mh"] = st["mh"] + beta * (gam * gh_true - st["mh"])
        st["me"] = st["me"] + beta * (h_true - st["me"])
        if step is not None:
            u = u + step
    return LoopRun(t=np.arange(steps) * p.dt, h=hs, active=acts, theta_hat=ths)

r"""Gains for tracking a drifting optimum, and when no gains can both track and stay safe.

The averaged Safe ES (paper, ALGORITHM; the discrete estimator's demodulation gain
Γᵢ = Re[1 − H(e^{jωᵢdt})], :func:`cbf_tune.core.demod.demod_gain`) moves θ̂ by
θ̂' = −k ω_f Γ ∇J while the CBF filter is inactive. Near the optimum ∇J ≈ H(θ̂ − θ*(t)), so
the error e = θ̂ − θ* obeys e' = −A e − θ̇*, A = k ω_f Γ H, and a constant drift θ̇* is
tracked with the steady lag

.. math::  e_\infty = -A^{-1}\dot\theta^* ,\qquad \|e_\infty\| \approx
           \frac{\|\dot\theta^*\|}{k\,\omega_f\,\Gamma\,\lambda}

(one knob: λ the curvature of J along the drift). On an active constraint the filter holds
the normal direction and the law holds in the tangent space: H, Γ and θ̇* are projected on
the null space of the active ∇h (P = I − ∇hᵀ(∇h∇hᵀ)⁻¹∇h; pseudo-inverse on a flat set of
optima such as steering's line).

Rules of :func:`design_for_drift`

1. **Track**: ‖e_∞‖ ≤ ``lag_limit`` needs k ≥ k_track = ‖(ω_f Γ H)⁺ θ̇*‖ / lag_limit; the
   design takes k = ``lag_safety`` · k_track (default 2: half the allowed lag) capped at the
   bound of rule 2, never below the base gains' k.
2. **Stay averaged**: the averaged law holds only while θ̂ moves slower than the dither
   and the estimator, k ω_f max eig(ΓH) ≤ min(ω_min, ω_f) / ``separation`` (default 10;
   on drifting pRad the loop with k at separation 4.2 diverged, at 7.4 it tracked).
   If k_track exceeds this bound (and the base's k, known to work), no k can track at that
   rate: the design says so (``feasible = False``, reason "track").
3. **Stay safe**: the applied setting θ̂ + S dips below h(θ̂) by up to a‖∇h‖₁ (the dither
   reach), and a barrier that drifts inward at ḣ < 0 is followed by the CBF
   (ḣ ≥ −c h) with the steady h ≈ ḣ/c, so the filter is given h − δ with the margin
   δ = ``dip_safety`` · a‖∇h‖₁ + max(0, −ḣ)/c. If δ exceeds ``max_margin`` (the back-off the
   user accepts), a is reduced to fit (down to ``min_amplitude`` of the base's); if it still
   does not fit, no gains stay safe at that rate (reason "safe").

This is a contract for the averaged loop; the study ``cbf-tune reproduce drift`` measures
where it holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.demod import demod_gain
from ..core.params import ESParams
from ..errors import ParameterError

__all__ = ["DriftDesign", "design_for_drift", "drift_design_from_model", "predicted_lag"]


@dataclass(frozen=True)
class DriftDesign:
    """Gains sized for a drift rate (module docstring).

    Attributes
    ----------
    params : ESParams
        The gains: the base ones with k (and nothing else) resized.
    margin : float
        δ [h units]: give the filter h − δ.
    k_track, k_max : float
        The smallest k that tracks within ``lag_limit``, the largest the averaging allows.
    lag : float
        Predicted steady lag ‖e_∞‖ with ``params`` [knob units].
    feasible : bool
    reason : str
        ``""``, ``"track"`` (no k tracks within the averaging bound) or ``"safe"`` (the
        margin exceeds the accepted back-off).
    notes : tuple of str
    """

    params: ESParams
    margin: float
    k_track: float
    k_max: float
    lag: float
    feasible: bool
    reason: str = ""
    notes: tuple[str, ...] = ()

    def summary(self) -> str:
        """A few lines for the CLI."""
        verdict = "feasible" if self.feasible else f"NOT feasible ({self.reason})"
        lines = [
            f"drift design: {verdict}",
            f"  k = {self.params.k:.4g} (tracking needs >= {self.k_track:.4g}, averaging "
            f"allows <= {self.k_max:.4g}); predicted lag {self.lag:.4g} knob units",
            f"  barrier margin: give the filter h - {self.margin:.4g}",
        ]
        return "\n".join(lines + [f"  {n}" for n in self.notes])


def _tangent(grad_h_active: np.ndarray, n: int) -> np.ndarray:
    if grad_h_active.size == 0:
        return np.eye(n)
    G = np.atleast_2d(grad_h_active)
    return np.eye(n) - G.T @ np.linalg.pinv(G @ G.T) @ G


def predicted_lag(
    params: ESParams,
    hessian: Any,
    theta_rate: Any,
    *,
    grad_h_active: Any = None,
) -> np.ndarray:
    """The averaged steady lag vector e_∞ = −(k ω_f Γ H)⁺ θ̇* [knob units] (module docstring),
    in the tangent space of the active constraints ``grad_h_active`` (rows) if given."""
    H = np.atleast_2d(np.asarray(hessian, dtype=float))
    v = np.asarray(theta_rate, dtype=float)
    n = H.shape[0]
    if H.shape != (n, n) or v.shape != (n,):
        raise ParameterError(
            f"hessian must be (n, n) and theta_rate (n,), got {H.shape}, {v.shape}"
        )
    gam = demod_gain(params.frequencies(n), params.omega_f, params.dt)
    P = _tangent(np.asarray([] if grad_h_active is None else grad_h_active, dtype=float), n)
    A = params.k * params.omega_f * P @ (gam[:, None] * H) @ P
    return -np.linalg.pinv(A, rcond=1e-8) @ (P @ v)


def design_for_drift(
    base: ESParams,
    *,
    hessian: Any,
    theta_rate: Any,
    grad_h: Any,
    h_rate: float = 0.0,
    active: Any = None,
    lag_limit: float,
    max_margin: float = np.inf,
    lag_safety: float = 2.0,
    separation: float = 10.0,
    dip_safety: float = 1.2,
    min_amplitude: float = 0.25,
) -> DriftDesign:
    """Size k and the barrier margin for tracking ``theta_rate`` (module docstring).

    Parameters
    ----------
    base : ESParams
        Gains to start from (the paper's, or ``cbf-tune design``'s); a, ω, ω_f, c kept.
    hessian : (n, n)
        ∇²J at the optimum [J per knob unit²].
    theta_rate : (n,)
        θ̇*: the expected speed of the optimum [knob units / s].
    grad_h : (m, n)
        ∇h at the optimum.
    h_rate : float
        ∂h/∂t along the tracked optimum [h units / s] (negative: the barrier closes in).
    active : (m,) bool, optional
        Which constraints are active at the optimum (default: none).
    lag_limit : float
        The largest acceptable steady lag ‖e_∞‖ [knob units].
    max_margin : float
        The largest back-off δ from the barrier the user accepts [h units]; the dither
        amplitude is reduced (to no less than ``min_amplitude`` of the base's, below which
        the gradient estimate drowns in the noise) until δ fits.
    """
    if not (np.isfinite(lag_limit) and lag_limit > 0):
        raise ParameterError(f"lag_limit must be a positive distance, got {lag_limit!r}")
    H = np.atleast_2d(np.asarray(hessian, dtype=float))
    n = H.shape[0]
    gh = np.atleast_2d(np.asarray(grad_h, dtype=float))
    act = np.zeros(gh.shape[0], bool) if active is None else np.asarray(active, bool)
    unit = base.replace(k=1.0)
    need = float(np.linalg.norm(predicted_lag(unit, H, theta_rate, grad_h_active=gh[act])))
    k_track = need / lag_limit
    gam = demod_gain(base.frequencies(n), base.omega_f, base.dt)
    P = _tangent(gh[act], n)
    lam = float(np.max(np.abs(np.linalg.eigvals(P @ (gam[:, None] * H) @ P))))
    w_min = min(float(np.min(base.frequencies(n))), base.omega_f)
    k_max = w_min / (separation * base.omega_f * lam) if lam > 0 else np.inf
    k = max(base.k, min(lag_safety * k_track, k_max))
    a = base.amplitudes(n)
    follow = max(0.0, -float(h_rate)) / base.c
    dip = float(np.max(np.abs(gh) @ a)) * dip_safety
    scale = 1.0
    if np.isfinite(max_margin) and dip + follow > max_margin:  # a smaller dither, down to
        scale = max(min_amplitude, (max_margin - follow) / dip) if dip > 0 else 1.0
    a_new = (
        tuple(float(x) for x in a * scale)
        if isinstance(base.a, tuple)
        else float(np.asarray(base.a) * scale)
    )
    params = base.replace(k=float(k), a=a_new)
    lag = float(np.linalg.norm(predicted_lag(params, H, theta_rate, grad_h_active=gh[act])))
    margin = dip * scale + follow
    notes = [f"dither dip {dip * scale:.4g} (a × {scale:.3g}) + barrier drift {follow:.4g} (ḣ/c)"]
    track_ok = k_track <= max(k_max, base.k)
    reason = "track" if not track_ok else ("safe" if margin > max_margin * (1 + 1e-9) else "")
    if not track_ok:
        notes.append(
            f"tracking needs k >= {k_track:.4g} but the averaged law holds only up to "
            f"{k_max:.4g}: the optimum moves too fast for any gains (lag {lag:.4g} > "
            f"{lag_limit:.4g} at the largest k)"
        )
    if margin > max_margin:
        notes.append(f"the margin {margin:.4g} exceeds the accepted back-off {max_margin:.4g}")
    return DriftDesign(
        params=params,
        margin=margin,
        k_track=k_track,
        k_max=k_max,
        lag=lag,
        feasible=not reason,
        reason=reason,
        notes=tuple(notes),
    )


def drift_design_from_model(
    plant: Any,
    rate: float,
    *,
    lag: float = 1.0,
    max_margin: float = np.inf,
    base: ESParams | None = None,
) -> DriftDesign:
    """:func:`design_for_drift` at the plant's constrained optimum (IPOPT), for an optimum
    moving ``rate`` % of a knob's range per 1,000 steps in the worst direction (the flattest
    curved direction of ΓH, where the lag is largest), with a lag limit of ``lag`` % of the
    smallest knob range and the paper's gains (``es_defaults``) as the base."""
    from ..runs.config import default_params

    if not (np.isfinite(rate) and rate > 0):
        raise ParameterError(f"drift rate must be a positive % per 1,000 steps, got {rate!r}")
    base = default_params(plant) if base is None else base
    o = plant.optimum()
    ex = plant.exact(o.theta)
    H = plant.hessians(o.theta)[0]
    span = plant.upper - plant.lower
    act = np.atleast_1d(ex.h) < 1e-6 * max(1.0, float(np.max(np.abs(ex.h))))
    P = _tangent(np.atleast_2d(ex.grad_h)[act], plant.n)
    gam = demod_gain(base.frequencies(plant.n), base.omega_f, base.dt)
    w, V = np.linalg.eig(P @ (gam[:, None] * H) @ P)
    w = np.abs(w)
    curved = w > 1e-6 * np.max(w)
    d = np.real(V[:, np.flatnonzero(curved)[np.argmin(w[curved])]])
    speed = rate / 100 * float(np.min(span)) / (1000 * base.dt)  # knob units / s
    return design_for_drift(
        base,
        hessian=H,
        theta_rate=speed * d / np.linalg.norm(d),
        grad_h=ex.grad_h,
        active=act,
        lag_limit=lag / 100 * float(np.min(span)),
        max_margin=max_margin,
    )

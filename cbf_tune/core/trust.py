r"""What every controller applies on top of the paper's law: a step cap and a dither margin.

Both are written once here, for numpy and for CasADi (the compiled step of
:mod:`cbf_tune.core.kernel` builds the same expressions with :data:`CASADI`), and every
controller calls them: :class:`~cbf_tune.core.es.SafeES` and
:class:`~cbf_tune.core.es.ClassicalES` (penalty included) inside the compiled step,
:class:`~cbf_tune.core.fast_es.CompensatedSafeES` and
:class:`~cbf_tune.core.fast_es.NewtonSafeES` in their numpy ``tell``.

**Trust region** (``ESParams.trust_radius`` = ρ, in the controller's units: scaled
units under a :class:`~cbf_tune.core.scaling.ScaledController`). The Euler step
Δθ̂_i = dt·k·ω_f·(−d_i + v_i) of the law is applied as

.. math::  \Delta\hat\theta_i \leftarrow \sigma_i\,\Delta\hat\theta_i,\qquad
           \sigma_i = \min\{1,\ \rho/\|\Delta\hat\theta_i\|_2\},

a step "hits the cap" when ‖Δθ̂_i‖₂ > ρ. With ρ = inf (the default) σ_i = 1 exactly, so
the paper's law is unchanged bit for bit. Departure from the paper: the paper's θ̂
moves along −G_J + v at any speed; where the estimate of ∇h is small or flat (an unsafe
start, a clipped bound) min{‖G_h‖⁻², M⁺} is large and v can be huge (the paper's own
proviso: h rises from an unsafe start "provided ... the gradient of h does not
vanish"). The cap keeps the direction and bounds the length, so the CBF condition's
sign is kept: a capped step still increases h to first order when the uncapped one
did.

**Dither margin** (``ESParams.dither_margin`` = κ ≥ 0). The plant measures h at
θ = θ̂ + a⊙sin(ωt), not at θ̂. To first order

.. math::  h(\hat\theta + a\odot\sin\omega t) \ge h(\hat\theta) - \textstyle\sum_i a_i
           |\partial_i h(\hat\theta)| \quad\text{for every } t,

since |Σᵢ aᵢ sin(ωᵢt) ∂ᵢh| ≤ Σᵢ aᵢ|∂ᵢh| (the bound is reached when the phases align,
which they do again and again for incommensurate ωᵢ). So the law is given the
tightened barrier

.. math::  \tilde\eta_h = \eta_h - \kappa\,\textstyle\sum_i (a_i/\Gamma_i)\,|G_{h,i}|

in place of η_h (each row of G_h for several metrics), Γᵢ the demodulation gain
(:func:`~cbf_tune.core.demod.demod_gain`): the paper's G_h averages to Γ⊙∇h, so
(aᵢ/Γᵢ)|G_h,ᵢ| estimates aᵢ|∂ᵢh|; the compensated controllers (whose estimate is ∇h) use
Γ = 1. With κ = 1 the CBF condition
keeps h(θ̂) ≥ Σᵢ aᵢ|∂ᵢh| practically, i.e. the *applied* setting θ̂ + S(t) safe to first
order. κ = 0 is the paper's law (bit for bit). A machine that accepts a dither dip of δ
below the barrier (``ESParams.dip_allowance`` = δ ≥ 0, h units; the designer's ``dip``)
gets the margin max{κ·Σᵢ aᵢ|G_h,ᵢ| − δ, 0} instead: h(θ̂ + S) ≥ −δ to first order, and
never a looser barrier than the paper's. The second-order term ½·Σᵢⱼ aᵢaⱼ|∂ᵢⱼh| is
not estimated by the controllers; a design that knows the curvature of h (the designer,
:mod:`cbf_tune.design.rules`) puts it into κ > 1. G_h is the paper's estimate
(≈ Γ⊙∇h, Γ ≤ 1, for SafeES; Γ-compensated for the faster controllers).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["cap_step", "cap_step_casadi", "dither_margin", "dither_margin_casadi"]


def cap_step(step: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The step capped at ‖·‖₂ ≤ ``radius`` per episode, and which episodes hit the cap.

    ``step`` (B, n); returns (capped step (B, n), hit (B,) bool). ``radius`` = inf returns
    ``step`` itself (not a copy) and no hits.
    """
    if not math.isfinite(radius):
        return step, np.zeros(step.shape[0], dtype=bool)
    norm = np.sqrt(np.einsum("bi,bi->b", step, step))
    hit = norm > radius
    if not hit.any():
        return step, hit
    scale = np.where(hit, radius / np.where(hit, norm, 1.0), 1.0)
    return step * scale[:, None], hit


def dither_margin(
    G_h: np.ndarray, a: np.ndarray, kappa: float, allowance: float = 0.0
) -> np.ndarray | float:
    """max{κ·Σᵢ aᵢ|G_h,ᵢ| − δ, 0} per episode and metric: G_h (B, m, n) → (B, m);
    κ = 0 → 0.0. ``a`` is the weight vector: the amplitudes, or a ⊘ Γ for the paper's
    estimates (module docstring)."""
    if kappa == 0.0:
        return 0.0
    return np.maximum(kappa * np.einsum("bmi,i->bm", np.abs(G_h), a) - allowance, 0.0)


def cap_step_casadi(step: Any, radius: Any) -> tuple[Any, Any]:
    """:func:`cap_step` for one episode as CasADi SX: (σ·step, hit), σ = min(1, ρ/‖step‖).

    ‖step‖ = 0 gives ρ/0 = inf, so σ = 1; ρ = inf gives σ = 1 exactly.
    """
    import casadi as ca

    norm = ca.sqrt(ca.sumsqr(step))
    return ca.fmin(1.0, radius / norm) * step, norm > radius


def dither_margin_casadi(G_h: Any, a: Any, kappa: Any, allowance: Any) -> Any:
    """:func:`dither_margin` for one episode and one row as CasADi SX (a sequential sum);
    κ = δ = 0 gives exactly 0."""
    import casadi as ca

    return ca.fmax(kappa * ca.dot(ca.fabs(G_h), a) - allowance, 0.0)

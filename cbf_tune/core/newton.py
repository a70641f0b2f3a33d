r"""The pieces of Newton-based Safe ES (:class:`cbf_tune.core.fast_es.NewtonSafeES`).

Its parameters (:class:`NewtonParams`), its saved state (:class:`NewtonState`), and the
array operations of one step, shared with the averaged loop of the gain designer
(:mod:`cbf_tune.design.averaged`): the curvature regularization, the Riccati step, the
trust-region cap of the Newton step and the safety filter in the Newton metric.
Every formula is the one stated in :mod:`cbf_tune.core.fast_es`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ParameterError, ShapeError
from ..filters.base import FilterResult, SafetyFilter
from ..validation import finite_array, positive
from .params import ESParams
from .state import ESState

__all__ = [
    "ESTIMATORS",
    "METRICS",
    "NewtonParams",
    "NewtonState",
    "metric_filter",
    "regularize_curvature",
    "riccati_step",
    "spd_inverse",
    "trust_scale",
]

#: How Newton-based Safe ES estimates ∇J, ∇h (and ∇²J): the paper's demodulation with
#: Γ-compensation, or recursive least squares of the local model (:mod:`cbf_tune.core.rls`).
ESTIMATORS = ("rls", "demod")
#: The metric of the safety filter's correction: P⁻¹ (the Newton step's own) or ‖·‖₂.
METRICS = ("newton", "euclidean")


@dataclass(frozen=True, kw_only=True)
class NewtonParams(ESParams):
    """ESParams plus the constants of Newton-based Safe ES (:mod:`cbf_tune.core.fast_es`).

    Parameters
    ----------
    omega_h : float, optional
        Rate of the Hessian estimator ω_H [rad/s] (default ω_f).
    omega_r : float, optional
        Rate of the Riccati filter ω_r [rad/s] (default ω_H); dt·ω_r < 2 required.
        ``0`` keeps P at its designed start P₀ (a fixed preconditioner: no Hessian
        estimate is needed, so only the first-order frequency conditions apply; needs
        ``hessian0`` or the controller's ``initial_hessian``).
    curvature_floor : float
        Smallest curvature used [J per knob unit²] (absolute floor λ_lo); ≥ 0.
    max_condition : float
        Largest condition number of H_r: λ_lo ≥ max|λ|/max_condition (> 1).
    curvature_cap : float
        Largest curvature used λ_hi (default inf).
    hessian0 : sequence of sequences, optional
        Designed start Hessian (n × n, knob units of the controller): the Hessian estimator
        starts there and P₀ = H_r(hessian0)⁻¹. Without it Ĥ starts at 0 and P at the end of
        the warm-up from the estimate.
    estimator : {"rls", "demod"}
        ``"rls"`` (default): the local model fitted by recursive least squares at the rate
        ω_f (and the Hessian's at ω_H), no cross-talk between knobs and no demodulation
        gain; ``"demod"``: the paper's estimators, Γ-compensated.
    filter_metric : {"newton", "euclidean"}
        ``"newton"`` (default): the filter's correction is the smallest in the metric of
        P⁻¹, so on an active constraint the step is the projected Newton step and its
        fixed point is the constrained optimum (∇J ∥ ∇h); ``"euclidean"``: the smallest in
        ‖·‖₂, whose fixed point there is P∇J ∥ ∇h instead.
    max_speed : float
        Trust region of the nominal Newton step: ‖Δθ̂ ⊘ a‖₂ ≤ max_speed·ω_min·dt per step,
        i.e. θ̂ moves at most ``max_speed`` dither amplitudes per radian of the slowest
        dither (default inf: no cap).
    """

    omega_h: float | None = None
    omega_r: float | None = None
    curvature_floor: float = 0.0
    max_condition: float = 1e3
    curvature_cap: float = math.inf
    hessian0: tuple[tuple[float, ...], ...] | None = None
    estimator: str = "rls"
    filter_metric: str = "newton"
    max_speed: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        set_ = object.__setattr__
        if self.omega_h is not None:
            set_(self, "omega_h", positive("omega_h", self.omega_h))
        if self.omega_r is not None:
            set_(self, "omega_r", positive("omega_r", self.omega_r, allow_zero=True))
        if self.dt * self.rate_r >= 2.0:
            raise ParameterError(
                f"dt·omega_r = {self.dt * self.rate_r:.3g} >= 2: the discrete Riccati filter is "
                f"unstable; use omega_r < {2.0 / self.dt:.4g} rad/s"
            )
        floor = positive("curvature_floor", self.curvature_floor, allow_zero=True)
        set_(self, "curvature_floor", floor)
        mc = positive("max_condition", self.max_condition)
        if mc <= 1.0:
            raise ParameterError(f"max_condition must be > 1, got {mc:g}")
        set_(self, "max_condition", mc)
        cap = float(self.curvature_cap)
        if not cap > max(self.curvature_floor, 0.0):
            raise ParameterError(
                f"curvature_cap must exceed curvature_floor = {self.curvature_floor:g}, got {cap!r}"
            )
        set_(self, "curvature_cap", cap)
        if self.hessian0 is not None:
            H = finite_array("hessian0", self.hessian0)
            if H.ndim != 2 or H.shape[0] != H.shape[1]:
                raise ShapeError(f"hessian0 must be a square matrix (n × n), got shape {H.shape}")
            set_(self, "hessian0", tuple(tuple(float(x) for x in row) for row in H))
        for name, allowed in (("estimator", ESTIMATORS), ("filter_metric", METRICS)):
            if getattr(self, name) not in allowed:
                raise ParameterError(
                    f"{name} must be one of {', '.join(map(repr, allowed))}, got "
                    f"{getattr(self, name)!r}"
                )
        speed = float(self.max_speed)
        if not speed > 0:
            raise ParameterError(f"max_speed must be > 0 (inf: no cap), got {self.max_speed!r}")
        set_(self, "max_speed", speed)
        if self.estimator == "rls":
            for name, rate in (("omega_f", self.omega_f), ("omega_h", self.rate_h)):
                if self.dt * rate >= 1.0:
                    raise ParameterError(
                        f"dt·{name} = {self.dt * rate:.3g} >= 1: the least-squares forgetting "
                        f"factor 1 − dt·{name} must be in (0, 1); lower {name}"
                    )

    @property
    def rate_h(self) -> float:
        """ω_H [rad/s]."""
        return self.omega_f if self.omega_h is None else float(self.omega_h)

    @property
    def rate_r(self) -> float:
        """ω_r [rad/s]."""
        return self.rate_h if self.omega_r is None else float(self.omega_r)

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        if self.hessian0 is not None:
            d["hessian0"] = [list(r) for r in self.hessian0]
        return d


@dataclass(frozen=True, kw_only=True)
class NewtonState(ESState):
    """:class:`~cbf_tune.core.es.ESState` plus the Hessian estimate and the Riccati state.

    With ``estimator="rls"`` the ESState fields hold the least-squares model about θ̂
    (G_J = g_J, η_J = c_J, G_h = g_h, η_h = c_h: estimates of ∇J, J(θ̂), ∇h, h(θ̂)),
    ``cov`` its gain matrix R (B, 1 + n, 1 + n), and ``hess_params``/``hess_cov`` the
    quadratic model of J that gives Ĥ (when the Hessian is estimated).
    """

    H_hat: np.ndarray  # (B, n, n): demod: the raw demodulated estimate; rls: the fitted one
    P: np.ndarray  # (B, n, n)
    P_ready: bool
    cov: np.ndarray | None = None
    hess_params: np.ndarray | None = None
    hess_cov: np.ndarray | None = None


def regularize_curvature(
    H: np.ndarray, floor: float, max_condition: float, cap: float
) -> tuple[np.ndarray, np.ndarray]:
    """(H_r, λ_lo) for symmetric-ized matrices H (B, n, n): H_r = V·clip(|λ|, λ_lo, cap)·Vᵀ.

    λ_lo = max(floor, max|λ|/max_condition) per matrix (at least 1e-300).
    """
    Hs = 0.5 * (H + np.swapaxes(H, -1, -2))
    lam, V = np.linalg.eigh(Hs)
    mag = np.abs(lam)
    lo = np.maximum(np.maximum(floor, mag.max(axis=-1) / max_condition), 1e-300)
    lam_r = np.clip(mag, lo[..., None], cap)
    return np.einsum("...ij,...j,...kj->...ik", V, lam_r, V), lo


def spd_inverse(Hr: np.ndarray) -> np.ndarray:
    """Inverse of symmetric positive definite matrices (B, n, n) by eigendecomposition."""
    lam, V = np.linalg.eigh(Hr)
    return np.einsum("...ij,...j,...kj->...ik", V, 1.0 / lam, V)


def riccati_step(
    P: np.ndarray, Hr: np.ndarray, lo: np.ndarray, rate_dt: float, cap: float
) -> np.ndarray:
    """Euler step P + dt·ω_r(P − P·H_r·P); symmetrized; eigenvalues clipped to [1/cap, 1/λ_lo].

    ``rate_dt`` = dt·ω_r.
    """
    P = P + rate_dt * (P - P @ Hr @ P)
    lam, V = np.linalg.eigh(0.5 * (P + np.swapaxes(P, -1, -2)))
    lam = np.clip(lam, 1.0 / cap, 1.0 / lo[..., None])
    return np.einsum("...ij,...j,...kj->...ik", V, lam, V)


def trust_scale(d: np.ndarray, a: np.ndarray, limit: float) -> np.ndarray:
    """min(1, limit/‖d ⊘ a‖₂) per episode (B,): the factor that caps the nominal direction d.

    ``limit`` = max_speed·ω_min/(k·ω_f), so that dt·k·ω_f·‖d ⊘ a‖₂ ≤ max_speed·ω_min·dt.
    """
    if not math.isfinite(limit):
        return np.ones(d.shape[0])
    norm = np.linalg.norm(d / a, axis=1)
    return np.minimum(1.0, limit / np.maximum(norm, 1e-300))


def metric_filter(
    safety_filter: SafetyFilter,
    P: np.ndarray,
    d: np.ndarray,
    G_h: np.ndarray,
    eta_h: np.ndarray,
    c: float,
    *,
    m_plus: float,
    gain: float,
    theta_hat: np.ndarray | None = None,
) -> FilterResult:
    r"""The safety filter in the metric of P⁻¹: min vᵀP⁻¹v s.t. c·η_h + G_hᵀ(−d + v) ≥ 0,
    and the filter's bounds and rate limits (a box on v), exactly.

    ``safety_filter.solve(..., metric=P)`` (:meth:`~cbf_tune.filters.SafetyFilter.solve`):
    with P = LLᵀ (Cholesky) and v = L·z the problem is, exactly,

    .. math::  \min_z \|z\|^2 \ \text{s.t.}\ (L^\top g_{h,j})^\top z \ge
               g_{h,j}^\top d - c\,\eta_{h,j}, \qquad \ell \le L z \le u,

    the filter's own in z (d_z = L⁻¹d, G_h,z = G_h·L; the CBF rows normalized and
    M⁺-capped in z, so M⁺ caps (G_hᵀPG_h)⁻¹), with the box of the filter's bounds and rate
    limit on v, ℓ = max((lower − θ̂)/g + d, d − max_step/g), u = min((upper − θ̂)/g + d,
    d + max_step/g) (so lower ≤ θ̂ + g(−d + v) ≤ upper and |g(−d + v)| ≤ max_step), as hard
    rows ±L·z of a QP filter (never relaxed: the "slack" policy slackens only the CBF
    rows; :mod:`cbf_tune.filters.problem`). Without bounds it is the filter's own problem
    for L⁻¹d and G_h·L, and v = L·z. ``theta_hat`` (B, n) is needed
    with bounds or rate limits. Shapes: P (B, n, n), d (B, n), G_h (B, m, n), eta_h (B, m).
    """
    th = theta_hat if safety_filter.uses_theta else None
    return safety_filter.solve(d, G_h, eta_h, c, m_plus=m_plus, theta_hat=th, gain=gain, metric=P)

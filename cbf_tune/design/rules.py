r"""The gain rules: from local model quantities (a model or a probe) to (a, k, ω, ω_f, c, M⁺, W).

Everything is in the controller's scaled units (:class:`~cbf_tune.core.scaling.Scaling`).
Notation: β = dt·ω_f, g = dt·k·ω_f (the Euler gain of θ̂), Γ the demodulation gains
(:mod:`cbf_tune.core.demod`), λ(·) eigenvalues.

The averaged loop and its stability
-----------------------------------
Linearized about a minimizer, with G tracking Γ⊙∇J through its filter, each eigenmode μ
of the loop matrix (``"safe"``: Γ^½∇²JΓ^½; ``"compensated"``: ∇²J; ``"newton"``: P∇²J)
obeys e' = e − g·G, G' = (1 − β)G + βμe, whose poles z² − (2 − β)z + 1 − β + βgμ = 0 lie
inside the unit circle iff g·μ < 1 (for 0 < β < 2): the **Euler limit** k·ω_f·dt·μ < 1.
The rules keep g·μ_max ≤ ``euler`` (default 0.5, a factor 2) over the whole path. In
continuous time the same loop has natural frequency ω_n = ω_f·√(kμ); averaging (the
theory behind ES) needs θ̂ to move slower than the dither, so ω_n ≤ ω_min/``separation``
(default 3). Where the filter is active the barrier value obeys the same loop with μ = c_eff
(c for compensated estimates; c·∇hᵀΓ∇h/∇hᵀΓ²∇h for the paper's): c is chosen so that
k·c_eff = ``barrier_damping`` (default ¼: the critically damped approach, no overshoot
into the unsafe side), and the barrier loop then also meets the Euler and separation limits.

The other rules
---------------
* **Speed**: while θ̂ moves, η (a low-pass) lags J, and J − η carries the trend
  J̇/ω_f; demodulated by (2/a)·sin ω_i t it is an error at the dither frequency that the
  G filter does not remove, and θ̂'s response to it acts as an extra dither. The rule
  bounds the speed of θ̂ along the gradient, k·ω_f·∇Jᵀd/‖∇J‖ (d the nominal direction:
  Γ⊙∇J, ∇J or P∇J; J̇ = k·ω_f·∇Jᵀd), in dither amplitudes per radian of the slowest
  dither: k·ω_f·∇Jᵀd/(‖∇J‖·a·ω_min) ≤ ``speed``. Measured (pRad, 100 episodes,
  compensated): designs up to 4 ended safe and converged, one at 5.8 diverged in a third
  of the episodes; the default ``speed`` = 2 keeps a factor 3. It binds far from the
  optimum, where ‖∇J‖ is large.
* **Frequencies**: candidate sets (:func:`choose_frequencies`: the given ratios if
  collision-free, consecutive odd integers, or for Newton
  :func:`~cbf_tune.core.demod.non_resonant_ratios`), scaled so that ω_max·dt = ``omega_dt``
  unless ``omega_max`` caps them; each is tried with each ω_f candidate.
* **ω_f** ≤ ``ripple``·Δ₁, Δ₁ = min|ω_i − ω_j| (the default 1 attenuates the ripple of the
  demodulated gradient at the slowest beat by at least 1/√2), Γ_min ≥ ``min_gamma`` for the
  compensated controllers; the candidates ``ripple``·Δ₁·{1, ½, ¼} are tried and the one
  with the fewest predicted steps kept. The ripple also biases the barrier rate: the
  filter constrains Ĝ_h, whose ripple correlates with the correction, so while the filter
  is active h does not fall at exactly c·k·ω_f (``cbf-tune reproduce tuning``, section on
  Γ compensation, measures 0.56 to 1.16 × c·k·ω_f over its four cases);
  ``ripple`` = 0.25 is the choice when Theorem 2's rate matters.
* **a** is the largest amplitude whose dither dip of h, a·Σ|∂ᵢh| + ½a²·max(0, −λ_min(∇²h)),
  stays within ``dip`` below max(h, 0) at every point of the paths from safe starts (a safe
  start never measures h < −dip) and above ``h_floor`` on the paths from unsafe starts,
  capped at ``a_max``.
* **Spread**: designed from random starts (``cbf-tune design --start random``), a also
  meets the same dip at all but a fraction ``spread_quantile`` (1 %) of 400 more safe
  starts drawn from the same spread with another seed (:func:`spread_amplitude`): the
  design's few starts do not know the start nearest a steep barrier, and the dither's dip
  during the warm-up (θ̂ still, so no barrier can help) is the amplitude's alone.
* **Noise** (white, σ_J per measurement): the demodulated gradient has noise
  σ_G = (σ_J/a)·√(2β/(2 − β)) per knob; a mode with Euler gain g·p (p = 1 for gradient ES,
  P's eigenvalue for Newton) then sits at an excess E[J] − J* = g·p·σ_J²/(2a²). With
  ``J_noise`` given, g (gradient ES) or P's largest eigenvalue 1/λ_lo (Newton) is limited
  so that r modes (r = rank of ∇²J) stay within it.
* **Signal vs noise**: SNR_q = ‖Γ⊙∇q‖/(σ_G·√n) at the starts, σ_G as above; the filter
  acts on Ĝ_h, so candidates with SNR_h < ``snr_h`` (default 5) rank last (measured on
  steering: a design with SNR_h ≈ 3 let I_c fall below its start value while η_h < 0,
  because Ĝ_h pointed the wrong way).
* **M⁺** = ``m_plus_factor``/min‖Γ⊙∇h‖² over the path: the cap binds only where G_h is
  ten times smaller than anywhere the loop goes; then lowered with the trust radius
  (next item), never below 1/min‖Γ⊙∇h‖² (so the law stays the exact CBF-QP on the path).
* **Trust radius and M⁺ together** (:func:`trust_region`; the paper has neither, its
  θ̂ moves at any speed). ρ = ``trust``·max(max_path g‖−d + v‖, g_speed), with g = dt·k·ω_f,
  d the nominal direction and v the law (with the dither margin) evaluated on the exact
  path quantities, g_speed = ``speed``·a·ω_min·dt the speed rule's step: the cap never
  binds on the designed path (the prediction is unchanged) and bounds every step off it.
  The safety term obeys, for any G_h, ‖v‖ = min{‖G_h‖⁻¹, M⁺‖G_h‖}·max{G_JᵀG_h − c·η̃_h, 0}
  ≤ ‖G_J‖ + c·|η̃_h|·√M⁺ (the min is largest, √M⁺, at ‖G_h‖ = M⁺^(−½)), so with
  M⁺ ≤ (ρ/(g·c·h_s))², h_s = max(``dip``, largest |h| at an unsafe path point), the
  barrier's part of a step is within the cap's worth of motion wherever |η̃_h| ≤ h_s,
  however flat the estimate of ∇h (the runaway of an unsafe start with a vanishing G_h).
* **Dither margin** κ (``ESParams.dither_margin``, :mod:`cbf_tune.core.trust`): the law
  is given η_h − max{κ·Σᵢaᵢ|G_h,ᵢ| − ``dip``, 0} (``ESParams.dip_allowance`` = ``dip``),
  so the dithered setting, not only θ̂, stays above −``dip``.
  κ = ``dither``·(1 + max_path ½·a·n·max(0, −λ_min(∇²h))/Σᵢ|∂ᵢh|): the first-order dip
  a·Σ|∂h| plus the curvature part of the amplitude rule's dip, in units of the
  first-order term, capped at 3 (the controllers divide the paper's G_h by Γ
  themselves). ``dither`` = 0 gives the paper's untightened law.
* **Warm-up** W = max(⌈ln(1/settle)/β⌉, one period of the slowest dither) (Newton without
  a designed Hessian: also ⌈ln(1/settle)/(dt·ω_H)⌉).
* **Newton**: ω_H = min(ω_f, Δ/2) with Δ the smallest gap of {ω_i} ∪ {2ω_i, ω_i ± ω_j};
  ω_r = ω_H; k from the same Euler, separation and speed limits with μ = λ(P₀∇²J) along
  the path; max_condition ∈ {10, 100} is a candidate like ω_f. The demodulated
  Hessian carries a ripple 8‖∇J‖/a at beats as slow as the smallest gap Δ; where its
  ratio to ‖∇²J‖ (after the ω_H filter) exceeds ``hessian_ripple`` on the path, the
  estimate cannot be followed there and ω_r is set so that P moves less than 5 % from the
  designed P₀ over the horizon (a designed start Hessian is then required).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.demod import check_frequencies, demod_gain, non_resonant_ratios
from ..core.fast_es import regularize_curvature, spd_inverse
from ..errors import ParameterError
from .quantities import LocalData

__all__ = [
    "DesignLimits",
    "Margin",
    "choose_frequencies",
    "direction_norm",
    "dither_margin_weight",
    "hessian_ripple",
    "local_rates",
    "margins_table",
    "signal_to_noise",
    "start_inverse",
    "trust_region",
]


@dataclass(frozen=True, kw_only=True)
class DesignLimits:
    """The stated margins of the gain rules (module docstring), all in scaled units.

    Attributes
    ----------
    euler : float
        Largest Euler number k·ω_f·dt·μ along the path (limit 1).
    separation : float
        Smallest ω_min/ω_n.
    speed : float
        Largest speed of θ̂ along the gradient in dither amplitudes per radian of the
        slowest dither, k·ω_f·∇Jᵀd/(‖∇J‖·a·ω_min) (d the nominal direction).
    barrier_damping : float
        k·c_eff (¼ = critically damped barrier approach).
    dip : float
        Largest dither dip of h below max(h, 0) at safe path points [units of h].
    h_floor : float
        Measured h must stay above this where the path is unsafe (−inf: no floor).
    J_noise : float or None
        Allowed noise-driven excess of J [units of J]; None: no noise rule.
    a_max : float
        Largest dither amplitude [scaled units].
    omega_dt : float
        ω_max·dt of the chosen frequencies.
    omega_max : float or None
        Largest allowed dither frequency [rad/s] (a machine's actuator bandwidth).
    min_gamma : float
        Smallest demodulation gain accepted by the compensated controllers.
    ripple : float
        Largest ω_f/Δ₁ (Δ₁ = min|ω_i − ω_j|, the slowest ripple of the demodulated gradient).
    settle : float
        Warm-up: the estimators' start-up transient decays below this fraction.
    m_plus_factor : float
        M⁺·min‖Γ⊙∇h‖² along the path.
    snr_h : float
        Smallest signal-to-noise of the demodulated ∇h at the starts (the filter acts on it).
    hessian_ripple : float
        Newton: largest ripple-to-signal of the demodulated Hessian for the Riccati filter to
        follow it; above, P stays near its designed start.
    trust : float
        Trust radius over the largest step of the designed path (> 1; inf: no cap, the
        paper's unbounded step).
    spread_quantile : float
        Fraction of the safe starts sampled from a design's spread whose dither dip may
        exceed ``dip`` (:func:`spread_amplitude`).
    dither : float
        Weight of the dither margin (1: the applied setting kept safe to first order and
        the design's curvature; 0: the paper's untightened barrier).
    """

    euler: float = 0.5
    separation: float = 3.0
    speed: float = 2.0
    barrier_damping: float = 0.25
    dip: float = 0.01
    h_floor: float = -math.inf
    J_noise: float | None = None
    a_max: float = 0.05
    omega_dt: float = 0.8
    omega_max: float | None = None
    min_gamma: float = 0.3
    ripple: float = 1.0
    settle: float = 0.05
    m_plus_factor: float = 100.0
    hessian_ripple: float = 0.3
    snr_h: float = 5.0
    trust: float = 2.0
    dither: float = 1.0
    spread_quantile: float = 0.01

    def __post_init__(self) -> None:
        for name in (
            "euler", "separation", "speed", "barrier_damping", "dip", "a_max", "omega_dt",
        ):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ParameterError(f"design limit {name} must be a positive number, got {v!r}")
        if self.euler >= 1.0:
            raise ParameterError(f"euler must be < 1 (the Euler limit itself), got {self.euler}")
        if self.omega_dt >= math.pi / 2:
            raise ParameterError(
                f"omega_dt = {self.omega_dt} leaves 2ω_max·dt ≥ π (the Hessian terms alias); "
                f"use < {math.pi / 2:.3f}"
            )
        if not 0 < self.settle < 1:
            raise ParameterError(f"settle must be in (0, 1), got {self.settle}")
        if not (isinstance(self.trust, int | float) and self.trust > 1):
            raise ParameterError(
                f"design limit trust must be > 1 (the cap over the path's largest step; inf: "
                f"no cap), got {self.trust!r}"
            )
        if not (isinstance(self.spread_quantile, int | float) and 0 <= self.spread_quantile < 1):
            raise ParameterError(
                f"design limit spread_quantile must be in [0, 1), got {self.spread_quantile!r}"
            )
        if not (isinstance(self.dither, int | float) and 0 <= self.dither < math.inf):
            raise ParameterError(
                f"design limit dither must be >= 0 (1: tightened by the dither; 0: the "
                f"paper's barrier), got {self.dither!r}"
            )


@dataclass(frozen=True)
class Margin:
    """One row of the design table: a margin, its value, its limit and whether it holds.

    ``applies=False``: the margin does not apply to this design (``note`` says why); the
    table shows it as "n/a", and it never fails (``ok`` is True)."""

    name: str
    value: float
    limit: float
    ok: bool
    kind: str = "≤"
    note: str = ""
    binding: bool = field(default=False, compare=False)
    applies: bool = True

    @classmethod
    def at_most(cls, name: str, value: float, limit: float, *, rel: float = 0.0, **kw) -> Margin:
        """The margin value ≤ limit·(1 + rel) (``rel``: room for the rounding of a value the
        design set exactly at its limit)."""
        return cls(name, float(value), limit, bool(value <= limit * (1 + rel)), **kw)

    @classmethod
    def at_least(cls, name: str, value: float, limit: float, *, rel: float = 0.0, **kw) -> Margin:
        """The margin value ≥ limit·(1 − rel)."""
        return cls(name, float(value), limit, bool(value >= limit * (1 - rel)), kind="≥", **kw)


def choose_frequencies(
    n: int,
    dt: float,
    limits: DesignLimits,
    *,
    omegas: Any = None,
    hessian: bool = False,
    search: bool = True,
) -> list[tuple[np.ndarray, str]]:
    """Candidate dither frequency sets [rad/s], each with how it was chosen.

    All are scaled to ω_max = min(omega_dt/dt, omega_max). Given ``omegas``: their ratios
    when collision-free (first order; for Newton also the Hessian's conditions). Newton:
    the non-resonant integer ratios. Gradient ES also tries consecutive odd integers
    (2j + 1, …, 2j + 2n − 1) for j = n − 1, …, 2n − 1 — every sum, difference and double
    of odd numbers is even, so they never collide at first order, and a larger j raises
    ω_min/ω_max (a faster speed limit) at the price of a smaller Δ₁ (a slower ω_f).
    ``search=False`` keeps only the given ratios when they are collision-free.
    """
    w_top = limits.omega_dt / dt
    if limits.omega_max is not None:
        w_top = min(w_top, float(limits.omega_max))
    out: list[tuple[np.ndarray, str]] = []
    if omegas is not None:
        w = np.asarray(omegas, dtype=float)
        if w.shape != (n,):
            raise ParameterError(f"omegas must have {n} entries, got {w.shape}")
        if check_frequencies(w, dt).ok(hessian=hessian):
            out.append((w * (w_top / w.max()), "given ratios, scaled to ω_max"))
            if not search:
                return out
    if hessian:
        r = np.asarray(non_resonant_ratios(n, hessian=True), dtype=float)
        out.append((r * (w_top / r.max()), f"non-resonant ratios {tuple(int(x) for x in r)}"))
        return out
    for j in range(max(n - 1, 0), 2 * n):
        r = 2.0 * np.arange(j, j + n) + 1.0
        out.append((r * (w_top / r.max()), f"odd ratios {tuple(int(x) for x in r)}"))
    return out


def min_beat(omegas: np.ndarray) -> float:
    """Δ₁ = min |ω_i − ω_j| [rad/s] (inf for one knob): the slowest ripple of G."""
    w = np.sort(np.asarray(omegas, dtype=float))
    return float(np.diff(w).min()) if w.size > 1 else math.inf


def local_rates(
    algo: str,
    H_J: np.ndarray,
    grad_h: np.ndarray,
    gamma: np.ndarray,
    *,
    P0: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Loop eigenvalue μ_max and the barrier factor ρ = c_eff/c at each point.

    Parameters
    ----------
    algo : {"safe", "compensated", "newton"}
    H_J : (P, n, n)
    grad_h : (P, m, n)
    gamma : (n,)
    P0 : (n, n) or (P, n, n), optional
        Newton's preconditioner (default: the regularized inverse at each point, μ = 1).

    Returns
    -------
    mu_max : (P,)
        Largest eigenvalue of the loop matrix (≥ 0; negative curvature is not a limit).
    rho : (P,)
        c_eff/c: 1 for compensated estimates; ∇hᵀΓ∇h/∇hᵀΓ²∇h ≥ 1 for the paper's (first
        metric).
    """
    H = 0.5 * (H_J + np.swapaxes(H_J, 1, 2))
    if algo == "safe":
        sg = np.sqrt(gamma)
        mu = np.linalg.eigvalsh(sg[:, None] * H * sg[None, :]).max(axis=1)
        gh = grad_h[:, 0, :]
        num = np.einsum("pi,i,pi->p", gh, gamma, gh)
        den = np.einsum("pi,i,pi->p", gh, gamma**2, gh)
        rho = np.where(den > 0, num / np.where(den > 0, den, 1.0), 1.0 / gamma.min())
    elif algo == "compensated":
        mu = np.linalg.eigvalsh(H).max(axis=1)
        rho = np.ones(H.shape[0])
    elif algo == "newton":
        if P0 is None:
            mu = np.ones(H.shape[0])
        else:
            Pb = np.broadcast_to(P0, H.shape)
            L = np.linalg.cholesky(0.5 * (Pb + np.swapaxes(Pb, 1, 2)))
            mu = np.linalg.eigvalsh(np.swapaxes(L, 1, 2) @ H @ L).max(axis=1)
        rho = np.ones(H.shape[0])
    else:
        raise ParameterError(f"unknown algo {algo!r}")
    return np.maximum(mu, 0.0), rho


def dither_dip(a: float, grad_h: np.ndarray, H_h: np.ndarray) -> np.ndarray:
    """a·Σ|∂ᵢh| + ½a²·max(0, −λ_min(∇²h)) per point and metric, shape (P, m)."""
    s1 = np.abs(grad_h).sum(axis=-1)
    lam_min = np.linalg.eigvalsh(0.5 * (H_h + np.swapaxes(H_h, -1, -2)))[..., 0]
    return a * s1 + 0.5 * a * a * grad_h.shape[-1] * np.maximum(0.0, -lam_min)


def dip_room(h: np.ndarray, limits: DesignLimits, safe_origin: Any = None) -> np.ndarray:
    """Room for the dither dip at each point (P, m), ≥ 0.

    On the path of a safe start (``safe_origin`` True, the default) the measured h may dip
    at most ``dip`` below max(h, 0); on the path of an unsafe start it must stay above
    ``h_floor`` (the hard floor of the machine).
    """
    so = np.ones(h.shape[0], dtype=bool) if safe_origin is None else np.asarray(safe_origin)
    so = so.reshape((-1,) + (1,) * (h.ndim - 1))
    room = np.where(so, limits.dip + np.maximum(h, 0.0), h - limits.h_floor)
    return np.maximum(room, 0.0)


def max_amplitude(
    h: np.ndarray,
    grad_h: np.ndarray,
    H_h: np.ndarray,
    limits: DesignLimits,
    safe_origin: Any = None,
) -> float:
    """Largest a whose dither dip meets ``dip`` (safe points) and ``h_floor`` (unsafe points).

    Solves a·S₁ + ½a²·n·C₂ ≤ room per point (room = dip + h where h ≥ 0, h − h_floor where
    h < 0) for the largest a, then takes the minimum over points and ``a_max``.
    """
    n = grad_h.shape[-1]
    s1 = np.abs(grad_h).sum(axis=-1)
    lam_min = np.linalg.eigvalsh(0.5 * (H_h + np.swapaxes(H_h, -1, -2)))[..., 0]
    c2 = 0.5 * n * np.maximum(0.0, -lam_min)
    room = dip_room(h, limits, safe_origin)
    with np.errstate(divide="ignore", invalid="ignore"):
        quad = np.where(
            c2 > 0,
            (-s1 + np.sqrt(s1 * s1 + 4 * c2 * room)) / (2 * np.where(c2 > 0, c2, 1.0)),
            np.where(s1 > 0, room / np.where(s1 > 0, s1, 1.0), math.inf),
        )
    return float(min(limits.a_max, np.nanmin(quad)))


def spread_amplitude(spread: LocalData, limits: DesignLimits) -> float:
    """The amplitude rule on a sample of starts from the design's spread (module docstring).

    At each safe sampled start the largest a whose dip a·S₁ + ½a²·n·C₂ stays within
    ``dip`` + h (as :func:`max_amplitude`); the result is the ``spread_quantile`` quantile
    of those, so that fraction of such starts may dip further (a start arbitrarily near
    a steep barrier would otherwise force a → 0). inf if no sampled start is safe.
    """
    safe = spread.h.min(axis=1) >= 0
    if not safe.any():
        return math.inf
    per = [
        max_amplitude(spread.h[i : i + 1], spread.grad_h[i : i + 1], spread.H_h[i : i + 1],
                      limits)
        for i in np.flatnonzero(safe)
    ]  # fmt: skip
    return float(np.quantile(per, limits.spread_quantile))


def gains_for(omegas: np.ndarray, omega_f: float, dt: float) -> np.ndarray:
    """Γ for the frequencies (shorthand)."""
    return demod_gain(omegas, omega_f, dt)


def warmup_steps(omega_f: float, dt: float, omegas: np.ndarray, settle: float) -> int:
    """W = max(⌈ln(1/settle)/β⌉, ⌈2π/(ω_min·dt)⌉)."""
    beta = omega_f * dt
    return int(
        max(math.ceil(math.log(1.0 / settle) / beta), math.ceil(2 * math.pi / (omegas.min() * dt)))
    )


def start_inverse(hessian0, kappa, origin, n_points) -> np.ndarray | None:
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


def hessian_ripple(path, a, w, wh, fc) -> float:
    """Ripple-to-signal of the demodulated Hessian: 8‖∇J‖/(a‖∇²J‖)·|LPF_H(Δ)| (path max).

    The first-order term a·∂_kJ·sin ω_k t times N_ii ~ (8/a²)cos 2ω_i t is a ripple of
    amplitude (8/a)|∂J| in Ĥ at beats as slow as the smallest gap Δ of the frequency set,
    attenuated by the Hessian filter to ω_H/√(ω_H² + Δ²).
    """
    gn = np.linalg.norm(path.grad_J, axis=1)
    hn = np.abs(np.linalg.eigvalsh(path.H_J)).max(axis=1)
    att = wh / math.hypot(wh, fc.min_gap)
    return float(np.max(8 * gn / (a * np.maximum(hn, 1e-300))) * att)


def nominal_direction(algo, path, gam, P0, kappa=None) -> np.ndarray:
    """d at each path point (P, n): Γ⊙∇J (safe), ∇J (compensated), P∇J (Newton)."""
    g = path.grad_J
    if algo == "safe":
        return g * gam
    if algo == "newton":
        if P0 is None:
            Hr, _ = regularize_curvature(path.H_J, 0.0, kappa or 1e3, math.inf)
            P0 = spd_inverse(Hr)
        return np.einsum("pij,pj->pi", P0, g)
    return g


def dither_margin_weight(algo, path, gam, a, limits) -> float:
    """κ of the module docstring ("Dither margin"): 0 when ``limits.dither`` is 0."""
    if limits.dither == 0:
        return 0.0
    n = path.grad_h.shape[-1]
    s1 = np.abs(path.grad_h).sum(axis=-1)
    lam_min = np.linalg.eigvalsh(0.5 * (path.H_h + np.swapaxes(path.H_h, -1, -2)))[..., 0]
    curv = 0.5 * a * n * np.maximum(0.0, -lam_min)
    ratio = float(np.max(curv / s1, initial=0.0, where=s1 > 0))
    kappa = limits.dither * (1.0 + ratio)
    return float(min(kappa, 3.0 * limits.dither))


def trust_region(algo, dt, k, wf, c, a, w, path, gam, P0, m_plus, kappa, limits, margin_k):
    """(ρ, M⁺, note) of the module docstring ("Trust radius and M⁺ together").

    ``m_plus``: the M⁺ of the ∇h rule; ``margin_k``: the dither margin weight κ; ``kappa``
    Newton's condition limit. Returns ρ = inf and M⁺ unchanged when ``limits.trust`` is inf.
    """
    from ..filters import law

    if not math.isfinite(limits.trust):
        return math.inf, m_plus, None
    g = dt * k * wf
    d = nominal_direction(algo, path, gam, P0, kappa)
    gh = path.grad_h[:, 0, :] * (gam if algo == "safe" else 1.0)
    # the controllers' margin weights a ⊘ Γ (paper's estimates) undo Γ: a·|∇h|
    dip = margin_k * (np.abs(path.grad_h[:, 0, :]) @ np.broadcast_to(a, (gh.shape[1],)))
    dip = dip - limits.dip
    eta = path.h[:, 0] - np.maximum(dip, 0.0)
    v, _ = law.correction(d, gh, eta, c, m_plus, law.NUMPY)
    path_step = float(np.max(np.linalg.norm(g * (v - d), axis=1), initial=0.0))
    speed_step = limits.speed * a * float(w.min()) * dt
    rho = limits.trust * max(path_step, speed_step)
    h_s = max(limits.dip, float(np.max(-path.h, initial=0.0)))
    cap = (rho / (g * max(c, 1e-300) * h_s)) ** 2
    ghn = np.einsum("pi,pi->p", gh, gh)
    exact = 1.0 / max(float(ghn[ghn > 0].min()) if (ghn > 0).any() else 1.0, 1e-300)
    note = None
    if cap < m_plus:
        m_new = max(cap, exact)
        note = (
            f"M⁺ lowered from {m_plus:.3g} to {m_new:.3g} with the trust radius ρ = {rho:.3g}"
            + ("" if cap >= exact else " (held at 1/min‖Γ∇h‖² so the law is exact on the path)")
        )
        m_plus = m_new
    return rho, m_plus, note


def direction_norm(algo, path, gam, P0, kappa=None) -> float:
    """max over the path of ∇Jᵀd/‖∇J‖: the speed of θ̂ along the gradient per unit k·ω_f.

    d = Γ⊙∇J (safe), ∇J (compensated), P∇J (Newton; without a designed P₀, P = H_r⁻¹ of
    the local Hessian, as it would track the estimate). J̇ = k·ω_f·∇Jᵀd is what leaks
    through J − η into the demodulated gradient, so motion along directions where J does
    not change (the null directions of P's large eigenvalues) does not count.
    """
    g = path.grad_J
    d = nominal_direction(algo, path, gam, P0, kappa)
    gn = np.linalg.norm(g, axis=1)
    proj = np.einsum("pi,pi->p", g, d) / np.where(gn > 0, gn, 1.0)
    return float(np.max(np.abs(proj)))


def signal_to_noise(w, wf, dt, a, start: LocalData, noise_J, noise_h) -> tuple[float, float]:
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


def margins_table(algo, dt, w, cand, a, path, limits, noise_J, fc, safe_origin) -> list[Margin]:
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
        # a fixed P (ω_r = 0) estimates no Hessian: NewtonSafeES then checks the first-order
        # conditions only (fc.ok(hessian=False)), and so does this table
        fixed = p.rate_r == 0.0
        out.append(
            Margin(
                "frequency collisions (Hessian)",
                len(fc.second_order),
                0,
                fixed or not fc.second_order,
                applies=not fixed,
                note="P fixed, ω_r = 0: no Hessian is estimated" if fixed else "",
            )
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
    wn = wf * math.sqrt(k * mu)
    sp = k * wf * cand["d_max"] / (a * float(w.min()))
    kce = k * c * rho
    out += [
        Margin.at_most(
            "Euler k·ω_f·dt·μ_max (path)",
            eul,
            limits.euler,
            rel=1e-9,
            binding=cand["bind"].startswith("Euler"),
        ),
        Margin.at_least(
            "separation ω_min/ω_n (path)",
            float(w.min()) / wn,
            limits.separation,
            rel=1e-9,
            binding=cand["bind"].startswith("separation"),
        ),
        Margin.at_most(
            "speed k·ω_f·∇Jᵀd/(‖∇J‖·a·ω_min) (path)",
            sp,
            limits.speed,
            rel=1e-9,
            binding=cand["bind"].startswith("speed"),
        ),
        Margin.at_most("barrier loop k·c_eff", kce, limits.barrier_damping, rel=1e-9),
        Margin.at_most("barrier loop Euler k·ω_f·dt·c_eff", beta * kce, limits.euler),
    ]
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
        out.append(Margin.at_least("SNR of G_J at the start", snr_J, 1.0))
    if math.isfinite(snr_h):
        out.append(Margin.at_least("SNR of G_h at the start", snr_h, limits.snr_h))
    if noise_J > 0:
        if limits.J_noise is not None:
            gp = dt * k * wf * (1.0 if algo != "newton" else 1.0 / max(p.curvature_floor, 1e-300))
            exc = w.size * gp * noise_J**2 / (2 * a * a)
            out.append(
                Margin.at_most(
                    "noise excess of J (scaled)",
                    exc,
                    limits.J_noise,
                    rel=1e-9,
                    binding=cand["bind"].startswith("noise"),
                )
            )
    settle = (1 - beta) ** p.warmup_steps
    out.append(Margin.at_most("warm-up settle (1−β)^W", settle, limits.settle))
    return out

r"""Faster Safe ES beside the paper's: Γ-compensated estimates, and Newton-based Safe ES.

Both controllers keep the paper's dither and protocol (:mod:`cbf_tune.core.es`, the same
``ask``/``tell``, batched episodes, the same safety-filter objects) and change what is
estimated and what the estimates are used for.

Notation: β = dt·ω_f; s_i = sin(ω t_i) (per knob); S_i = a⊙s_i; M, N and the demodulation
gains Γ (per knob) and Γ_H (per Hessian entry) as in :mod:`cbf_tune.core.demod`; ⊘ is
element-wise division; g = dt·k·ω_f.

Exact discretization
--------------------
Steps i = 0, 1, …, t_i = i·dt; explicit Euler, every right-hand side evaluated at the old
state of step i.

* ``ask`` returns θ_i = θ̂_i + S_i; ``tell`` takes J_i = J(θ_i), h_i = h(θ_i).
* Warm-up: for i < ``warmup_steps``, k = 0 (θ̂ stays; the filter is not evaluated).
* Estimates (ĝ_J, ĝ_h, η̂_h) of ∇J, ∇h and h at θ̂, from the old state:

  - paper's estimators (``CompensatedSafeES``; Newton with ``estimator="demod"``), eqs.
    gj_dyn–etah_dyn: first tell η_J ← J_0, η_h ← h_0, G_J = G_h = 0; then
    G_J ← G_J + β((J_i − η_J)M_i − G_J), η_J ← η_J + β(J_i − η_J), the same for G_h, η_h.
    Compensated: ĝ_J = G_J ⊘ Γ, ĝ_h = G_h ⊘ Γ (each row), η̂_h = η_h; these average to
    ∇J and ∇h instead of Γ⊙∇J, Γ⊙∇h (:func:`~cbf_tune.core.demod.demod_gain`). With
    ``decoding="instantaneous"`` (after the warm-up): ĝ_J = R_i⁻¹G_J, ĝ_h = R_i⁻¹G_h
    (each row), R_i of :func:`~.decoding.unit_response` at the same step; with
    ``track_reference=True`` the η update gains + ĝ_Jᵀ·Δθ̂_i, + ĝ_h·Δθ̂_i (section "Γ
    compensation and Theorem 2's rate").
  - least squares (Newton with ``estimator="rls"``, the default): the local linear model
    q ≈ c_q + g_qᵀS of J and of each h_j, fitted by recursive least squares with
    forgetting 1 − β, its reference moved with θ̂ (:mod:`cbf_tune.core.rls`, exact
    recursion there); ĝ_J = g_J, ĝ_h = g_h, η̂_h = c_h. No demodulation gain, and no
    ripple from the other knobs' dither (a frozen θ̂ on a quadratic signal is fitted
    exactly).
* Nominal direction d: ``CompensatedSafeES`` d = ĝ_J; ``NewtonSafeES`` d = σ·P·ĝ_J with
  the trust-region factor σ = min(1, ``max_speed``·ω_min/(k·ω_f·‖P·ĝ_J ⊘ a‖₂)) (so the
  nominal step moves θ̂ by at most ``max_speed``·ω_min·dt dither amplitudes).
* Filter: v = filter.solve(d, ĝ_h, η̂_h, c, gain = g), the correction of the CBF condition
  c·η̂_h + ĝ_hᵀ(−d + v) ≥ 0 (closed form or QP: any
  :class:`~cbf_tune.filters.SafetyFilter`), the smallest in ‖·‖₂; Newton with
  ``filter_metric="newton"`` (the default): the smallest in vᵀP⁻¹v with the filter's
  bounds and rate limit held exactly (:func:`~cbf_tune.core.newton.metric_filter`, where
  the transformed problem is stated), so on an active constraint the step is
  −g·P(ĝ_J − λĝ_h), whose fixed point is the constrained optimum ∇J = λ∇h.
* θ̂ ← θ̂ + g·(−d + v); then the estimators take J_i, h_i (and the least-squares models
  move their reference by the same step).

Γ compensation and Theorem 2's rate
-----------------------------------
With uniform Γ the compensated law is the paper's law with k/Γ and c·Γ²; with unequal Γ_i
the paper's averaged estimates tilt the barrier condition, and compensation removes the
tilt: in the averaged loop (estimates replaced by Γ⊙∇J(θ̂), Γ⊙∇h(θ̂), h(θ̂)) an active
linear barrier decays as h_{i+1} = (1 − c·g)·h_i. With the paper's estimators two
biases the averaged loop does not have remain: the **demodulation ripple** (at a frozen θ̂
the estimates of a linear signal are exactly G_i = R_i·∇J and R_i·∇h with one matrix R_i,
:func:`~.decoding.unit_response`, mean diag Γ) and the **motion ripple** (η lags J(θ̂),
h(θ̂) by about their rate of change over ω_f, a ripple at ω_i common to both estimates).

Two opt-in options of :class:`CompensatedSafeES` remove them: ``decoding="instantaneous"``
takes ĝ = R_i⁻¹·G (the exact decoding of a linear signal at a frozen θ̂) in place of G ⊘
Γ, and ``track_reference=True`` moves the reference after each step, η_J ← η_J + ĝ_Jᵀ·Δθ̂,
η_h ← η_h + ĝ_h·Δθ̂ (after the estimators' own update, with the estimates the step used).
Both are refused when R_i comes within :data:`MIN_GAIN` of singular after the warm-up
(:func:`~.decoding.min_response`). The moving reference closes a loop through the
estimates (with the filter inactive, η_J's error e = J(θ̂) − η_J obeys
e ← (1 − β)e + g·ĝ_Jᵀ(ĝ_J − ∇J), and ĝ_J − ∇J carries e·M), so with noise it can
diverge: the options are off by default. The rates each variant reaches, and where the
options diverge, are measured by the tuning study (``cbf-tune reproduce tuning``,
section "Γ compensation"; :mod:`cbf_tune.comparisons.studies.tuning.gamma`).

Newton-based Safe ES
--------------------
After Ghaffari, Krstić & Nešić, "Multivariable Newton-based extremum seeking",
Automatica 48(8), 2012, discretized the same way.

* Hessian estimate Ĥ (only when P adapts, ω_r > 0): ``demod``: Ĥ ← Ĥ + dt·ω_H((J_i −
  η_J)N_i − Ĥ) from Ĥ = Γ_H ⊙ ``hessian0`` (or 0), compensated and symmetrized
  H_c = ½(Ĥ ⊘ Γ_H + (Ĥ ⊘ Γ_H)ᵀ); ``rls``: the quadratic model c + gᵀS + ½SᵀHS of J fitted
  by least squares with forgetting 1 − dt·ω_H (its H starts at ``hessian0``), H_c = H.
* Regularized curvature: H_r = V·diag(clip(|λ|, λ_lo, λ_hi))·Vᵀ from H_c = V diag(λ) Vᵀ,
  with λ_lo = max(``curvature_floor``, max|λ|/``max_condition``) and λ_hi =
  ``curvature_cap``: positive definite, so −P·ĝ_J is a descent direction.
* Riccati filter for P ≈ H_r⁻¹, rate ω_r (``omega_r``), Euler:
  P ← P + dt·ω_r(P − P·H_r·P), then symmetrized and its eigenvalues clipped to
  [1/λ_hi, 1/λ_lo] (a projection that keeps P positive definite and bounded; the
  discrete Riccati map is locally stable for dt·ω_r < 2 and its fixed point is H_r⁻¹).
* ``omega_r = 0``: P stays at its designed start P₀ (a fixed preconditioner; Ĥ is not
  estimated and only the first-order frequency conditions are checked).
* P's start, at the first adapting step: ``hessian0`` (a designed Hessian, P₀ =
  H_r(hessian0)⁻¹) or, without it, H_r⁻¹ of the warm-up's estimate (so ``warmup_steps``
  ≥ 1 is then required). The Riccati filter runs on adapting steps only (Ĥ runs from
  step 0), using Ĥ of the old state like every other right-hand side.

With P = H⁻¹ the averaged loop is θ̂' ≈ −k·ω_f·(θ̂ − θ*) in every direction: the rate is
set by k alone, not by the Hessian's condition number. The frequency conditions
(no collision among {ω_i}, {2ω_i}, {ω_i ± ω_j}) are checked at construction
(:func:`~cbf_tune.core.demod.check_frequencies`).

Implementation: numpy, vectorized over B episodes; one step is a fixed sequence of array
operations (matrix products, a batched symmetric eigendecomposition and Cholesky
factorization), so it maps onto a CasADi function like :mod:`cbf_tune.core.kernel` if it
must be compiled.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ParameterError, ShapeError
from ..filters.base import FilterResult
from ..validation import finite_array
from .decoding import min_response, response_step, unit_response
from .demod import hessian_gain, hessian_signal
from .es import ESState
from .newton import (
    NewtonParams,
    NewtonState,
    metric_filter,
    regularize_curvature,
    riccati_step,
    spd_inverse,
    trust_scale,
)
from .numpy_es import MIN_GAIN, _NumpyES
from .params import ESParams
from .rls import LocalModelRLS

__all__ = [
    "MIN_GAIN",
    "CompensatedSafeES",
    "NewtonParams",
    "NewtonSafeES",
    "NewtonState",
    "regularize_curvature",
    "riccati_step",
    "spd_inverse",
]


class CompensatedSafeES(_NumpyES):
    """Safe ES with Γ-compensated estimates: d = G_J ⊘ Γ, filter on G_h ⊘ Γ.

    The paper's estimators, dither, warm-up and filter; only the estimates are divided by
    the exact demodulation gains (module docstring). Same constructor and protocol as
    :class:`~cbf_tune.core.es.SafeES`. Two opt-in corrections (module docstring, "Γ
    compensation and Theorem 2's rate") remove the two biases the paper's estimates carry
    into the filter; both default off, which is the plain Γ compensation.

    Parameters
    ----------
    params : ESParams
    theta0 : array_like, shape (n,) or (B, n)
    safety_filter : SafetyFilter, optional
        Default :class:`~cbf_tune.filters.ClosedFormFilter`.
    n_constraints : int, optional
    on_nonfinite : {"hold", "stop"}
        Accepted as by SafeES, but this controller holds no episode: a NaN/inf J or h
        raises (:attr:`~cbf_tune.core.base.ESBase.holds_nonfinite`).
    decoding : {"mean", "instantaneous"}
        ``"mean"``: divide by Γ (the mean gain). ``"instantaneous"``: solve R_i·ĝ = G with
        R_i the estimator's exact response at step i to unit gradients
        (:func:`~.decoding.unit_response`), which removes the demodulation ripple (at 2ω_i,
        ω_i ± ω_j) of a linear signal.
    track_reference : bool
        After each step Δθ̂, move η_J and η_h by ĝ_Jᵀ·Δθ̂ and ĝ_h·Δθ̂, so that η follows
        h(θ̂) and J(θ̂) without the lag 1/ω_f whose product with M is a ripple of O(k/a).
        Applies to the demodulated estimates only.

    Raises
    ------
    ParameterError
        If a demodulation gain Γ_i is below :data:`MIN_GAIN`, an unknown ``decoding``, or
        (``"instantaneous"`` or ``track_reference``) a smallest singular value of R_i after
        the warm-up below :data:`MIN_GAIN` (:func:`~.decoding.min_response`): the estimates
        then carry a ripple that decoding amplifies and that the moving reference feeds
        back (on ``quadratic`` with ω = 7, 11, ω_f = 7, σ_min = 0.014, and a noise-free run
        with the moving reference alone diverged before this check existed).
    """

    def __init__(
        self,
        params: ESParams,
        theta0: Any,
        *,
        decoding: str = "mean",
        track_reference: bool = False,
        **options: Any,
    ) -> None:
        super().__init__(params, theta0, **options)  # safety_filter, n_constraints, on_nonfinite
        if decoding not in ("mean", "instantaneous"):
            raise ParameterError(
                f"decoding must be 'mean' (divide by Γ) or 'instantaneous' (by the estimator's "
                f"response R_i), got {decoding!r}"
            )
        self.decoding = decoding
        self.track_reference = bool(track_reference)
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._R = np.zeros((self.n, self.n))
        self._eta_R = np.zeros(self.n)
        if decoding == "instantaneous" or self.track_reference:
            s_min = min_response(params, self.n)
            if s_min < MIN_GAIN:
                amp = f"{1 / s_min:.0f}-fold" if s_min > 0 else "without bound (R_i singular)"
                raise ParameterError(
                    f"the estimator's response R_i to unit gradients has a singular value down to "
                    f"{s_min:.3g} < {MIN_GAIN} after the warm-up (ω = "
                    f"{', '.join(f'{x:g}' for x in self._w)}, ω_f = {params.omega_f:g}): "
                    f"decoding would amplify ripple and noise {amp}; lower ω_f below the gaps "
                    f"|ω_i − ω_j| and 2ω_i, lengthen the warm-up (R_i settles in about 5/ω_f), "
                    f"or use decoding='mean' without track_reference"
                )

    def estimates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ĝ_J, ĝ_h, η̂_h), batched shapes (B, n), (B, m, n), (B, m) (module docstring)."""
        if self.decoding == "mean" or self._i < max(self.params.warmup_steps, 1):
            return super().estimates()
        e = self._estimator_state()
        Rinv = np.linalg.inv(self._R)
        return e["G_J"] @ Rinv.T, e["G_h"] @ Rinv.T, e["eta_h"]

    def _filter(self, d, gh, eta, gain) -> FilterResult:
        self._last = (d, gh)
        return super()._filter(d, gh, eta, gain)

    def _advance_extra(self, dev_J, S, J) -> None:
        if self.decoding == "instantaneous":
            self._R, self._eta_R = response_step(self._R, self._eta_R, self.params, self._a,
                                                  self._w, self._i)  # fmt: skip

    def _moved(self, step: np.ndarray) -> None:
        super()._moved(step)
        if self.track_reference and self._last is not None:
            d, gh = self._last
            s = self._state
            s["eta_J"] = s["eta_J"] + np.einsum("bi,bi->b", d, step)
            s["eta_h"] = s["eta_h"] + np.einsum("bji,bi->bj", gh, step)

    def set_state(self, state: ESState) -> None:
        super().set_state(state)
        self._R, self._eta_R = unit_response(self.params, self.n, self._i)[-1]


class NewtonSafeES(_NumpyES):
    r"""Newton-based Safe ES: d = σ·P·ĝ_J, P ≈ H⁻¹ by a Riccati filter (module docstring).

    The filter (``filter_metric="newton"``), with g = dt·k·ω_f and the safety filter's
    bounds and rate limit (if any):

    .. math::  v = \arg\min_v v^\top P^{-1} v \ \text{s.t.}\
               c\,\hat\eta_{h,j} + \hat g_{h,j}^\top(-d + v) \ge 0\ (j = 1..m),\quad
               \text{lower} \le \hat\theta + g(-d + v) \le \text{upper},\quad
               |g(-d + v)_i| \le \text{max\_step}_i,

    solved exactly in z = L⁻¹v (P = LLᵀ), where the box on v is the hard rows
    ℓ ≤ L·z ≤ u (module docstring, "Filter"); θ̂ ← θ̂ + g(−d + v).

    Parameters
    ----------
    params : NewtonParams
    theta0 : array_like, shape (n,) or (B, n)
    safety_filter : SafetyFilter, optional
        Default :class:`~cbf_tune.filters.ClosedFormFilter`. A QP filter's bounds and rate
        limit hold in either metric: with ``filter_metric="newton"`` they are the hard rows
        ℓ ≤ L·z ≤ u of the problem in z (module docstring, "Filter").
    n_constraints : int, optional
    on_nonfinite : {"hold", "stop"}
        As :class:`CompensatedSafeES` (no hold: a NaN/inf raises).
    strict_frequencies : bool
        Raise if the dither frequencies collide for the Hessian estimate (default True);
        False only records the collisions in :attr:`frequency_check`.
    initial_hessian : array_like (n, n) or (B, n, n), optional
        Start Hessian(s) in place of ``params.hessian0`` (e.g. one per episode, from a
        model at each start): Ĥ starts at it and P₀ = H_r⁻¹.

    Raises
    ------
    ParameterError
        Colliding frequencies, a Γ below :data:`MIN_GAIN` (``estimator="demod"``), neither
        ``hessian0`` nor a warm-up, or a ``hessian0`` of the wrong size.
    """

    def __init__(
        self,
        params: NewtonParams,
        theta0: Any,
        *,
        strict_frequencies: bool = True,
        initial_hessian: Any = None,
        **options: Any,
    ) -> None:
        if not isinstance(params, NewtonParams):
            raise TypeError(
                f"NewtonSafeES needs NewtonParams (ESParams plus omega_h, omega_r, "
                f"curvature_floor, ...), got {type(params).__name__}"
            )
        self._demod = params.estimator == "demod"
        super().__init__(params, theta0, **options)  # safety_filter, n_constraints, on_nonfinite
        fc = self.frequency_check
        self._fixed = params.rate_r == 0.0
        if strict_frequencies and not fc.ok(hessian=not self._fixed):
            raise ParameterError(
                "dither frequencies collide for the Hessian estimate: "
                + "; ".join(fc.first_order + fc.second_order + fc.aliased)
                + ". Choose ω_i = ω₀·r_i with r from cbf_tune.core.demod.non_resonant_ratios, "
                "or keep P fixed at a designed start (omega_r = 0 with hessian0: only the "
                "first-order conditions apply; `cbf-tune design --algo newton` designs both)"
            )
        self.gamma_h = hessian_gain(self._w, params.omega_f, params.dt)
        if self._demod and not self._fixed and (self.gamma_h < MIN_GAIN).any():
            raise ParameterError(
                f"Hessian demodulation gain min Γ_H = {self.gamma_h.min():.3g} < {MIN_GAIN}: "
                f"a difference frequency |ω_i − ω_j| is too slow for ω_f = {params.omega_f:g}"
            )
        if self._fixed and params.hessian0 is None and initial_hessian is None:
            raise ParameterError(
                "omega_r = 0 keeps P at its designed start: give hessian0 or initial_hessian"
            )
        no_h0 = params.hessian0 is None and initial_hessian is None
        if no_h0 and params.k > 0 and params.warmup_steps < 1:
            raise ParameterError(
                "NewtonSafeES needs hessian0 (a designed Hessian) or warmup_steps >= 1 (P then "
                "starts from the warm-up's Hessian estimate)"
            )
        self._P0: np.ndarray | None = None
        H0 = params.hessian0 if initial_hessian is None else initial_hessian
        n, B = self.n, self.B
        self._H_start = np.zeros((B, n, n))  # the Hessian estimate's start (compensated)
        if H0 is not None:  # P₀ from it, and the estimator starts there too
            H0 = finite_array("initial_hessian", H0)
            if H0.shape not in ((n, n), (B, n, n)):
                raise ShapeError(
                    f"the start Hessian has shape {H0.shape}, expected ({n}, {n}) or "
                    f"({B}, {n}, {n})"
                )
            H0 = np.broadcast_to(H0, (B, n, n))
            self._P0 = spd_inverse(self._regularize(H0)[0])
            self._H_start = np.array(H0, dtype=float)
        self._H = self.gamma_h * self._H_start if self._demod else self._H_start.copy()
        self._hess: LocalModelRLS | None = None
        self._P = np.zeros((self.B, self.n, self.n))
        self._P_ready = False
        p = params
        self._speed_limit = p.max_speed * float(self._w.min()) / max(p.k * p.omega_f, 1e-300)

    # ------------------------------------------------------------- curvature
    def _regularize(self, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        return regularize_curvature(H, p.curvature_floor, p.max_condition, p.curvature_cap)

    def curvature(self) -> np.ndarray:
        """The compensated, symmetrized Hessian estimate H_c (B, n, n)."""
        if self._hess is not None:
            return self._hess.hessian(0)
        Hc = self._H / self.gamma_h if self._demod else self._H
        return 0.5 * (Hc + np.swapaxes(Hc, 1, 2))

    @property
    def P(self) -> np.ndarray:
        """The Riccati state P ≈ H_r⁻¹, shape (n, n) or (B, n, n)."""
        return self._out(self._P)

    @property
    def H_hat(self) -> np.ndarray:
        """The compensated Hessian estimate H_c, shape (n, n) or (B, n, n)."""
        return self._out(self.curvature())

    def _direction(self, gJ: np.ndarray) -> np.ndarray:
        if not self._P_ready:  # first adapting step: P₀ designed, or from the warm-up's Ĥ
            if self._P0 is not None:
                self._P = self._P0.copy()
            else:
                self._P = spd_inverse(self._regularize(self.curvature())[0])
            self._P_ready = True
        d = np.einsum("bij,bj->bi", self._P, gJ)
        return d * trust_scale(d, self._a, self._speed_limit)[:, None]

    def _filter(self, d, gh, eta, gain) -> FilterResult:
        if self.params.filter_metric == "euclidean":
            return super()._filter(d, gh, eta, gain)
        th = self._state["theta_hat"] if self.safety_filter.uses_theta else None
        return metric_filter(
            self.safety_filter, self._P, d, gh, eta, self.params.c, m_plus=self._m_plus,
            gain=gain, theta_hat=th,
        )  # fmt: skip

    def _advance_extra(self, dev_J: np.ndarray | None, S: np.ndarray, J: np.ndarray) -> None:
        p = self.params
        if self._fixed:  # a fixed preconditioner: no Hessian estimate, no Riccati filter
            return
        if self._P_ready:  # the Riccati filter runs while adapting (P is set by _direction)
            Hr, lo = self._regularize(self.curvature())
            self._P = riccati_step(self._P, Hr, lo, p.dt * p.rate_r, p.curvature_cap)
        if self._demod:
            N = hessian_signal(self._i * p.dt, self._a, self._w)
            self._H = self._H + p.dt * p.rate_h * (dev_J[:, None, None] * N - self._H)
            return
        if self._hess is None:  # first tell: the quadratic model of J starts here
            self._hess = LocalModelRLS(
                self.B, self.n, self._a, p.dt * p.rate_h, quadratic=True, y0=J[:, None]
            )
            for col, (j, k) in enumerate(self._hess.pairs, start=1 + self.n):
                self._hess.X[:, col, 0] = self._H_start[:, j, k]
        self._hess.update(S, J[:, None])

    def _moved(self, step: np.ndarray) -> None:
        super()._moved(step)
        if self._hess is not None:
            self._hess.shift(step)

    # ------------------------------------------------------------- save/load
    def get_state(self) -> NewtonState:
        base = super().get_state()
        hess = self._hess
        return NewtonState(
            **{f: getattr(base, f) for f in ESState.__dataclass_fields__},
            H_hat=self._H.copy() if hess is None else hess.hessian(0),
            P=self._P.copy(),
            P_ready=self._P_ready,
            cov=None if self._rls is None else self._rls.R.copy(),
            hess_params=None if hess is None else hess.X.copy(),
            hess_cov=None if hess is None else hess.R.copy(),
        )

    def set_state(self, state: ESState) -> None:
        super().set_state(state)
        self._hess = None
        if isinstance(state, NewtonState):
            self._H = state.H_hat.copy()
            self._P = state.P.copy()
            self._P_ready = bool(state.P_ready)
            if state.hess_params is not None and state.hess_cov is not None:
                p = self.params
                y0 = state.hess_params[:, 0, :]
                self._hess = LocalModelRLS(
                    self.B, self.n, self._a, p.dt * p.rate_h, quadratic=True, y0=y0
                )
                self._hess.X = state.hess_params.copy()
                self._hess.R = state.hess_cov.copy()
        else:
            self._H = self.gamma_h * self._H_start if self._demod else self._H_start.copy()
            self._P = np.zeros((self.B, self.n, self.n))
            self._P_ready = False

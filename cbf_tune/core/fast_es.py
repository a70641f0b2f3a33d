r"""Faster Safe ES beside the paper's: Γ-compensated estimates, and Newton-based Safe ES.

Both controllers keep the paper's estimators and dither exactly (:mod:`cbf_tune.core.es`,
same ``ask``/``tell`` protocol, batched episodes, the same safety-filter objects) and
change only what the estimates are used for.

Notation: β = dt·ω_f; s_i = sin(ω_i t_i); M, N and the demodulation gains Γ (per knob) and
Γ_H (per Hessian entry) as in :mod:`cbf_tune.core.demod`; ⊘ is element-wise division.

Exact discretization
--------------------
Steps i = 0, 1, …, t_i = i·dt; explicit Euler, every right-hand side evaluated at the old
state of step i.

* ``ask`` returns θ_i = θ̂_i + a⊙sin(ω t_i); ``tell`` takes J_i = J(θ_i), h_i = h(θ_i).
  First tell: η_J ← J_0, η_h ← h_0; G_J = G_h = 0 (and Ĥ = 0).
* Estimators, exactly the paper's (eqs. gj_dyn–etah_dyn):
  G_J ← G_J + β((J_i − η_J)M_i − G_J), η_J ← η_J + β(J_i − η_J), the same for G_h, η_h.
* Compensated estimates: Ĝ_J = G_J ⊘ Γ, Ĝ_h = G_h ⊘ Γ (each row), which average to ∇J and
  ∇h instead of Γ⊙∇J, Γ⊙∇h (:func:`~cbf_tune.core.demod.demod_gain`).
* :class:`CompensatedSafeES`: nominal direction d = Ĝ_J. :class:`NewtonSafeES`:
  d = P·Ĝ_J (below).
* Filter: v = filter.solve(d, Ĝ_h, η_h, c, gain = dt·k·ω_f), the correction of the CBF
  condition c·η_h + Ĝ_hᵀ(−d + v) ≥ 0 (closed form or QP: any
  :class:`~cbf_tune.filters.SafetyFilter`). θ̂ ← θ̂ + dt·k·ω_f·(−d + v).
* Warm-up: for i < ``warmup_steps``, k = 0 (θ̂ stays; the filter is not evaluated).

With uniform Γ the compensated law is the paper's law with k/Γ and c·Γ; with the paper's
Γ (0.2–0.8) the paper's filter lets h fall at about (c/Γ)·k·ω_f instead of Theorem 2's
c·k·ω_f, and unequal Γ_i tilt the barrier condition. Compensation removes both.

Newton-based Safe ES
--------------------
After Ghaffari, Krstić & Nešić, "Multivariable Newton-based extremum seeking",
Automatica 48(8), 2012, discretized the same way.

* Hessian estimator, rate ω_H (``omega_h``), from Ĥ = Γ_H ⊙ ``hessian0`` (or 0):
  Ĥ ← Ĥ + dt·ω_H((J_i − η_J)N_i − Ĥ), with N_i = N(t_i); compensated and symmetrized
  H_c = ½(Ĥ ⊘ Γ_H + (Ĥ ⊘ Γ_H)ᵀ).
* Regularized curvature: H_r = V·diag(clip(|λ|, λ_lo, λ_hi))·Vᵀ from H_c = V diag(λ) Vᵀ,
  with λ_lo = max(``curvature_floor``, max|λ|/``max_condition``) and λ_hi =
  ``curvature_cap``: positive definite, so −P·Ĝ_J is a descent direction.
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
set by k alone, not by the Hessian's condition number. The frequency conditions the
Hessian estimate needs (no collision among {ω_i}, {2ω_i}, {ω_i ± ω_j}) are checked at
construction (:func:`~cbf_tune.core.demod.check_frequencies`).

Implementation: numpy, vectorized over B episodes; one step is a fixed sequence of array
operations (matrix products, a batched symmetric eigendecomposition), so it maps onto a
CasADi function like :mod:`cbf_tune.core.kernel` if it must be compiled (the
eigendecomposition would become a closed form for small n or a Cholesky-based floor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ParameterError, ShapeError
from ..filters.base import FilterStatus, SafetyFilter
from ..filters.closed_form import ClosedFormFilter
from ..validation import finite_array, positive
from .demod import check_frequencies, demod_gain, hessian_gain, hessian_signal
from .es import ESBase, ESState, StepInfo, n_rows
from .params import ESParams

__all__ = [
    "CompensatedSafeES",
    "NewtonParams",
    "NewtonSafeES",
    "NewtonState",
    "regularize_curvature",
    "riccati_step",
    "spd_inverse",
]

#: Smallest demodulation gain accepted for compensation: dividing by less would multiply
#: the ripple and noise of that estimate by more than 20.
MIN_GAIN = 0.05


@dataclass(frozen=True, kw_only=True)
class NewtonParams(ESParams):
    """ESParams plus the constants of Newton-based Safe ES (module docstring).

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
        starts at Γ_H ⊙ hessian0 and P₀ = H_r(hessian0)⁻¹. Without it Ĥ starts at 0 and P
        at the end of the warm-up from the estimate.
    """

    omega_h: float | None = None
    omega_r: float | None = None
    curvature_floor: float = 0.0
    max_condition: float = 1e3
    curvature_cap: float = math.inf
    hessian0: tuple[tuple[float, ...], ...] | None = None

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
    """:class:`~cbf_tune.core.es.ESState` plus the Hessian estimate and the Riccati state."""

    H_hat: np.ndarray  # (B, n, n) raw demodulated estimate
    P: np.ndarray  # (B, n, n)
    P_ready: bool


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


class _NumpyES(ESBase):
    """Compensated Safe ES machinery in numpy (state arrays, filter, protocol)."""

    holds_nonfinite = False  # tell() has no hold: a NaN/inf raises (ESBase)

    def __init__(
        self,
        params: ESParams,
        theta0: Any,
        *,
        safety_filter: SafetyFilter | None = None,
        n_constraints: int | None = None,
    ) -> None:
        super().__init__(params, theta0, n_constraints=n_constraints)
        if safety_filter is None:
            safety_filter = ClosedFormFilter()
        if not isinstance(safety_filter, SafetyFilter):
            raise TypeError(
                f"safety_filter must be a cbf_tune.filters.SafetyFilter, got "
                f"{type(safety_filter).__name__}"
            )
        self.safety_filter = safety_filter
        self._m_plus = safety_filter.effective_m_plus(params.m_plus)
        safety_filter.reset()
        p = params
        self.gamma = demod_gain(self._w, p.omega_f, p.dt)
        self.frequency_check = check_frequencies(self._w, p.dt)
        if (self.gamma < MIN_GAIN).any():
            i = int(np.argmin(self.gamma))
            raise ParameterError(
                f"demodulation gain Γ_{i + 1} = {self.gamma[i]:.3g} < {MIN_GAIN} for ω = "
                f"{self._w[i]:g} rad/s with ω_f = {p.omega_f:g}: compensation would amplify its "
                f"ripple and noise {1 / self.gamma[i]:.0f}-fold; raise ω_{i + 1} or lower ω_f"
            )
        self._state: dict[str, np.ndarray] | None = None

    # ------------------------------------------------------------- state
    def _new_state(self, J: Any, h: Any) -> dict[str, np.ndarray]:
        B, n = self.B, self.n
        m = n_rows(h)
        if self._m is None:
            self._m = m
        if m > 1 and not self.safety_filter.supports_multiple_constraints:
            raise ParameterError(
                f"h has {m} safety metrics but {type(self.safety_filter).__name__} handles one; "
                f"use QPFilter"
            )
        return {
            "theta_hat": self._theta0.copy(),
            "G_J": np.zeros((B, n)),
            "eta_J": np.broadcast_to(np.asarray(J, dtype=float), (B,)).copy(),
            "G_h": np.zeros((B, m, n)),
            "eta_h": np.broadcast_to(np.asarray(h, dtype=float).reshape(-1, m), (B, m)).copy(),
        }

    def _get(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        s = self._state
        return (self._theta0 if key == "theta_hat" else np.zeros(shape)) if s is None else s[key]

    @property
    def theta_hat(self) -> np.ndarray:
        return self._out(self._get("theta_hat", (self.B, self.n)))

    @property
    def G_J(self) -> np.ndarray:
        return self._out(self._get("G_J", (self.B, self.n)))

    @property
    def eta_J(self) -> np.ndarray:
        return self._out(self._get("eta_J", (self.B,)))

    @property
    def G_h(self) -> np.ndarray:
        return self._out_h(self._get("G_h", (self.B, self._m or 1, self.n)))

    @property
    def eta_h(self) -> np.ndarray:
        return self._out_h(self._get("eta_h", (self.B, self._m or 1)))

    def compensated(self) -> tuple[np.ndarray, np.ndarray]:
        """(Ĝ_J, Ĝ_h) = (G_J ⊘ Γ, G_h ⊘ Γ), batched shapes (B, n), (B, m, n)."""
        s = self._state
        if s is None:
            return np.zeros((self.B, self.n)), np.zeros((self.B, self._m or 1, self.n))
        return s["G_J"] / self.gamma, s["G_h"] / self.gamma

    def ask(self) -> np.ndarray:
        theta = self._get("theta_hat", (self.B, self.n)) + self._a * np.sin(self._w * self.t)
        return theta if self._batched else theta[0].copy()

    # ------------------------------------------------------------- step
    def _direction(self, GJc: np.ndarray, adapting: bool) -> np.ndarray:
        """Nominal direction d (descent is −d)."""
        return GJc

    def _advance_extra(self, dev_J: np.ndarray, t: float, adapting: bool) -> None:
        """Update the extra estimators (Newton); called before the paper's estimators move."""

    def tell(self, J: Any, h: Any) -> StepInfo:
        """One Euler step with J, h measured at θ_i = :meth:`ask` (module docstring).

        Raises
        ------
        ShapeError, NonFiniteError
            Wrong shape or NaN/inf; the state is left untouched.
        """
        Jv = self._check_J(J)
        hv = self._check_h(h)
        if self._state is None:
            self._state = self._new_state(Jv, hv)
        s = self._state
        p = self.params
        i = self._i
        t = i * p.dt
        k = self._k_now()
        beta = p.dt * p.omega_f
        Jb = np.broadcast_to(np.asarray(Jv, dtype=float), (self.B,))
        hb = np.asarray(hv, dtype=float).reshape(self.B, -1)
        M = (2.0 / self._a) * np.sin(self._w * t)
        dev_J = Jb - s["eta_J"]
        dev_h = hb - s["eta_h"]
        res = None
        step = None
        if k > 0.0:
            GJc, Ghc = s["G_J"] / self.gamma, s["G_h"] / self.gamma
            d = self._direction(GJc, True)
            gain = p.dt * k * p.omega_f
            th = s["theta_hat"] if self.safety_filter.uses_theta else None
            res = self.safety_filter.solve(
                d, Ghc, s["eta_h"], p.c, m_plus=self._m_plus, theta_hat=th, gain=gain
            )
            step = gain * (res.v - d)
        self._advance_extra(dev_J, t, k > 0.0)
        s["G_J"] = s["G_J"] + beta * (dev_J[:, None] * M - s["G_J"])
        s["eta_J"] = s["eta_J"] + beta * dev_J
        s["G_h"] = s["G_h"] + beta * (dev_h[:, :, None] * M - s["G_h"])
        s["eta_h"] = s["eta_h"] + beta * dev_h
        if step is not None:
            s["theta_hat"] = s["theta_hat"] + step
        self._i = i + 1
        if res is None:
            v = np.zeros((self.B, self.n))
            active = np.zeros(self.B, dtype=bool)
            status = np.full(self.B, FilterStatus.WARMUP, dtype=np.int8)
            return self._info(i, t, False, v, active, status, None)
        return self._info(i, t, True, res.v, res.active, res.status, res)

    def _info(self, i, t, adapting, v, active, status, res) -> StepInfo:
        if self._batched:
            return StepInfo(i, t, adapting, v, active, status, res)
        return StepInfo(i, t, adapting, v[0], active[0], status[0], res)

    # ------------------------------------------------------------- save/load
    def get_state(self) -> ESState:
        """A copy of the state (batched shapes); G_J, G_h are the paper's raw estimator states."""
        s = self._state
        if s is None:  # before the first tell: the base's zero state (no kernel exists here)
            return super().get_state()
        return ESState(step=self._i, initialized=True, **{k: v.copy() for k, v in s.items()})

    def set_state(self, state: ESState) -> None:
        """Restore a state from :meth:`get_state` (shapes must match)."""
        if state.theta_hat.shape != (self.B, self.n):
            raise ShapeError(
                f"state has theta_hat {state.theta_hat.shape}, controller ({self.B}, {self.n})"
            )
        self._i = int(state.step)
        if not state.initialized:
            self._state = None
            self._theta0 = state.theta_hat.copy()
            return
        if self._m is None:
            self._m = state.G_h.shape[1]
        self._state = {
            "theta_hat": state.theta_hat.copy(),
            "G_J": state.G_J.copy(),
            "eta_J": state.eta_J.copy(),
            "G_h": state.G_h.copy(),
            "eta_h": state.eta_h.copy(),
        }


class CompensatedSafeES(_NumpyES):
    """Safe ES with Γ-compensated estimates: d = G_J ⊘ Γ, filter on G_h ⊘ Γ.

    The paper's estimators, dither, warm-up and filter; only the estimates are divided by
    the exact demodulation gains (module docstring). Same constructor and protocol as
    :class:`~cbf_tune.core.es.SafeES`.

    Parameters
    ----------
    params : ESParams
    theta0 : array_like, shape (n,) or (B, n)
    safety_filter : SafetyFilter, optional
        Default :class:`~cbf_tune.filters.ClosedFormFilter`.
    n_constraints : int, optional

    Raises
    ------
    ParameterError
        If a demodulation gain Γ_i is below :data:`MIN_GAIN`.
    """


class NewtonSafeES(_NumpyES):
    """Newton-based Safe ES: d = P·(G_J ⊘ Γ), P ≈ H⁻¹ by a Riccati filter (module docstring).

    Parameters
    ----------
    params : NewtonParams
    theta0 : array_like, shape (n,) or (B, n)
    safety_filter : SafetyFilter, optional
    n_constraints : int, optional
    strict_frequencies : bool
        Raise if the dither frequencies collide for the Hessian estimate (default True);
        False only records the collisions in :attr:`frequency_check`.
    initial_hessian : array_like (n, n) or (B, n, n), optional
        Start Hessian(s) in place of ``params.hessian0`` (e.g. one per episode, from a
        model at each start): Ĥ starts at Γ_H ⊙ it and P₀ = H_r⁻¹.

    Raises
    ------
    ParameterError
        Colliding frequencies, a Γ below :data:`MIN_GAIN`, neither ``hessian0`` nor a
        warm-up, or a ``hessian0`` of the wrong size.
    """

    def __init__(
        self,
        params: NewtonParams,
        theta0: Any,
        *,
        safety_filter: SafetyFilter | None = None,
        n_constraints: int | None = None,
        strict_frequencies: bool = True,
        initial_hessian: Any = None,
    ) -> None:
        if not isinstance(params, NewtonParams):
            raise TypeError(
                f"NewtonSafeES needs NewtonParams (ESParams plus omega_h, omega_r, "
                f"curvature_floor, ...), got {type(params).__name__}"
            )
        super().__init__(params, theta0, safety_filter=safety_filter, n_constraints=n_constraints)
        fc = self.frequency_check
        self._fixed = params.rate_r == 0.0
        if strict_frequencies and not fc.ok(hessian=not self._fixed):
            raise ParameterError(
                "dither frequencies collide for the Hessian estimate: "
                + "; ".join(fc.first_order + fc.second_order + fc.aliased)
                + ". Choose ω_i = ω₀·r_i with r from cbf_tune.core.demod.non_resonant_ratios"
            )
        self.gamma_h = hessian_gain(self._w, params.omega_f, params.dt)
        if not self._fixed and (self.gamma_h < MIN_GAIN).any():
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
        self._H0 = np.zeros((B, n, n))
        if H0 is not None:  # P₀ from it, and the estimator starts there too
            H0 = finite_array("initial_hessian", H0)
            if H0.shape not in ((n, n), (B, n, n)):
                raise ShapeError(
                    f"the start Hessian has shape {H0.shape}, expected ({n}, {n}) or "
                    f"({B}, {n}, {n})"
                )
            H0 = np.broadcast_to(H0, (B, n, n))
            self._P0 = spd_inverse(self._regularize(H0)[0])
            self._H0 = self.gamma_h * H0
        self._H = self._H0.copy()
        self._P = np.zeros((self.B, self.n, self.n))
        self._P_ready = False

    # ------------------------------------------------------------- curvature
    def _regularize(self, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        return regularize_curvature(H, p.curvature_floor, p.max_condition, p.curvature_cap)

    def curvature(self) -> np.ndarray:
        """The compensated, symmetrized Hessian estimate H_c (B, n, n)."""
        Hc = self._H / self.gamma_h
        return 0.5 * (Hc + np.swapaxes(Hc, 1, 2))

    @property
    def P(self) -> np.ndarray:
        """The Riccati state P ≈ H_r⁻¹, shape (n, n) or (B, n, n)."""
        return self._out(self._P)

    @property
    def H_hat(self) -> np.ndarray:
        """The compensated Hessian estimate H_c, shape (n, n) or (B, n, n)."""
        return self._out(self.curvature())

    def _direction(self, GJc: np.ndarray, adapting: bool) -> np.ndarray:
        if not self._P_ready:  # first adapting step: P₀ designed, or from the warm-up's Ĥ
            if self._P0 is not None:
                self._P = self._P0.copy()
            else:
                self._P = spd_inverse(self._regularize(self.curvature())[0])
            self._P_ready = True
        return np.einsum("bij,bj->bi", self._P, GJc)

    def _advance_extra(self, dev_J: np.ndarray, t: float, adapting: bool) -> None:
        p = self.params
        if self._fixed:  # a fixed preconditioner: no Hessian estimate, no Riccati filter
            return
        if adapting:  # the Riccati filter runs while adapting (P is set by _direction)
            Hr, lo = self._regularize(self.curvature())
            self._P = riccati_step(self._P, Hr, lo, p.dt * p.rate_r, p.curvature_cap)
        N = hessian_signal(t, self._a, self._w)
        self._H = self._H + p.dt * p.rate_h * (dev_J[:, None, None] * N - self._H)

    # ------------------------------------------------------------- save/load
    def get_state(self) -> NewtonState:
        base = super().get_state()
        return NewtonState(
            **{f: getattr(base, f) for f in base.__dataclass_fields__},
            H_hat=self._H.copy(),
            P=self._P.copy(),
            P_ready=self._P_ready,
        )

    def set_state(self, state: ESState) -> None:
        super().set_state(state)
        if isinstance(state, NewtonState):
            self._H = state.H_hat.copy()
            self._P = state.P.copy()
            self._P_ready = bool(state.P_ready)
        else:
            self._H = self._H0.copy()
            self._P = np.zeros((self.B, self.n, self.n))
            self._P_ready = False

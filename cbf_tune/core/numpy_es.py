"""The numpy machinery shared by :class:`~cbf_tune.core.fast_es.CompensatedSafeES` and
:class:`~cbf_tune.core.fast_es.NewtonSafeES`: state arrays, the estimators, the filter
call and the ``ask``/``tell`` protocol, vectorized over B episodes (the exact
discretization is stated in :mod:`cbf_tune.core.fast_es`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ParameterError, ShapeError
from ..filters.base import FilterResult, FilterStatus
from .demod import check_frequencies, demod_gain
from .es import ESBase, ESState, StepInfo, n_rows
from .rls import LocalModelRLS
from .trust import cap_step, dither_margin

__all__ = ["MIN_GAIN"]

#: Smallest demodulation gain accepted for compensation: dividing by less would multiply
#: the ripple and noise of that estimate by more than 20.
MIN_GAIN = 0.05


class _ReadOnly:
    """``obj.<name>`` is ``get(obj, name)`` for the attribute's own name; read-only."""

    def __init__(self, get: Any) -> None:
        self._get = get

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        return self if obj is None else self._get(obj, self.name)

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(f"{self.name!r} is estimator state; use set_state()")


def _estimate(obj: Any, name: str) -> np.ndarray:
    """The estimator array ``name``, shaped as SafeES's (one episode: no batch axis)."""
    return obj._out(obj._estimator_state()[name])


def _estimate_rows(obj: Any, name: str) -> np.ndarray:
    """The same for an array with one row per safety metric."""
    return obj._out_h(obj._estimator_state()[name])


class _NumpyES(ESBase):
    """Compensated Safe ES machinery in numpy (state arrays, filter, protocol)."""

    holds_nonfinite = False  # tell() has no hold: a NaN/inf raises (ESBase)
    #: The paper's estimators (False: least squares, set by NewtonSafeES).
    _demod = True

    def _setup(self) -> None:
        p = self.params
        self.gamma = demod_gain(self._w, p.omega_f, p.dt)
        self.frequency_check = check_frequencies(self._w, p.dt)
        if self._demod and (self.gamma < MIN_GAIN).any():
            i = int(np.argmin(self.gamma))
            raise ParameterError(
                f"demodulation gain Γ_{i + 1} = {self.gamma[i]:.3g} < {MIN_GAIN} for ω = "
                f"{self._w[i]:g} rad/s with ω_f = {p.omega_f:g}: compensation would amplify its "
                f"ripple and noise {1 / self.gamma[i]:.0f}-fold; raise ω_{i + 1} or lower ω_f"
            )
        self._state: dict[str, np.ndarray] | None = None
        self._rls: LocalModelRLS | None = None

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
        Jb = np.broadcast_to(np.asarray(J, dtype=float), (B,)).copy()
        hb = np.broadcast_to(np.asarray(h, dtype=float).reshape(-1, m), (B, m)).copy()
        if not self._demod:
            p = self.params
            y0 = np.concatenate([Jb[:, None], hb], axis=1)
            self._rls = LocalModelRLS(B, n, self._a, p.dt * p.omega_f, quadratic=False, y0=y0)
            return {"theta_hat": self._theta0.copy()}
        return {
            "theta_hat": self._theta0.copy(),
            "G_J": np.zeros((B, n)),
            "eta_J": Jb,
            "G_h": np.zeros((B, m, n)),
            "eta_h": hb,
        }

    def _estimator_state(self) -> dict[str, np.ndarray]:
        """G_J, eta_J, G_h, eta_h of the state (least squares: g_J, c_J, g_h, c_h)."""
        s = self._state
        if s is None:
            B, n, m = self.B, self.n, self._m or 1
            return {
                "G_J": np.zeros((B, n)),
                "eta_J": np.zeros(B),
                "G_h": np.zeros((B, m, n)),
                "eta_h": np.zeros((B, m)),
            }
        if self._rls is None:
            return {k: s[k] for k in ("G_J", "eta_J", "G_h", "eta_h")}
        c, g = self._rls.c, self._rls.g
        return {"G_J": g[:, 0], "eta_J": c[:, 0], "G_h": g[:, 1:], "eta_h": c[:, 1:]}

    @property
    def theta_hat(self) -> np.ndarray:
        s = self._state
        return self._out(self._theta0 if s is None else s["theta_hat"])

    # the raw estimator state, shaped as SafeES's (one episode: no batch axis)
    G_J = _ReadOnly(_estimate)
    eta_J = _ReadOnly(_estimate)
    G_h = _ReadOnly(_estimate_rows)
    eta_h = _ReadOnly(_estimate_rows)

    def estimates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ĝ_J, ĝ_h, η̂_h), batched shapes (B, n), (B, m, n), (B, m) (module docstring)."""
        e = self._estimator_state()
        if self._rls is not None:
            return e["G_J"], e["G_h"], e["eta_h"]
        return e["G_J"] / self.gamma, e["G_h"] / self.gamma, e["eta_h"]

    def compensated(self) -> tuple[np.ndarray, np.ndarray]:
        """(Ĝ_J, Ĝ_h): the estimates of ∇J and ∇h, batched shapes (B, n), (B, m, n)."""
        gJ, gh, _ = self.estimates()
        return gJ, gh

    def ask(self) -> np.ndarray:
        s = self._state
        th = self._theta0 if s is None else s["theta_hat"]
        theta = th + self._a * np.sin(self._w * self.t)
        return theta if self._batched else theta[0].copy()

    # ------------------------------------------------------------- step
    def _direction(self, gJ: np.ndarray) -> np.ndarray:
        """Nominal direction d (descent is −d)."""
        return gJ

    def _filter(self, d, gh, eta, gain) -> FilterResult:
        s = self._state
        th = s["theta_hat"] if self.safety_filter.uses_theta else None
        return self.safety_filter.solve(
            d, gh, eta, self.params.c, m_plus=self._m_plus, theta_hat=th, gain=gain
        )

    def _advance_extra(self, dev_J: np.ndarray, S: np.ndarray, J: np.ndarray) -> None:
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
        Jb = np.broadcast_to(np.asarray(Jv, dtype=float), (self.B,))
        hb = np.asarray(hv, dtype=float).reshape(self.B, -1)
        S = np.broadcast_to(self._a * np.sin(self._w * t), (self.B, self.n))
        res = None
        step = None
        capped = np.zeros(self.B, dtype=bool)
        if k > 0.0:
            gJ, gh, eta = self.estimates()
            d = self._direction(gJ)
            gain = p.dt * k * p.omega_f
            if p.dither_margin:  # compensated estimates: the weights are a
                eta = eta - dither_margin(gh, self._a, p.dither_margin, p.dip_allowance)
            res = self._filter(d, gh, eta, gain)
            step, capped = cap_step(gain * (res.v - d), p.trust_radius)
        dev_J = Jb - s["eta_J"] if self._rls is None else None
        self._advance_extra(dev_J, S, Jb)
        if self._rls is None:
            beta = p.dt * p.omega_f
            M = (2.0 / self._a) * np.sin(self._w * t)
            dev_h = hb - s["eta_h"]
            s["G_J"] = s["G_J"] + beta * (dev_J[:, None] * M - s["G_J"])
            s["eta_J"] = s["eta_J"] + beta * dev_J
            s["G_h"] = s["G_h"] + beta * (dev_h[:, :, None] * M - s["G_h"])
            s["eta_h"] = s["eta_h"] + beta * dev_h
        else:
            self._rls.update(S, np.concatenate([Jb[:, None], hb], axis=1))
        if step is not None:
            s["theta_hat"] = s["theta_hat"] + step
            self._moved(step)
        self._i = i + 1
        if res is None:
            v = np.zeros((self.B, self.n))
            active = np.zeros(self.B, dtype=bool)
            status = np.full(self.B, FilterStatus.WARMUP, dtype=np.int8)
            return self._info(i, t, False, v, active, status, None, capped)
        return self._info(i, t, True, res.v, res.active, res.status, res, capped)

    def _moved(self, step: np.ndarray) -> None:
        """θ̂ moved by ``step``: the least-squares models follow it."""
        if self._rls is not None:
            self._rls.shift(step)

    def _info(self, i, t, adapting, v, active, status, res, capped) -> StepInfo:
        if self._batched:
            return StepInfo(i, t, adapting, v, active, status, res, False, capped)
        return StepInfo(i, t, adapting, v[0], active[0], status[0], res, False, bool(capped[0]))

    # ------------------------------------------------------------- save/load
    def get_state(self) -> ESState:
        """A copy of the state (batched shapes); G_J, G_h are the estimator states (the
        paper's raw G, or the least-squares gradients)."""
        s = self._state
        if s is None:  # before the first tell: the base's zero state (no kernel exists here)
            return super().get_state()
        e = self._estimator_state()
        return ESState(
            step=self._i,
            initialized=True,
            theta_hat=s["theta_hat"].copy(),
            **{k: v.copy() for k, v in e.items()},
        )

    def set_state(self, state: ESState) -> None:
        """Restore a state from :meth:`get_state` (shapes must match)."""
        if state.theta_hat.shape != (self.B, self.n):
            raise ShapeError(
                f"state has theta_hat {state.theta_hat.shape}, controller ({self.B}, {self.n})"
            )
        self._i = int(state.step)
        if not state.initialized:
            self._state = None
            self._rls = None
            self._theta0 = state.theta_hat.copy()
            return
        if self._m is None:
            self._m = state.G_h.shape[1]
        if self._demod:
            self._state = {
                "theta_hat": state.theta_hat.copy(),
                "G_J": state.G_J.copy(),
                "eta_J": state.eta_J.copy(),
                "G_h": state.G_h.copy(),
                "eta_h": state.eta_h.copy(),
            }
            return
        cov = getattr(state, "cov", None)
        if cov is None:
            raise ParameterError(
                "this controller estimates by least squares: restore a state taken from its "
                "own get_state() (a NewtonState with cov)"
            )
        p = self.params
        y0 = np.concatenate([state.eta_J[:, None], state.eta_h], axis=1)
        rls = LocalModelRLS(self.B, self.n, self._a, p.dt * p.omega_f, quadratic=False, y0=y0)
        rls.X[:, 1:, 0] = state.G_J
        rls.X[:, 1:, 1:] = np.swapaxes(state.G_h, 1, 2)
        rls.R = np.array(cov, dtype=float, copy=True)
        self._rls = rls
        self._state = {"theta_hat": state.theta_hat.copy()}

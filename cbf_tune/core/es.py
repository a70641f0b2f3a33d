r"""Safe ES and Classical ES controllers (paper, section ALGORITHM).

The update equations (continuous time, paper eqs. th_dyn–etah_dyn, and their explicit
Euler discretization) are written once, next to the code that runs them, in
:mod:`cbf_tune.core.kernel`; the safety law in :mod:`cbf_tune.filters.law`. This module
is the controllers' protocol around them.

Discretization (exact contract of these classes)
-------------------------------------------------
Steps i = 0, 1, 2, …, t_i = i·dt.

* :meth:`ask` returns θ_i = θ̂_i + a⊙sin(ω t_i) (the point to measure).
* :meth:`tell` takes J_i = J(θ_i), h_i = h(θ_i). On the first tell,
  η_J ← J_0 and η_h ← h_0; G_J = G_h = 0 at the start.
* Explicit Euler, every right-hand side evaluated at step i (old states):
  x_{i+1} = x_i + dt·f(x_i, J_i, h_i, t_i), with M = M(t_i) (:mod:`cbf_tune.core.kernel`).
  The safety term is the filter's correction v_i (the paper's closed form by default,
  evaluated inside the compiled step when the filter declares it,
  :attr:`~cbf_tune.filters.SafetyFilter.kernel_law`; otherwise the filter's ``solve``,
  e.g. a :class:`~cbf_tune.filters.QPFilter`, which gives the same v where
  ‖G_h‖² ≥ 1/M⁺ and adds bounds, rate limits and several constraints).
* Warm-up: for i < ``warmup_steps``, k = 0: θ̂ stays, only the estimators move
  (the filter is not evaluated).
* Off the paper, both off by default (:mod:`cbf_tune.core.trust`): the trust radius
  ``ESParams.trust_radius`` caps ‖θ̂_{i+1} − θ̂_i‖₂ (``StepInfo.capped``), and the dither
  margin ``ESParams.dither_margin`` tightens η_h by the dither's effect on h.

With m safety metrics, G_h has one row and η_h one entry per metric
(QP filters only). B episodes (θ̂₀ of shape (B, n)) advance together with the
same dither; each has its own state.

Bad measurements
----------------
A ``tell`` that raises (wrong shape, a non-numeric value, a filter error) leaves the
controller exactly as it was. A NaN or inf J or h:

* one episode (θ̂₀ of shape (n,)): :class:`~cbf_tune.errors.NonFiniteError`;
* a batch, ``on_nonfinite="hold"`` (default): that episode is **held** for this step:
  its θ̂, G_J, η_J, G_h, η_h stay as they were and its measurement is not used, while
  the other episodes take their Euler step; ``StepInfo.nonfinite`` marks it (its
  correction is reported as 0). An episode held at its first tell starts its
  estimators (η ← its measurement, G = 0) at its first finite measurement.
* a batch, ``on_nonfinite="stop"``: :class:`~cbf_tune.errors.NonFiniteError` and no
  episode moves (the behaviour of one episode).

Implementation: the step is one CasADi SX function evaluated through
zero-copy buffers (:mod:`cbf_tune.core.kernel`); a QP filter's correction is
computed outside it and passed in.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ..errors import ParameterError
from ..filters.base import FilterStatus
from .base import ESBase, _capped, n_rows
from .params import ESParams
from .state import ESState, StepInfo
from .trust import dither_margin

__all__ = ["ClassicalES", "ESBase", "ESState", "SafeES", "StepInfo", "n_rows"]

log = logging.getLogger(__name__)


class SafeES(ESBase):
    """Safe Extremum Seeking (paper eqs. th_dyn–etah_dyn), explicit Euler.

    See the module docstring for the exact discretization.

    Parameters
    ----------
    params : ESParams
    theta0 : array_like, shape (n,) or (B, n)
        Initial θ̂ (B episodes advance together).
    safety_filter : SafetyFilter, optional
        Default: :class:`~cbf_tune.filters.ClosedFormFilter` (the paper's law,
        one constraint). Use a :class:`~cbf_tune.filters.QPFilter` for several
        constraints, bounds or rate limits.
    n_constraints : int, optional
        m, the number of safety metrics (default: fixed by the first ``tell``).
    on_nonfinite : {"hold", "stop"}
        A batch's episode whose J or h is NaN/inf: hold it, the others go on
        (default), or raise and move none (module docstring, "Bad measurements").

    Examples
    --------
    >>> p = ESParams(dt=0.012, a=0.005, k=0.04, omega_f=10.0, omegas=[5, 7, 11, 13])
    >>> es = SafeES(p, [1.0, 1.0, 1.0, 1.0])
    >>> theta = es.ask()
    >>> info = es.tell(J=0.1, h=0.2)
    """

    def _setup(self) -> None:
        # the filter declares whether its law runs inside the compiled step (capability,
        # not type: a ClosedFormFilter subclass that overrides solve() is called)
        self._mode = "closed" if self.safety_filter.kernel_law == "closed-form" else "external"
        self._ok_status = np.full(self.B, FilterStatus.OK, dtype=np.int8)
        self._ok_status.flags.writeable = False

    def _check_m(self, m: int) -> None:
        super()._check_m(m)
        if m > 1 and not self.safety_filter.supports_multiple_constraints:
            raise ParameterError(
                f"state has {m} safety metrics but {type(self.safety_filter).__name__} "
                f"handles one; use QPFilter"
            )

    def tell(self, J: Any, h: Any) -> StepInfo:
        """Advance one Euler step with the measurements at θ_i = :meth:`ask`.

        Parameters
        ----------
        J : float or array_like (B,)
            Cost measured at θ_i.
        h : float, array_like (m,), (B,) or (B, m)
            Safety metric(s) measured at θ_i.

        Raises
        ------
        ShapeError, NonFiniteError
            Wrong shape, not numeric, or NaN/inf (one episode, or ``on_nonfinite =
            "stop"``); the state is left untouched, as it is when the filter raises.
        """
        Jv = self._check_J(J)
        hv = self._check_h(h)
        bad = self._bad(Jv, hv) if self._hold else None
        if bad is not None:
            Jv, hv = self._prepare_held(Jv, hv, bad)
        if self._kernel is None and n_rows(hv) > 1:
            if not self.safety_filter.supports_multiple_constraints:
                raise ParameterError(
                    f"h has {n_rows(hv)} safety metrics but {type(self.safety_filter).__name__} "
                    f"handles one; use QPFilter"
                )
        p = self.params
        i = self._i
        t = i * p.dt
        k = self._k_now()
        kern, undo = self._kernel, None
        if kern is None or self._pending is not None:
            kern, undo = self._begin(Jv, hv, bad)
        res = None
        if k > 0.0 and self._mode == "external":
            gain = p.dt * k * p.omega_f
            th = kern.theta_hat if self.safety_filter.uses_theta else None
            eta = kern.eta_h  # the paper's barrier (κ = 0), the kernel's own array as before
            if p.dither_margin:
                eta = eta - dither_margin(kern.G_h, self._mw, p.dither_margin, p.dip_allowance)
            try:
                res = self.safety_filter.solve(
                    kern.G_J, kern.G_h, eta, p.c, m_plus=self._m_plus, theta_hat=th,
                    gain=gain,
                )  # fmt: skip
                kern.v[:] = res.v
            except BaseException:
                self._undo(undo)
                raise
        kern.set_measurement(Jv, hv)
        if bad is None:  # the all-finite path, inlined
            kern.step(t, (i + 1) * p.dt, k)
            self._i = i + 1
            self._pending = None
        else:
            self._advance(kern, t, k, bad)
        held = self._off if bad is None else bad
        if k == 0.0:
            return self._report(i, t, False, self._zeros_v, self._off, self._no_status, None, held)
        capped = _capped(kern, bad)
        if res is None:  # closed form inside the kernel
            v_used, active = kern.v_used.copy(), kern.active > 0
            return self._report(i, t, True, v_used, active, self._ok_status, None, held, capped)
        v, active = res.v, res.active
        if bad is not None:  # a held episode's correction was not applied
            v, active = v.copy(), active.copy()
            v[bad], active[bad] = 0.0, False
        return self._report(i, t, True, v, active, res.status, res, held, capped)


class ClassicalES(ESBase):
    """Classical ES (paper eqs. th_dyn_classical–etaj_dyn_classical), explicit Euler.

    θ̂' = −kω_f G_J with the same estimator, dither and warm-up as
    :class:`SafeES` (module docstring). With ``params.penalty = w > 0`` the
    controller descends the penalized cost J − w·Σᵢ hᵢ (the usual way to add
    safety to Classical ES); then ``h`` is required in :meth:`tell`, and G_J, η_J
    estimate the gradient and value of the penalized cost.
    """

    _mode = "classical"
    filtered = False

    def __init__(self, params: ESParams, theta0: Any, *, on_nonfinite: str = "hold") -> None:
        super().__init__(params, theta0, on_nonfinite=on_nonfinite)
        self.penalty = params.penalty

    def _kernel_m(self, m: int) -> int:
        return 0

    def tell(self, J: Any, h: Any = None) -> StepInfo:
        """Advance one Euler step with J (and h when a penalty is set) measured at θ_i."""
        Jv = self._check_J(J)
        hv = None
        if self.penalty > 0:
            if h is None:
                raise ParameterError(
                    f"ClassicalES with penalty w = {self.penalty:g} descends J − w·h and needs h: "
                    f"call tell(J, h)"
                )
            hv = self._check_h(h)
        elif h is not None:
            hv = self._check_h(h)  # validated, then ignored (Classical ES has no safety term)
        bad = self._bad(Jv, hv) if self._hold else None  # batched: J, h are arrays
        if bad is not None:
            Jv, hv = self._prepare_held(Jv, hv, bad)
        if self.penalty > 0:
            self._m = n_rows(hv)
            Jv = Jv - self.penalty * (hv if isinstance(hv, float) else hv.sum(axis=1))
        p = self.params
        i = self._i
        t = i * p.dt
        k = self._k_now()
        kern = self._kernel
        if kern is None or self._pending is not None:
            kern, _ = self._begin(Jv, None, bad)
        kern.set_measurement(Jv, None)
        self._advance(kern, t, k, bad)
        held = self._off if bad is None else bad
        capped = _capped(kern, bad) if k > 0.0 else self._off
        return self._report(
            i, t, k > 0.0, self._zeros_v, self._off, self._no_status, None, held, capped
        )


#: The names phase A's :mod:`cbf_tune.core.fast_es` imported (kept for code written against them).
_ESBase = ESBase
_n_rows = n_rows

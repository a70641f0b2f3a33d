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
import math
from typing import Any

import numpy as np

from ..errors import ParameterError, ShapeError
from ..filters.base import FilterStatus, SafetyFilter
from ..filters.closed_form import ClosedFormFilter
from ..validation import finite_array, integer, require_finite
from .demod import demod_gain
from .kernel import StepKernel
from .params import ESParams
from .state import KEEP as _KEEP
from .state import ESState, StepInfo, check_state
from .state import measurement as _measurement
from .trust import dither_margin

__all__ = ["ClassicalES", "ESBase", "ESState", "SafeES", "StepInfo", "n_rows"]

log = logging.getLogger(__name__)


_ON_NONFINITE = ("hold", "stop")


def _capped(kern: StepKernel, bad: np.ndarray | None) -> np.ndarray:
    """(B,) the episodes whose step hit the trust radius (a held episode did not step)."""
    capped = kern.capped > 0
    if bad is not None:
        capped &= ~bad
    return capped


def n_rows(h: np.ndarray | float) -> int:
    """m, the number of safety metrics of a checked h (a float: 1; an array (B, m): m)."""
    return 1 if isinstance(h, float) else h.shape[1]


class ESBase:
    """The public base of the ES controllers: validation, dither, shapes, the protocol.

    What every controller of :mod:`cbf_tune.core` shares, and what a new one (e.g.
    :mod:`cbf_tune.core.fast_es`) subclasses: the checks of ``params`` (an
    :class:`~cbf_tune.core.params.ESParams`) and θ̂₀ (shape (n,) or (B, n)), the dither
    a⊙sin(ω t_i) and step counter (:attr:`step`, :attr:`t`), the measurement checks
    (``_check_J``, ``_check_h``), batched and unbatched read-outs, the step kernel of
    :mod:`cbf_tune.core.kernel` and :meth:`get_state`/:meth:`set_state` of the paper's
    estimator state. A subclass implements ``tell``.

    Attributes
    ----------
    holds_nonfinite : bool
        Class attribute: ``tell`` implements the ``on_nonfinite = "hold"`` policy of a
        batch (module docstring, "Bad measurements"). A subclass whose ``tell`` does not
        sets it False; then a NaN/inf measurement raises
        :class:`~cbf_tune.errors.NonFiniteError` for a batch too (the "stop" policy), so
        a bad value never enters the state.
    filtered : bool
        Class attribute: the controller has a safety filter, the ``safety_filter``
        argument (None: the paper's closed form); False for :class:`ClassicalES`. A
        subclass sets its own state in the ``_setup`` hook, called last in ``__init__``.
    """

    _mode = "closed"
    holds_nonfinite: bool = True
    filtered: bool = True

    def _attach_filter(self, safety_filter: Any) -> None:
        """Set :attr:`safety_filter` (None: the paper's closed form) and the M⁺ it applies,
        and reset it; a TypeError for anything but a
        :class:`~cbf_tune.filters.SafetyFilter`, a ParameterError for a one-row filter
        with ``n_constraints`` > 1."""
        if safety_filter is None:
            safety_filter = ClosedFormFilter()
        elif not isinstance(safety_filter, SafetyFilter):
            raise TypeError(
                f"safety_filter must be a cbf_tune.filters.SafetyFilter (ClosedFormFilter, "
                f"QPFilter, CvxpyFilter), got {type(safety_filter).__name__}"
            )
        if self._m is not None and self._m > 1 and not safety_filter.supports_multiple_constraints:
            raise ParameterError(
                f"{type(safety_filter).__name__} handles one safety constraint but "
                f"n_constraints = {self._m}; use QPFilter"
            )
        self.safety_filter = safety_filter
        self._m_plus = safety_filter.effective_m_plus(self.params.m_plus)
        safety_filter.reset()

    def _setup(self) -> None:
        """Hook: a subclass's own state, set at the end of ``__init__``."""

    def __init__(
        self,
        params: ESParams,
        theta0: Any,
        *,
        safety_filter: SafetyFilter | None = None,
        n_constraints: int | None = None,
        on_nonfinite: str = "hold",
    ) -> None:
        if on_nonfinite not in _ON_NONFINITE:
            raise ParameterError(
                f"on_nonfinite must be 'hold' (hold an episode whose J or h is NaN/inf, the "
                f"others go on) or 'stop' (raise, nothing moves), got {on_nonfinite!r}"
            )
        if not isinstance(params, ESParams):
            raise TypeError(
                f"params must be an ESParams, got {type(params).__name__}; build one with "
                f"ESParams(dt=..., a=..., k=..., omega_f=..., omegas=[...])"
            )
        th = finite_array("theta0", theta0)
        if th.ndim == 1 and th.shape[0] >= 1:
            self._batched = False
            th = th[None, :]
        elif th.ndim == 2 and th.shape[0] >= 1 and th.shape[1] >= 1:
            self._batched = True
        else:
            raise ShapeError(
                f"theta0 must have shape (n,) for one episode or (B, n) for B episodes, got "
                f"shape {th.shape}"
            )
        self.params = params
        self.B, self.n = th.shape
        self._a = params.amplitudes(self.n)
        self._w = params.frequencies(self.n)
        # the dither margin's weights: G_h of the paper's estimators averages to Γ⊙∇h
        # (cbf_tune.core.trust), so a ⊘ Γ; the compensated controllers use a (_setup)
        self._mw = self._a / demod_gain(self._w, params.omega_f, params.dt)
        self._theta0 = np.ascontiguousarray(th, dtype=float).copy()
        self._m: int | None = (
            None if n_constraints is None else integer("n_constraints", n_constraints, minimum=1)
        )
        self._i = 0
        self._kernel: StepKernel | None = None
        self._m_plus = params.m_plus
        self._no_status = np.full(self.B, FilterStatus.WARMUP, dtype=np.int8)
        self._no_status.flags.writeable = False
        self._zeros_v = np.zeros((self.B, self.n))
        self._zeros_v.flags.writeable = False
        self._off = np.zeros(self.B, dtype=bool)
        self._off.flags.writeable = False
        self.on_nonfinite = on_nonfinite
        # hold bad episodes (batches only: one episode has nothing to go on without it)
        self._hold = self._batched and on_nonfinite == "hold" and self.holds_nonfinite
        self._pending: np.ndarray | None = None  # (B,) estimators not started yet
        if self.filtered:
            self._attach_filter(safety_filter)
        elif safety_filter is not None:
            raise ParameterError(f"{type(self).__name__} has no safety filter")
        self._setup()

    # ------------------------------------------------------------- the kernel
    def _kernel_m(self, m: int) -> int:
        return m

    def _make_kernel(self, m: int) -> StepKernel:
        p = self.params
        k = StepKernel(
            self.B, self.n, self._kernel_m(m),
            a=self._a, w=self._w, omega_f=p.omega_f, dt=p.dt, c=p.c,
            m_plus=self._m_plus, mode=self._mode, radius=p.trust_radius,
            kappa=p.dither_margin, allowance=p.dip_allowance, margin_weights=self._mw,
        )  # fmt: skip
        k.theta_hat[:] = self._theta0
        k.theta[:] = self._theta0 + self._a * np.sin(self._w * 0.0)
        return k

    # ---------------------------------------------------------------- shapes
    def _out(self, x: np.ndarray) -> np.ndarray:
        return x.copy() if self._batched else x[0].copy()

    def _out_h(self, x: np.ndarray) -> np.ndarray:
        y = x[:, 0] if x.shape[1] == 1 else x
        return y.copy() if self._batched else y[0].copy()

    @property
    def step(self) -> int:
        """Index i of the next step (number of completed tells)."""
        return self._i

    @property
    def t(self) -> float:
        """t_i = i·dt of the next step [s]."""
        return self._i * self.params.dt

    @property
    def batched(self) -> bool:
        return self._batched

    @property
    def n_constraints(self) -> int | None:
        """m, fixed by the constructor or the first tell (None before)."""
        return self._m

    @property
    def theta_hat(self) -> np.ndarray:
        """θ̂, shape (n,) or (B, n)."""
        k = self._kernel
        return self._out(self._theta0 if k is None else k.theta_hat)

    @property
    def theta0(self) -> np.ndarray:
        """θ̂ at the start."""
        return self._out(self._theta0)

    @property
    def G_J(self) -> np.ndarray:
        """Estimate of ∇J, shape (n,) or (B, n)."""
        k = self._kernel
        return self._out(np.zeros((self.B, self.n)) if k is None else k.G_J)

    @property
    def eta_J(self) -> np.ndarray:
        """Estimate of J, shape () or (B,) (0 before the first tell)."""
        k = self._kernel
        return self._out(np.zeros(self.B) if k is None else k.eta_J)

    @property
    def G_h(self) -> np.ndarray:
        """Estimate of ∇h: (n,), (m, n), (B, n) or (B, m, n) (m axis dropped when m = 1)."""
        k = self._kernel
        m = self._m or 1
        return self._out_h(np.zeros((self.B, m, self.n)) if k is None or k.m == 0 else k.G_h)

    @property
    def eta_h(self) -> np.ndarray:
        """Estimate of h: (), (m,), (B,) or (B, m) (m axis dropped when m = 1)."""
        k = self._kernel
        m = self._m or 1
        return self._out_h(np.zeros((self.B, m)) if k is None or k.m == 0 else k.eta_h)

    def dither(self, t: float | None = None) -> np.ndarray:
        """S(t) = a⊙sin(ωt), shape (n,) (default: at the next step's t_i)."""
        return self._a * np.sin(self._w * (self.t if t is None else t))

    # -------------------------------------------------------------- protocol
    def ask(self) -> np.ndarray:
        """θ_i = θ̂_i + a⊙sin(ω t_i): where to measure next, shape (n,) or (B, n)."""
        k = self._kernel
        if k is None:
            theta = self._theta0 + self._a * np.sin(self._w * self.t)
        else:
            theta = k.theta.copy()
        return theta if self._batched else theta[0]

    def _check_J(self, J: Any) -> np.ndarray | float:
        if not self._batched and isinstance(J, float | int) and not isinstance(J, bool):
            if not math.isfinite(J):
                require_finite("J", np.asarray(J, dtype=float), hint=_KEEP)
            return float(J)
        arr = _measurement("J", J)
        if self._batched:
            if arr.shape != (self.B,):
                raise ShapeError(
                    f"J must have shape ({self.B},) (one value per episode), got {arr.shape}"
                )
        elif arr.size != 1:
            raise ShapeError(f"J must be a scalar for one episode, got shape {arr.shape}")
        arr = arr.reshape(self.B)
        if not self._hold and not np.isfinite(arr).all():
            require_finite("J", arr, hint=_KEEP)
        return arr

    def _check_h(self, h: Any) -> np.ndarray | float:
        if (
            not self._batched
            and isinstance(h, float | int)
            and not isinstance(h, bool)
            and self._m in (None, 1)
        ):
            if not math.isfinite(h):
                require_finite("h", np.asarray(h, dtype=float), hint=_KEEP)
            return float(h)
        arr = _measurement("h", h)
        B = self.B
        if self._batched:
            if arr.shape == (B,):
                m = 1
            elif arr.ndim == 2 and arr.shape[0] == B and arr.shape[1] >= 1:
                m = arr.shape[1]
            else:
                raise ShapeError(
                    f"h must have shape ({B},) or ({B}, m) for {B} episodes, got {arr.shape}"
                )
        elif arr.ndim == 0:
            m = 1
        elif arr.ndim == 1 and arr.shape[0] >= 1:
            m = arr.shape[0]
        else:
            raise ShapeError(f"h must be a scalar or shape (m,) for one episode, got {arr.shape}")
        if self._m is not None and m != self._m:
            raise ShapeError(f"h has {m} safety metric(s) but this controller has {self._m}")
        arr = arr.reshape(B, m)
        if not self._hold and not np.isfinite(arr).all():
            require_finite("h", arr, hint=_KEEP)
        return arr

    def _bad(self, J: np.ndarray, h: np.ndarray | None) -> np.ndarray | None:
        """(B,) mask of the episodes whose J or h is NaN/inf, or None if there are none."""
        if np.isfinite(J).all() and (h is None or np.isfinite(h).all()):
            return None
        bad = ~np.isfinite(J)
        if h is not None:
            bad |= ~np.isfinite(h).all(axis=1)
        return bad

    def _prepare_held(
        self, J: np.ndarray, h: np.ndarray | None, bad: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Copies of J, h with finite placeholders in the held rows (restored after the step)."""
        J = J.copy()
        J[bad] = 0.0
        if h is not None:
            h = h.copy()
            h[bad] = 0.0
        return J, h

    def _begin(
        self, J: np.ndarray | float, h: np.ndarray | float | None, bad: np.ndarray | None
    ) -> tuple[StepKernel, Any]:
        """The kernel ready for this step, and how to undo that if the step is rejected.

        Starts the kernel on the first tell; starts the estimators of pending episodes
        that now have a finite measurement (η ← J_i, h_i).
        """
        kern = self._kernel
        if kern is None:
            undo = ("new", self._m)
            kern = self._start(J, h)
            if bad is not None:
                self._pending = bad.copy()
            return kern, undo
        pend = self._pending
        if pend is None:
            return kern, None
        start = pend if bad is None else pend & ~bad
        undo = ("rows", start, kern.eta_J[start].copy(), None)
        kern.eta_J[start] = J[start]
        if h is not None and kern.m:
            undo = ("rows", start, undo[2], kern.eta_h[start].copy())
            kern.eta_h[start] = h[start]
        return kern, undo

    def _undo(self, undo: Any) -> None:
        """Put back what :meth:`_begin` changed (a rejected tell leaves no trace)."""
        if undo is None:
            return
        if undo[0] == "new":
            self._kernel, self._m, self._pending = None, undo[1], None
            return
        _, start, eta_J, eta_h = undo
        kern = self._kernel
        kern.eta_J[start] = eta_J
        if eta_h is not None:
            kern.eta_h[start] = eta_h

    def _advance(self, kern: StepKernel, t: float, k: float, bad: np.ndarray | None) -> None:
        """The Euler step; held episodes (``bad``) keep their state."""
        i = self._i
        t_next = (i + 1) * self.params.dt
        if bad is None:
            kern.step(t, t_next, k)
            self._i = i + 1
            self._pending = None  # every episode has a finite measurement: all started
            return
        x_old = kern.x[bad]
        kern.step(t, t_next, k)
        kern.x[bad] = x_old
        kern.theta[bad] = x_old[:, : self.n] + self._a * np.sin(self._w * t_next)
        kern.v_used[bad] = 0.0
        kern.active[bad] = 0.0
        if self._pending is not None:
            self._pending = self._pending & bad
            if not self._pending.any():
                self._pending = None
        self._i = i + 1
        log.debug("step %d: held episode(s) %s (J or h NaN/inf)", i, np.flatnonzero(bad))

    def _start(self, J: np.ndarray | float, h: np.ndarray | float | None) -> StepKernel:
        """Build the kernel on the first tell: η_J ← J_0, η_h ← h_0, G_J = G_h = 0."""
        m = 1 if h is None else n_rows(h)
        if self._m is None and h is not None:
            self._m = m
        kern = self._make_kernel(m)
        kern.eta_J[:] = J
        if h is not None and kern.m:
            kern.eta_h[:] = h if isinstance(h, float) else h.reshape(kern.eta_h.shape)
        self._kernel = kern
        return kern

    def _k_now(self) -> float:
        return 0.0 if self._i < self.params.warmup_steps else self.params.k

    # ------------------------------------------------------------ save/load
    def get_state(self) -> ESState:
        """A copy of the full state (batched shapes)."""
        k = self._kernel
        m = self._m or 1
        if k is None:
            return ESState(
                step=self._i,
                theta_hat=self._theta0.copy(),
                G_J=np.zeros((self.B, self.n)),
                eta_J=np.zeros(self.B),
                G_h=np.zeros((self.B, m, self.n)),
                eta_h=np.zeros((self.B, m)),
                initialized=False,
            )
        has_h = k.m > 0
        return ESState(
            step=self._i,
            theta_hat=k.theta_hat.copy(),
            G_J=k.G_J.copy(),
            eta_J=k.eta_J.copy(),
            G_h=k.G_h.copy() if has_h else np.zeros((self.B, m, self.n)),
            eta_h=k.eta_h.copy() if has_h else np.zeros((self.B, m)),
            initialized=True,
            pending=None if self._pending is None else self._pending.copy(),
        )

    def set_state(self, state: ESState) -> None:
        """Restore a state from :meth:`get_state`.

        Every field is checked first (an :class:`ESState`; step an integer >= 0; the
        arrays finite and of this controller's shapes; m consistent with the
        controller's), so a bad state raises and leaves the controller unchanged.
        """
        m = check_state(state, self.B, self.n)
        self._check_m(m)
        self._i = int(state.step)
        if not state.initialized:
            self._kernel = None
            self._pending = None
            self._theta0 = np.array(state.theta_hat, dtype=float)
            return
        if self._m is None:
            self._m = m
        kern = self._make_kernel(m)
        kern.theta_hat[:] = state.theta_hat
        kern.G_J[:] = state.G_J
        kern.eta_J[:] = state.eta_J
        if kern.m:
            kern.G_h[:] = state.G_h
            kern.eta_h[:] = state.eta_h
        kern.theta[:] = state.theta_hat + self._a * np.sin(self._w * (self._i * self.params.dt))
        self._kernel = kern
        pend = None if state.pending is None else np.array(state.pending, dtype=bool)
        self._pending = pend if pend is not None and pend.any() else None

    def _check_m(self, m: int) -> None:
        """A restored state's number of safety metrics must suit this controller."""
        if self._m is not None and m != self._m:
            raise ShapeError(f"state has {m} safety metric(s) but this controller has {self._m}")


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
            return self._info(i, t, False, self._zeros_v, self._off, self._no_status, None, held)
        capped = _capped(kern, bad)
        if res is None:  # closed form inside the kernel
            status = self._ok_status
            if not self._batched:
                return StepInfo(
                    i, t, True, kern.v_used[0].copy(), bool(kern.active[0] > 0), status[0], None,
                    False, bool(capped[0]),
                )  # fmt: skip
            return StepInfo(
                i, t, True, kern.v_used.copy(), kern.active > 0, status, None, held, capped
            )
        v, active = res.v, res.active
        if bad is not None:  # a held episode's correction was not applied
            v, active = v.copy(), active.copy()
            v[bad], active[bad] = 0.0, False
        return self._info(i, t, True, v, active, res.status, res, held, capped)

    def _info(self, i, t, adapting, v, active, status, res, held, capped=None) -> StepInfo:
        if self._batched:
            return StepInfo(
                i,
                t,
                adapting,
                v,
                active,
                status,
                res,
                held,
                self._off if capped is None else capped,
            )
        return StepInfo(
            i, t, adapting, v[0], active[0], status[0], res, False,
            False if capped is None else bool(capped[0]),
        )  # fmt: skip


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
        capped = _capped(kern, bad) if k > 0.0 else self._off
        if self._batched:
            held = self._off if bad is None else bad
            return StepInfo(
                i, t, k > 0.0, self._zeros_v, self._off, self._no_status, None, held, capped
            )
        return StepInfo(
            i, t, k > 0.0, self._zeros_v[0], self._off[0], self._no_status[0], None, False,
            bool(capped[0]),
        )  # fmt: skip


#: The names phase A's :mod:`cbf_tune.core.fast_es` imported (kept for code written against them).
_ESBase = ESBase
_n_rows = n_rows

"""The base of the ES controllers: validation, dither, shapes, undo, state, the step report.

:class:`ESBase` is what every controller of :mod:`cbf_tune.core` shares (:class:`SafeES`,
:class:`ClassicalES`, the numpy controllers of :mod:`cbf_tune.core.fast_es`); the
discretization it serves is stated in :mod:`cbf_tune.core.es`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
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

__all__ = ["ESBase", "n_rows"]

log = logging.getLogger(__name__)


_ON_NONFINITE = ("hold", "stop")


@dataclass(frozen=True, slots=True)
class _Undo:
    """What :meth:`ESBase._begin` changed, to put back if the step is rejected.

    ``new_kernel``: the kernel was built by this tell (undo: drop it, restore ``m``);
    otherwise the estimators of the episodes ``rows`` were started (undo: their old
    η_J and η_h).
    """

    new_kernel: bool
    m: int | None = None
    rows: np.ndarray | None = None
    eta_J: np.ndarray | None = None
    eta_h: np.ndarray | None = None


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
    ) -> tuple[StepKernel, _Undo | None]:
        """The kernel ready for this step, and how to undo that if the step is rejected.

        Starts the kernel on the first tell; starts the estimators of pending episodes
        that now have a finite measurement (η ← J_i, h_i).
        """
        kern = self._kernel
        if kern is None:
            undo = _Undo(new_kernel=True, m=self._m)
            kern = self._start(J, h)
            if bad is not None:
                self._pending = bad.copy()
            return kern, undo
        pend = self._pending
        if pend is None:
            return kern, None
        start = pend if bad is None else pend & ~bad
        has_h = h is not None and kern.m > 0
        undo = _Undo(
            new_kernel=False,
            rows=start,
            eta_J=kern.eta_J[start].copy(),
            eta_h=kern.eta_h[start].copy() if has_h else None,
        )
        kern.eta_J[start] = J[start]
        if has_h:
            kern.eta_h[start] = h[start]
        return kern, undo

    def _undo(self, undo: _Undo | None) -> None:
        """Put back what :meth:`_begin` changed (a rejected tell leaves no trace)."""
        if undo is None:
            return
        if undo.new_kernel:
            self._kernel, self._m, self._pending = None, undo.m, None
            return
        kern = self._kernel
        kern.eta_J[undo.rows] = undo.eta_J
        if undo.eta_h is not None:
            kern.eta_h[undo.rows] = undo.eta_h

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

    def _report(
        self,
        i: int,
        t: float,
        adapting: bool,
        v: np.ndarray,
        active: np.ndarray,
        status: np.ndarray,
        res: Any = None,
        held: Any = False,
        capped: np.ndarray | None = None,
    ) -> StepInfo:
        """The :class:`StepInfo` of step i from batched arrays (one episode: its row, and
        ``nonfinite`` False since a NaN raises); ``capped`` (B,): the step hit the trust
        radius (None: no episode did)."""
        if self._batched:
            return StepInfo(
                step=i, t=t, adapting=adapting, correction=v, safety_active=active,
                status=status, filter_result=res, nonfinite=held,
                capped=self._off if capped is None else capped,
            )  # fmt: skip
        return StepInfo(
            step=i, t=t, adapting=adapting, correction=v[0], safety_active=active[0],
            status=status[0], filter_result=res,
            capped=False if capped is None else bool(capped[0]),
        )  # fmt: skip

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

"""One step of the lesson's Safe ES run, explained: what the side panel shows.

:func:`step_view` takes the estimates G_J, G_h, η_h of step i, re-solves the lesson's
filter at them (the correction v, equal to the one the run applied), evaluates each CBF row
c·η_h + G_hᵀ(−G_J + v) ≥ 0, and for the QP poses the normalized rows ĝⱼᵀv ≥ r̂ⱼ with
:func:`cbf_tune.filters.qp.build_qp_batch` and marks the ones that bind (the active rows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from ..filters import FilterStatus
from ..filters.qp import build_qp_batch
from ..validation import integer
from .lesson import Lesson, make_page_filter

__all__ = ["BIND_TOL", "RowView", "StepView", "step_view"]

#: Tolerance for "this QP row binds": |ĝᵀv − r̂| ≤ BIND_TOL·(1 + |r̂|). The filters return
#: solutions verified to 1e-9 (QPFilter's feasibility_tol); 1e-7 leaves room for the
#: backends' own accuracy (OSQP polishes to about 1e-9) while a row that is slack by more
#: than 1e-7 in units of G_J is clearly not binding.
BIND_TOL = 1e-7


@dataclass(frozen=True)
class RowView:
    """One normalized CBF row of the QP, ĝᵀv ≥ r̂, at one step.

    ``margin`` = ĝᵀv − r̂ (≥ 0 when the row holds; 0 when it binds). A row with G_h = 0 is
    dropped by the M⁺ cap (``dropped``, margin NaN).
    """

    index: int
    name: str
    g_hat: np.ndarray
    r_hat: float
    margin: float
    binding: bool
    dropped: bool


@dataclass(frozen=True)
class StepView:
    """Step i of the Safe ES run, explained (what the side panel shows).

    Attributes
    ----------
    step, t : int, float
        Index and time [s].
    adapting : bool
        k > 0 at this step (False during the warm-up: the filter is not applied).
    theta_hat, theta : ndarray (2,)
        θ̂_i and the dithered θ_i = θ̂_i + a·sin(ω t_i).
    G_J : ndarray (n,)
    G_h : ndarray (m, n)
    eta_h : ndarray (m,)
        The estimates at step i (before its update).
    grad_J, grad_h, h : ndarray
        The exact ∇J, ∇h, h at θ̂_i.
    filter_name : str
        ``"closed-form"`` or ``"qp:<backend>"``.
    v : ndarray (n,)
        The filter re-solved at the estimates of step i.
    v_recorded : ndarray (n,)
        The correction the run applied at step i (zeros during the warm-up).
    active : bool
        v ≠ 0.
    status : str
        :class:`~cbf_tune.filters.FilterStatus` name of the re-solve.
    nominal_margin : ndarray (m,)
        c·η_h − G_hᵀG_J: the CBF row at v = 0 (negative: the nominal step breaks it).
    margin : ndarray (m,)
        c·η_h + G_hᵀ(−G_J + v) ≥ 0: the CBF row with the correction (0 where it binds).
    gh_norm2 : ndarray (m,)
        ‖G_h,j‖².
    capped : ndarray of bool (m,)
        ‖G_h,j‖²·M⁺ ≤ 1: the closed form uses M⁺ instead of ‖G_h‖⁻².
    A : float
        The closed form's multiplier, v = A·G_h (m = 1; NaN otherwise).
    rows : tuple of RowView
        The QP rows (``build_qp_batch``), with the binding ones marked.
    """

    step: int
    t: float
    adapting: bool
    theta_hat: np.ndarray
    theta: np.ndarray
    G_J: np.ndarray
    G_h: np.ndarray
    eta_h: np.ndarray
    grad_J: np.ndarray
    grad_h: np.ndarray
    h: np.ndarray
    filter_name: str
    v: np.ndarray
    v_recorded: np.ndarray
    active: bool
    status: str
    nominal_margin: np.ndarray
    margin: np.ndarray
    gh_norm2: np.ndarray
    capped: np.ndarray
    A: float
    rows: tuple[RowView, ...]

    @property
    def active_rows(self) -> list[int]:
        """Indices of the binding QP rows."""
        return [r.index for r in self.rows if r.binding]


def step_view(lesson: Lesson, step: int) -> StepView:
    """Explain step ``step`` of the lesson's Safe ES run (see :class:`StepView`)."""
    N = lesson.n_steps
    i = integer("step", step, minimum=0)
    if i >= N:
        raise ParameterError(f"step must be in 0..{N - 1}, got {step}")
    s, r = lesson.settings, lesson.safe
    G_J = r.G_J[i]
    G_h = r.G_h[i]
    eta_h = r.eta_h[i]
    filt = make_page_filter(s)
    res = filt.solve(G_J[None], G_h[None], eta_h[None], s.c, m_plus=s.m_plus)
    v = res.v[0]
    gg = np.einsum("mi,mi->m", G_h, G_h)
    nominal = s.c * eta_h - G_h @ G_J
    margin = s.c * eta_h + G_h @ (-G_J + v)
    A = float(v @ G_h[0] / gg[0]) if G_h.shape[0] == 1 and gg[0] > 0 else math.nan
    q = build_qp_batch(G_J[None], G_h[None], eta_h[None], s.c, m_plus=s.m_plus)
    rows = []
    names = lesson.safe.constraint_names
    active = bool(np.any(v != 0.0))
    for j in range(G_h.shape[0]):
        rhat = float(q.rhs[0, j])
        ghat = q.rows[0, j]
        dropped = not math.isfinite(rhat)
        mg = math.nan if dropped else float(ghat @ v - rhat)
        binding = active and not dropped and abs(mg) <= BIND_TOL * (1.0 + abs(rhat))
        rows.append(RowView(j, names[j], ghat.copy(), rhat, mg, binding, dropped))
    return StepView(
        step=i,
        t=float(r.t[i]),
        adapting=i >= s.warmup_steps and s.k > 0,
        theta_hat=r.theta_hat[i].copy(),
        theta=r.theta[i].copy(),
        G_J=G_J.copy(),
        G_h=G_h.copy(),
        eta_h=eta_h.copy(),
        grad_J=lesson.exact.grad_J[i].copy(),
        grad_h=lesson.exact.grad_h[i].copy(),
        h=lesson.exact.h[i].copy(),
        filter_name=filt.name,
        v=v.copy(),
        v_recorded=r.correction[i].copy(),
        active=active,
        status=FilterStatus(int(res.status[0])).name,
        nominal_margin=nominal,
        margin=margin,
        gh_norm2=gg,
        capped=gg * s.m_plus <= 1.0,
        A=A,
        rows=tuple(rows),
    )

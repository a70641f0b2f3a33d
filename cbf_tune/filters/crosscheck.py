"""Cross-check the closed-form filter against every QP backend on a set of states.

>>> from cbf_tune.filters import cross_check, random_states
>>> states = random_states(4, 500, rng=0)
>>> print(cross_check(*states, c=1.0))          # doctest: +SKIP

For each backend: the largest ‖v_QP − v_closed‖∞ over all states and over the
regular states (‖G_h‖² ≥ 1/M⁺, where the QP is the paper's QP1–QP2 verbatim),
how many states differ by more than ``tol`` and the median time per solve
(over the states where the filter is active, i.e. a QP is actually solved).
The row ``qp:<solver> (no M⁺ cap)`` solves QP1–QP2 verbatim everywhere, to show
where and why it departs from the closed form: only where ‖G_h‖² < 1/M⁺.
"""

from __future__ import annotations

import contextlib
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import SolverNotFoundError
from .base import FilterStatus, SafetyFilter
from .closed_form import ClosedFormFilter
from .cvxpy_filter import CvxpyFilter
from .qp import QPFilter, available_solvers

__all__ = ["CrossCheckReport", "CrossCheckRow", "cross_check", "random_states"]


def random_states(
    n: int,
    count: int,
    *,
    rng: int | np.random.Generator | None = None,
    tiny_fraction: float = 0.15,
    scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random filter states (G_J, G_h, eta_h) of shapes (N, n), (N, n), (N,).

    Gradients are Gaussian with random log-uniform magnitudes over six decades
    (so both branches of the M⁺ cap occur; ``tiny_fraction`` of the states get
    ‖G_h‖ below 1e-2, i.e. ‖G_h‖² < 1/M⁺ for M⁺ = 1e4), η_h is Gaussian:
    about half the states need a correction.
    """
    g = np.random.default_rng(rng)
    mag = lambda lo, hi: 10 ** g.uniform(lo, hi, (count, 1))  # noqa: E731
    G_J = g.standard_normal((count, n)) * mag(-3, 1) * scale
    G_h = g.standard_normal((count, n)) * mag(-2, 1) * scale
    tiny = g.random(count) < tiny_fraction
    G_h[tiny] *= 10 ** g.uniform(-6, -3, (int(tiny.sum()), 1))
    eta_h = g.standard_normal(count) * scale
    return G_J, G_h, eta_h


@dataclass(frozen=True)
class CrossCheckRow:
    backend: str
    max_diff: float
    max_diff_regular: float
    n_differ: int
    n_regular_differ: int
    n_relaxed_or_held: int
    median_us: float
    solves: int


@dataclass
class CrossCheckReport:
    """Result of :func:`cross_check`; ``str()`` gives a table, :meth:`to_pandas` a DataFrame."""

    n_states: int
    n_active: int
    n_tiny: int
    m_plus: float
    tol: float
    closed_form_median_us: float
    rows: list[CrossCheckRow] = field(default_factory=list)

    def to_pandas(self):  # pragma: no cover - thin wrapper
        import pandas as pd

        return pd.DataFrame([r.__dict__ for r in self.rows]).set_index("backend")

    def to_markdown(self) -> str:
        head = (
            f"{self.n_states} states ({self.n_active} with an active filter, {self.n_tiny} with "
            f"‖G_h‖² < 1/M⁺, M⁺ = {self.m_plus:g}); closed form "
            f"{self.closed_form_median_us:.1f} µs per call; tolerance {self.tol:g}\n\n"
        )
        lines = [
            "| backend | max diff (all) | max diff (‖G_h‖² ≥ 1/M⁺) | states > tol (all / regular) "
            "| relaxed or held | µs per solve (median) |",
            "|---|---|---|---|---|---|",
        ]
        for r in self.rows:
            lines.append(
                f"| {r.backend} | {r.max_diff:.2e} | {r.max_diff_regular:.2e} | "
                f"{r.n_differ} / {r.n_regular_differ} | {r.n_relaxed_or_held} | {r.median_us:.1f} |"
            )
        return head + "\n".join(lines) + "\n"

    __str__ = to_markdown

    def row(self, backend: str) -> CrossCheckRow:
        for r in self.rows:
            if r.backend == backend:
                return r
        raise KeyError(backend)


def _default_filters(raw_solver: str | None) -> list[SafetyFilter]:
    filters: list[SafetyFilter] = [QPFilter(), QPFilter("osqp-block")]
    solvers = available_solvers()
    for s in ("osqp", "daqp"):
        if s in solvers:
            filters.append(QPFilter(s, fast=True))
    for s in solvers:
        filters.append(QPFilter(s, fast=False))
    with contextlib.suppress(SolverNotFoundError):  # cvxpy without Clarabel: skip that row
        filters.append(CvxpyFilter("CLARABEL"))
    if raw_solver and raw_solver in solvers:
        filters.append(QPFilter(raw_solver, fast=raw_solver in ("osqp", "daqp"), m_plus_cap=False))
    return filters


def _label(f: SafetyFilter) -> str:
    if isinstance(f, QPFilter):
        own = f.solver in ("batched", "osqp-block")  # backends of their own: no route to name
        label = f"qp:{f.solver}" + ("" if own else " (fast)" if f.fast else " (qpsolvers)")
        return label + ("" if f.m_plus_cap else " (no M⁺ cap)")
    return f.name


def cross_check(
    G_J: Any,
    G_h: Any,
    eta_h: Any,
    c: float = 1.0,
    *,
    m_plus: float = 1e4,
    filters: list[SafetyFilter] | None = None,
    tol: float = 1e-8,
    raw_solver: str | None = "daqp",
) -> CrossCheckReport:
    """Compare the closed form with QP backends on N states.

    Parameters
    ----------
    G_J, G_h, eta_h : array_like, shapes (N, n), (N, n), (N,)
        The states (one constraint).
    c, m_plus : float
        Filter constants.
    filters : list of SafetyFilter, optional
        What to compare; default: the batched exact solver (QPFilter's default), the
        block-diagonal OSQP problem, the fast osqp/daqp paths, every installed qpsolvers
        backend, cvxpy/Clarabel, and ``raw_solver`` without the M⁺ cap.
    tol : float
        A state "differs" when ‖v_QP − v_closed‖∞ > tol.
    """
    G_J = np.asarray(G_J, dtype=float)
    G_h = np.asarray(G_h, dtype=float)
    eta_h = np.asarray(eta_h, dtype=float)
    N = G_J.shape[0]
    Gh3, eh2 = G_h[:, None, :], eta_h[:, None]
    cf = ClosedFormFilter(m_plus=m_plus)
    ref = cf.solve(G_J, Gh3, eh2, c, m_plus=m_plus)
    regular = np.einsum("bi,bi->b", G_h, G_h) * m_plus >= 1.0
    active = ref.active
    t_cf = []
    for b in range(min(N, 200)):
        t0 = time.perf_counter()
        cf.solve(G_J[b : b + 1], Gh3[b : b + 1], eh2[b : b + 1], c, m_plus=m_plus)
        t_cf.append(time.perf_counter() - t0)
    report = CrossCheckReport(
        n_states=N,
        n_active=int(active.sum()),
        n_tiny=int((~regular).sum()),
        m_plus=m_plus,
        tol=tol,
        closed_form_median_us=float(np.median(t_cf) * 1e6),
    )
    for f in filters if filters is not None else _default_filters(raw_solver):
        v = np.zeros_like(G_J)
        st = np.zeros(N, dtype=np.int8)
        times = []
        f.reset()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for b in range(N):
                t0 = time.perf_counter()
                r = f.solve(G_J[b : b + 1], Gh3[b : b + 1], eh2[b : b + 1], c, m_plus=m_plus)
                dt = time.perf_counter() - t0
                if active[b]:
                    times.append(dt)
                v[b], st[b] = r.v[0], r.status[0]
        d = np.max(np.abs(v - ref.v), axis=1)
        report.rows.append(
            CrossCheckRow(
                backend=_label(f),
                max_diff=float(d.max(initial=0.0)),
                max_diff_regular=float(d[regular].max(initial=0.0)),
                n_differ=int((d > tol).sum()),
                n_regular_differ=int((d[regular] > tol).sum()),
                n_relaxed_or_held=int((st != FilterStatus.OK).sum()),
                median_us=float(np.median(times) * 1e6) if times else 0.0,
                solves=len(times),
            )
        )
    return report

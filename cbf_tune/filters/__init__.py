"""Safety filters: the paper's closed form, and the CBF-QP (batched, OSQP, qpsolvers, cvxpy).

>>> from cbf_tune.filters import ClosedFormFilter, QPFilter
>>> ClosedFormFilter(m_plus=1e4).correction(G_J, G_h, eta_h, c)     # doctest: +SKIP
>>> QPFilter().correction(G_J, G_h, eta_h, c)        # the batched exact solver  # doctest: +SKIP
>>> QPFilter("osqp").correction(G_J, G_h, eta_h, c)  # OSQP per episode          # doctest: +SKIP

Layout:

* :mod:`~cbf_tune.filters.base`: the interface (SafetyFilter, FilterResult, FilterStatus);
* :mod:`~cbf_tune.filters.law`: the paper's M⁺-capped closed form, written once (numpy
  and CasADi); :mod:`~cbf_tune.filters.closed_form`: ClosedFormFilter;
* :mod:`~cbf_tune.filters.problem`: the CBF-QP as posed (normalized rows, M⁺ cap, bounds,
  rate limits, the relaxed problem); :mod:`~cbf_tune.filters.verify`: the check of
  every solution (feasibility and KKT optimality);
* :mod:`~cbf_tune.filters.qp`: QPFilter and the infeasibility policy;
  :mod:`~cbf_tune.filters.cvxpy_filter`: CvxpyFilter;
* :mod:`~cbf_tune.filters.backends`: one module per QP backend (batched, osqp,
  osqp-block, daqp, qpsolvers, cvxpy), each returning a QPSolution;
  :mod:`~cbf_tune.filters.kkt`: the small KKT linear algebra the batched solver and the
  verification share; :mod:`~cbf_tune.filters.compiled`: the in-loop one-row path
  (pose, solve, check) as compiled CasADi functions over B episodes;
* :mod:`~cbf_tune.filters.crosscheck`: compare them all (:func:`cross_check`).
"""

from typing import Any

from .base import FilterResult, FilterStatus, SafetyFilter
from .closed_form import ClosedFormFilter
from .crosscheck import CrossCheckReport, cross_check, random_states
from .cvxpy_filter import CvxpyFilter
from .qp import QPFilter, available_solvers

__all__ = [
    "HIGH_ACCURACY",
    "ClosedFormFilter",
    "CrossCheckReport",
    "CvxpyFilter",
    "FilterResult",
    "FilterStatus",
    "QPFilter",
    "SafetyFilter",
    "available_solvers",
    "cross_check",
    "make_filter",
    "random_states",
]


def __getattr__(name: str) -> Any:
    if name == "HIGH_ACCURACY":  # imported on demand: it imports qpsolvers (see .qp)
        from .backends.qpsolvers import HIGH_ACCURACY

        return HIGH_ACCURACY
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_filter(kind: str = "closed-form", solver: str | None = None, **options) -> SafetyFilter:
    """Build a filter by name: ``"closed-form"``, ``"qp"`` (:class:`QPFilter` with
    ``solver``; default its default, the batched exact solver), or ``"cvxpy"`` (cvxpy
    solver ``solver``)."""
    from ..errors import UnknownNameError

    if kind == "closed-form":
        if solver is not None:
            raise UnknownNameError("the closed-form filter takes no solver; use --filter qp")
        return ClosedFormFilter(**options)
    if kind == "qp":
        return QPFilter(solver, **options) if solver else QPFilter(**options)
    if kind == "cvxpy":
        return CvxpyFilter(solver or "CLARABEL", **options)
    raise UnknownNameError(f"unknown filter {kind!r}; choose closed-form, qp or cvxpy")

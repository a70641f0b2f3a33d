"""Safety filters: the paper's closed form, and the CBF-QP through qpsolvers or cvxpy.

>>> from cbf_tune.filters import ClosedFormFilter, QPFilter
>>> ClosedFormFilter(m_plus=1e4).correction(G_J, G_h, eta_h, c)     # doctest: +SKIP
>>> QPFilter(solver="osqp").correction(G_J, G_h, eta_h, c)          # doctest: +SKIP

See :mod:`cbf_tune.filters.qp` for the QP, its M⁺ cap, bounds, rate limits and
the infeasibility policy, and :func:`cross_check` to compare them all.
"""

from .base import FilterResult, FilterStatus, SafetyFilter
from .closed_form import ClosedFormFilter
from .crosscheck import CrossCheckReport, cross_check, random_states
from .cvxpy_filter import CvxpyFilter
from .qp import HIGH_ACCURACY, QPFilter, available_solvers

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


def make_filter(kind: str = "closed-form", solver: str | None = None, **options) -> SafetyFilter:
    """Build a filter by name: ``"closed-form"``, ``"qp"`` (qpsolvers backend ``solver``),
    or ``"cvxpy"`` (cvxpy solver ``solver``)."""
    from ..errors import UnknownNameError

    if kind == "closed-form":
        if solver is not None:
            raise UnknownNameError("the closed-form filter takes no solver; use --filter qp")
        return ClosedFormFilter(**options)
    if kind == "qp":
        return QPFilter(solver or "osqp", **options)
    if kind == "cvxpy":
        return CvxpyFilter(solver or "CLARABEL", **options)
    raise UnknownNameError(f"unknown filter {kind!r}; choose closed-form, qp or cvxpy")

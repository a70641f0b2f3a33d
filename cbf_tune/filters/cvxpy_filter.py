"""The CBF-QP posed in cvxpy: an independent modelling route for cross-validation.

Same problem, verification and policies as :class:`~cbf_tune.filters.QPFilter`
(:mod:`cbf_tune.filters.qp`); the QP is written as a parametrized cvxpy problem
(:mod:`cbf_tune.filters.backends.cvxpy`), compiled once per shape and re-solved with new
parameter values each step. Slower than the in-loop QP paths (milliseconds per solve),
it exists to check them through a different modelling layer and solver interface.
"""

from __future__ import annotations

from typing import Any

from ..errors import ParameterError
from .backends import Backend, make_backend
from .qp import _CBFQPFilter, solver_default

__all__ = ["CvxpyFilter"]


class CvxpyFilter(_CBFQPFilter):
    """The CBF-QP through cvxpy.

    Parameters
    ----------
    solver : str
        A cvxpy solver name installed here (default ``"CLARABEL"``; see
        ``cvxpy.installed_solvers()``).
    m_plus, m_plus_cap, lower, upper, max_step, on_infeasible, slack_weight
        As for :class:`~cbf_tune.filters.QPFilter`.
    feasibility_tol, optimality_tol : float
        Acceptance tolerances of the returned v (as for QPFilter).
    solver_options : dict, optional
        Passed to ``Problem.solve``; checked once by a trial solve.
    fast : bool
        Only True: cvxpy is this filter's one route.
    """

    @solver_default("CLARABEL")
    def __init__(self, solver: str = "CLARABEL", **options: Any) -> None:
        super().__init__(solver, **options)

    def _make_backend(self, solver: Any, fast: bool, opts: dict[str, Any]) -> Backend:
        if not fast:
            raise ParameterError(
                "CvxpyFilter has one route (cvxpy); fast=False applies to QPFilter only"
            )
        backend = make_backend("cvxpy", solver, **opts)
        self.solver = backend.solver
        self.name = backend.name
        return backend

    @property
    def solver_options(self) -> dict[str, Any]:
        """The settings passed to ``Problem.solve`` (defaults and yours)."""
        return self._backend.options

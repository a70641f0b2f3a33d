"""The CBF-QP posed in cvxpy: an independent modelling route for cross-validation.

Same problem, verification and policies as :class:`~cbf_tune.filters.QPFilter`
(:mod:`cbf_tune.filters.qp`); the QP is written as a parametrized cvxpy problem
(:mod:`cbf_tune.filters.backends.cvxpy`), compiled once per shape and re-solved with new
parameter values each step. Slower than the in-loop QP paths (milliseconds per solve),
it exists to check them through a different modelling layer and solver interface.
"""

from __future__ import annotations

from typing import Any, Literal

from .backends import make_backend
from .qp import _CBFQPFilter, _solver_options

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
    """

    def __init__(
        self,
        solver: str = "CLARABEL",
        *,
        m_plus: float | None = None,
        m_plus_cap: bool = True,
        lower: Any = None,
        upper: Any = None,
        max_step: Any = None,
        on_infeasible: Literal["slack", "hold", "raise"] = "slack",
        slack_weight: float = 1e6,
        feasibility_tol: float = 1e-9,
        optimality_tol: float | None = None,
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(m_plus=m_plus)
        opts = _solver_options(solver_options)
        backend = make_backend("cvxpy", solver, **opts)
        self.solver = backend.solver
        self.name = backend.name
        self._setup(
            backend,
            m_plus_cap=m_plus_cap,
            lower=lower,
            upper=upper,
            max_step=max_step,
            on_infeasible=on_infeasible,
            slack_weight=slack_weight,
            feasibility_tol=feasibility_tol,
            optimality_tol=optimality_tol,
            check_options=bool(opts),
        )

    @property
    def solver_options(self) -> dict[str, Any]:
        """The settings passed to ``Problem.solve`` (defaults and yours)."""
        return self._backend.options

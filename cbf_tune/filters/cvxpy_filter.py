"""The CBF-QP posed in cvxpy: an independent modelling route for cross-validation.

Same problem as :class:`~cbf_tune.filters.QPFilter` (same normalization, M⁺ cap,
box and policies; see :mod:`cbf_tune.filters.qp`), written as a parametrized
cvxpy problem (DPP) that is compiled once per shape and re-solved with new
parameter values each step. Slower than the in-loop QP paths (milliseconds per
solve), it exists to check them through a different modelling layer and solver
interface.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np

from ..errors import InfeasibleError, SolverNotFoundError
from .base import FilterResult, FilterStatus, SafetyFilter
from .qp import _QPOptions, build_qp_batch

__all__ = ["CvxpyFilter"]

log = logging.getLogger(__name__)

_BIG = 1e8  # finite stand-in for an infinite bound (interior-point solvers need finite data)


class CvxpyFilter(_QPOptions, SafetyFilter):
    """The CBF-QP through cvxpy.

    Parameters
    ----------
    solver : str
        A cvxpy solver name installed here (default ``"CLARABEL"``; see
        ``cvxpy.installed_solvers()``).
    m_plus, m_plus_cap, lower, upper, max_step, on_infeasible, slack_weight
        As for :class:`~cbf_tune.filters.QPFilter`.
    feasibility_tol : float
        Acceptance tolerance of the returned v on every row.
    solver_options : dict, optional
        Passed to ``Problem.solve``.
    """

    supports_multiple_constraints = True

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
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(m_plus=m_plus)
        import cvxpy as cp

        self._cp = cp
        installed = cp.installed_solvers()
        if solver.upper() not in installed:
            raise SolverNotFoundError(
                f"cvxpy solver {solver!r} is not installed; installed: {', '.join(installed)}"
            )
        self.solver = solver.upper()
        self.name = f"cvxpy:{self.solver.lower()}"
        self._set_qp_options(
            m_plus_cap, lower, upper, max_step, on_infeasible, slack_weight, feasibility_tol
        )
        self.solver_options = {**self._default_options(self.solver), **(solver_options or {})}
        self._problems: dict[tuple[int, int, bool, bool], tuple[Any, ...]] = {}

    @staticmethod
    def _default_options(solver: str) -> dict[str, Any]:
        return {
            "CLARABEL": {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12},
            "OSQP": {"eps_abs": 1e-10, "eps_rel": 1e-10, "polish": True, "max_iter": 100000},
            "SCS": {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iters": 200000},
        }.get(solver, {})

    def _problem(self, m: int, n: int, box: bool, slack: bool) -> tuple[Any, ...]:
        key = (m, n, box, slack)
        if key not in self._problems:
            cp = self._cp
            v = cp.Variable(n)
            rows = cp.Parameter((m, n))
            rhs = cp.Parameter(m)
            cons = []
            obj = cp.sum_squares(v)
            s = None
            if slack:
                s = cp.Variable(m, nonneg=True)
                cons.append(rows @ v + s >= rhs)
                obj = obj + self.slack_weight * cp.sum_squares(s)
            else:
                cons.append(rows @ v >= rhs)
            lb = ub = None
            if box:
                lb, ub = cp.Parameter(n), cp.Parameter(n)
                cons += [v >= lb, v <= ub]
            prob = cp.Problem(cp.Minimize(obj), cons)
            self._problems[key] = (prob, v, rows, rhs, lb, ub)
        return self._problems[key]

    def _run(self, m, n, rows, rhs, lb, ub, slack) -> np.ndarray | None:
        prob, v, P_rows, P_rhs, P_lb, P_ub = self._problem(m, n, lb is not None, slack)
        keep = np.isfinite(rhs)
        P_rows.value = np.where(keep[:, None], rows, 0.0)
        P_rhs.value = np.where(keep, rhs, -1.0)  # a dropped row reads 0 >= -1
        if lb is not None:
            P_lb.value = np.clip(lb, -_BIG, _BIG)
            P_ub.value = np.clip(ub, -_BIG, _BIG)
        try:
            prob.solve(solver=self.solver, **self.solver_options)
        except Exception as exc:  # cvxpy.SolverError and backend errors: policy applies
            log.debug("cvxpy/%s raised %s", self.solver, exc)
            return None
        if prob.status not in ("optimal",) or v.value is None:
            return None
        return np.asarray(v.value, dtype=float)

    def solve(
        self,
        G_J: np.ndarray,
        G_h: np.ndarray,
        eta_h: np.ndarray,
        c: float,
        *,
        m_plus: float,
        theta_hat: np.ndarray | None = None,
        gain: float | None = None,
    ) -> FilterResult:
        B, m, n = G_h.shape
        q = build_qp_batch(
            G_J, G_h, eta_h, c,
            m_plus=m_plus if self.m_plus_cap else None,
            theta_hat=theta_hat, gain=gain,
            lower=self.lower, upper=self.upper, max_step=self.max_step,
        )  # fmt: skip
        v = np.zeros((B, n))
        status = np.zeros(B, dtype=np.int8)
        slack = np.zeros((B, m))
        tol = self.feasibility_tol
        for b in np.flatnonzero(~q.zero_ok):
            lb = None if q.lb is None else q.lb[b]
            ub = None if q.ub is None else q.ub[b]
            rows, rhs = q.rows[b], q.rhs[b]
            keep = np.isfinite(rhs)

            def ok(x, hard_only=False, rows=rows, rhs=rhs, keep=keep, lb=lb, ub=ub):
                if x is None or not np.all(np.isfinite(x)):
                    return False
                if not hard_only and np.any(
                    rows[keep] @ x < rhs[keep] - tol * (1 + abs(rhs[keep]))
                ):
                    return False
                return lb is None or bool(
                    np.all(x >= lb - tol * (1 + abs(lb))) and np.all(x <= ub + tol * (1 + abs(ub)))
                )

            x = None if q.box_empty[b] else self._run(m, n, rows, rhs, lb, ub, False)
            if ok(x):
                v[b] = x
                continue
            if self.on_infeasible == "raise":
                raise InfeasibleError(
                    f"safety QP of episode {b} has no verified solution (cvxpy/{self.solver})"
                )
            if self.on_infeasible == "slack" and not q.box_empty[b]:
                x = self._run(m, n, rows, rhs, lb, ub, True)
                if ok(x, hard_only=True):
                    v[b] = x
                    slack[b, keep] = np.maximum(rhs[keep] - rows[keep] @ x, 0.0)
                    status[b] = FilterStatus.RELAXED
                    continue
            v[b] = G_J[b]
            status[b] = FilterStatus.HELD
        return FilterResult(
            v=v, active=np.any(v != 0, axis=1), status=status, slack=slack, solver=self.name
        )

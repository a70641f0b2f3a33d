"""The QP modelled in cvxpy: an independent modelling route for cross-validation.

Written as a parametrized cvxpy problem (DPP), compiled once per shape and re-solved with
new parameter values each step. Slower than the in-loop paths (milliseconds per solve),
it checks them through a different modelling layer and solver interface.
"""

from __future__ import annotations

from typing import Any

import cvxpy as cp
import numpy as np

from ...errors import ParameterError, SolverNotFoundError
from ..problem import StackedQP
from .base import Backend, SolveStatus

__all__ = ["ACCURACY", "DEFAULTS", "CvxpyBackend"]

#: High-accuracy settings per cvxpy solver name.
DEFAULTS: dict[str, dict[str, Any]] = {
    "CLARABEL": {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12},
    "OSQP": {"eps_abs": 1e-10, "eps_rel": 1e-10, "polish": True, "max_iter": 100000},
    "SCS": {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iters": 200000},
}


#: Default ``optimality_tol`` per cvxpy solver: Clarabel measured 1e-8 (two or three rows and
#: a box; ``python tests/filter_floors.py``), as for :data:`.qpsolvers.ACCURACY` 10× that
#: rounded up to the tolerance of the same solver through qpsolvers; others 1e-9.
ACCURACY: dict[str, float] = {"CLARABEL": 1e-6, "SCS": 1e-7}


class CvxpyBackend(Backend):
    """``Problem.solve(solver=...)`` on a DPP problem per (m, nv, box, weights)."""

    prints = True  # cvxpy may hand the problem to OSQP or HiGHS, which print from C
    rescale = True

    def __init__(self, solver: str = "CLARABEL", options: dict[str, Any] | None = None) -> None:
        if not isinstance(solver, str):
            raise ParameterError(
                f"the cvxpy solver must be a name such as 'CLARABEL', got {solver!r}; "
                f"installed: {', '.join(cp.installed_solvers())}"
            )
        installed = cp.installed_solvers()
        if solver.upper() not in installed:
            raise SolverNotFoundError(
                f"cvxpy solver {solver!r} is not installed; installed: {', '.join(installed)}; "
                f"install another with pip (e.g. `pip install clarabel`)"
            )
        solver = solver.upper()
        super().__init__(solver, {**DEFAULTS.get(solver, {}), **(options or {})})
        self.name = f"cvxpy:{solver.lower()}"
        self.accuracy = ACCURACY.get(solver, Backend.accuracy)
        self._problems: dict[tuple[Any, ...], tuple[Any, ...]] = {}

    def _problem(self, qp: StackedQP, j: int) -> tuple[Any, ...]:
        # the finite bounds are constraints, the others absent (no big-M stand-ins: an
        # interior-point method started against a bound of 1e8 stalls)
        none = np.zeros(qp.nv, dtype=bool)
        lo_fin = none if qp.lo is None else np.isfinite(qp.lo[j])
        hi_fin = none if qp.hi is None else np.isfinite(qp.hi[j])
        key = (qp.m, qp.nv, qp.weights.tobytes(), lo_fin.tobytes(), hi_fin.tobytes())
        if key not in self._problems:
            x = cp.Variable(qp.nv)
            A, b = cp.Parameter((qp.m, qp.nv)), cp.Parameter(qp.m)
            w = np.sqrt(qp.hessian_diagonal() / 2.0)
            cons = [A @ x >= b]
            lo = hi = None
            if lo_fin.any():
                lo = cp.Parameter(int(lo_fin.sum()))
                cons.append(x[np.flatnonzero(lo_fin)] >= lo)
            if hi_fin.any():
                hi = cp.Parameter(int(hi_fin.sum()))
                cons.append(x[np.flatnonzero(hi_fin)] <= hi)
            prob = cp.Problem(cp.Minimize(cp.sum_squares(cp.multiply(w, x))), cons)
            self._problems[key] = (prob, x, A, b, lo, hi)
        return self._problems[key]

    def solve_episode(
        self, qp: StackedQP, j: int, key: int
    ) -> tuple[np.ndarray | None, SolveStatus, int]:
        prob, x, A, b, lo, hi = self._problem(qp, j)
        keep = np.isfinite(qp.rhs[j])
        A.value = np.where(keep[:, None], qp.A[j], 0.0)
        b.value = np.where(keep, qp.rhs[j], -1.0)  # a dropped row reads 0 >= -1
        if lo is not None and qp.lo is not None:
            lo.value = qp.lo[j][np.isfinite(qp.lo[j])]
        if hi is not None and qp.hi is not None:
            hi.value = qp.hi[j][np.isfinite(qp.hi[j])]
        prob.solve(solver=self.solver, **self.options)
        if prob.status in ("infeasible", "infeasible_inaccurate"):
            return None, SolveStatus.INFEASIBLE, 0
        if prob.status != "optimal" or x.value is None:
            return None, SolveStatus.FAILED, 0
        return np.asarray(x.value, dtype=float), SolveStatus.SOLVED, 0

"""Any solver qpsolvers knows, one ``qpsolvers.solve_problem`` call per episode.

The slow but general path (and the cross-check of the in-loop ones): every installed
qpsolvers backend, at the settings of :data:`HIGH_ACCURACY`.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from ...errors import SolverNotFoundError
from ..problem import StackedQP
from .base import INF, Backend, SolveStatus

__all__ = ["ACCURACY", "HIGH_ACCURACY", "INSTALL_HINT", "QpsolversBackend", "available_solvers"]

#: Settings passed to each solver (through qpsolvers) for high accuracy.
HIGH_ACCURACY: dict[str, dict[str, Any]] = {
    "osqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "polishing": True, "max_iter": 100000},
    "clarabel": {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12},
    "proxqp": {"eps_abs": 1e-12, "eps_rel": 0.0},
    "scs": {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iters": 200000},
    "piqp": {"eps_abs": 1e-12, "eps_rel": 1e-12},
    "cvxopt": {"abstol": 1e-12, "reltol": 1e-12, "feastol": 1e-12},
    "ecos": {"abstol": 1e-12, "reltol": 1e-12, "feastol": 1e-12},
    "highs": {
        "output_flag": False,
        "primal_feasibility_tolerance": 1e-10,
        "dual_feasibility_tolerance": 1e-10,
    },
    "daqp": {"primal_tol": 1e-12, "dual_tol": 1e-12},
    "qpalm": {"eps_abs": 1e-12, "eps_rel": 1e-12},
}

#: Default ``optimality_tol`` per solver (relative KKT residual, :mod:`cbf_tune.filters.verify`),
#: 10× the largest that ``python tests/filter_floors.py --states 3000 --seed 0`` measured
#: (6000 one-row states over seven decades, 300 relaxed, 300 with 2–3 rows and a box):
#: HiGHS 3.2e-6 (its QP solver leaves components ~1e-6 of the row's normal in v, whatever
#: its tolerance settings), ProxQP 1e-6 and Clarabel 1e-7 (several rows and a box), SCS
#: 3.2e-9. Every other measured solver (OSQP, DAQP, quadprog) reached 1e-14 and gets the
#: 1e-9 of the in-loop paths; unmeasured ones (not installed here) get 1e-9 too.
ACCURACY: dict[str, float] = {"highs": 1e-5, "proxqp": 1e-5, "clarabel": 1e-6, "scs": 1e-7}

#: pip package of each solver qpsolvers can use.
INSTALL_HINT: dict[str, str] = {
    "osqp": "osqp",
    "daqp": "daqp",
    "quadprog": "quadprog",
    "clarabel": "clarabel",
    "proxqp": "proxsuite",
    "scs": "scs",
    "highs": "highspy",
    "piqp": "piqp",
    "cvxopt": "cvxopt",
    "ecos": "ecos",
    "qpalm": "qpalm",
    "gurobi": "gurobipy",
    "mosek": "mosek",
    "hpipm": "hpipm_python",
    "qpoases": "qpoases",
    "jaxopt_osqp": "jaxopt",
    "kvxopt": "kvxopt",
    "sip": "sip-python",
    "qpax": "qpax",
}

#: Solvers whose QP method has absolute tolerances of ~1e-7: the relaxed problem is handed
#: to them as ‖v‖² + ρ‖s‖² (see :meth:`~cbf_tune.filters.problem.StackedQP.hessian_diagonal`).
_ABSOLUTE_TOLERANCES = {"highs"}

#: Solvers that print from C even when qpsolvers asks them not to (HiGHS: its banner).
_PRINTS = {"highs", "osqp"}


def available_solvers() -> list[str]:
    """Solvers installed and usable through qpsolvers (sorted)."""
    return sorted(qpsolvers.available_solvers)


def _csc(M: np.ndarray) -> sp.csc_matrix:
    """``scipy.sparse.csc_matrix(M)`` of a small dense M (its nonzeros, column by column),
    from the CSC arrays: the same matrix at a third of the cost of the dense conversion."""
    nz = M.T != 0  # column by column
    rows = np.broadcast_to(np.arange(M.shape[0]), nz.shape)[nz].astype(np.int32)
    ptr = np.concatenate([[0], np.cumsum(nz.sum(axis=1))]).astype(np.int32)
    return sp.csc_matrix((M.T[nz], rows, ptr), shape=M.shape)


class QpsolversBackend(Backend):
    """One ``qpsolvers.solve_problem`` per episode with the named solver."""

    rescale = True

    def __init__(self, solver: str, options: dict[str, Any] | None = None) -> None:
        installed = available_solvers()
        if solver not in installed:
            hint = INSTALL_HINT.get(solver)
            fix = (
                f"install it with `pip install {hint}`"
                if hint
                else f"check the name (qpsolvers knows: {', '.join(sorted(INSTALL_HINT))})"
            )
            raise SolverNotFoundError(
                f"QP solver {solver!r} is not available; installed backends: "
                f"{', '.join(installed)}; {fix}"
            )
        super().__init__(solver, {**HIGH_ACCURACY.get(solver, {}), **(options or {})})
        self.name = f"qpsolvers:{solver}"
        self.accuracy = ACCURACY.get(solver, Backend.accuracy)
        self.prints = solver in _PRINTS
        self.hessian_divide_by = "min" if solver in _ABSOLUTE_TOLERANCES else "max"
        self.sparse = solver in qpsolvers.sparse_solvers and solver not in qpsolvers.dense_solvers

    def solve_episode(
        self, qp: StackedQP, j: int, key: int
    ) -> tuple[np.ndarray | None, SolveStatus, int]:
        keep = np.isfinite(qp.rhs[j])  # dropped rows are left out (quadprog needs finite data)
        A, b = qp.A[j][keep], qp.rhs[j][keep]
        hd = qp.hessian_diagonal(self.hessian_divide_by)
        G: Any = -A if A.shape[0] else None
        h = -b if A.shape[0] else None
        lo = hi = None
        if qp.lo is not None and qp.hi is not None:
            lo, hi = np.clip(qp.lo[j], -INF, INF), np.clip(qp.hi[j], -INF, INF)
        if self.sparse:  # the matrices scipy's csc_matrix(dense) makes, built directly
            P: Any = _csc(np.diag(hd))
            G = _csc(G) if G is not None else None
        else:
            P = np.diag(hd)
        problem = qpsolvers.Problem(
            P,
            np.zeros(qp.nv),
            G,
            h,
            lb=lo,
            ub=hi,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = qpsolvers.solve_problem(problem, solver=self.solver, **self.options)
        iters = 0
        if isinstance(sol.extras, dict):
            for k in ("iter", "iterations", "iter_count"):
                if k in sol.extras:
                    iters = int(np.asarray(sol.extras[k]).ravel()[0])
        if not sol.found or sol.x is None:
            return None, SolveStatus.FAILED, iters
        return np.asarray(sol.x, dtype=float), SolveStatus.SOLVED, iters

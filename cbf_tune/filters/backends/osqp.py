"""OSQP with one persistent problem per (episode, shape), updated in place every step.

The matrices keep their sparsity pattern from step to step, so each step only copies
the new rows and bounds into OSQP (``update_data_vec`` / ``update_data_mat`` of
osqp ≥ 1.0) and re-solves warm-started; polishing then solves the KKT system of the
detected active set, which makes the answer exact to rounding where it succeeds.
OSQP 1.1 prints "Polishing not needed" from C whatever ``verbose`` says, so every call
runs inside :func:`~cbf_tune.filters.backends.base.quiet_stdout`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from ..problem import StackedQP
from .base import INF, Backend, SolveStatus

__all__ = ["DEFAULTS", "OsqpBackend"]

#: In-loop OSQP settings: tight tolerances, polishing, warm starts.
DEFAULTS: dict[str, Any] = {
    "eps_abs": 1e-9,
    "eps_rel": 1e-9,
    "polishing": True,
    "polish_refine_iter": 5,
    "max_iter": 20000,
    "verbose": False,
    "warm_starting": True,
}


class OsqpBackend(Backend):
    """A persistent ``osqp.OSQP`` problem per (episode, m, nv, box, weights)."""

    name = "osqp"
    prints = True

    def __init__(self, solver: str = "osqp", options: dict[str, Any] | None = None) -> None:
        super().__init__("osqp", {**DEFAULTS, **(options or {})})
        self._probs: dict[tuple[Any, ...], Any] = {}

    def _setup(self, qp: StackedQP) -> Any:
        m, nv = qp.m, qp.nv
        P = sp.diags(qp.hessian_diagonal(), format="csc")
        blocks = [np.ones((m, nv))]  # dense pattern: any row update keeps the structure
        if qp.has_box:
            blocks.append(np.eye(nv))
        A = sp.csc_matrix(np.vstack(blocks))
        prob = osqp.OSQP()
        rows = A.shape[0]
        prob.setup(P, np.zeros(nv), A, np.full(rows, -INF), np.full(rows, INF), **self.options)
        return prob

    def solve_episode(
        self, qp: StackedQP, j: int, key: int
    ) -> tuple[np.ndarray | None, SolveStatus, int]:
        pkey = (key, qp.m, qp.nv, qp.lo is not None, float(qp.weights[-1]))
        prob = self._probs.get(pkey)
        if prob is None:
            prob = self._probs[pkey] = self._setup(qp)
        A = qp.A[j]
        # CSC data column by column: (A_1c .. A_mc, [1 for the box row of x_c])
        Ax = (np.vstack([A, np.ones((1, qp.nv))]) if qp.has_box else A).T.ravel()
        lv = np.clip(qp.rhs[j], -INF, INF)
        uv = np.full(qp.m, INF)
        if qp.lo is not None and qp.hi is not None:
            lv = np.concatenate([lv, np.clip(qp.lo[j], -INF, INF)])
            uv = np.concatenate([uv, np.clip(qp.hi[j], -INF, INF)])
        s = getattr(prob, "_solver", None)
        if s is not None and hasattr(s, "update_data_vec"):  # osqp >= 1.0 fast path
            s.update_data_vec(q=None, l=lv, u=uv)
            s.update_data_mat(P_x=None, P_i=None, A_x=Ax, A_i=None)
            s.solve()
            status, iters, x = s.info.status_val, int(s.info.iter), np.array(s.solution.x)
        else:  # public API
            prob.update(l=lv, u=uv, Ax=Ax)
            res = prob.solve(raise_error=False)
            status, iters, x = res.info.status_val, int(res.info.iter), np.asarray(res.x)
        St = osqp.SolverStatus
        if status in (St.OSQP_PRIMAL_INFEASIBLE, St.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            return None, SolveStatus.INFEASIBLE, iters
        if status != St.OSQP_SOLVED:
            return None, SolveStatus.FAILED, iters
        return x, SolveStatus.SOLVED, iters

    def reset(self) -> None:
        self._probs.clear()

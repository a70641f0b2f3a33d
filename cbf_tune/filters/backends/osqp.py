"""OSQP with one persistent problem per (episode, shape), updated in place every step.

The matrices keep their sparsity pattern from step to step, so each step only copies
the new rows and bounds into OSQP (``update_data_vec`` / ``update_data_mat`` of
osqp ≥ 1.0) and re-solves warm-started; polishing then solves the KKT system of the
detected active set, which makes the answer exact to rounding where it succeeds.
OSQP 1.1 prints "Polishing not needed" from C whatever ``verbose`` says, so every call
runs inside :func:`~cbf_tune.filters.backends.base.quiet_stdout`.

Where ADMM does not reach the tight tolerances within ``max_iter`` (degenerate vertices,
e.g. two rows and three bounds active: bench_qp part 2 had 2 of 1000 such episodes, which
the filter then relaxed where DAQP solved them), the episode is solved once more as a
new problem at :data:`LOOSE` tolerances, where polishing finds the active set; a polished
point is returned (the filter verifies it like any other), anything else stays FAILED
(settings: :data:`RETRY`).
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from ..problem import StackedQP
from .base import INF, Backend, SolveStatus, _Discard

__all__ = ["DEFAULTS", "LOOSE", "RETRY", "OsqpBackend"]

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
#: ADMM tolerances of the retry after ``max_iter`` (module docstring), and of the
#: block-diagonal backend's first solve: polishing needs only the active set.
LOOSE: dict[str, float] = {"eps_abs": 1e-5, "eps_rel": 1e-5}
#: Settings of the retry: :data:`LOOSE`, and no Ruiz scaling (the rows are normalized, P
#: is diagonal). On the bench_qp episode that hit max_iter (two rows, three bounds
#: active), ADMM with scaling stalled (no ρ update: OSQP times its ρ updates by the setup
#: time, tiny here) at 1e-9 and at 1e-5; without scaling it polished after 1275
#: iterations.
RETRY: dict[str, Any] = {**LOOSE, "scaling": 0}
_POLISHED = 1  # info.status_polish: 1 polished, −1 failed, 2 no active set detected
_UPPER_ONE = np.array([INF])  # the one row's upper bound (read by OSQP, never written)
_DISCARD = _Discard()


class OsqpBackend(Backend):
    """A persistent ``osqp.OSQP`` problem per (episode, m, nv, box, weights)."""

    name = "osqp"
    prints = True

    def __init__(self, solver: str = "osqp", options: dict[str, Any] | None = None) -> None:
        super().__init__("osqp", {**DEFAULTS, **(options or {})})
        self._probs: dict[tuple[Any, ...], Any] = {}

    def _setup(self, qp: StackedQP, override: dict[str, Any] | None = None) -> Any:
        m, nv = qp.m, qp.nv
        P = sp.diags(qp.hessian_diagonal(), format="csc")
        blocks = [np.ones((m, nv))]  # dense pattern: any row update keeps the structure
        if qp.has_box:
            blocks.append(np.eye(nv))
        A = sp.csc_matrix(np.vstack(blocks))
        prob = osqp.OSQP()
        rows = A.shape[0]
        opts = {**self.options, **(override or {})}
        prob.setup(P, np.zeros(nv), A, np.full(rows, -INF), np.full(rows, INF), **opts)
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
            if status == osqp.SolverStatus.OSQP_MAX_ITER_REACHED:
                status, more, x = self._retry(qp, lv, uv, Ax)
                iters += more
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

    def one_row(self, a: list[float], rhat: float, key: int) -> tuple[list[float] | None, int]:
        """The in-loop case, one row aᵀx ≥ r̂ and no box (unit weights): the persistent
        problem of :meth:`solve_episode` for that shape, updated and re-solved warm-started.
        ``(x, iterations)``, x None unless OSQP reports it solved (the filter's general
        path then solves the episode again, with the retry, and applies the policy).
        OSQP's "Polishing not needed" goes through Python's ``sys.stdout``, which is
        swapped for the call (no file-descriptor redirection: a few µs saved per solve)."""
        n = len(a)
        pkey = (key, 1, n, False, 1.0)
        prob = self._probs.get(pkey)
        if prob is None:
            template = StackedQP(np.ones(n), np.zeros((1, 1, n)), np.zeros((1, 1)), None, None, n)
            prob = self._probs[pkey] = self._setup(template)
        s = getattr(prob, "_solver", None)
        if s is None or not hasattr(s, "update_data_vec"):
            return None, 0  # osqp < 1.0: the general path's public API
        s.update_data_vec(q=None, l=np.array([min(max(rhat, -INF), INF)]), u=_UPPER_ONE)
        s.update_data_mat(P_x=None, P_i=None, A_x=np.array(a), A_i=None)
        out = sys.stdout
        sys.stdout = _DISCARD
        try:
            s.solve()
        finally:
            sys.stdout = out
        iters = int(s.info.iter)
        if s.info.status_val != osqp.SolverStatus.OSQP_SOLVED:
            return None, iters
        return s.solution.x.tolist(), iters

    def _retry(
        self, qp: StackedQP, lv: np.ndarray, uv: np.ndarray, Ax: np.ndarray
    ) -> tuple[int, int, np.ndarray]:
        """Solve the episode once more as a new problem with :data:`RETRY` settings:
        ``(status, iterations, x)``, status SOLVED only where polishing succeeded."""
        prob = self._setup(qp, RETRY)
        s = prob._solver
        s.update_data_vec(q=None, l=lv, u=uv)
        s.update_data_mat(P_x=None, P_i=None, A_x=Ax, A_i=None)
        s.solve()
        St = osqp.SolverStatus
        ok = s.info.status_val == St.OSQP_SOLVED and s.info.status_polish == _POLISHED
        status = St.OSQP_SOLVED if ok else St.OSQP_MAX_ITER_REACHED
        return status, int(s.info.iter), np.array(s.solution.x)

    def reset(self) -> None:
        self._probs.clear()

r"""OSQP with one block-diagonal problem for all episodes, updated in place every step.

The k episodes' QPs are independent, so they are one QP in the stacked variable
(x_1, …, x_K) with block-diagonal P and A: one OSQP problem per batch shape, set up once,
whose rows and bounds are copied in each step (``update_data_vec`` /
``update_data_mat`` of osqp ≥ 1.0) and re-solved warm-started. Block b belongs to episode
b of the batch (the ``episodes`` keys), so each episode warm-starts from its own last
solution; a block whose episode needs no solve this step gets free rows and bounds
(−∞, ∞) and solves to x = 0. The capacity grows to the largest episode index seen.

OSQP's stopping test is on the ∞-norm of the stacked residuals, so every block meets the
same absolute tolerances as a problem of its own; polishing solves the KKT system of the
detected active set of the whole problem (exact to rounding where it succeeds, as for the
per-episode backend :mod:`~cbf_tune.filters.backends.osqp`). If OSQP reports the stacked
problem primal infeasible, its certificate δy is split by blocks: the blocks whose own part
certifies infeasibility (Aᵦᵀδyᵦ ≈ 0, uᵦᵀδyᵦ⁺ + lᵦᵀδyᵦ⁻ < 0) are reported INFEASIBLE and the
rest is solved again without them. A stacked solve that stops for another reason returns
its point with status FAILED: the filter verifies every block and uses those that pass.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from ..problem import StackedQP
from .base import INF, Backend, QPSolution, SolveStatus, quiet_stdout
from .osqp import DEFAULTS

__all__ = ["OsqpBlockBackend"]


class _Block:
    """The persistent stacked problem of one shape (capacity K blocks)."""

    def __init__(self, qp: StackedQP, K: int, options: dict[str, Any]) -> None:
        m, nv, box = qp.m, qp.nv, qp.has_box
        self.K, self.m, self.nv, self.box = K, m, nv, box
        self.rows = m + (nv if box else 0)  # constraint rows per block
        P = sp.diags(np.tile(qp.hessian_diagonal(), K), format="csc")
        blk = np.ones((m, nv))  # dense pattern: any row update keeps the structure
        if box:
            blk = np.vstack([blk, np.eye(nv)])
        A = sp.block_diag([sp.csc_matrix(blk)] * K, format="csc")
        self.l = np.full(K * self.rows, -INF)
        self.u = np.full(K * self.rows, INF)
        self.Ax = np.zeros(A.nnz)
        self.prob = osqp.OSQP()
        self.prob.setup(P, np.zeros(K * nv), A, self.l, self.u, **options)
        self.ones = np.ones((K, 1, nv))

    def solve(self, qp: StackedQP, slots: np.ndarray) -> tuple[int, np.ndarray, int, np.ndarray]:
        """Copy the episodes' data into their blocks (the others free), solve once:
        ``(status_val, x (k, nv), iterations, prim_inf_cert (K, rows))``."""
        K, m, nv, R = self.K, self.m, self.nv, self.rows
        lower = self.l.reshape(K, R)
        upper = self.u.reshape(K, R)
        lower[:] = -INF
        upper[:] = INF
        lower[slots, :m] = np.clip(qp.rhs, -INF, INF)
        data = np.zeros((K, m + (1 if self.box else 0), nv))
        data[slots, :m] = qp.A
        if self.box:
            lower[slots, m:] = np.clip(qp.lo, -INF, INF)
            upper[slots, m:] = np.clip(qp.hi, -INF, INF)
            data[:, m] = 1.0
        # CSC data column by column: (A_1c .. A_mc, [1 for the box row of x_c]) per block
        self.Ax[:] = data.transpose(0, 2, 1).ravel()
        s = self.prob._solver
        s.update_data_vec(q=None, l=self.l, u=self.u)
        s.update_data_mat(P_x=None, P_i=None, A_x=self.Ax, A_i=None)
        s.solve()
        x = np.array(s.solution.x).reshape(K, nv)[slots]
        cert = np.asarray(s.solution.prim_inf_cert).reshape(K, R)
        return s.info.status_val, x, int(s.info.iter), cert


class OsqpBlockBackend(Backend):
    """One block-diagonal OSQP problem for the whole batch (module docstring)."""

    name = "osqp-block"
    prints = True  # OSQP 1.1 prints "Polishing not needed" from C
    batched = True

    def __init__(self, solver: str = "osqp-block", options: dict[str, Any] | None = None) -> None:
        super().__init__("osqp-block", {**DEFAULTS, **(options or {})})
        self._blocks: dict[tuple[Any, ...], _Block] = {}

    def _block(self, qp: StackedQP, need: int) -> _Block:
        key = (qp.m, qp.nv, qp.has_box, float(qp.weights[-1]))
        blk = self._blocks.get(key)
        if blk is None or need > blk.K:
            blk = self._blocks[key] = _Block(qp, need, self.options)
        return blk

    def solve(self, qp: StackedQP, episodes: Sequence[int]) -> QPSolution:
        slots = np.asarray(episodes, dtype=np.intp)
        if slots.size != qp.k or (slots.size and slots.min() < 0):
            slots = np.arange(qp.k)  # no batch positions given: block j is episode j
        with quiet_stdout():
            return self._solve(qp, slots)

    def _solve(self, qp: StackedQP, slots: np.ndarray) -> QPSolution:
        k = qp.k
        blk = self._block(qp, int(slots.max(initial=-1)) + 1)
        x = np.full((k, qp.nv), np.nan)
        status = np.full(k, SolveStatus.FAILED, dtype=np.int8)
        iters = np.zeros(k, dtype=np.int64)
        msgs = [""] * k
        St = osqp.SolverStatus
        left = np.arange(k)
        while left.size:
            sub = _rows(qp, left)
            st, xs, it, cert = blk.solve(sub, slots[left])
            iters[left] += it
            if st in (St.OSQP_PRIMAL_INFEASIBLE, St.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
                bad = _certified(sub, cert[slots[left]])
                if not bad.any():  # no block certifies alone: the most negative one
                    bad[np.argmin(_cert_value(sub, cert[slots[left]]))] = True
                status[left[bad]] = SolveStatus.INFEASIBLE
                for j in left[bad].tolist():
                    msgs[j] = "osqp-block: primal infeasible (its block of the certificate)"
                left = left[~bad]
                continue
            x[left] = xs
            if st == St.OSQP_SOLVED:
                status[left] = SolveStatus.SOLVED
            else:
                for j in left.tolist():
                    msgs[j] = f"osqp-block: stacked solve stopped with status {st}"
            break
        return QPSolution(x, status, iters, tuple(msgs))

    def solve_episode(
        self, qp: StackedQP, j: int, key: int
    ) -> tuple[np.ndarray | None, SolveStatus, int]:
        sol = self.solve(_rows(qp, np.array([j])), [0])
        st = SolveStatus(int(sol.status[0]))
        return (sol.x[0] if st == SolveStatus.SOLVED else None), st, int(sol.iterations[0])

    def reset(self) -> None:
        self._blocks.clear()


def _rows(qp: StackedQP, idx: np.ndarray) -> StackedQP:
    if idx.size == qp.k:
        return qp
    lo = None if qp.lo is None else qp.lo[idx]
    hi = None if qp.hi is None else qp.hi[idx]
    return StackedQP(qp.weights, qp.A[idx], qp.rhs[idx], lo, hi, qp.n)


def _cert_value(qp: StackedQP, y: np.ndarray) -> np.ndarray:
    """Per block uᵀy⁺ + lᵀy⁻ of its part y (k, rows) of OSQP's certificate (< 0 certifies,
    with Aᵀy ≈ 0); rows: (A, [I if box]) with l = (l_rows, [lo]), u = (∞, [hi])."""
    m = qp.m
    yp, yn = np.maximum(y, 0.0), np.minimum(y, 0.0)
    val = np.einsum("km,km->k", yn[:, :m], np.clip(qp.rhs, -INF, INF))
    val += INF * yp[:, :m].sum(axis=1)  # a row's upper side is open
    if qp.has_box:
        val += np.einsum("ki,ki->k", yn[:, m:], np.clip(qp.lo, -INF, INF))
        val += np.einsum("ki,ki->k", yp[:, m:], np.clip(qp.hi, -INF, INF))
    return val


def _certified(qp: StackedQP, y: np.ndarray) -> np.ndarray:
    """Blocks whose part of the certificate proves them infeasible on its own."""
    m = qp.m
    aty = np.einsum("km,kmi->ki", y[:, :m], qp.A)
    if qp.has_box:
        aty = aty + y[:, m:]
    size = np.abs(y).max(axis=1)
    flat = np.abs(aty).max(axis=1) <= 1e-6 * np.maximum(size, 1e-300)
    return (size > 0) & flat & (_cert_value(qp, y) < -1e-9 * size)

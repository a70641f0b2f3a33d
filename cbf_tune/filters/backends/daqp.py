"""DAQP's dense dual active-set solver, called directly (the in-loop dense path).

Exact to rounding where it succeeds (an active-set method solves the KKT system of the
final active set). Arrays are preallocated per problem shape and reused every step.
"""

from __future__ import annotations

from typing import Any

import daqp
import numpy as np

from ..problem import StackedQP
from .base import INF, Backend, SolveStatus

__all__ = ["DEFAULTS", "DaqpBackend"]

#: DAQP settings for high accuracy (its dual and primal tolerances at rounding level).
DEFAULTS: dict[str, Any] = {"primal_tol": 1e-12, "dual_tol": 1e-12}

_EXIT_INFEASIBLE = -1  # DAQP_EXIT_INFEASIBLE


class DaqpBackend(Backend):
    """``daqp.solve`` per episode: ``min ½xᵀHx s.t. lo ≤ x ≤ hi, l ≤ A x``."""

    name = "daqp"

    def __init__(self, solver: str = "daqp", options: dict[str, Any] | None = None) -> None:
        super().__init__("daqp", {**DEFAULTS, **(options or {})})
        self._bufs: dict[tuple[Any, ...], tuple[np.ndarray, ...]] = {}
        self._last: tuple[Any, tuple[np.ndarray, ...]] = (None, ())
        self._one: dict[int, tuple[np.ndarray, ...]] = {}

    def _buffers(self, qp: StackedQP) -> tuple[np.ndarray, ...]:
        key = (qp.m, qp.nv, qp.lo is not None, float(qp.weights[-1]))  # weights: 1 or (1, ρ)
        bufs = self._bufs.get(key)
        if bufs is None:
            nv, m = qp.nv, qp.m
            bufs = self._bufs[key] = (
                np.diag(qp.hessian_diagonal()),
                np.zeros(nv),
                np.zeros((m, nv)),
                np.full(nv + m, INF),
                np.full(nv + m, -INF),
                np.zeros(nv + m, dtype=np.int32),
            )
        return bufs

    def solve_episode(
        self, qp: StackedQP, j: int, key: int
    ) -> tuple[np.ndarray | None, SolveStatus, int]:
        if qp is not self._last[0]:  # one lookup per solve() call, not per episode
            self._last = (qp, self._buffers(qp))
        H, f, A, bu, bl, sense = self._last[1]
        nv = H.shape[0]
        A[:] = qp.A[j]
        # the first nv entries of the bound vectors are simple bounds on x, then the rows
        # (DAQP reads ±inf as no bound)
        if qp.lo is not None and qp.hi is not None:
            bu[:nv] = qp.hi[j]
            bl[:nv] = qp.lo[j]
        bl[nv:] = qp.rhs[j]
        sense[:] = 0  # DAQP writes its active set here
        x, _fval, exitflag, info = daqp.solve(H, f, A, bu, bl, sense, **self.options)
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        if exitflag == _EXIT_INFEASIBLE:
            return None, SolveStatus.INFEASIBLE, iters
        if exitflag < 1:
            return None, SolveStatus.FAILED, iters
        return np.asarray(x, dtype=float), SolveStatus.SOLVED, iters

    def one_row(self, a: list[float], rhat: float, key: int) -> tuple[list[float] | None, int]:
        """The in-loop case, one row aᵀx ≥ r̂ and no box (unit weights), on preallocated
        arrays: ``(x, iterations)``, x None where DAQP reports no solution. The same call
        as :meth:`solve_episode` on that problem."""
        n = len(a)
        bufs = self._one.get(n)
        if bufs is None:
            bufs = self._one[n] = (
                2.0 * np.eye(n),  # diag(P) = 2·weights/max(weights), weights 1
                np.zeros(n),
                np.zeros((1, n)),
                np.full(n + 1, INF),
                np.full(n + 1, -INF),
                np.zeros(n + 1, dtype=np.int32),
            )
        H, f, A, bu, bl, sense = bufs
        A[0] = a
        bl[n] = rhat
        sense[:] = 0
        x, _fval, exitflag, info = daqp.solve(H, f, A, bu, bl, sense, **self.options)
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        return (x.tolist() if exitflag >= 1 else None), iters

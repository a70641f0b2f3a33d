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
per-episode backend :mod:`~cbf_tune.filters.backends.osqp`). ADMM stops at looser
tolerances than the per-episode backend's (:data:`DEFAULTS`) and only has to find the
active set; where polishing fails (or detects no active set), the stacked problem is solved
again at the tight ones.
If OSQP reports the stacked problem primal infeasible, its certificate δy is split by
blocks: the blocks whose own part certifies infeasibility (Aᵦᵀδyᵦ ≈ 0,
uᵦᵀδyᵦ⁺ + lᵦᵀδyᵦ⁻ < 0) are reported INFEASIBLE and the rest is solved again without them.
If even the tight solve is not polished, each episode of that step is solved as its own
OSQP problem (the per-episode backend). That is the usual case for the relaxed problem
with a rate limit (P = diag(2/ρ, 2) spans six decades): on 300 seeded batches of 20
rate-limited relaxed episodes with one to three rows, every stacked solve needed the tight
re-solve and 3316 of the 5958 episodes the per-episode fallback (Ruiz scaling on or off). A
stacked solve that stops for another reason returns its point with status FAILED: the
filter verifies every block and uses those that pass.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from ..problem import StackedQP
from .base import INF, Backend, QPSolution, SolveStatus, _Discard
from .osqp import DEFAULTS as EPISODE_DEFAULTS
from .osqp import LOOSE, OsqpBackend

__all__ = ["DEFAULTS", "ONE_ROW", "OsqpBlockBackend"]

#: The per-episode settings (:data:`.osqp.DEFAULTS`) with ADMM stopped early: polishing
#: solves the KKT system of the active set ADMM detects, so ADMM only has to find that
#: set (measured on the bench_qp states: polishing succeeded in every stacked solve at
#: 1e-5, with half the iterations of 1e-9). Where polishing fails or finds no active set
#: (multipliers below its threshold: the relaxed problem's are of order 1e-7), the stacked
#: problem is solved again at the per-episode tolerances (:data:`TIGHT`). No Ruiz
#: scaling: the rows are normalized and P is diagonal already
#: (:mod:`cbf_tune.filters.problem`), and with scaling every matrix update cost ~85 µs of
#: rescaling at B = 100 (OSQP's update_time; 7 µs without).
DEFAULTS: dict[str, Any] = {
    **EPISODE_DEFAULTS,
    **LOOSE,
    "check_termination": 5,
    "scaling": 0,
}
#: Overrides of :data:`DEFAULTS` for the problems of one row per episode (no box, not
#: relaxed: the in-loop case), each where the user did not set it: P = 2I against unit rows, ρ = 2
#: instead of OSQP's 0.1, no over-relaxation (α = 1 instead of 1.6), ADMM to 1e-3, two
#: refinement steps of the polished point instead of five. Measured on the bench_qp states
#: at B = 100 (one row per episode, warm-started, 30 steps; OSQP's own run time, best
#: step; ``python comparisons/bench_qp.py`` times the whole loop): 25 ADMM iterations and
#: ~170 µs per stacked solve with :data:`DEFAULTS`, 10 and ~110 µs with ρ = 1 and eps
#: 1e-3, 5 and ~92 µs with these (about 60 µs of it polishing), every solve polished and
#: the solutions the same to 6e-16 (one refinement step: 2.5e-12). With one row the
#: only wrong active set polishing can pick is the empty one (r̂ > 0 wherever a solve is
#: posed), and its residual r̂ sends the problem to the tight re-solve. Elsewhere these
#: settings polished on wrong active sets or not at all: with several rows (bench_qp part
#: 2, 3 rows: 2 of 1000 episodes not verified, hence relaxed) and with a box or in the
#: relaxed problem (ρ = 1, eps 1e-3 on 300 seeded rate-limited batches of 20: 80 tight
#: re-solves instead of 8, 15 episodes to the per-episode fallback instead of 0, and a
#: relaxed episode OSQP did not solve), so those keep :data:`DEFAULTS`.
ONE_ROW: dict[str, Any] = {
    "rho": 2.0,
    "alpha": 1.0,
    "eps_abs": 1e-3,
    "eps_rel": 1e-3,
    "polish_refine_iter": 2,
}
#: The settings of the second solve where polishing failed.
TIGHT = {"eps_abs": EPISODE_DEFAULTS["eps_abs"], "eps_rel": EPISODE_DEFAULTS["eps_rel"]}
_DISCARD = _Discard()
_POLISHED = 1  # info.status_polish: 1 polished, −1 failed, 2 no active set detected
_SOLVED = osqp.SolverStatus.OSQP_SOLVED
_INFEASIBLE = (
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
)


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
        # CSC data column by column: (A_1c .. A_mc, [1 for the box row of x_c]) per block
        self.Ax = np.zeros(A.nnz)
        self.data = self.Ax.reshape(K, nv, m + (1 if box else 0))
        if box:
            self.data[:, :, m] = 1.0
        self.prob = osqp.OSQP()
        self.prob.setup(P, np.zeros(K * nv), A, self.l, self.u, **options)
        loose = {k: options[k] for k in TIGHT if k in options}
        self.loose = loose if any(loose[k] > TIGHT[k] for k in loose) else None
        self.tight_solves = 0  #: stacked solves repeated at TIGHT (not polished)

    def solve(
        self, qp: StackedQP, slots: np.ndarray
    ) -> tuple[int, np.ndarray, int, np.ndarray | None]:
        """Copy the episodes' data into their blocks (the others free), solve once:
        ``(status_val, x (k, nv), iterations, prim_inf_cert (K, rows) or None)``."""
        K, m, nv, R = self.K, self.m, self.nv, self.rows
        lower = self.l.reshape(K, R)
        upper = self.u.reshape(K, R)
        # every block, in order (the usual in-loop case): views, no fancy indexing
        every = slots.size == K and bool(slots[-1] == K - 1)
        if every:
            np.clip(qp.rhs, -INF, INF, out=lower[:, :m])
            self.data[:, :, :m] = qp.A.transpose(0, 2, 1)
            if self.box:
                np.clip(qp.lo, -INF, INF, out=lower[:, m:])
                np.clip(qp.hi, -INF, INF, out=upper[:, m:])
        else:
            lower[:] = -INF
            lower[slots, :m] = np.clip(qp.rhs, -INF, INF)
            self.data[:, :, :m] = 0.0
            self.data[slots, :, :m] = qp.A.transpose(0, 2, 1)
            if self.box:
                upper[:] = INF
                lower[slots, m:] = np.clip(qp.lo, -INF, INF)
                upper[slots, m:] = np.clip(qp.hi, -INF, INF)
        s = self.prob._solver
        s.update_data_vec(q=None, l=self.l, u=self.u)
        s.update_data_mat(P_x=None, P_i=None, A_x=self.Ax, A_i=None)
        s.solve()
        info = s.info
        iters = int(info.iter)
        status, polish = info.status_val, info.status_polish
        x = np.asarray(s.solution.x).reshape(K, nv)
        if not every:
            x = x[slots]
        if (
            self.loose is not None
            and status == _SOLVED
            and (
                polish != _POLISHED
                or info.prim_res > TIGHT["eps_abs"] * (1.0 + np.abs(x).max(initial=0.0))
            )
        ):
            # not polished, or polished on a wrong active set: at the loose tolerances
            # ADMM may stop inside a row's tolerance (e.g. 0ᵀx ≥ r̂ with r̂ < eps_abs), and
            # the polished point then keeps that residual (OSQP's prim_res, ‖Ax − z‖∞;
            # the rows are unit vectors, so |aᵀx| ≤ ‖x‖ sets its scale)
            self.tight_solves += 1
            self.prob.update_settings(**TIGHT)
            s.solve()  # warm-started from the loose solution
            info = s.info
            iters += int(info.iter)
            status, polish = info.status_val, info.status_polish
            self.prob.update_settings(**self.loose)
            x = np.asarray(s.solution.x).reshape(K, nv)
            if not every:
                x = x[slots]
        self.polished = polish == _POLISHED
        cert = None
        if status in _INFEASIBLE:
            cert = np.asarray(s.solution.prim_inf_cert).reshape(K, R)
        return status, x, iters, cert


class OsqpBlockBackend(Backend):
    """One block-diagonal OSQP problem for the whole batch (module docstring)."""

    name = "osqp-block"
    prints = True  # OSQP 1.1 prints "Polishing not needed" (through Python's sys.stdout)
    batched = True

    def __init__(self, solver: str = "osqp-block", options: dict[str, Any] | None = None) -> None:
        super().__init__("osqp-block", {**DEFAULTS, **(options or {})})
        given = set(options or {})
        self._one_row_options = {
            **self.options,
            **{k: v for k, v in ONE_ROW.items() if k not in given},
        }
        self._episode = OsqpBackend("osqp", {k: v for k, v in (options or {}).items()})
        self.episode_solves = 0  #: episodes solved one by one (stacked solve not polished)
        self._blocks: dict[tuple[Any, ...], _Block] = {}

    def _block(self, qp: StackedQP, need: int) -> _Block:
        key = (qp.m, qp.nv, qp.has_box, float(qp.weights[-1]))
        blk = self._blocks.get(key)
        if blk is None or need > blk.K:
            one_row = qp.m == 1 and not qp.has_box and not qp.relaxed
            opts = self._one_row_options if one_row else self.options
            blk = self._blocks[key] = _Block(qp, need, opts)
        return blk

    def solve(self, qp: StackedQP, episodes: Sequence[int]) -> QPSolution:
        slots = np.asarray(episodes, dtype=np.intp)
        if slots.size != qp.k or (slots.size and slots.min() < 0):
            slots = np.arange(qp.k)  # no batch positions given: block j is episode j
        # OSQP 1.1's "Polishing not needed" goes through Python's sys.stdout: swapping it
        # is enough (no file-descriptor redirection, a few µs per step saved)
        out = sys.stdout
        sys.stdout = _DISCARD
        try:
            return self._solve(qp, slots)
        finally:
            sys.stdout = out

    def _solve(self, qp: StackedQP, slots: np.ndarray) -> QPSolution:
        k = qp.k
        blk = self._block(qp, int(slots.max(initial=-1)) + 1)
        first = blk.solve(qp, slots)
        if first[0] == _SOLVED and blk.polished:  # the usual case: every block solved
            solved = np.full(k, SolveStatus.SOLVED, dtype=np.int8)
            return QPSolution(first[1], solved, np.full(k, first[2], dtype=np.int64), _blank(k))
        x = np.full((k, qp.nv), np.nan)
        status = np.full(k, SolveStatus.FAILED, dtype=np.int8)
        iters = np.zeros(k, dtype=np.int64)
        msgs = [""] * k
        St = osqp.SolverStatus
        left = np.arange(k)
        pending: tuple[Any, ...] | None = first
        while left.size:
            sub = _rows(qp, left)
            st, xs, it, cert = pending if pending is not None else blk.solve(sub, slots[left])
            pending = None
            iters[left] += it
            if st in _INFEASIBLE:
                bad = _certified(sub, cert[slots[left]])
                if not bad.any():  # no block certifies alone: the most negative one
                    bad[np.argmin(_cert_value(sub, cert[slots[left]]))] = True
                status[left[bad]] = SolveStatus.INFEASIBLE
                for j in left[bad].tolist():
                    msgs[j] = "osqp-block: primal infeasible (its block of the certificate)"
                left = left[~bad]
                continue
            x[left] = xs
            if st == St.OSQP_SOLVED and blk.polished:
                status[left] = SolveStatus.SOLVED
            elif st == St.OSQP_SOLVED or st == St.OSQP_MAX_ITER_REACHED:
                # not polished even at the tight tolerances (hard relaxed problems of
                # several rows and a box): each episode as its own OSQP problem, polished
                # on its own (the per-episode backend)
                self.episode_solves += left.size
                one = self._episode.solve(sub, slots[left].tolist())
                x[left], status[left] = one.x, one.status
                iters[left] += one.iterations
                for j, mj in zip(left.tolist(), one.messages):
                    msgs[j] = mj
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
        self._episode.reset()


@functools.lru_cache(maxsize=8)
def _blank(k: int) -> tuple[str, ...]:
    """k empty messages (shared: a tuple)."""
    return ("",) * k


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

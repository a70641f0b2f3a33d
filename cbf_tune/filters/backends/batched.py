r"""The batched exact solver: the small QPs of all B episodes at once, vectorized in numpy.

It solves, for k episodes of a :class:`~cbf_tune.filters.problem.StackedQP`,

.. math::  \min_x\ \sum_i w_i x_i^2 \quad\text{s.t.}\quad a_j^\top x \ge l_j\ (j = 1..m),
           \qquad lo \le x \le hi,

where the rows are the filter's normalized CBF rows ĝ_j, r̂_j (and, in the relaxed
problem, x = (v, s) with the unit entries of the slacks), and the box carries the bounds
on θ̂ and the rate limits (:mod:`cbf_tune.filters.problem`).

**One row, no box** (the in-loop case of Safe ES with one safety metric): the minimizer is
``x = max{l, 0}·a/‖a‖²``; the filter's rows are unit vectors (or zero) and it is
computed as ``max{l, 0}·a`` (then the closed form A·G_h of the paper's law to rounding,
:mod:`cbf_tune.filters.problem`). A zero row with l > 0 (no M⁺ cap) is infeasible.

**Several rows, no box**: every active set of the rows at once (2^m − 1 ≤ 15 of them),
each solved exactly; the one that meets the KKT conditions (λ ≥ 0, every row) is the
minimizer. Where none does (dependent rows, or infeasible ones), Goldfarb–Idnani decides.

**Everything else** (several rows with bounds or rate limits, the relaxed problem of
several rows): the dual active-set method of Goldfarb and Idnani (Math. Programming 27,
1983; the method of quadprog, and of DAQP in another linear algebra), run on the k
episodes in lockstep. With H = diag(2w) (scaled by 1/max w, which does not change the
minimizer) and the constraints c_iᵀx ≥ d_i (the rows, x ≥ lo, −x ≥ −hi), it starts from
the box's own minimizer x = clip(0, lo, hi) with the bounds it touches active (a dual
feasible start: Hx is a nonnegative combination of their normals) and, while some
constraint p is violated, raises its multiplier u_p:

.. math::  z = H^{-1}(c_p - N r), \qquad N^\top z = 0

(N: the active constraints' normals, r: how their multipliers change), with the full step
t₂ = −(c_pᵀx − d_p)/(zᵀc_p), which makes p active, or the partial step
t₁ = min_{r_j > 0} u_j/r_j, which drops the constraint whose multiplier reaches zero
first. If z = 0 and no r_j > 0, the episode's QP is **infeasible** (Goldfarb–Idnani's
certificate: no x satisfies the active constraints and c_p together). Bounds in the
active set fix their variables, so each step needs only the m × m Gram matrix of the
active rows on the free variables, ``G = A_S,R H_R⁻¹ A_S,Rᵀ``, one batched solve
(``numpy.linalg.solve`` on (k, m, m)). In exact arithmetic the method ends after finitely
many steps at the minimizer (or the infeasibility certificate).

When no constraint is violated (by more than 1e-12·(1 + |d_i|)), the solution is
recomputed **exactly from the final active set** (the free variables' KKT system
``G λ = l_S − A_S,F x_F``, ``x_R = H_R⁻¹ A_S,Rᵀ λ``, x_F at its bounds), as DAQP and
polished OSQP do: the answer is exact to rounding, not to an iterative tolerance. An
episode that has not finished after ``max_iter`` steps (default 4·(m + 2·nv) + 10;
Goldfarb–Idnani needs about one step per constraint active at the solution plus one per
drop) is reported FAILED and the filter's infeasibility policy applies; the filter
verifies every returned x (:mod:`cbf_tune.filters.verify`) like any backend's.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np

from ...errors import ParameterError
from ...validation import integer, reject_unknown
from ..kkt import row_gram, solve_small
from ..problem import StackedQP
from .base import Backend, QPSolution, SolveStatus

__all__ = ["DEFAULTS", "BatchedBackend", "solve_batch"]

#: Settings: ``max_iter`` None means 4·(m + 2·nv) + 10 steps per episode.
DEFAULTS: dict[str, Any] = {"max_iter": None}

_VIOLATED = 1e-12  # a constraint violated by more than this·(1 + |d|) is added
_DEPENDENT = 1e-9  # zᵀc_p ≤ this·c_pᵀH⁻¹c_p: c_p depends on the active normals (z = 0)
_POSITIVE = 1e-12  # r_j > this·(1 + ‖r‖∞): a candidate of the partial step
_BROKEN = 1e-10  # the final x violates a constraint by this·(1 + |d|): not solved
_REFINE = 2  # steps of iterative refinement of the final KKT solve
_ENUMERATE = 4  # rows up to which the box-free problem enumerates its active sets
_BLOWUP = 1e10  # multipliers above this·(1 + max|d|): the dual diverges (infeasible)


class BatchedBackend(Backend):
    """All k episodes in one vectorized call (module docstring); no per-episode loop."""

    name = "batched"
    batched = True

    def __init__(self, solver: str = "batched", options: dict[str, Any] | None = None) -> None:
        opts = dict(options or {})
        reject_unknown("batched solver option", opts, DEFAULTS, error=ParameterError)
        opts = {**DEFAULTS, **opts}
        if opts["max_iter"] is not None:
            opts["max_iter"] = integer("max_iter", opts["max_iter"], minimum=1)
        super().__init__("batched", opts)

    def solve(self, qp: StackedQP, episodes: Sequence[int]) -> QPSolution:
        return solve_batch(qp, max_iter=self.options["max_iter"])

    #: The in-loop one-row solve x = r̂·ĝ can run inside the filter's compiled one-row
    #: path (:mod:`cbf_tune.filters.compiled`): same solution as :func:`_one_row`.
    fuses_one_row = True

    def solve_episode(
        self, qp: StackedQP, j: int, key: int
    ) -> tuple[np.ndarray | None, SolveStatus, int]:
        lo = None if qp.lo is None else qp.lo[j : j + 1]
        hi = None if qp.hi is None else qp.hi[j : j + 1]
        one = StackedQP(qp.weights, qp.A[j : j + 1], qp.rhs[j : j + 1], lo, hi, qp.n)
        sol = solve_batch(one, max_iter=self.options["max_iter"])
        st = SolveStatus(int(sol.status[0]))
        return (sol.x[0] if st == SolveStatus.SOLVED else None), st, int(sol.iterations[0])


def solve_batch(qp: StackedQP, *, max_iter: int | None = None) -> QPSolution:
    """Solve the k episodes of ``qp`` (module docstring); x is NaN where not SOLVED."""
    if qp.m == 1:
        if qp.lo is None and not qp.relaxed:
            return _one_row(qp)
        # a segment without slope (rounding) is FAILED there: Goldfarb–Idnani redoes it
        return _redo(qp, _one_row_box(qp), redo_status=SolveStatus.FAILED, max_iter=max_iter)
    if qp.lo is None and not qp.relaxed and qp.m <= _ENUMERATE:
        # no valid active set (dependent or infeasible rows): Goldfarb–Idnani decides
        return _redo(qp, _enumerate(qp), redo_status=SolveStatus.FAILED, max_iter=max_iter)
    return _dual_active_set(qp, max_iter)


def _redo(qp: StackedQP, sol: QPSolution, *, redo_status: int, max_iter: int | None) -> QPSolution:
    """``sol`` with its episodes of status ``redo_status`` solved again by Goldfarb–Idnani."""
    redo = sol.status == redo_status
    if not redo.any():
        return sol
    i = np.flatnonzero(redo)
    sub = _dual_active_set(_take(qp, i), max_iter)
    sol.x[i], sol.status[i], sol.iterations[i] = sub.x, sub.status, sub.iterations
    msgs = list(sol.messages)
    for j, b in enumerate(i.tolist()):
        msgs[b] = sub.messages[j]
    return QPSolution(sol.x, sol.status, sol.iterations, tuple(msgs))


def _enumerate(qp: StackedQP) -> QPSolution:
    """Several rows, no box: every active set S at once (2^m − 1 of them), each solved
    exactly (x = H⁻¹A_Sᵀλ, G_S λ = l_S); the minimizer is x of the S whose λ ≥ 0 and whose
    x meets every row (KKT). Episodes where no S qualifies (rows numerically dependent, or
    the rows infeasible) are FAILED here and handed to Goldfarb–Idnani."""
    k, m, nv = qp.k, qp.m, qp.nv
    subsets = _subsets(m)  # (s, m) bool, smallest first
    fin = np.isfinite(qp.rhs)
    rhs = np.where(fin, qp.rhs, 0.0)
    Hinv = 1.0 / qp.hessian_diagonal()
    S = subsets[None, :, :] & fin[:, None, :]  # a dropped row is never active
    A = np.broadcast_to(qp.A[:, None], (k, len(subsets), m, nv)).reshape(-1, m, nv)
    Sf = S.reshape(-1, m)
    G, Ah = row_gram(A, np.broadcast_to(Hinv, (A.shape[0], nv)), Sf)
    b = np.where(Sf, np.repeat(rhs, len(subsets), axis=0), 0.0)
    lam = np.where(Sf, solve_small(G, b), 0.0)
    x = np.einsum("km,kmi->ki", lam, Ah).reshape(k, len(subsets), nv)
    lam = lam.reshape(k, len(subsets), m)
    scale = 1.0 + np.abs(rhs)
    slack = (np.einsum("kmi,ksi->ksm", qp.A, x) - rhs[:, None, :]) / scale[:, None, :]
    feasible = np.all(~fin[:, None, :] | (slack >= -_VIOLATED), axis=2)
    dual_ok = np.all(lam >= -_VIOLATED * (1.0 + np.abs(lam).max(axis=2, keepdims=True)), axis=2)
    valid = feasible & dual_ok & np.all(np.isfinite(x), axis=2)
    pick = valid.argmax(axis=1)
    ar = np.arange(k)
    found = valid[ar, pick]
    # one step of iterative refinement on the chosen set's rows (as in _exact)
    Sp = S[ar, pick]
    xp = x[ar, pick]
    Gp = G.reshape(k, len(subsets), m, m)[ar, pick]
    res = np.where(Sp, rhs - np.einsum("kmi,ki->km", qp.A, xp), 0.0)
    xp = xp + Hinv * np.einsum("km,kmi->ki", np.where(Sp, solve_small(Gp, res), 0.0), qp.A)
    out = np.where(found[:, None], xp, np.nan)
    status = np.where(found, SolveStatus.SOLVED, SolveStatus.FAILED).astype(np.int8)
    msgs = tuple("" if f else "batched: no active set qualified" for f in found.tolist())
    return QPSolution(out, status, np.full(k, len(subsets), dtype=np.int64), msgs)


@functools.cache
def _subsets(m: int) -> np.ndarray:
    """The nonempty subsets of m rows as boolean masks, by size (m ≤ :data:`_ENUMERATE`)."""
    masks = [[bool(i >> j & 1) for j in range(m)] for i in range(1, 2**m)]
    return np.array(sorted(masks, key=sum))


def _take(qp: StackedQP, idx: np.ndarray) -> StackedQP:
    lo = None if qp.lo is None else qp.lo[idx]
    hi = None if qp.hi is None else qp.hi[idx]
    return StackedQP(qp.weights, qp.A[idx], qp.rhs[idx], lo, hi, qp.n)


def _one_row(qp: StackedQP) -> QPSolution:
    """One row, no box: x = max{l, 0}·a (rows of unit length or zero, unit weights)."""
    a = qp.A[:, 0]
    rhs = qp.rhs[:, 0]
    x = np.maximum(rhs, 0.0)[:, None] * a  # a dropped row (l = −∞) gives 0
    status = np.zeros(qp.k, dtype=np.int8)
    bad = (rhs > 0) & ~a.any(axis=1)  # 0ᵀx ≥ l > 0
    if bad.any():
        x[bad] = np.nan
        status[bad] = SolveStatus.INFEASIBLE
        msgs = tuple("batched: infeasible (zero row, r̂ > 0)" if b else "" for b in bad)
    else:
        msgs = ("",) * qp.k
    # the norm of a unit row is 1 to rounding; a row that is not unit would need a/‖a‖²
    return QPSolution(x, status, np.ones(qp.k, dtype=np.int64), msgs)


def _one_row_box(qp: StackedQP) -> QPSolution:
    """One row aᵀx ≥ l with a box (or the relaxed one-row problem): the 1-D dual.

    For λ ≥ 0 the box-constrained minimizer of Σwᵢxᵢ² − λ(aᵀx − l) is
    x(λ) = clip(λβ, lo, hi) with β = a/(2w), and φ(λ) = aᵀx(λ) is nondecreasing and
    piecewise linear, with breakpoints where some λβᵢ meets lo_i or hi_i. If
    φ(0) ≥ l, x(0) = clip(0, lo, hi) is the minimizer; if sup φ < l, no x in the box meets
    the row (infeasible); otherwise the segment of breakpoints where φ crosses l
    fixes which variables are at a bound, and λ* = (l − Σ_bound aᵢxᵢ)/Σ_free aᵢβᵢ
    solves the KKT system of that active set exactly. No iterations."""
    k, nv = qp.k, qp.nv
    a = qp.A[:, 0]
    rhs = qp.rhs[:, 0]
    lo = np.full((k, nv), -np.inf) if qp.lo is None else qp.lo
    hi = np.full((k, nv), np.inf) if qp.hi is None else qp.hi
    beta = a / qp.hessian_diagonal()  # a/(2w), w scaled as handed to every solver
    x0 = np.minimum(np.maximum(0.0, lo), hi)
    need = np.einsum("ki,ki->k", a, x0) < rhs
    x = x0.copy()
    status = np.zeros(k, dtype=np.int8)
    if need.any():
        ix = np.flatnonzero(need)
        a_, b_, lo_, hi_, rh_ = a[ix], beta[ix], lo[ix], hi[ix], rhs[ix]
        with np.errstate(divide="ignore", invalid="ignore"):
            bp = np.concatenate([lo_ / b_, hi_ / b_], axis=1)
        bp = np.where(np.isfinite(bp) & (bp > 0), bp, np.inf)
        bp.sort(axis=1)
        fin = np.isfinite(bp)
        xb = np.clip(
            np.where(fin, bp, 0.0)[:, :, None] * b_[:, None, :], lo_[:, None], hi_[:, None]
        )
        phi = np.where(fin, np.einsum("kbi,ki->kb", xb, a_), np.inf)
        reach = phi >= rh_[:, None]
        j = reach.argmax(axis=1)  # the first breakpoint where φ ≥ l
        ar = np.arange(ix.size)
        lam_b = bp[ar, j]
        lam_a = np.where(j > 0, bp[ar, np.maximum(j - 1, 0)], 0.0)
        mid = np.where(np.isfinite(lam_b), 0.5 * (lam_a + lam_b), 2.0 * lam_a + 1.0)
        line = mid[:, None] * b_
        free = (line > lo_) & (line < hi_)
        held = np.clip(line, lo_, hi_)
        slope = np.einsum("ki,ki->k", np.where(free, a_ * b_, 0.0), np.ones_like(a_))
        rest = np.einsum("ki,ki->k", np.where(free, 0.0, a_ * held), np.ones_like(a_))
        ok = reach.any(axis=1) & (slope > 0)
        lam = (rh_ - rest) / np.where(ok, slope, 1.0)
        xi = np.clip(np.where(free, lam[:, None] * b_, held), lo_, hi_)
        # sup φ < l (no breakpoint reaches l and the last segment is flat): infeasible;
        # a reaching segment without slope is a rounding artefact: FAILED, redone by GI
        infeasible = ~reach.any(axis=1) | (~np.isfinite(lam_b) & (slope <= 0))
        x[ix] = np.where(ok[:, None], xi, np.nan)
        status[ix] = np.where(
            ok, SolveStatus.SOLVED, np.where(infeasible, SolveStatus.INFEASIBLE, SolveStatus.FAILED)
        )
    msgs = tuple(
        ""
        if st == 0
        else "batched: infeasible (the box cannot meet the row)"
        if st == SolveStatus.INFEASIBLE
        else "batched: failed"
        for st in status.tolist()
    )
    return QPSolution(x, status, np.ones(k, dtype=np.int64), msgs)


def _constraints(qp: StackedQP) -> tuple[np.ndarray, np.ndarray]:
    """All constraints cᵢᵀx ≥ dᵢ: C (k, p, nv) = [A; I; −I], d (k, p) = [l; lo; −hi]
    (−∞ for an absent one); without box just the rows."""
    if qp.lo is None or qp.hi is None:
        return qp.A, qp.rhs
    k, nv = qp.k, qp.nv
    eye = np.broadcast_to(np.eye(nv), (k, nv, nv))
    C = np.concatenate([qp.A, eye, -eye], axis=1)
    return C, np.concatenate([qp.rhs, qp.lo, -qp.hi], axis=1)


def _dual_active_set(qp: StackedQP, max_iter: int | None) -> QPSolution:
    """Goldfarb–Idnani on all episodes in lockstep (module docstring)."""
    k, m, nv = qp.k, qp.m, qp.nv
    C, d = _constraints(qp)
    p = C.shape[1]
    box = p > m
    present = np.isfinite(d)
    d0 = np.where(present, d, 0.0)
    scale = 1.0 + np.abs(d0)
    big = _BLOWUP * scale.max(axis=1)  # multipliers beyond this: numerically infeasible
    Hinv = 1.0 / qp.hessian_diagonal()  # (nv,)
    cap = 4 * (m + 2 * nv) + 10 if max_iter is None else int(max_iter)

    x = np.zeros((k, nv))
    act = np.zeros((k, p), dtype=bool)  # the active set: rows, then x ≥ lo, then −x ≥ −hi
    u = np.zeros((k, p))  # their multipliers (≥ 0)
    if box:  # start from the box's own minimizer clip(0, lo, hi) (dual feasible, below)
        lo_, hi_ = d0[:, m : m + nv], -d0[:, m + nv :]
        at_lo = present[:, m : m + nv] & (lo_ > 0)
        at_hi = present[:, m + nv :] & (hi_ < 0) & ~at_lo
        x = np.where(at_lo, lo_, np.where(at_hi, hi_, 0.0))
        act[:, m : m + nv], act[:, m + nv :] = at_lo, at_hi
        H = qp.hessian_diagonal()
        u[:, m : m + nv] = np.where(at_lo, H * lo_, 0.0)  # Hx = α e_i at x_i = lo_i > 0
        u[:, m + nv :] = np.where(at_hi, -H * hi_, 0.0)  # Hx = −β e_i at x_i = hi_i < 0
    cur = np.full(k, -1)  # the constraint being added (−1: pick the most violated)
    u_cur = np.zeros(k)  # its multiplier so far
    status = np.full(k, SolveStatus.FAILED, dtype=np.int8)
    iters = np.zeros(k, dtype=np.int64)
    running = np.ones(k, dtype=bool)
    stuck = np.zeros(k, dtype=bool)  # left without an answer: a Farkas certificate decides
    y_rows = np.zeros((k, m))  # the candidate certificate of those: row weights ≥ 0
    for _ in range(cap):
        # pick the most violated constraint where none is being added
        pick = running & (cur < 0)
        if pick.any():
            ip = np.flatnonzero(pick)
            s = np.einsum("kpi,ki->kp", C[ip], x[ip]) - d0[ip]
            viol = np.where(present[ip] & ~act[ip], -s / scale[ip], -np.inf)
            j = viol.argmax(axis=1)
            done = viol[np.arange(ip.size), j] <= _VIOLATED
            status[ip[done]] = SolveStatus.SOLVED
            running[ip[done]] = False
            new = ip[~done]
            cur[new] = j[~done]
            u_cur[new] = 0.0
        idx = np.flatnonzero(running)
        if idx.size == 0:
            break
        iters[idx] += 1
        ar = np.arange(idx.size)
        Ci, acti, ui, xi, ci = C[idx], act[idx], u[idx], x[idx], cur[idx]
        cp = Ci[ar, ci]  # (r, nv) the normal of the constraint being added
        S = acti[:, :m]
        if box:
            L, U = acti[:, m : m + nv], acti[:, m + nv :]
            hf = Hinv * ~(L | U)  # H⁻¹ on the free variables, 0 on the fixed ones
        else:
            hf = np.broadcast_to(Hinv, xi.shape)
        A = Ci[:, :m]
        G, Ah = row_gram(A, hf, S)
        mu = np.where(S, solve_small(G, np.where(S, np.einsum("kmi,ki->km", Ah, cp), 0.0)), 0.0)
        q = cp - np.einsum("km,kmi->ki", mu, A)  # c_p − A_Sᵀμ
        z = hf * q
        zc = np.einsum("ki,ki->k", z, cp)
        ref = np.einsum("ki,i,ki->k", cp, Hinv, cp)
        r = np.concatenate([mu, q, -q], axis=1) if box else mu
        r = np.where(acti, r, 0.0)
        cand = acti & (r > _POSITIVE * (1.0 + np.abs(r).max(axis=1, initial=0.0))[:, None])
        ratio = np.where(cand, ui / np.where(cand, r, 1.0), np.inf)
        jdrop = ratio.argmin(axis=1)
        t1 = ratio[ar, jdrop]
        moves = zc > _DEPENDENT * ref
        s_p = np.einsum("ki,ki->k", cp, xi) - d0[idx, ci]
        t2 = np.maximum(np.where(moves, -s_p / np.where(moves, zc, 1.0), np.inf), 0.0)
        dead_end = ~moves & ~np.isfinite(t1)  # c_p = N r with r ≤ 0: infeasible
        full = moves & (t2 <= t1)
        t = np.where(full, t2, np.where(np.isfinite(t1), t1, 0.0))
        # the step: x += t·z, u_active −= t·r, u_p += t
        x[idx] = xi + t[:, None] * z
        ui = np.where(acti, np.maximum(ui - t[:, None] * r, 0.0), 0.0)
        uc = u_cur[idx] + t
        partial = ~full & ~dead_end
        acti[ar[partial], jdrop[partial]] = False  # drop: its multiplier reached zero
        ui[ar[partial], jdrop[partial]] = 0.0
        acti[ar[full], ci[full]] = True  # add: p is now active
        ui[ar[full], ci[full]] = uc[full]
        act[idx], u[idx] = acti, ui
        u_cur[idx] = uc
        cur[idx[full]] = -1
        # leave the loop: a dead end (certificate c_p − N r = 0: weights (−r, 1)), or
        # multipliers so large that the iterate has lost its precision (weights u)
        blown = ~dead_end & (np.maximum(ui.max(axis=1), uc) > big[idx])
        out = dead_end | blown
        if out.any():
            w = np.where(dead_end[:, None], -np.minimum(r[:, :m], 0.0), ui[:, :m])
            row_p = ci < m
            w[ar[row_p], ci[row_p]] += np.where(dead_end, 1.0, uc)[row_p]
            y_rows[idx[out]] = w[out]
            stuck[idx[out]] = True
            running[idx[out]] = False
    solved = status == SolveStatus.SOLVED
    if solved.any():
        i_s = np.flatnonzero(solved)
        x[i_s] = _exact(qp, act[i_s], C[i_s], d0[i_s], Hinv, x[i_s])
        # a constraint the exact solution violates: the active set lost its precision
        # (near-dependent normals); its multipliers are the certificate to test
        s_all = np.einsum("kpi,ki->kp", C[i_s], x[i_s]) - d0[i_s]
        off = np.any(present[i_s] & (s_all < -_BROKEN * scale[i_s]), axis=1)
        if off.any():
            i_off = i_s[off]
            y_rows[i_off] = u[i_off, :m]
            stuck[i_off] = True
            solved[i_off] = False
    if stuck.any():
        i_st = np.flatnonzero(stuck)
        lo = None if qp.lo is None else qp.lo[i_st]
        hi = None if qp.hi is None else qp.hi[i_st]
        cert = _farkas(qp.A[i_st], qp.rhs[i_st], lo, hi, y_rows[i_st])
        status[i_st] = np.where(cert, SolveStatus.INFEASIBLE, SolveStatus.FAILED)
    x[~solved] = np.nan
    msgs = tuple(
        "" if st == SolveStatus.SOLVED else f"batched: {SolveStatus(st).name.lower()}"
        for st in status.tolist()
    )
    return QPSolution(x, status, iters, msgs)


def _farkas(
    A: np.ndarray, rhs: np.ndarray, lo: np.ndarray | None, hi: np.ndarray | None, y: np.ndarray
) -> np.ndarray:
    """Whether the row weights y ≥ 0 (k, m) prove ``A x ≥ l, lo ≤ x ≤ hi`` infeasible:
    ``max_{lo≤x≤hi} (Aᵀy)ᵀx < yᵀl`` (Farkas), with a margin of 1e-9 of the terms."""
    fin = np.isfinite(rhs)
    y = np.where(fin, np.maximum(y, 0.0), 0.0)
    a = np.einsum("km,kmi->ki", y, A)
    need = np.einsum("km,km->k", y, np.where(fin, rhs, 0.0))
    tiny = np.abs(a) <= 1e-12 * (1.0 + np.abs(y).sum(axis=1))[:, None]
    a = np.where(tiny, 0.0, a)
    if lo is None or hi is None:
        best = np.where(np.all(tiny, axis=1), 0.0, np.inf)
        size = np.zeros(a.shape[0])
    else:
        with np.errstate(invalid="ignore"):  # 0·inf: a zero weight on an open side
            terms = np.where(a > 0, a * hi, np.where(a < 0, a * lo, 0.0))
        best = terms.sum(axis=1)
        size = np.abs(np.where(np.isfinite(terms), terms, 0.0)).sum(axis=1)
    margin = 1e-9 * (size + np.abs(y * np.where(fin, rhs, 0.0)).sum(axis=1))
    return (y.sum(axis=1) > 0) & (best < need - margin)


def _exact(
    qp: StackedQP,
    act: np.ndarray,
    C: np.ndarray,
    d0: np.ndarray,
    Hinv: np.ndarray,
    x_iter: np.ndarray,
) -> np.ndarray:
    """x from the KKT system of the final active set (module docstring); the iterate
    where that system is singular to working precision."""
    m, nv = qp.m, qp.nv
    S = act[:, :m]
    A = C[:, :m]
    if C.shape[1] > m:
        L, U = act[:, m : m + nv], act[:, m + nv :]
        xF = np.where(L, d0[:, m : m + nv], np.where(U, -d0[:, m + nv :], 0.0))
        hf = Hinv * ~(L | U)
    else:
        xF = np.zeros_like(x_iter)
        hf = np.broadcast_to(Hinv, x_iter.shape)
    G, _ = row_gram(A, hf, S)
    x = xF
    for _ in range(1 + _REFINE):  # solve, then refine on the rows' residual l_S − A_S x
        res = np.where(S, d0[:, :m] - np.einsum("kmi,ki->km", A, x), 0.0)
        x = x + hf * np.einsum("km,kmi->ki", np.where(S, solve_small(G, res), 0.0), A)
    good = np.all(np.isfinite(x), axis=1)
    return np.where(good[:, None], x, x_iter)

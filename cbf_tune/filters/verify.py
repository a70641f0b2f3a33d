r"""Verification of a QP solution: feasible, and optimal by its KKT conditions.

A backend's x for ``min Σᵢ wᵢxᵢ²  s.t.  A x ≥ l,  lo ≤ x ≤ hi`` (a
:class:`~cbf_tune.filters.problem.StackedQP`) is accepted only if

1. **primal feasibility**: x is finite, every row ``A_j x ≥ l_j − ε_p(1 + |l_j|)`` and every
   bound likewise (ε_p = ``feasibility_tol``);
2. **stationarity with dual feasibility and complementarity**: there are multipliers
   λ ≥ 0 of the rows and α, β ≥ 0 of the lower and upper bounds such that

   .. math::  2 W x = A^\top\lambda + \alpha - \beta

   to ``ε_d = optimality_tol`` (relative, below), where a multiplier may be nonzero only
   on a row or bound that holds with equality to ε_d·(1 + |l_j|) (complementarity).
   For the CBF-QP this is v = Σⱼ (λⱼ/2)·ĝⱼ (plus box multipliers): v is a nonnegative
   combination of the active normalized rows, as qpsolvers' ``Solution.is_optimal``
   checks with the solver's duals.

The multipliers are not taken from the solver (their sign conventions and accuracy
differ between backends): they are the nonnegative least-squares fit of the
stationarity equation on the active rows and bounds (``scipy.optimize.nnls``; in
closed form when a single row and no bound is active, the in-loop case, which for a few
one-row episodes is evaluated in Python floats, term by term the same), and the
stationarity residual e = 2Wx − Aᵀλ − α + β is measured per block of variables
(v, and s in the relaxed problem) relative to the terms it balances:

.. math::  \|e_{block}\|_\infty \le \varepsilon_d\,
           (1 + \max\{\|2Wx\|_\infty, \| |A^\top|\lambda + \alpha + \beta \|_\infty\}_{block})

(in the relaxed problem the multipliers are of order ρ‖s‖ and cancel in the v block).

For the CBF-QP with one active row this residual is 2(v − (ĝᵀv)ĝ): the part of v off
the row's normal, i.e. twice the error of v to first order, so ε_d is (about) the
relative accuracy of v the check accepts. Its default per backend, and why, is in
:data:`cbf_tune.filters.backends.ACCURACY`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import law
from .kkt import row_gram, solve_small
from .problem import StackedQP

__all__ = ["FLOAT_EPISODES", "Verdict", "one_row_check", "verify"]


@dataclass(frozen=True)
class Verdict:
    """The verification of k solutions.

    Attributes
    ----------
    ok : ndarray of bool (k,)
        Finite, feasible to ``feasibility_tol`` and stationary to ``optimality_tol``.
    primal : ndarray (k,)
        Largest relative violation of a row or bound (0 if feasible; inf if x is not finite).
    dual : ndarray (k,)
        Relative stationarity residual (module docstring; inf if x is not finite).
    complementarity : ndarray (k,)
        Largest relative slack of a row or bound given a positive multiplier (at most
        ``optimality_tol``: only rows and bounds that close are candidates).
    """

    ok: np.ndarray
    primal: np.ndarray
    dual: np.ndarray
    complementarity: np.ndarray


def _violation(x: np.ndarray, qp: StackedQP) -> np.ndarray:
    """max over rows and bounds of the relative violation (k,)."""
    ax = np.einsum("kmi,ki->km", qp.A, x)
    fin = np.isfinite(qp.rhs)
    rhs = np.where(fin, qp.rhs, 0.0)  # −∞: a dropped row, never violated
    worst = np.where(fin, (rhs - ax) / (1.0 + np.abs(rhs)), 0.0).max(axis=1, initial=0.0)
    if qp.lo is not None and qp.hi is not None:
        lo = np.where(np.isfinite(qp.lo), qp.lo, -np.inf)
        hi = np.where(np.isfinite(qp.hi), qp.hi, np.inf)
        with np.errstate(invalid="ignore"):  # ±inf/inf: an absent bound, never the max
            low = np.nan_to_num((lo - x) / (1.0 + np.abs(lo)), nan=0.0, neginf=0.0)
            high = np.nan_to_num((x - hi) / (1.0 + np.abs(hi)), nan=0.0, neginf=0.0)
        worst = np.maximum(worst, np.maximum(low, high).max(axis=1, initial=0.0))
    return worst


def _residual_norm(g: np.ndarray, fit: np.ndarray, terms: np.ndarray, n: int) -> np.ndarray:
    """Relative stationarity residual of (k, nv) arrays, per block, worst block (k,);
    ``terms`` = Σ|each multiplier's contribution|, the size of what the fit balances."""
    e = np.abs(g - fit)
    scale = np.maximum(np.abs(g), terms)
    blocks = [slice(0, n)] + ([slice(n, None)] if g.shape[1] > n else [])
    return np.max([e[:, b].max(axis=1) / (1.0 + scale[:, b].max(axis=1)) for b in blocks], axis=0)


def _stationarity(x: np.ndarray, qp: StackedQP, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Relative stationarity residual and complementarity of each x (module docstring).

    Rows and bounds within ``tol`` of equality are the candidates for a multiplier; the
    complementarity returned is the largest relative slack of one that got a positive
    multiplier (≤ tol by construction: what the fit used)."""
    w = qp.weights
    g = 2.0 * w * x  # ∇ Σ w x²
    fin = np.isfinite(qp.rhs)
    rhs = np.where(fin, qp.rhs, 0.0)
    s_row = (np.einsum("kmi,ki->km", qp.A, x) - rhs) / (1.0 + np.abs(rhs))
    act = fin & (s_row <= tol)
    if qp.lo is not None and qp.hi is not None:
        with np.errstate(invalid="ignore"):  # an absent bound: inf slack, never active
            s_lo = np.where(np.isfinite(qp.lo), (x - qp.lo) / (1.0 + np.abs(qp.lo)), np.inf)
            s_hi = np.where(np.isfinite(qp.hi), (qp.hi - x) / (1.0 + np.abs(qp.hi)), np.inf)
        at_lo, at_hi = s_lo <= tol, s_hi <= tol
    else:
        s_lo = s_hi = np.full(x.shape, np.inf)
        at_lo = at_hi = np.zeros(x.shape, dtype=bool)
    simple = (act.sum(axis=1) <= 1) & ~(at_lo | at_hi).any(axis=1)
    dual = np.empty(qp.k)
    comp = np.zeros(qp.k)
    if simple.any():  # at most one active row a: λ = max(aᵀW⁻¹g / aᵀW⁻¹a, 0)
        a = np.where(act[simple][..., None], qp.A[simple], 0.0).sum(axis=1)
        aa = np.einsum("ki,ki->k", a / w, a)
        lam = np.maximum(np.einsum("ki,ki->k", a / w, g[simple]) / np.where(aa > 0, aa, 1.0), 0.0)
        fit = lam[:, None] * a
        dual[simple] = _residual_norm(g[simple], fit, np.abs(fit), qp.n)
        s_act = np.where(act[simple], s_row[simple], -np.inf).max(axis=1, initial=-np.inf)
        comp[simple] = np.where(lam > 0, np.maximum(s_act, 0.0), 0.0)
    if simple.all():
        return dual, comp
    rest = np.flatnonzero(~simple)
    d_c, c_c = _certificate(x[rest], g[rest], qp, rest, act[rest], s_row[rest],
                            at_lo[rest], at_hi[rest], s_lo[rest], s_hi[rest])  # fmt: skip
    dual[rest], comp[rest] = d_c, c_c
    hard = rest[d_c > tol]  # no certificate from the least-squares fit: NNLS decides
    if hard.size:
        _nnls(x, g, qp, hard, act, s_row, at_lo, at_hi, s_lo, s_hi, dual, comp)
    return dual, comp


def _certificate(x, g, qp, idx, act, s_row, at_lo, at_hi, s_lo, s_hi):
    """Multipliers for the episodes ``idx`` in one vectorized pass: λ of the candidate rows
    by least squares on the free variables (those at no candidate bound; in the W⁻¹
    norm, :mod:`cbf_tune.filters.kkt`), clipped at 0; then each candidate bound takes the
    residual of its variable that has its sign (α ≥ 0 at a lower bound, β ≥ 0 at an
    upper one). What is left is the stationarity residual. These multipliers are a valid
    certificate whenever that residual is within the tolerance; where it is not (for
    instance a negative λ from a rank-deficient fit), NNLS is tried."""
    w = qp.weights
    A = qp.A[idx]
    free = ~(at_lo | at_hi)
    G, Ah = row_gram(A, free / w, act)
    lam = np.where(act, solve_small(G, np.where(act, np.einsum("kmi,ki->km", Ah, g), 0.0)), 0.0)
    lam = np.maximum(lam, 0.0)
    rows = np.einsum("km,kmi->ki", lam, A)
    rho = g - rows
    alpha = np.where(at_lo, np.maximum(rho, 0.0), 0.0)
    beta = np.where(at_hi, np.maximum(-rho, 0.0), 0.0)
    fit = rows + alpha - beta
    terms = np.einsum("km,kmi->ki", lam, np.abs(A)) + alpha + beta
    dual = _residual_norm(g, fit, terms, qp.n)
    slacks = np.concatenate(
        [np.where(lam > 0, s_row, -np.inf), np.where(alpha > 0, s_lo, -np.inf),
         np.where(beta > 0, s_hi, -np.inf)], axis=1,
    )  # fmt: skip
    comp = np.maximum(slacks.max(axis=1, initial=-np.inf), 0.0)
    return dual, comp


def _nnls(x, g, qp, idx, act, s_row, at_lo, at_hi, s_lo, s_hi, dual, comp) -> None:
    """Nonnegative least squares of the stationarity equation on the candidate rows and
    bounds, one episode at a time (scipy), for the episodes ``idx``; keeps the smaller
    residual of this fit and the one already in ``dual``."""
    from scipy.optimize import nnls  # here: importing scipy.optimize takes a second

    w = qp.weights
    eye = np.eye(qp.nv)
    isw = 1.0 / np.sqrt(w)  # fit in the W⁻¹ norm (the dual's natural scaling)
    for j in idx.tolist():  # rows and bounds active: nonnegative least squares
        M = np.hstack([qp.A[j, act[j]].T, eye[:, at_lo[j]], -eye[:, at_hi[j]]])
        Ms, gs = M * isw[:, None], g[j] * isw
        mu, _ = nnls(Ms, gs)
        pos = mu > 0  # refine on NNLS's positive set (its active-set steps stop early)
        if pos.any():
            ref = np.linalg.lstsq(Ms[:, pos], gs, rcond=None)[0]
            if np.all(ref > 0):
                mu[pos] = ref
        terms = np.abs(M) @ mu
        dj = _residual_norm(g[j][None], (M @ mu)[None], terms[None], qp.n)[0]
        if dj < dual[j]:
            slacks = np.concatenate([s_row[j, act[j]], s_lo[j, at_lo[j]], s_hi[j, at_hi[j]]])
            dual[j] = dj
            comp[j] = max(float(np.max(slacks[mu > 0], initial=0.0)), 0.0)


def one_row_check(x: Any, a: Any, rhs: Any, tol: Any, ops: law.ArrayOps) -> tuple[Any, Any, Any]:
    """``(primal, dual, complementarity)`` of one-row, box-free QPs with unit weights:
    :func:`_violation` and :func:`_stationarity` for that case, written once for every
    namespace of :mod:`~cbf_tune.filters.law` (Python floats for a few episodes, numpy
    for a batch, CasADi for the batched solver's compiled one-row path). x must be
    finite; ``rhs = −∞`` is a dropped row (never violated, never a candidate)."""
    ax = ops.dot(a, x)
    kept = rhs > -np.inf
    s = ops.where(kept, (ax - rhs) / (1.0 + ops.abs(rhs)), np.inf)
    aa = ops.dot(a, a)
    # the row is a candidate: λ = max(aᵀg / aᵀa, 0) with g = 2x; otherwise λ = 0
    lam = ops.where(s <= tol, ops.maximum(2.0 * ax / ops.where(aa > 0, aa, 1.0), 0.0), 0.0)
    g = ops.scale(2.0, x)
    fit = ops.scale(lam, a)
    err = ops.absmax(ops.sub(g, fit))
    scale = ops.maximum(ops.absmax(g), ops.absmax(fit))
    comp = ops.where(lam > 0, ops.maximum(s, 0.0), 0.0)
    return ops.maximum(-s, 0.0), err / (1.0 + scale), comp


def _one_row(x: list[float], a: list[float], rhs: float, tol: float) -> tuple[float, ...]:
    """:func:`one_row_check` for one episode in Python floats (numpy's per-call overhead
    exceeds this arithmetic); inf for a non-finite x."""
    if not all(map(math.isfinite, x)):
        return math.inf, math.inf, math.inf
    return one_row_check(x, a, rhs, tol, law.PYTHON)


#: Up to this many episodes of one-row, box-free QPs are verified in Python floats.
FLOAT_EPISODES = 4


def verify(
    qp: StackedQP, x: np.ndarray, *, feasibility_tol: float, optimality_tol: float
) -> Verdict:
    """Verify the solutions ``x (k, nv)`` of ``qp`` (module docstring); NaN rows fail."""
    if qp.m == 1 and qp.lo is None and not qp.relaxed:  # one row, no box: one_row_check
        if qp.k <= FLOAT_EPISODES:
            xs, rows, rhs = x.tolist(), qp.A[:, 0].tolist(), qp.rhs[:, 0].tolist()
            res = [_one_row(xs[j], rows[j], rhs[j], optimality_tol) for j in range(qp.k)]
            primal, dual, comp = np.array(res).T
        else:
            finite = np.isfinite(x).all(axis=1)
            xf = np.where(finite[:, None], x, 0.0)
            with np.errstate(invalid="ignore"):  # (ax − rhs)/(1 + |rhs|) of a dropped row
                primal, dual, comp = one_row_check(
                    xf, qp.A[:, 0], qp.rhs[:, 0], optimality_tol, law.NUMPY
                )
            if not finite.all():
                primal, dual, comp = (np.where(finite, q, np.inf) for q in (primal, dual, comp))
        ok = (primal <= feasibility_tol) & (dual <= optimality_tol)  # inf where not finite
        return Verdict(ok=ok, primal=primal, dual=dual, complementarity=comp)
    finite = np.all(np.isfinite(x), axis=1)
    primal = np.full(qp.k, np.inf)
    dual = np.full(qp.k, np.inf)
    comp = np.full(qp.k, np.inf)
    if finite.any():
        xf = x[finite]
        sub = _take(qp, finite)
        primal[finite] = _violation(xf, sub)
        dual[finite], comp[finite] = _stationarity(xf, sub, optimality_tol)
    ok = finite & (primal <= feasibility_tol) & (dual <= optimality_tol)
    return Verdict(ok=ok, primal=primal, dual=dual, complementarity=comp)


def _take(qp: StackedQP, mask: np.ndarray) -> StackedQP:
    if mask.all():
        return qp
    lo = None if qp.lo is None else qp.lo[mask]
    hi = None if qp.hi is None else qp.hi[mask]
    return StackedQP(qp.weights, qp.A[mask], qp.rhs[mask], lo, hi, qp.n)

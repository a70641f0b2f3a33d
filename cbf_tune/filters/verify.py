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
closed form when a single row and no bound is active, the in-loop case), and the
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

from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

from .problem import StackedQP

__all__ = ["Verdict", "verify"]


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
    with np.errstate(invalid="ignore"):  # −∞ rows: inf − inf is never the max
        ax = np.einsum("kmi,ki->km", qp.A, x)
        fin = np.isfinite(qp.rhs)
        rows = np.where(fin, (qp.rhs - ax) / (1.0 + np.abs(qp.rhs)), 0.0)
        worst = rows.max(axis=1, initial=0.0)
        if qp.has_box:
            lo_fin, hi_fin = np.isfinite(qp.lo), np.isfinite(qp.hi)
            low = np.where(lo_fin, (qp.lo - x) / (1.0 + np.abs(qp.lo)), 0.0)
            high = np.where(hi_fin, (x - qp.hi) / (1.0 + np.abs(qp.hi)), 0.0)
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
    with np.errstate(invalid="ignore"):
        s_row = (np.einsum("kmi,ki->km", qp.A, x) - qp.rhs) / (1.0 + np.abs(qp.rhs))
        s_lo = (x - qp.lo) / (1.0 + np.abs(qp.lo))
        s_hi = (qp.hi - x) / (1.0 + np.abs(qp.hi))
        act = np.isfinite(qp.rhs) & (s_row <= tol)
        at_lo = np.isfinite(qp.lo) & (s_lo <= tol)
        at_hi = np.isfinite(qp.hi) & (s_hi <= tol)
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
    eye = np.eye(qp.nv)
    isw = 1.0 / np.sqrt(w)  # fit in the W⁻¹ norm (the dual's natural scaling)
    for j in np.flatnonzero(~simple):  # rows and bounds active: nonnegative least squares
        M = np.hstack([qp.A[j, act[j]].T, eye[:, at_lo[j]], -eye[:, at_hi[j]]])
        Ms, gs = M * isw[:, None], g[j] * isw
        mu, _ = nnls(Ms, gs)
        pos = mu > 0  # refine on NNLS's positive set (its active-set steps stop early)
        if pos.any():
            ref = np.linalg.lstsq(Ms[:, pos], gs, rcond=None)[0]
            if np.all(ref > 0):
                mu[pos] = ref
        terms = np.abs(M) @ mu
        dual[j] = _residual_norm(g[j][None], (M @ mu)[None], terms[None], qp.n)[0]
        slacks = np.concatenate([s_row[j, act[j]], s_lo[j, at_lo[j]], s_hi[j, at_hi[j]]])
        comp[j] = max(float(np.max(slacks[mu > 0], initial=0.0)), 0.0)
    return dual, comp


def verify(
    qp: StackedQP, x: np.ndarray, *, feasibility_tol: float, optimality_tol: float
) -> Verdict:
    """Verify the solutions ``x (k, nv)`` of ``qp`` (module docstring); NaN rows fail."""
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
    return StackedQP(
        qp.weights, qp.A[mask], qp.rhs[mask], qp.lo[mask], qp.hi[mask], qp.n, qp.has_box
    )

r"""The CBF-QP the QP filters pose: normalized rows, the M⁺ cap, bounds, rate limits.

For each episode, in the correction v ∈ Rⁿ (Δθ̂ = κ(−G_J + v), step gain κ = dt·k·ω_f):

.. math::

    \min_v\ \|v\|^2 \quad\text{s.t.}\quad
    \hat g_j^\top v \ \ge\ \hat r_j \quad (j = 1..m), \qquad
    \ell \le v \le u.

* Row j is the paper's c·η_h,j + G_h,jᵀ(−G_J + v) ≥ 0 (QP1–QP2), normalized by
  ‖G_h,j‖: ĝ_j = G_h,j/‖G_h,j‖ and, with r_j = G_h,jᵀG_J − c·η_h,j,
  r̂_j = r_j/‖G_h,j‖ (same solution, better conditioning).
* **M⁺ cap** (``m_plus`` given): where r_j > 0 the right-hand side is
  r̂_j = A_j·‖G_h,j‖ with A_j the coefficient of the paper's law
  (:func:`cbf_tune.filters.law.coefficient`, the one definition of the capped closed form),
  and a row with G_h,j = 0 is dropped. For m = 1 without box the QP's solution
  max{r̂, 0}·ĝ is then the closed form A·G_h everywhere; where ‖G_h‖² ≥ 1/M⁺,
  A·‖G_h‖ = r/‖G_h‖ and the QP is QP1–QP2 verbatim. ``m_plus=None``: QP1–QP2 verbatim
  everywhere (rows with ‖G_h,j‖² < 1e-300 count as zero rows; G_h,j = 0 with r_j > 0 is
  then infeasible).
* The box ℓ ≤ v ≤ u carries bounds on θ̂ after the step,
  ``lower ≤ θ̂ + Δθ̂ ≤ upper`` ⇔ ``(lower − θ̂)/κ + G_J ≤ v ≤ (upper − θ̂)/κ + G_J``,
  and a rate limit ``|Δθ̂_i| ≤ max_step_i`` ⇔ ``G_J − max_step/κ ≤ v ≤ G_J + max_step/κ``.

**In a metric** (:meth:`cbf_tune.filters.SafetyFilter.solve` with ``metric`` P = LLᵀ:
min vᵀP⁻¹v, e.g. Newton Safe ES's filter) the QP is posed in z = L⁻¹v, where the objective
is ‖z‖²: the CBF rows are those above for G_h,j·L and L⁻¹G_J (normalized and M⁺-capped in
z: M⁺ caps (G_h,jᵀPG_h,j)⁻¹; r_j is unchanged, G_h,jᵀL·L⁻¹G_J = G_h,jᵀG_J), and the box
ℓ ≤ v ≤ u (formed from the nominal direction in θ as above) becomes the **hard rows**
``L z ≥ ℓ`` and ``−L z ≥ −u`` (``QPBatch.hard``; −∞ where a side is open). They are
general linear rows, not variable bounds: stacked after the CBF rows in
:class:`StackedQP`'s ``A``, never normalized or capped, never given a slack. v = 0 ⇔ z = 0,
so the "v = 0" test and the empty-box test below are those of the box on v.

If v = 0 satisfies every row it is the unique minimizer and no solver is called. Rows
with 0 < r̂_j ≤ 1e-10 (units of G_J) count as satisfied by v = 0: the exact solution there
has ‖v‖ ≤ 1e-10, and interior-point backends lose accuracy on such degenerate rows.

The **relaxed problem** of the "slack" policy,
``min ‖v‖² + ρ‖s‖²`` s.t. ``ĝ_jᵀv + s_j ≥ r̂_j``, ``s ≥ 0``, the box (and any hard rows)
hard, a slack on each CBF row only, is handed to
most solvers divided by ρ (``‖v‖²/ρ + ‖s‖²``): the same minimizer, but multipliers of
order ‖s‖ instead of ρ‖s‖. With ρ = 1e6 the unscaled form made OSQP stop at its
iteration limit (issue 10, item 5) where the scaled one converges and polishes in a few
hundred iterations; HiGHS alone needs the unscaled form
(:meth:`StackedQP.hessian_diagonal`).

:class:`StackedQP` is the form every backend and :func:`cbf_tune.filters.verify.verify`
read: ``min Σᵢ wᵢxᵢ²  s.t.  A x ≥ rhs,  lo ≤ x ≤ hi`` with x = v (n) or (v, s) (n + m).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ParameterError
from . import law

__all__ = ["QPBatch", "StackedQP", "build_qp_batch", "pose_rows", "pose_rows_batch", "stack"]

_TINY = 1e-300  # ‖G_h,j‖² below this: a zero row
ZERO_RHS = 1e-10  # r̂ at or below this: v = 0 (error at most this, see the module docstring)


@dataclass
class QPBatch:
    """The normalized QP data of a batch of B episodes (module docstring).

    Attributes
    ----------
    rows : ndarray (B, m, n)
        ĝ_j (zero for a dropped row).
    rhs : ndarray (B, m)
        r̂_j (−∞ for a dropped row).
    lb, ub : ndarray (B, n) or None
        Box on v (None without bounds and rate limits).
    zero_ok : ndarray of bool (B,)
        v = 0 satisfies every row (then v = 0 is the solution).
    box_empty : ndarray of bool (B,)
        lb > ub somewhere: even the hard rows cannot hold.
    hard, hard_rhs : ndarray (B, p, n), (B, p) or None
        Hard general rows ``hard·x ≥ hard_rhs`` (−∞: absent): the box on v = L·z of the
        problem in a metric (module docstring), never relaxed, normalized or capped.
    """

    rows: np.ndarray
    rhs: np.ndarray
    lb: np.ndarray | None
    ub: np.ndarray | None
    zero_ok: np.ndarray
    box_empty: np.ndarray
    hard: np.ndarray | None = None
    hard_rhs: np.ndarray | None = None


def row_rhs(gg: Any, r: Any, m_plus: float | None, ops: law.ArrayOps) -> tuple[Any, Any]:
    """``(‖G_h‖, r̂)`` of a row from gg = ‖G_h‖² and r = G_hᵀG_J − cη_h (module docstring),
    in any namespace of :mod:`~cbf_tune.filters.law`; ĝ = G_h/‖G_h‖ (0 for a zero row).

    r̂ = −∞ drops a row: a zero row with the cap, or one with r ≤ 0 without it (a zero row
    with r > 0 and no cap keeps r̂ = r > 0: 0ᵀv ≥ r, infeasible)."""
    zero = gg < _TINY
    norm = ops.sqrt(ops.where(zero, 1.0, gg))
    if m_plus is None:
        return norm, ops.where(ops.both(zero, r <= 0), -np.inf, r / norm)
    # where r > 0: r̂ = A·‖G_h‖ with A the law's coefficient; a zero row is dropped
    rhat = ops.where(r > 0, law.coefficient(gg, r, m_plus, ops) * norm, r / norm)
    return norm, ops.where(zero, -np.inf, rhat)


def pose_rows(
    G_J: np.ndarray, G_h: np.ndarray, eta_h: np.ndarray, c: float, *, m_plus: float | None
) -> tuple[list[int], StackedQP | None, list[int]]:
    """One row and no box per episode, posed in Python floats (:data:`~.law.PYTHON`; the
    in-loop case, where numpy's per-call overhead would dominate): the same definitions
    as :func:`build_qp_batch`. Returns the episodes to solve with their
    :class:`StackedQP` (None if none), and those whose row is infeasible (0ᵀv ≥ r > 0
    without the cap). The others need no correction (v = 0)."""
    ops = law.PYTHON
    solve: list[int] = []
    infeasible: list[int] = []
    ghat: list[list[float]] = []
    rhat: list[float] = []
    for b in range(G_J.shape[0]):
        g = G_h[b, 0].tolist()
        gg = ops.dot(g, g)
        norm, rh = row_rhs(gg, ops.dot(G_J[b].tolist(), g) - c * float(eta_h[b, 0]), m_plus, ops)
        if rh <= ZERO_RHS:
            continue
        if gg < _TINY:
            infeasible.append(b)
            continue
        solve.append(b)
        ghat.append([x / norm for x in g])
        rhat.append(rh)
    if not solve:
        return solve, None, infeasible
    n = G_J.shape[1]
    A = np.array(ghat).reshape(len(solve), 1, n)
    qp = StackedQP(np.ones(n), A, np.array(rhat).reshape(-1, 1), None, None, n)
    return solve, qp, infeasible


def pose_rows_batch(
    G_J: np.ndarray, G_h: np.ndarray, eta_h: np.ndarray, c: float, *, m_plus: float | None
) -> tuple[np.ndarray, StackedQP | None, np.ndarray]:
    """:func:`pose_rows` vectorized with numpy, for more than a few episodes (one numpy
    call per quantity beats a Python loop over them): the same definitions and, with the
    dot products summed left to right (:data:`~.law.NUMPY_SEQUENTIAL`), the same rows bit
    for bit; returned as index arrays."""
    ops = law.NUMPY_SEQUENTIAL
    g = G_h[:, 0]
    gg = ops.dot(g, g)
    norm, rh = row_rhs(gg, ops.dot(G_J, g) - c * eta_h[:, 0], m_plus, ops)
    need = rh > ZERO_RHS
    zero = gg < _TINY
    infeasible = np.flatnonzero(need & zero)
    solve = np.flatnonzero(need & ~zero) if infeasible.size else np.flatnonzero(need)
    if not solve.size:
        return solve, None, infeasible
    n = G_J.shape[1]
    A = (g[solve] / norm[solve, None])[:, None, :]
    return solve, StackedQP(np.ones(n), A, rh[solve, None], None, None, n), infeasible


def build_qp_batch(
    G_J: np.ndarray,
    G_h: np.ndarray,
    eta_h: np.ndarray,
    c: float,
    *,
    m_plus: float | None,
    theta_hat: np.ndarray | None = None,
    gain: float | None = None,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
    max_step: np.ndarray | None = None,
    metric_factor: np.ndarray | None = None,
    nominal: np.ndarray | None = None,
) -> QPBatch:
    """Pose the CBF-QP of every episode (``m_plus=None``: no M⁺ cap).

    With ``metric_factor`` L (B, n, n) the QP is the one in z of min vᵀP⁻¹v, P = LLᵀ,
    v = L·z (module docstring): G_J, G_h are then L⁻¹d and G_h·L, ``nominal`` is d (the
    box on v is formed from it) and the box becomes the hard rows ±L·z ≥ (ℓ, −u)."""
    gg = law.NUMPY.dot(G_h, G_h)
    r = law.NUMPY.dot(G_h, G_J[:, None, :]) - c * eta_h
    norm, rhs = row_rhs(gg, r, m_plus, law.NUMPY)
    rows = np.where((gg < _TINY)[..., None], 0.0, G_h / norm[..., None])
    lb = ub = None
    if lower is not None or upper is not None or max_step is not None:
        if theta_hat is None or gain is None or gain <= 0:
            raise ParameterError(
                "a QP filter with bounds or a rate limit needs theta_hat and gain = dt·k·ω_f > 0"
            )
        d = G_J if metric_factor is None else nominal
        if d is None:
            raise ParameterError("build_qp_batch with metric_factor needs nominal (d in θ)")
        B, n = d.shape
        lb = np.full((B, n), -np.inf)
        ub = np.full((B, n), np.inf)
        if lower is not None:
            lb = np.maximum(lb, (lower - theta_hat) / gain + d)
        if upper is not None:
            ub = np.minimum(ub, (upper - theta_hat) / gain + d)
        if max_step is not None:
            lb = np.maximum(lb, d - max_step / gain)
            ub = np.minimum(ub, d + max_step / gain)
    zero_ok = np.all(rhs <= ZERO_RHS, axis=1)
    box_empty = np.zeros(G_J.shape[0], dtype=bool)
    if lb is not None:
        zero_ok &= np.all((lb <= 0) & (ub >= 0), axis=1)  # v = 0 ⇔ z = 0
        box_empty = np.any(lb > ub, axis=1)
    if metric_factor is None or lb is None:
        return QPBatch(rows=rows, rhs=rhs, lb=lb, ub=ub, zero_ok=zero_ok, box_empty=box_empty)
    L = metric_factor  # the box on v = L·z: L·z ≥ ℓ, −L·z ≥ −u (no box on z)
    hard, hard_rhs = np.concatenate([L, -L], axis=1), np.concatenate([lb, -ub], axis=1)
    return QPBatch(rows, rhs, None, None, zero_ok, box_empty, hard=hard, hard_rhs=hard_rhs)


@dataclass(frozen=True)
class StackedQP:
    """k episodes' QPs in the form the backends solve (module docstring).

    ``min Σᵢ weights_i·x_i²  s.t.  A x ≥ rhs,  lo ≤ x ≤ hi`` per episode.

    Attributes
    ----------
    weights : ndarray (nv,)
        Objective weights: 1 on v, ρ on s (relaxed problem).
    A : ndarray (k, m, nv)
        Rows (ĝ_j, and the unit entry of s_j in the relaxed problem).
    rhs : ndarray (k, m)
        r̂_j; −∞ marks a dropped row.
    lo, hi : ndarray (k, nv) or None
        Variable bounds (±∞ for none; s ≥ 0 in the relaxed problem); None without box.
    n : int
        Number of v variables (x[:, :n] is v).
    """

    weights: np.ndarray
    A: np.ndarray
    rhs: np.ndarray
    lo: np.ndarray | None
    hi: np.ndarray | None
    n: int

    @property
    def has_box(self) -> bool:
        """Variable bounds are given (the relaxed problem always has s ≥ 0)."""
        return self.lo is not None

    @property
    def k(self) -> int:
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        return int(self.A.shape[1])

    @property
    def nv(self) -> int:
        return int(self.weights.shape[0])

    @property
    def relaxed(self) -> bool:
        return self.nv > self.n

    def hessian_diagonal(self, divide_by: str = "max") -> np.ndarray:
        """diag(P) of ½xᵀPx as handed to a solver: 2·weights/max(weights) (default) or
        2·weights/min(weights) (``divide_by="min"``).

        Both have the minimizer of Σ wᵢxᵢ². For the relaxed problem, "max" (‖v‖²/ρ + ‖s‖²)
        keeps the multipliers of order ‖s‖, which OSQP, ProxQP and the interior-point
        solvers need (module docstring); HiGHS, whose QP solver has absolute tolerances
        of about 1e-7, needs "min" (‖v‖² + ρ‖s‖²), else it stops at a vertex."""
        w = self.weights
        return 2.0 * w / (w.max() if divide_by == "max" else w.min())

    def scale(self) -> np.ndarray:
        """σ (k,): the largest |l_j| or violation of a bound by x = 0, per episode.

        A lower bound of ‖x*‖∞ for unit rows; the QP in y = x/σ has data of order 1."""
        with np.errstate(invalid="ignore"):
            sig = np.where(np.isfinite(self.rhs), np.abs(self.rhs), 0.0).max(axis=1, initial=0.0)
            if self.lo is not None and self.hi is not None:
                lo = np.where(np.isfinite(self.lo), self.lo, 0.0)
                hi = np.where(np.isfinite(self.hi), -self.hi, 0.0)
                sig = np.maximum(sig, np.maximum(lo, hi).max(axis=1, initial=0.0))
        return np.where(sig > _TINY, sig, 1.0)

    def scaled(self, sigma: np.ndarray) -> StackedQP:
        """The same QPs in y = x/σ (σ (k,) > 0): the minimizer is x*/σ."""
        sg = sigma[:, None]
        lo = None if self.lo is None else self.lo / sg
        hi = None if self.hi is None else self.hi / sg
        return StackedQP(self.weights, self.A, self.rhs / sg, lo, hi, self.n)


def stack(q: QPBatch, idx: np.ndarray, *, slack_weight: float | None = None) -> StackedQP:
    """The episodes ``idx`` of ``q`` as a :class:`StackedQP`: the hard problem, or with
    ``slack_weight = ρ`` the relaxed one (variables (v, s), a slack on each CBF row only;
    the box and the hard rows stay hard). The CBF rows come first in ``A``, then the hard
    rows."""
    rows, rhs = q.rows[idx], q.rhs[idx]
    k, m, n = rows.shape
    box = q.lb is not None and q.ub is not None
    lo = q.lb[idx] if box else None
    hi = q.ub[idx] if box else None
    hard = q.hard is not None and q.hard_rhs is not None
    if slack_weight is None:
        if hard:
            rows = np.concatenate([rows, q.hard[idx]], axis=1)
            rhs = np.concatenate([rhs, q.hard_rhs[idx]], axis=1)
        return StackedQP(np.ones(n), rows, rhs, lo, hi, n)
    eye = np.broadcast_to(np.eye(m), (k, m, m))
    weights = np.concatenate([np.ones(n), np.full(m, float(slack_weight))])
    A = np.concatenate([rows, eye], axis=2)
    if hard:
        Hr = q.hard[idx]
        A = np.concatenate([A, np.concatenate([Hr, np.zeros((k, Hr.shape[1], m))], 2)], axis=1)
        rhs = np.concatenate([rhs, q.hard_rhs[idx]], axis=1)
    return StackedQP(
        weights,
        A,
        rhs,
        np.concatenate([lo if box else np.full((k, n), -np.inf), np.zeros((k, m))], axis=1),
        np.concatenate([hi if box else np.full((k, n), np.inf), np.full((k, m), np.inf)], axis=1),
        n,
    )

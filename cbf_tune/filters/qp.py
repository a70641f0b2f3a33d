r"""The safety filter as an explicit CBF-QP, solved by any qpsolvers backend.

For each episode the QP is, in the correction v ∈ Rⁿ (Δθ̂ = κ(−G_J + v) with
the step gain κ = dt·k·ω_f):

.. math::

    \min_v\ \|v\|^2 \quad\text{s.t.}\quad
    \hat g_j^\top v \ \ge\ \hat r_j \quad (j = 1..m), \qquad
    \ell \le v \le u,

where, for each safety row j with estimates G_h,j, η_h,j,

* ``r_j = G_h,jᵀ G_J − c·η_h,j`` (the row is c·η_h,j + G_h,jᵀ(−G_J + v) ≥ 0 of
  the paper's QP1–QP2), normalized by ``‖G_h,j‖``: ĝ_j = G_h,j/‖G_h,j‖,
  r̂_j = r_j/‖G_h,j‖ (same solution, better conditioning);
* **M⁺ cap** (``m_plus_cap=True``, default): where ``‖G_h,j‖² < 1/M⁺`` and
  r_j > 0, r_j is replaced by ``r_j·M⁺‖G_h,j‖²``, and a row with G_h,j = 0 is
  dropped. For m = 1 this makes the QP's solution exactly the paper's closed
  form ``min{‖G_h‖⁻², M⁺}·max{r, 0}·G_h`` everywhere; where ‖G_h‖² ≥ 1/M⁺ the
  QP is QP1–QP2 verbatim. With ``m_plus_cap=False`` the QP is QP1–QP2 verbatim
  everywhere: where ‖G_h‖ is tiny its solution r/‖G_h‖ grows without bound
  (it stays finite: rows with ‖G_h‖² < 1e-300 count as zero rows), and
  G_h = 0 with r > 0 is infeasible (handled by the policy below).
* the box ℓ ≤ v ≤ u carries what has no closed form: bounds on θ̂ after the
  step, ``lower ≤ θ̂ + Δθ̂ ≤ upper`` ⇔ ``(lower − θ̂)/κ + G_J ≤ v ≤ (upper − θ̂)/κ + G_J``,
  and a rate limit ``|Δθ̂_i| ≤ max_step_i`` ⇔ ``G_J − max_step/κ ≤ v ≤ G_J + max_step/κ``.

If v = 0 satisfies every row it is the unique minimizer of ‖v‖² and is
returned without a solver call (this is exact, and spares the solver). Rows
with 0 < r̂_j ≤ 1e-10 (in units of G_J) count as satisfied by v = 0: the exact
solution there has ‖v‖ ≤ 1e-10, and interior-point backends lose accuracy on
such degenerate rows (strict complementarity fails as r̂ → 0).

Infeasibility and failures (conflicting rows, bounds; or a solver that does
not return a verified solution) are never replaced by the nominal step.
Every returned v is checked: finite, every row satisfied to
``feasibility_tol``. The policy ``on_infeasible``:

``"slack"`` (default)
    solve ``min ‖v‖² + ρ‖s‖²`` s.t. ``ĝ_jᵀv + s_j ≥ r̂_j``, ``s ≥ 0``, the box
    hard; status RELAXED, ``slack`` reports each row's violation. If that also
    fails (or the box is empty) → HELD.
``"hold"``
    v = G_J, so θ̂ stays where it is this step (status HELD).
``"raise"``
    raise :class:`~cbf_tune.errors.InfeasibleError`.

Backends. ``solver="osqp"`` uses a persistent OSQP problem per episode,
updated in place each step (warm-started); ``solver="daqp"`` calls DAQP's
dense active-set solver directly. Any other name (or ``fast=False``) goes
through :func:`qpsolvers.solve_problem` each step. Solver tolerances are set
tight (:data:`HIGH_ACCURACY`) so that the QP agrees with the closed form to
1e-8.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..errors import InfeasibleError, ParameterError, ShapeError, SolverNotFoundError
from ..validation import finite_array, positive
from .base import FilterResult, FilterStatus, SafetyFilter

__all__ = ["HIGH_ACCURACY", "QPBatch", "QPFilter", "available_solvers", "build_qp_batch"]

log = logging.getLogger(__name__)

_INF = 1e30  # OSQP_INFTY / DAQP_INF: "no bound"
_TINY = 1e-300
_ZERO_RHS = 1e-10  # r̂ at or below this: v = 0 (error at most this, see module docstring)

#: Settings passed to each backend (through qpsolvers) for high accuracy.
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

_INSTALL_HINT = {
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


def available_solvers() -> list[str]:
    """QP backends installed and usable through qpsolvers (sorted)."""
    import qpsolvers

    return sorted(qpsolvers.available_solvers)


@dataclass
class QPBatch:
    """The normalized QP data of a batch (see the module docstring).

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
    """

    rows: np.ndarray
    rhs: np.ndarray
    lb: np.ndarray | None
    ub: np.ndarray | None
    zero_ok: np.ndarray
    box_empty: np.ndarray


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
) -> QPBatch:
    """Pose the CBF-QP of every episode (``m_plus=None``: no M⁺ cap)."""
    gg = np.einsum("bmi,bmi->bm", G_h, G_h)
    r = np.einsum("bmi,bi->bm", G_h, G_J) - c * eta_h
    if m_plus is not None:
        scale = np.minimum(1.0, m_plus * gg)
        r = np.where(r > 0, r * scale, r)
    zero = gg < _TINY
    norm = np.sqrt(np.where(zero, 1.0, gg))
    rows = np.where(zero[..., None], 0.0, G_h / norm[..., None])
    rhs = r / norm
    if m_plus is not None:  # a zero row with the cap needs v·0 >= 0 (or less): always true
        rhs = np.where(zero, -np.inf, rhs)
    else:  # without the cap a zero row keeps its r: infeasible if r > 0
        rhs = np.where(zero & (r <= 0), -np.inf, rhs)
    lb = ub = None
    if lower is not None or upper is not None or max_step is not None:
        if theta_hat is None or gain is None or gain <= 0:
            raise ParameterError(
                "a QPFilter with bounds or a rate limit needs theta_hat and gain = dt·k·ω_f > 0"
            )
        B, n = G_J.shape
        lb = np.full((B, n), -np.inf)
        ub = np.full((B, n), np.inf)
        if lower is not None:
            lb = np.maximum(lb, (lower - theta_hat) / gain + G_J)
        if upper is not None:
            ub = np.minimum(ub, (upper - theta_hat) / gain + G_J)
        if max_step is not None:
            lb = np.maximum(lb, G_J - max_step / gain)
            ub = np.minimum(ub, G_J + max_step / gain)
    zero_ok = np.all(rhs <= _ZERO_RHS, axis=1)
    box_empty = np.zeros(G_J.shape[0], dtype=bool)
    if lb is not None:
        zero_ok &= np.all((lb <= 0) & (ub >= 0), axis=1)
        box_empty = np.any(lb > ub, axis=1)
    return QPBatch(rows=rows, rhs=rhs, lb=lb, ub=ub, zero_ok=zero_ok, box_empty=box_empty)


# --------------------------------------------------------------------- backends
class _Outcome:
    __slots__ = ("infeasible", "iterations", "x")

    def __init__(self, x: np.ndarray | None, iterations: int = 0, infeasible: bool = False):
        self.x = x
        self.iterations = iterations
        self.infeasible = infeasible


def _stacked(
    rows: np.ndarray,
    rhs: np.ndarray,
    lb: np.ndarray | None,
    ub: np.ndarray | None,
    slack: bool,
    rho: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dense data of one QP in the variables x = (v) or (v, s).

    Returns (P, A, l_A, var_lo, var_hi): min ½xᵀPx s.t. l_A ≤ A x, var_lo ≤ x ≤ var_hi.
    """
    m, n = rows.shape
    nv = n + (m if slack else 0)
    P = np.zeros((nv, nv))
    P[np.arange(n), np.arange(n)] = 2.0
    if slack:
        P[np.arange(n, nv), np.arange(n, nv)] = 2.0 * rho
        A = np.hstack([rows, np.eye(m)])
    else:
        A = rows
    var_lo = np.full(nv, -np.inf)
    var_hi = np.full(nv, np.inf)
    if lb is not None:
        var_lo[:n] = lb
        var_hi[:n] = ub
    if slack:
        var_lo[n:] = 0.0
    return P, A, rhs.copy(), var_lo, var_hi


class _QpsolversBackend:
    """Any qpsolvers backend, one ``solve_problem`` call per episode."""

    def __init__(self, solver: str, options: dict[str, Any]) -> None:
        import qpsolvers

        self.solver = solver
        self.options = {**HIGH_ACCURACY.get(solver, {}), **options}
        self.sparse = solver in qpsolvers.sparse_solvers and solver not in qpsolvers.dense_solvers
        self._qp = qpsolvers

    def solve(self, rows, rhs, lb, ub, *, slack: bool, rho: float, b: int) -> _Outcome:
        keep = np.isfinite(rhs)
        P, A, l_A, lo, hi = _stacked(rows[keep], rhs[keep], lb, ub, slack, rho)
        nv = P.shape[0]
        G = -A if A.shape[0] else None
        h = -l_A if A.shape[0] else None
        has_box = bool(np.isfinite(lo).any() or np.isfinite(hi).any())
        lo_ = np.where(np.isfinite(lo), lo, -_INF) if has_box else None
        hi_ = np.where(np.isfinite(hi), hi, _INF) if has_box else None
        if self.sparse:
            import scipy.sparse as sp

            P = sp.csc_matrix(P)
            G = sp.csc_matrix(G) if G is not None else None
        problem = self._qp.Problem(P, np.zeros(nv), G, h, lb=lo_, ub=hi_)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = self._qp.solve_problem(problem, solver=self.solver, **self.options)
        except Exception as exc:  # backend errors are reported, then the policy applies
            log.debug("qpsolvers/%s raised %s", self.solver, exc)
            return _Outcome(None)
        x = sol.x if sol.found else None
        iters = 0
        for key in ("iter", "iterations", "iter_count"):
            if isinstance(sol.extras, dict) and key in sol.extras:
                iters = int(np.asarray(sol.extras[key]).ravel()[0])
        return _Outcome(None if x is None else np.asarray(x, dtype=float), iters)


class _DaqpBackend:
    """DAQP's dense dual active-set solver called directly (no rebuild, ~10 µs)."""

    def __init__(self, options: dict[str, Any]) -> None:
        import daqp

        self._daqp = daqp
        self.options = {**HIGH_ACCURACY["daqp"], **options}
        self.solver = "daqp"
        self._one: dict[int, tuple[np.ndarray, ...]] = {}

    def solve_one(self, ghat: list[float], rhat: float, b: int) -> _Outcome:
        """One row ĝᵀv ≥ r̂, no box: the in-loop case, with preallocated arrays."""
        n = len(ghat)
        bufs = self._one.get(n)
        if bufs is None:
            bufs = self._one[n] = (
                2.0 * np.eye(n),
                np.zeros(n),
                np.zeros((1, n)),
                np.full(n + 1, _INF),
                np.full(n + 1, -_INF),
                np.zeros(n + 1, dtype=np.int32),
            )
        H, f, A, bu, bl, sense = bufs
        A[0] = ghat
        bl[n] = rhat
        sense[:] = 0
        x, _fval, exitflag, info = self._daqp.solve(H, f, A, bu, bl, sense, **self.options)
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        if exitflag == -1:
            return _Outcome(None, iters, infeasible=True)
        return _Outcome(np.asarray(x, dtype=float) if exitflag >= 1 else None, iters)

    def solve(self, rows, rhs, lb, ub, *, slack: bool, rho: float, b: int) -> _Outcome:
        keep = np.isfinite(rhs)
        P, A, l_A, lo, hi = _stacked(rows[keep], rhs[keep], lb, ub, slack, rho)
        nv = P.shape[0]
        # DAQP: the first nv entries of the bound vectors are simple bounds on x
        bupper = np.concatenate([np.where(np.isfinite(hi), hi, _INF), np.full(A.shape[0], _INF)])
        blower = np.concatenate([np.where(np.isfinite(lo), lo, -_INF), l_A])
        sense = np.zeros(bupper.shape[0], dtype=np.int32)
        A_ = np.ascontiguousarray(A) if A.shape[0] else np.zeros((0, nv))
        x, _fval, exitflag, info = self._daqp.solve(
            P, np.zeros(nv), A_, bupper, blower, sense, **self.options
        )
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        if exitflag == -1:  # DAQP_EXIT_INFEASIBLE
            return _Outcome(None, iters, infeasible=True)
        if exitflag < 1:
            return _Outcome(None, iters)
        return _Outcome(np.asarray(x, dtype=float), iters)


class _OsqpBackend:
    """A persistent OSQP problem per (episode, structure), updated in place every step."""

    def __init__(self, options: dict[str, Any]) -> None:
        import osqp

        self._osqp = osqp
        self.solver = "osqp"
        self.settings = {
            "eps_abs": 1e-9,
            "eps_rel": 1e-9,
            "polishing": True,
            "polish_refine_iter": 5,
            "max_iter": 20000,
            "verbose": False,
            "warm_starting": True,
            **options,
        }
        self._probs: dict[tuple[int, int, int, bool, bool], Any] = {}

    def _setup(self, m: int, n: int, has_box: bool, slack: bool, rho: float):
        import scipy.sparse as sp

        nv = n + (m if slack else 0)
        P = sp.diags([2.0] * n + [2.0 * rho] * (nv - n), format="csc")
        blocks = [np.hstack([np.ones((m, n)), np.eye(m)]) if slack else np.ones((m, n))]
        if has_box:
            blocks.append(np.hstack([np.eye(n), np.zeros((n, nv - n))]))
        if slack:
            blocks.append(np.hstack([np.zeros((m, n)), np.eye(m)]))
        A = sp.csc_matrix(np.vstack(blocks))
        rows = A.shape[0]
        prob = self._osqp.OSQP()
        prob.setup(P, np.zeros(nv), A, np.full(rows, -_INF), np.full(rows, _INF), **self.settings)
        return prob, A

    def solve_one(self, ghat: list[float], rhat: float, b: int) -> _Outcome:
        """One row ĝᵀv ≥ r̂, no box: update the persistent problem in place."""
        return self.solve(np.array([ghat]), np.array([rhat]), None, None, slack=False, rho=1.0, b=b)

    def solve(self, rows, rhs, lb, ub, *, slack: bool, rho: float, b: int) -> _Outcome:
        m, n = rows.shape
        has_box = lb is not None
        key = (b, m, n, has_box, slack)
        entry = self._probs.get(key)
        if entry is None:
            entry = self._probs[key] = self._setup(m, n, has_box, slack, rho)
        prob, A = entry
        # CSC data, column by column: v-columns hold (ĝ_1j..ĝ_mj, [1 box]); s-columns are fixed
        vcols = [rows] + ([np.ones((1, n))] if has_box else [])
        Ax_v = np.vstack(vcols).T.ravel()
        Ax = np.concatenate([Ax_v, A.data[Ax_v.shape[0] :]]) if slack else Ax_v
        l_rows = np.where(np.isfinite(rhs), rhs, -_INF)
        lows = [l_rows]
        ups = [np.full(m, _INF)]
        if has_box:
            lows.append(np.where(np.isfinite(lb), lb, -_INF))
            ups.append(np.where(np.isfinite(ub), ub, _INF))
        if slack:
            lows.append(np.zeros(m))
            ups.append(np.full(m, _INF))
        lv, uv = np.concatenate(lows), np.concatenate(ups)
        s = getattr(prob, "_solver", None)
        if s is not None and hasattr(s, "update_data_vec"):  # osqp>=1.0 fast path
            s.update_data_vec(q=None, l=lv, u=uv)
            s.update_data_mat(P_x=None, P_i=None, A_x=Ax, A_i=None)
            s.solve()
            status, iters, x = s.info.status_val, int(s.info.iter), np.array(s.solution.x)
        else:  # public API
            prob.update(l=lv, u=uv, Ax=Ax)
            res = prob.solve(raise_error=False)
            status, iters, x = res.info.status_val, int(res.info.iter), np.asarray(res.x)
        St = self._osqp.SolverStatus
        if status in (St.OSQP_PRIMAL_INFEASIBLE, St.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            return _Outcome(None, iters, infeasible=True)
        if status != St.OSQP_SOLVED:
            return _Outcome(None, iters)
        return _Outcome(x, iters)

    def reset(self) -> None:
        self._probs.clear()


# ----------------------------------------------------------------------- filter
class _QPOptions:
    """Validation of the options QPFilter and CvxpyFilter share (bounds, rate limit, policy)."""

    lower: np.ndarray | None
    upper: np.ndarray | None
    max_step: np.ndarray | None

    def _set_qp_options(
        self, m_plus_cap, lower, upper, max_step, on_infeasible, slack_weight, feasibility_tol
    ) -> None:
        if on_infeasible not in ("slack", "hold", "raise"):
            raise ParameterError(
                f"on_infeasible must be 'slack', 'hold' or 'raise', got {on_infeasible!r}"
            )
        self.m_plus_cap = bool(m_plus_cap)
        self.lower = None if lower is None else np.asarray(lower, dtype=float)
        self.upper = None if upper is None else np.asarray(upper, dtype=float)
        for nm, arr in (("lower", self.lower), ("upper", self.upper)):
            if arr is not None and (arr.ndim != 1 or np.isnan(arr).any()):
                raise ParameterError(
                    f"{nm} must be a 1-D array of bounds (±inf allowed), got {arr}"
                )
        if self.lower is not None and self.upper is not None:
            if self.lower.shape != self.upper.shape:
                raise ShapeError(f"lower {self.lower.shape} and upper {self.upper.shape} differ")
            if np.any(self.lower > self.upper):
                raise ParameterError(f"lower {self.lower} exceeds upper {self.upper} somewhere")
        self.max_step = None
        if max_step is not None:
            ms = finite_array("max_step", max_step)
            if np.any(ms <= 0):
                raise ParameterError(f"max_step must be > 0, got {max_step!r}")
            self.max_step = ms
        self.on_infeasible = on_infeasible
        self.slack_weight = positive("slack_weight", slack_weight)
        self.feasibility_tol = positive("feasibility_tol", feasibility_tol)

    @property
    def uses_theta(self) -> bool:
        """Bounds or a rate limit: the filter needs θ̂ and the step gain."""
        return self.lower is not None or self.upper is not None or self.max_step is not None


class QPFilter(_QPOptions, SafetyFilter):
    """The CBF safety filter as an explicit QP (several constraints, bounds, rate limits).

    Parameters
    ----------
    solver : str
        A qpsolvers backend name (``"osqp"`` default; ``"daqp"``, ``"quadprog"``,
        ``"clarabel"``, ``"proxqp"``, ``"scs"``, ``"highs"``, ... whatever is
        installed: :func:`available_solvers`).
    m_plus : float, optional
        M⁺ (default: the controller's ``ESParams.m_plus``; 1e4 standalone).
    m_plus_cap : bool
        Apply the M⁺ cap to rows with ‖G_h,j‖² < 1/M⁺ (module docstring).
    lower, upper : array_like (n,), optional
        Bounds on θ̂ after each step [knob units]; ±inf for none. To keep the
        dithered θ = θ̂ + S inside machine limits, pass the limits shrunk by a.
    max_step : float or array_like (n,), optional
        Largest |Δθ̂ᵢ| per step [knob units].
    on_infeasible : {"slack", "hold", "raise"}
        Policy when the QP is infeasible or its solver fails (module docstring).
    slack_weight : float
        ρ, the penalty on the slack (in units of ‖v‖²).
    fast : bool
        Use the in-loop fast path for osqp/daqp (persistent OSQP problem;
        direct DAQP call). ``False`` goes through qpsolvers every step.
    feasibility_tol : float
        A solver's x is accepted only if x is finite and every row holds to
        ``feasibility_tol·(1 + |r̂|)`` (normalized rows, units of G_J).
    solver_options : dict, optional
        Extra backend settings (override :data:`HIGH_ACCURACY`).
    """

    supports_multiple_constraints = True

    def __init__(
        self,
        solver: str = "osqp",
        *,
        m_plus: float | None = None,
        m_plus_cap: bool = True,
        lower: Any = None,
        upper: Any = None,
        max_step: Any = None,
        on_infeasible: Literal["slack", "hold", "raise"] = "slack",
        slack_weight: float = 1e6,
        fast: bool = True,
        feasibility_tol: float = 1e-9,
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(m_plus=m_plus)
        installed = available_solvers()
        if solver not in installed:
            hint = _INSTALL_HINT.get(solver)
            fix = (
                f"install it with `pip install {hint}`"
                if hint
                else f"check the name (qpsolvers knows: {', '.join(sorted(_INSTALL_HINT))})"
            )
            raise SolverNotFoundError(
                f"QP solver {solver!r} is not available; installed backends: "
                f"{', '.join(installed)}; {fix}"
            )
        self.solver = solver
        self.name = f"qp:{solver}"
        self._set_qp_options(
            m_plus_cap, lower, upper, max_step, on_infeasible, slack_weight, feasibility_tol
        )
        opts = dict(solver_options or {})
        self.fast = bool(fast) and solver in ("osqp", "daqp")
        if self.fast and solver == "osqp":
            self._backend: Any = _OsqpBackend(opts)
        elif self.fast and solver == "daqp":
            self._backend = _DaqpBackend(opts)
        else:
            self._backend = _QpsolversBackend(solver, opts)

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d.update(
            solver=self.solver,
            fast=self.fast,
            m_plus_cap=self.m_plus_cap,
            lower=None if self.lower is None else self.lower.tolist(),
            upper=None if self.upper is None else self.upper.tolist(),
            max_step=None if self.max_step is None else np.atleast_1d(self.max_step).tolist(),
            on_infeasible=self.on_infeasible,
            slack_weight=self.slack_weight,
            feasibility_tol=self.feasibility_tol,
        )
        return d

    def reset(self) -> None:
        if hasattr(self._backend, "reset"):
            self._backend.reset()

    def _verify(self, x: np.ndarray | None, rows, rhs, lb, ub) -> bool:
        if x is None or not np.all(np.isfinite(x)):
            return False
        tol = self.feasibility_tol
        keep = np.isfinite(rhs)
        if keep.any() and np.any(rows[keep] @ x < rhs[keep] - tol * (1 + np.abs(rhs[keep]))):
            return False
        if lb is not None and (
            np.any(x < lb - tol * (1 + np.abs(lb))) or np.any(x > ub + tol * (1 + np.abs(ub)))
        ):
            return False
        return True

    def solve(
        self,
        G_J: np.ndarray,
        G_h: np.ndarray,
        eta_h: np.ndarray,
        c: float,
        *,
        m_plus: float,
        theta_hat: np.ndarray | None = None,
        gain: float | None = None,
    ) -> FilterResult:
        B, m, n = G_h.shape
        lean = self.fast and m == 1 and not self.uses_theta
        if not lean:
            for nm, arr in (("lower", self.lower), ("upper", self.upper)):
                if arr is not None and arr.shape != (n,):
                    raise ShapeError(
                        f"QPFilter {nm} has shape {arr.shape}, the parameters are ({n},)"
                    )
        v = np.zeros((B, n))
        iters = np.zeros(B, dtype=np.int64)
        status = slack = None
        rest: list[int] | range = (
            self._solve_lean(G_J, G_h, eta_h, c, m_plus, v, iters) if lean else range(B)
        )
        if rest:
            status = np.zeros(B, dtype=np.int8)
            slack = np.zeros((B, m))
            self._solve_general(
                G_J, G_h, eta_h, c, m_plus, theta_hat, gain, list(rest), v, status, slack, iters
            )
        else:  # every episode solved in the lean path: all OK, no slack
            status = self._zeros_status(B)
        active = np.any(v != 0.0, axis=1) if B > 1 else np.array([bool(v.any())])
        return FilterResult(
            v=v, active=active, status=status, slack=slack, iterations=iters, solver=self.name
        )

    def _zeros_status(self, B: int) -> np.ndarray:
        """A read-only all-OK status array per batch size (shared: never written)."""
        cache = self.__dict__.setdefault("_ok_status", {})
        arr = cache.get(B)
        if arr is None:
            arr = cache[B] = np.zeros(B, dtype=np.int8)
            arr.flags.writeable = False
        return arr

    def _solve_lean(self, G_J, G_h, eta_h, c, m_plus, v, iters) -> list[int]:
        """One safety row and no box (the in-loop case): the same normalized QP as
        :func:`build_qp_batch`, posed with Python floats to spare numpy's per-call
        overhead. Returns the episodes left for the general path (a failed or
        infeasible solve, handled there by the policy)."""
        cap = m_plus if self.m_plus_cap else None
        tol = self.feasibility_tol
        rest = []
        for b in range(G_J.shape[0]):
            g = G_h[b, 0].tolist()
            gg = sum(x * x for x in g)
            r = sum(a * x for a, x in zip(G_J[b].tolist(), g)) - c * float(eta_h[b, 0])
            if cap is not None and r > 0 and cap * gg < 1.0:
                r *= cap * gg
            if gg < _TINY:
                if cap is None and r > 0:
                    rest.append(b)  # 0ᵀv ≥ r > 0: infeasible, the policy decides
                continue
            nrm = math.sqrt(gg)
            rhat = r / nrm
            if rhat <= _ZERO_RHS:
                continue  # v = 0 is optimal
            ghat = [x / nrm for x in g]
            out = self._backend.solve_one(ghat, rhat, b)
            iters[b] = out.iterations
            x = None if out.x is None else out.x.tolist()
            # accept only a finite x satisfying the row (NaN fails the comparison too)
            if (
                x is not None
                and sum(a * y for a, y in zip(ghat, x)) >= rhat - tol * (1.0 + abs(rhat))
                and all(math.isfinite(y) for y in x)
            ):
                v[b] = x
            else:
                rest.append(b)
        return rest

    def _solve_general(
        self, G_J, G_h, eta_h, c, m_plus, theta_hat, gain, idx, v, status, slack, iters
    ) -> None:
        _, m, n = G_h.shape
        q = build_qp_batch(
            G_J, G_h, eta_h, c,
            m_plus=m_plus if self.m_plus_cap else None,
            theta_hat=theta_hat, gain=gain,
            lower=self.lower, upper=self.upper, max_step=self.max_step,
        )  # fmt: skip
        for b in idx:
            if q.zero_ok[b]:
                continue
            lb = None if q.lb is None else q.lb[b]
            ub = None if q.ub is None else q.ub[b]
            if q.box_empty[b]:
                self._give_up(b, "the bounds/rate limit leave no admissible step", G_J, v, status)
                continue
            out = self._backend.solve(
                q.rows[b], q.rhs[b], lb, ub, slack=False, rho=self.slack_weight, b=b
            )
            iters[b] = out.iterations
            if self._verify(out.x, q.rows[b], q.rhs[b], lb, ub):
                v[b] = out.x[:n]
                continue
            why = "infeasible" if out.infeasible else "no verified solution from the solver"
            if self.on_infeasible == "raise":
                raise InfeasibleError(
                    f"safety QP of episode {b} at this step: {why} ({self.solver}); "
                    f"rows ĝ={q.rows[b].tolist()}, r̂={q.rhs[b].tolist()}, "
                    f"box lb={None if lb is None else lb.tolist()}, "
                    f"ub={None if ub is None else ub.tolist()}. "
                    f"Use on_infeasible='slack' or 'hold' to continue instead"
                )
            if self.on_infeasible == "slack":
                out2 = self._backend.solve(
                    q.rows[b], q.rhs[b], lb, ub, slack=True, rho=self.slack_weight, b=b
                )
                iters[b] += out2.iterations
                x2 = None if out2.x is None else out2.x[:n]
                inf_rows = np.full_like(q.rhs[b], -np.inf)  # check only the hard rows
                if self._verify(x2, q.rows[b], inf_rows, lb, ub):
                    v[b] = x2
                    keep = np.isfinite(q.rhs[b])
                    viol = np.zeros(m)
                    viol[keep] = np.maximum(q.rhs[b][keep] - q.rows[b][keep] @ x2, 0.0)
                    slack[b] = viol
                    status[b] = FilterStatus.RELAXED
                    log.info("QP episode %d %s: relaxed, max slack %.3g", b, why, viol.max())
                    continue
                why += "; the slack problem failed too"
            self._give_up(b, why, G_J, v, status)

    def _give_up(
        self, b: int, why: str, G_J: np.ndarray, v: np.ndarray, status: np.ndarray
    ) -> None:
        if self.on_infeasible == "raise":
            raise InfeasibleError(f"safety QP of episode {b}: {why} ({self.solver})")
        v[b] = G_J[b]  # Δθ̂ = κ(−G_J + v) = 0: hold θ̂
        status[b] = FilterStatus.HELD
        log.warning("QP episode %d: %s; holding θ̂ this step", b, why)

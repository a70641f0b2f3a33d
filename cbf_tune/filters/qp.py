r"""The safety filter as an explicit CBF-QP: posing, verification, infeasibility policy.

The QP of each episode (normalized rows ĝ_j, r̂_j with the M⁺ cap of the paper's law, the
box of bounds and rate limits) is defined in :mod:`cbf_tune.filters.problem`; the
backends that solve it in :mod:`cbf_tune.filters.backends`. This module holds what the
QP filters share, once:

**Verification.** Every x a backend returns is checked for feasibility *and* optimality
(KKT: v is a nonnegative combination of the active rows plus box multipliers, with
complementarity; :mod:`cbf_tune.filters.verify`), to ``feasibility_tol`` and to the
backend's ``optimality_tol`` (defaults: :data:`cbf_tune.filters.backends.base` and the
backend modules, measured). An x that fails is never used.

**Infeasibility policy** ``on_infeasible``, applied where the QP is infeasible, the
solver fails, or its x fails verification (never replaced by the nominal step):

``"slack"`` (default)
    solve the relaxed problem ``min ‖v‖² + ρ‖s‖²`` s.t. ``ĝ_jᵀv + s_j ≥ r̂_j``,
    ``s ≥ 0``, the box hard (ρ = ``slack_weight``; posed well scaled, see
    :mod:`cbf_tune.filters.problem`), verified the same way: status RELAXED, ``slack``
    reports each row's violation. If that fails too (or the box is empty) → HELD.
``"hold"``
    v = G_J, so θ̂ stays where it is this step (status HELD).
``"raise"``
    raise :class:`~cbf_tune.errors.InfeasibleError`.

If v = 0 satisfies every row it is returned without a solver call (it is the unique
minimizer). **In a metric** (``solve(..., metric=P)``: min vᵀP⁻¹v) the QP is solved in
z = L⁻¹v, the bounds and rate limits as hard rows ±L·z (:mod:`cbf_tune.filters.problem`),
with the same verification and policies (the "slack" policy relaxes the CBF rows only;
HELD is v = G_J exactly).

Backends: ``QPFilter()`` = ``QPFilter("batched")`` (the exact batched solver, every episode
in one vectorized call; the default), ``QPFilter("osqp-block")`` (one block-diagonal OSQP
problem for all episodes), ``QPFilter("osqp")`` (persistent OSQP
problems per episode, warm-started), ``QPFilter("daqp")`` (DAQP called directly), any other
qpsolvers name (or ``fast=False``) through ``qpsolvers.solve_problem``;
:class:`~cbf_tune.filters.CvxpyFilter` through cvxpy.
"""

from __future__ import annotations

import inspect
import logging
import math
import operator
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import numpy as np

from ..errors import InfeasibleError, ParameterError, ShapeError
from ..validation import finite_array, positive
from . import compiled, law
from .backends import make_backend
from .backends.base import Backend, QPSolution, SolveStatus
from .base import FilterResult, FilterStatus, SafetyFilter
from .problem import _TINY as TINY
from .problem import (
    ZERO_RHS,
    QPBatch,
    StackedQP,
    build_qp_batch,
    pose_rows,
    pose_rows_batch,
    row_rhs,
    stack,
)
from .verify import FLOAT_EPISODES as _FLOAT_EPISODES
from .verify import Verdict, verify

_PY = law.PYTHON
_dot = law.PYTHON.dot

__all__ = ["QPBatch", "QPFilter", "available_solvers", "build_qp_batch"]  # and HIGH_ACCURACY

log = logging.getLogger(__name__)

_POLICIES = ("slack", "hold", "raise")
#: Solver names with a backend of their own only (no qpsolvers route).
_OWN_BACKENDS = ("batched", "osqp-block")
#: Solver names with an in-loop backend (``fast=True``).
_IN_LOOP = ("batched", "osqp-block", "osqp", "daqp")


def available_solvers() -> list[str]:
    """QP solvers installed and usable through qpsolvers (sorted)."""
    from .backends.qpsolvers import available_solvers as solvers

    return solvers()


def __getattr__(name: str) -> Any:
    # HIGH_ACCURACY lives with the qpsolvers backend; importing it imports qpsolvers (and
    # every solver it finds: about a second), so only when asked for
    if name == "HIGH_ACCURACY":
        from .backends.qpsolvers import HIGH_ACCURACY

        return HIGH_ACCURACY
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _solver_options(options: Any) -> dict[str, Any]:
    if options is None:
        return {}
    if not isinstance(options, Mapping) or not all(isinstance(k, str) for k in options):
        raise ParameterError(
            f"solver_options must be a dict of setting names to values, e.g. "
            f"{{'max_iter': 1000}}, got {options!r}"
        )
    return dict(options)


def solver_default(default: str) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Give a QP filter's ``__init__(self, solver=default, **options)`` the signature of
    :meth:`_CBFQPFilter.__init__` with that default: the keyword options are written once
    (there) and still show in ``help()``, the API reference and ``inspect.signature``
    (which the run config and the Xopt generator read to know a filter's options)."""

    def mark(init: Callable[..., None]) -> Callable[..., None]:
        sig = inspect.signature(_CBFQPFilter.__init__)
        pars = [
            p.replace(default=default) if p.name == "solver" else p for p in sig.parameters.values()
        ]
        init.__signature__ = sig.replace(parameters=pars)  # type: ignore[attr-defined]
        return init

    return mark


class _CBFQPFilter(SafetyFilter):
    """What :class:`QPFilter` and :class:`~cbf_tune.filters.CvxpyFilter` share: options,
    posing, verification and the infeasibility policy (module docstring)."""

    supports_multiple_constraints = True

    def __init__(
        self,
        solver: Any,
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
        optimality_tol: float | None = None,
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(m_plus=m_plus)
        opts = _solver_options(solver_options)
        backend = self._make_backend(solver, fast, opts)
        if on_infeasible not in _POLICIES:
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
        self.optimality_tol = positive(
            "optimality_tol", backend.accuracy if optimality_tol is None else optimality_tol
        )
        self._backend = backend
        if opts:
            backend.check_options()

    def _make_backend(self, solver: Any, fast: bool, opts: dict[str, Any]) -> Backend:
        """The backend for ``solver`` (sets ``solver`` and ``name``)."""
        raise NotImplementedError

    @property
    def uses_theta(self) -> bool:
        """Bounds or a rate limit: the filter needs θ̂ and the step gain."""
        return self.lower is not None or self.upper is not None or self.max_step is not None

    @property
    def backend(self) -> Backend:
        """The backend that solves the QPs."""
        return self._backend

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d.update(
            solver=self.solver,
            backend=self._backend.name,
            m_plus_cap=self.m_plus_cap,
            lower=None if self.lower is None else self.lower.tolist(),
            upper=None if self.upper is None else self.upper.tolist(),
            max_step=None if self.max_step is None else np.atleast_1d(self.max_step).tolist(),
            on_infeasible=self.on_infeasible,
            slack_weight=self.slack_weight,
            feasibility_tol=self.feasibility_tol,
            optimality_tol=self.optimality_tol,
        )
        return d

    def reset(self) -> None:
        self._backend.reset()

    def _ok_status(self, B: int) -> np.ndarray:
        """A read-only all-OK status array per batch size (shared: never written)."""
        cache = self.__dict__.setdefault("_ok_cache", {})
        arr = cache.get(B)
        if arr is None:
            arr = cache[B] = np.zeros(B, dtype=np.int8)
            arr.flags.writeable = False
        return arr

    def _verified(self, qp: StackedQP, idx: Sequence[int]) -> tuple[QPSolution, Verdict]:
        sol = self._backend.solve(qp, idx)
        ver = verify(
            qp, sol.x, feasibility_tol=self.feasibility_tol, optimality_tol=self.optimality_tol
        )
        return sol, ver

    def _pose(self, G_J, G_h, eta_h, c, m_plus, theta_hat, gain, L=None, d=None) -> QPBatch:
        return build_qp_batch(
            G_J, G_h, eta_h, c,
            m_plus=m_plus if self.m_plus_cap else None,
            theta_hat=theta_hat, gain=gain,
            lower=self.lower, upper=self.upper, max_step=self.max_step,
            metric_factor=L, nominal=d,
        )  # fmt: skip

    def _solve(self, G_J, G_h, eta_h, c, m_plus, theta_hat, gain) -> FilterResult:
        B, m, _ = G_h.shape
        backend = self._backend
        if m == 1 and not self.uses_theta and backend.batched:
            res = self._one_row(backend, G_J, G_h, eta_h, c, m_plus)
            if res is not None:
                return res
        if m == 1 and not self.uses_theta and B <= _FLOAT_EPISODES:
            one_row = getattr(backend, "one_row", None)
            if one_row is not None:
                res = self._lean(one_row, G_J, G_h, eta_h, c, m_plus)
                if res is not None:
                    return res
        if m == 1 and not self.uses_theta:  # the in-loop case: one row, no box
            why: dict[int, str] = {}
            cap = m_plus if self.m_plus_cap else None
            # Python floats for a few episodes, numpy otherwise (the same rows bit for bit)
            pose = pose_rows_batch if B > _FLOAT_EPISODES else pose_rows
            need, qp, infeasible = pose(G_J, G_h, eta_h, c, m_plus=cap)
            for b in np.asarray(infeasible).tolist():
                why[b] = "infeasible: G_h = 0 and r > 0 without the M⁺ cap"
            return self._finish(None, qp, need, why, (G_J, G_h, eta_h, c, m_plus, theta_hat, gain))
        return self._general((G_J, G_h, eta_h, c, m_plus, theta_hat, gain))

    def _solve_metric(self, G_J, G_h, eta_h, c, m_plus, theta_hat, gain, L) -> FilterResult:
        """The QP in z = L⁻¹v (:meth:`SafetyFilter.solve`): CBF rows G_h·L for L⁻¹G_J, and
        the box on v as the hard rows ±L·z (:func:`~cbf_tune.filters.problem.build_qp_batch`).
        """
        dz = np.linalg.solve(L, G_J[:, :, None])[:, :, 0]
        return self._general((dz, G_h @ L, eta_h, c, m_plus, theta_hat, gain), L=L, d=G_J)

    def _lean(self, one_row, G_J, G_h, eta_h, c, m_plus) -> FilterResult | None:
        """A few episodes of the in-loop case (one row, no box) on a backend with a
        one-row solve (DAQP, OSQP): posed as :func:`~.problem.pose_rows` poses them, solved,
        and every solution verified as :func:`~.verify.verify` does (:func:`_verified_row`),
        all in Python floats. None where an episode is infeasible, unsolved or not
        verified: :meth:`_solve` then takes the general path, which solves it again,
        reports it and applies the policy."""
        B, _, n = G_h.shape
        cap = m_plus if self.m_plus_cap else None
        ftol, otol = self.feasibility_tol, self.optimality_tol
        v = np.zeros((B, n))
        iters = np.zeros(B, dtype=np.int64)
        active = np.zeros(B, dtype=bool)
        for b in range(B):
            g = G_h[b, 0].tolist()
            gg = _dot(g, g)
            norm, rh = row_rhs(gg, _dot(G_J[b].tolist(), g) - c * float(eta_h[b, 0]), cap, _PY)
            if rh <= ZERO_RHS:
                continue
            if gg < TINY:
                return None  # 0ᵀv ≥ r̂ > 0: infeasible
            a = [x / norm for x in g]
            x, it = one_row(a, rh, b)
            if x is None or not _verified_row(x, a, rh, ftol, otol):
                return None
            v[b] = x
            iters[b] = it
            active[b] = any(x)
        return FilterResult(
            v=v, active=active, status=self._ok_status(B), iterations=iters, solver=self.name
        )

    def _general(self, args, L=None, d=None) -> FilterResult:
        """Every episode posed with numpy (:func:`build_qp_batch`): several rows, a box, or
        the hard rows of a metric."""
        n = args[1].shape[2]
        for nm, arr in (("lower", self.lower), ("upper", self.upper)):
            if arr is not None and arr.shape != (n,):
                raise ShapeError(
                    f"{self.name} {nm} has shape {arr.shape}, the parameters are ({n},)"
                )
        q = self._pose(*args, L=L, d=d)
        why: dict[int, str] = {}
        for b in np.flatnonzero(q.box_empty & ~q.zero_ok).tolist():
            why[b] = "the bounds/rate limit leave no admissible step"
        need = np.flatnonzero(~(q.zero_ok | q.box_empty))
        qp = stack(q, need) if need.size else None
        return self._finish(q, qp, need, why, args, L=L, d=d)

    def _finish(self, q, qp, need, why, args, L=None, d=None) -> FilterResult:
        """Solve and verify ``qp`` (episodes ``need``); the policy where ``why`` says."""
        G_J, G_h = args[0], args[1]
        B, m, n = G_h.shape
        v = np.zeros((B, n))
        iters = np.zeros(B, dtype=np.int64)
        if qp is not None:
            sol, ver = self._verified(qp, need)
            idx = np.asarray(need, dtype=np.intp)
            iters[idx] = sol.iterations
            if ver.ok.all():
                v[idx] = sol.x[:, :n]
            else:
                v[idx[ver.ok]] = sol.x[ver.ok, :n]
                for j in np.flatnonzero(~ver.ok).tolist():
                    why[int(idx[j])] = _failure(sol, ver, j)
        if not why:
            active = np.any(v != 0.0, axis=1) if B > 1 else np.array([bool(v.any())])
            return FilterResult(
                v=v, active=active, status=self._ok_status(B), iterations=iters, solver=self.name
            )
        if q is None:  # the policy needs the whole batch posed (rows, bounds)
            q = self._pose(*args, L=L, d=d)
        status = np.zeros(B, dtype=np.int8)
        slack = np.zeros((B, m))
        self._apply_policy(q, G_J, why, v, status, slack, iters)
        return FilterResult(
            v=v,
            active=np.any(v != 0.0, axis=1),
            status=status,
            slack=slack,
            iterations=iters,
            solver=self.name,
        )

    def _one_row(self, backend, G_J, G_h, eta_h, c, m_plus) -> FilterResult | None:
        """The compiled one-row path of a batched backend (:mod:`cbf_tune.filters.compiled`):
        pose, the backend's solve (fused into the same call for the batched solver), the
        verification. None where an episode is infeasible or not verified: :meth:`solve`
        then takes the general path, which reports it and applies the policy."""
        B, _, n = G_h.shape
        paths = self.__dict__.setdefault("_paths", {})
        path = paths.get((B, n))
        if path is None:
            path = paths[(B, n)] = compiled.OneRowPath(B, n, self.m_plus_cap)
        ftol, otol = self.feasibility_tol, self.optimality_tol
        if getattr(backend, "fuses_one_row", False):
            path.fused(G_J, G_h, eta_h, c, m_plus, ftol, otol)
            iters = (path.code == compiled.OK).astype(np.int64)
        else:
            path.pose(G_J, G_h, eta_h, c, m_plus)
            if path.pose_code.max() == compiled.INFEASIBLE:  # codes NONE < SOLVE < INFEASIBLE
                return None
            need = np.flatnonzero(path.pose_code == compiled.SOLVE)
            if need.size == B:  # the usual in-loop case: views, no copies
                qp = StackedQP(np.ones(n), path.ghat[:, None, :], path.rhat[:, None], None, None, n)
                sol = backend.solve(qp, need)
                x, iters = sol.x, sol.iterations
            else:
                x = np.zeros((B, n))
                iters = np.zeros(B, dtype=np.int64)
                if need.size:
                    A, rhs = path.ghat[need][:, None, :], path.rhat[need][:, None]
                    sol = backend.solve(StackedQP(np.ones(n), A, rhs, None, None, n), need)
                    x[need] = sol.x
                    iters[need] = sol.iterations
            path.check(x, ftol, otol)
        code = path.code
        if code.max(initial=0.0) > compiled.OK:
            return None
        return FilterResult(
            v=path.v.copy(),
            active=code == compiled.OK,
            status=self._ok_status(B),
            iterations=iters,
            solver=self.name,
        )

    def _apply_policy(self, q, G_J, why, v, status, slack, iters) -> None:
        """The infeasibility policy for the episodes in ``why`` (module docstring)."""
        if self.on_infeasible == "raise":
            b = min(why)
            lb = None if q.lb is None else q.lb[b].tolist()
            ub = None if q.ub is None else q.ub[b].tolist()
            hard = "" if q.hard_rhs is None else f", hard rows (metric) ≥ {q.hard_rhs[b].tolist()}"
            raise InfeasibleError(
                f"safety QP of episode {b} at this step: {why[b]} ({self.name}); "
                f"rows ĝ={q.rows[b].tolist()}, r̂={q.rhs[b].tolist()}, box lb={lb}, ub={ub}"
                f"{hard}. Use on_infeasible='slack' or 'hold' to continue instead"
            )
        held = sorted(why)
        if self.on_infeasible == "slack":
            idx = np.array([b for b in held if not q.box_empty[b]], dtype=np.intp)
            if idx.size:
                qp = stack(q, idx, slack_weight=self.slack_weight)
                sol, ver = self._verified(qp, idx.tolist())
                iters[idx] += sol.iterations
                n = v.shape[1]
                for j, b in enumerate(idx):
                    if not ver.ok[j]:
                        why[b] += f"; the relaxed problem failed too ({_failure(sol, ver, j)})"
                        continue
                    v[b] = sol.x[j, :n]
                    keep = np.isfinite(q.rhs[b])
                    slack[b, keep] = np.maximum(q.rhs[b, keep] - q.rows[b, keep] @ v[b], 0.0)
                    status[b] = FilterStatus.RELAXED
                    held.remove(b)
                    log.info("QP episode %d %s: relaxed, max slack %.3g", b, why[b], slack[b].max())
        for b in held:
            v[b] = G_J[b]  # Δθ̂ = κ(−G_J + v) = 0: hold θ̂
            status[b] = FilterStatus.HELD
            log.warning("QP episode %d: %s (%s); holding θ̂ this step", b, why[b], self.name)


def _verified_row(x: list[float], a: list[float], rhs: float, ftol: float, otol: float) -> bool:
    """:func:`~.verify.verify` of one one-row, box-free episode (unit weights) in Python
    floats: the same arithmetic as :func:`~.verify.one_row_check` with
    :data:`~.law.PYTHON`, inlined (about 1 µs for n = 4 instead of 8: no per-operation
    calls), so the same verdict bit for bit. Feasibility within ``ftol``·(1 + |r̂|),
    stationarity 2x = λa with λ ≥ 0 within ``otol``·(1 + scale)."""
    if not all(map(math.isfinite, x)):
        return False
    ax = _dot(a, x)
    s = (ax - rhs) / (1.0 + abs(rhs)) if rhs > -math.inf else math.inf
    if max(-s, 0.0) > ftol:
        return False
    aa = _dot(a, a)
    lam = max(2.0 * ax / (aa if aa > 0 else 1.0), 0.0) if s <= otol else 0.0
    g = [2.0 * y for y in x]
    fit = [lam * y for y in a]
    err = max(map(abs, map(operator.sub, g, fit)))
    scale = max(max(map(abs, g)), max(map(abs, fit)))
    return err / (1.0 + scale) <= otol


def _failure(sol: QPSolution, ver: Verdict, j: int) -> str:
    """Why episode j of a solve was not accepted, in words."""
    st = sol.status[j]
    if st == SolveStatus.INFEASIBLE:
        return "infeasible"
    if st != SolveStatus.SOLVED:
        return f"no solution from the solver ({sol.messages[j] or 'failed'})"
    return (
        f"solution not verified (violation {ver.primal[j]:.1e}, "
        f"stationarity residual {ver.dual[j]:.1e})"
    )


class QPFilter(_CBFQPFilter):
    """The CBF safety filter as an explicit QP (several constraints, bounds, rate limits).

    Parameters
    ----------
    solver : str
        ``"batched"`` (default): the exact batched solver, all episodes in one vectorized
        call (:mod:`cbf_tune.filters.backends.batched`); ``"osqp-block"``: one
        block-diagonal OSQP problem for all episodes, updated in place
        (:mod:`cbf_tune.filters.backends.osqp_block`); ``"osqp"``: a persistent OSQP
        problem per episode; ``"daqp"``: DAQP called per episode; any other qpsolvers
        name (``"quadprog"``, ``"clarabel"``, ``"proxqp"``, ``"scs"``, ``"highs"``, ...
        whatever is installed: :func:`available_solvers`) through
        ``qpsolvers.solve_problem`` per episode. Why ``"batched"`` is the default: it is
        exact (the KKT system of the final active set, solved directly; agrees with DAQP
        to rounding, ``comparisons/bench_qp.py``), needs no tolerances, iteration limits
        or compiled extension, and costs a few times the closed form where the per-episode
        solvers cost tens of times (same benchmark). OSQP, the QP solver the project
        started with, stays one word away and is cross-checked on every state of the
        filters study.
    m_plus : float, optional
        M⁺ (default: the controller's ``ESParams.m_plus``; 1e4 standalone).
    m_plus_cap : bool
        Apply the M⁺ cap to rows with ‖G_h,j‖² < 1/M⁺ (:mod:`cbf_tune.filters.problem`).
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
        For ``"osqp"`` and ``"daqp"``: use their in-loop backends (persistent OSQP
        problems; direct DAQP calls); ``False`` goes through qpsolvers every step.
        ``"batched"`` and ``"osqp-block"`` have no qpsolvers route (``fast=False`` is an
        error).
    feasibility_tol : float
        A solver's x is accepted only if every row and bound holds to
        ``feasibility_tol·(1 + |r̂|)`` (normalized rows, units of G_J).
    optimality_tol : float, optional
        ... and its KKT stationarity residual is at most this (relative,
        :mod:`cbf_tune.filters.verify`). Default: the backend's measured accuracy
        (``QPFilter(s).backend.accuracy``).
    solver_options : dict, optional
        Extra backend settings (override :data:`HIGH_ACCURACY`); checked once by a trial
        solve, a bad name or value raises :class:`~cbf_tune.errors.ParameterError`.
    """

    @solver_default("batched")
    def __init__(self, solver: str = "batched", **options: Any) -> None:
        super().__init__(solver, **options)

    def _make_backend(self, solver: Any, fast: bool, opts: dict[str, Any]) -> Backend:
        if not isinstance(solver, str):
            raise ParameterError(
                f"solver must be a qpsolvers name such as 'osqp' or 'daqp', got {solver!r}; "
                f"installed: {', '.join(available_solvers())}"
            )
        if solver in _OWN_BACKENDS and not fast:
            raise ParameterError(
                f"QPFilter({solver!r}) has no qpsolvers route (fast=False); use fast=True, "
                f"or a qpsolvers name with fast=False (installed: "
                f"{', '.join(available_solvers())})"
            )
        self.fast = bool(fast) and solver in _IN_LOOP
        if solver in _OWN_BACKENDS:
            backend = make_backend(solver, **opts)
        else:
            backend = make_backend(solver if self.fast else "qpsolvers", solver, **opts)
        self.solver = solver
        self.name = f"qp:{solver}"
        return backend

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["fast"] = self.fast
        return d

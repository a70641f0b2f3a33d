r"""The in-loop QP filter's one-row path as compiled CasADi functions over B episodes.

In Safe ES with one safety metric and no bounds, every step poses one normalized row per
episode, solves it and verifies the solution. In numpy that is some forty calls on small
arrays, each costing about a microsecond of interpreter overhead; here each stage is one
call of a compiled function mapped over the B episodes (as the controller's step,
:mod:`cbf_tune.core.kernel`): the formulas are the ones of the numpy and Python-float
paths, written once in :mod:`cbf_tune.filters.law`'s array namespaces and applied to
CasADi SX:

``pose``
    gg = ‖G_h‖², r = G_JᵀG_h − cη_h, (‖G_h‖, r̂) = :func:`~cbf_tune.filters.problem.row_rhs`,
    ĝ = G_h/‖G_h‖; code 0 where r̂ ≤ ``ZERO_RHS`` (v = 0 without a solver), 1 where the
    QP must be solved, 2 where it is infeasible (G_h = 0, r̂ > 0, no M⁺ cap).
``check``
    the verification :func:`~cbf_tune.filters.verify.one_row_check` of a given x (the
    backend's solution), with the filter's tolerances: code 1 (verified, v = x),
    3 (not verified: the policy applies), 0 and 2 as posed.
``fused``
    pose, the batched solver's one-row solution x = r̂·ĝ
    (:mod:`cbf_tune.filters.backends.batched`), and check, in one call.

Each is compiled to C once per (n, B, cap) and cached on disk (:mod:`cbf_tune.codegen`;
without a compiler it runs in CasADi's virtual machine, same formulas) and evaluated through
zero-copy buffers. The sums in the dot products run left to right, as in the Python-float
path; numpy's ``einsum`` may pair them, so the paths agree to a few units in the last place.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from . import law
from .problem import _TINY, ZERO_RHS, row_rhs
from .verify import one_row_check

__all__ = ["INFEASIBLE", "NONE", "OK", "SOLVE", "UNVERIFIED", "OneRowPath"]

#: Codes per episode (pose: NONE, SOLVE, INFEASIBLE; check and fused: NONE, OK,
#: INFEASIBLE, UNVERIFIED).
NONE, OK, SOLVE, INFEASIBLE, UNVERIFIED = 0, 1, 1, 2, 3


def _pose_expr(gj: Any, gh: Any, eta: Any, c: Any, m_plus: Any, capped: bool) -> tuple:
    import casadi as ca

    ops = law.casadi_ops()
    gg = ops.dot(gh, gh)
    norm, rh = row_rhs(gg, ops.dot(gj, gh) - c * eta, m_plus if capped else None, ops)
    zero = gg < _TINY
    need = rh > ZERO_RHS
    ghat = ops.where(zero, ca.SX.zeros(gh.shape[0]), gh / norm)
    code = ops.where(need, ops.where(zero, float(INFEASIBLE), float(SOLVE)), float(NONE))
    return ghat, rh, code


def _check_expr(x: Any, ghat: Any, rh: Any, code: Any, ftol: Any, otol: Any) -> tuple:
    import casadi as ca

    ops = law.casadi_ops()
    primal, dual, _ = one_row_check(x, ghat, rh, otol, ops)
    ok = ops.both(primal <= ftol, dual <= otol)
    out = ops.where(code == SOLVE, ops.where(ok, float(OK), float(UNVERIFIED)), code)
    v = ops.where(out == OK, x, ca.SX.zeros(x.shape[0]))
    return v, out, primal, dual


@functools.lru_cache(maxsize=64)
def _function(stage: str, n: int, capped: bool, B: int) -> tuple[Any, bool]:
    """The SX function of ``stage`` for one episode, mapped over B, compiled if possible:
    ``(function, compiled)``. Inputs: the per-episode arrays, then the shared scalars."""
    import casadi as ca

    from ..codegen import compile_function

    sym = ca.SX.sym
    if stage == "pose":
        per = [sym("G_J", n), sym("G_h", n), sym("eta_h")]
        shared = [sym("c"), sym("m_plus")]
        outs = list(_pose_expr(*per, *shared, capped))
    elif stage == "check":
        per = [sym("x", n), sym("ghat", n), sym("rhat"), sym("code")]
        shared = [sym("ftol"), sym("otol")]
        outs = list(_check_expr(*per, *shared))
    elif stage == "fused":
        per = [sym("G_J", n), sym("G_h", n), sym("eta_h")]
        shared = [sym("c"), sym("m_plus"), sym("ftol"), sym("otol")]
        ghat, rh, code = _pose_expr(*per, *shared[:2], capped)
        x = _one_row_solution(code, rh, ghat)
        outs = list(_check_expr(x, ghat, rh, code, *shared[2:]))
    else:
        raise ValueError(stage)
    name = f"qp_one_row_{stage}_{n}_{'cap' if capped else 'nocap'}"
    f = ca.Function(name, per + shared, outs)
    if B > 1:
        f = f.map(B, [False] * len(per) + [True] * len(shared), [False] * len(outs), {})
        ins = [ca.MX.sym(f"i{i}", f.size_in(i)) for i in range(f.n_in())]
        f = ca.Function(f"{name}_B{B}", ins, f(*ins))
    fc = compile_function(f)
    return (f, False) if fc is None else (fc, True)


def _one_row_solution(code: Any, rh: Any, ghat: Any) -> Any:
    """x = r̂·ĝ where the QP is solved (code SOLVE), else 0: the batched solver's one-row
    solution (:func:`cbf_tune.filters.backends.batched.solve_batch`)."""
    ops = law.casadi_ops()
    return ops.where(code == SOLVE, rh, 0.0) * ghat


class _Buffered:
    """A compiled function with numpy arrays bound to its inputs and outputs."""

    def __init__(self, f: Any, ins: list[np.ndarray], outs: list[np.ndarray]) -> None:
        buf, self._ev = f.buffer()
        for i, arr in enumerate(ins):
            buf.set_arg(i, memoryview(arr))
        for i, arr in enumerate(outs):
            buf.set_res(i, memoryview(arr))
        self._buf = buf  # keep alive with the arrays it points to
        self._arrays = (ins, outs)

    def __call__(self) -> None:
        self._ev()


class OneRowPath:
    """The compiled one-row stages for B episodes of n parameters (module docstring).

    Arrays (numpy views of the buffers, overwritten by each call): after :meth:`pose`,
    ``ghat (B, n)``, ``rhat (B,)``, ``pose_code (B,)``; after :meth:`check` or
    :meth:`fused`, ``v (B, n)``, ``code (B,)``, ``primal (B,)``, ``dual (B,)``.
    """

    def __init__(self, B: int, n: int, capped: bool) -> None:
        self.B, self.n, self.capped = B, n, capped
        z = np.zeros
        self.G_J, self.G_h, self.eta = z((B, n)), z((B, n)), z(B)
        self.ghat, self.rhat, self.pose_code = z((B, n)), z(B), z(B)
        self.x = z((B, n))
        self.v, self.code, self.primal, self.dual = z((B, n)), z(B), z(B), z(B)
        self.consts = z(4)  # c, M⁺, feasibility_tol, optimality_tol
        self._stages: dict[str, _Buffered] = {}
        self.compiled = True

    def _stage(self, stage: str) -> _Buffered:
        st = self._stages.get(stage)
        if st is None:
            f, compiled = _function(stage, self.n, self.capped, self.B)
            self.compiled &= compiled
            c = [self.consts[i : i + 1] for i in range(4)]
            outs = [self.v, self.code, self.primal, self.dual]
            if stage == "pose":
                ins = [self.G_J, self.G_h, self.eta, *c[:2]]
                outs = [self.ghat, self.rhat, self.pose_code]
            elif stage == "check":
                ins = [self.x, self.ghat, self.rhat, self.pose_code, *c[2:]]
            else:
                ins = [self.G_J, self.G_h, self.eta, *c]
            st = self._stages[stage] = _Buffered(f, ins, outs)
        return st

    def _inputs(self, G_J, G_h, eta_h, c, m_plus) -> None:
        self.G_J[:] = G_J
        self.G_h[:] = G_h[:, 0]
        self.eta[:] = eta_h[:, 0]
        self.consts[0] = c
        self.consts[1] = m_plus

    def pose(self, G_J, G_h, eta_h, c, m_plus) -> None:
        """Pose the rows of G_J (B, n), G_h (B, 1, n), η_h (B, 1): fills ghat, rhat,
        pose_code."""
        self._inputs(G_J, G_h, eta_h, c, m_plus)
        self._stage("pose")()

    def check(self, x, feasibility_tol, optimality_tol) -> None:
        """Verify x (B, n) against the last :meth:`pose`: fills v, code, primal, dual."""
        self.x[:] = x
        self.consts[2] = feasibility_tol
        self.consts[3] = optimality_tol
        self._stage("check")()

    def fused(self, G_J, G_h, eta_h, c, m_plus, feasibility_tol, optimality_tol) -> None:
        """Pose, the batched solver's x = r̂·ĝ and check in one call: fills v, code,
        primal, dual."""
        self._inputs(G_J, G_h, eta_h, c, m_plus)
        self.consts[2] = feasibility_tol
        self.consts[3] = optimality_tol
        self._stage("fused")()

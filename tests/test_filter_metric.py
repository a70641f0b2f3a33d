"""The safety filter in a metric (min vᵀP⁻¹v) with bounds and rate limits: every backend
against a dense reference in v (tests/metric_reference.py), each infeasibility policy, the
hard rows' place in the QP data, and Newton Safe ES with a box (issue 11)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from filter_cases import BACKEND_IDS, BACKENDS
from metric_reference import reference

from cbf_tune.core.fast_es import NewtonParams, NewtonSafeES
from cbf_tune.core.newton import metric_filter
from cbf_tune.errors import InfeasibleError, ParameterError, ShapeError
from cbf_tune.filters import ClosedFormFilter, FilterStatus, QPFilter
from cbf_tune.filters.base import FilterResult, SafetyFilter
from cbf_tune.filters.problem import build_qp_batch, stack

N = 3
M_PLUS = 1e4
GAIN = 0.1
BOX = {"lower": np.full(N, -1.2), "upper": np.full(N, 1.2), "max_step": np.full(N, 0.05)}
#: Backends exact to rounding (active-set methods, or OSQP's polished KKT solve): on these
#: cases at most 2.6e-14 from the reference (relative, the quantity asserted below; HiGHS
#: 6.6e-13). 1e-9 is the filters' default optimality_tol for them: the verification
#: rejects a v further off the optimum than about that.
EXACT = ("batched", "osqp-block", "osqp-fast", "daqp-fast", "daqp-qpsolvers", "osqp-qpsolvers",
         "quadprog-qpsolvers", "highs-qpsolvers")  # fmt: skip


def _batch(seed: int, B: int, m: int):
    """Random SPD metrics (condition up to ~1e2), rows over 1.5 decades, θ̂ near and beyond
    the bounds; episode 0 lies outside the upper bound by more than one step (empty box)."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((B, N, N))
    P = A @ np.swapaxes(A, 1, 2) + 0.3 * np.eye(N)
    d = rng.standard_normal((B, N))
    G_h = rng.standard_normal((B, m, N)) * 10 ** rng.uniform(-1, 0.5, (B, m, 1))
    eta = rng.uniform(-2.0, 0.5, (B, m))
    th = rng.uniform(-1.25, 1.25, (B, N))
    th[0] = [1.5, 0.0, 0.0]
    return P, d, G_h, eta, th


def _expected(P, d, G_h, eta, th, policy):
    """(v, status) per episode from the dense reference under ``policy``."""
    out = []
    for b in range(d.shape[0]):
        args = (P[b], d[b], G_h[b], eta[b], 1.0, M_PLUS, th[b], GAIN)
        v = reference(*args, **BOX)
        if v is not None:
            out.append((v, FilterStatus.OK))
            continue
        v = reference(*args, **BOX, rho=1e6) if policy == "slack" else None
        out.append((d[b], FilterStatus.HELD) if v is None else (v, FilterStatus.RELAXED))
    return out


CASES = [(1, 1), (2, 2), (3, 2)]  # (seed, m)

#: Backends whose accuracy floor on these relaxed (slack) problems lies above what the
#: verification accepts, so it rejects their relaxed solution and the policy holds θ̂
#: (status HELD where the reference says RELAXED): the only status they may differ in,
#: and only in the episodes listed (seed, episode), with the residual measured there
#: (``python tests/filter_floors.py --metric`` prints them for every backend).
#: Clarabel: stationarity residual 5.3e-6 and 1.3e-6 against optimality_tol 1e-6;
#: SCS: a hard-row violation 1.2e-9 against feasibility_tol 1e-9 (its stationarity,
#: 7e-11, is well inside). Every other backend must give the reference's status.
RELAXED_MAY_HOLD = {
    "clarabel-qpsolvers": {(2, 9), (2, 16)},
    "cvxpy-clarabel": {(2, 16)},
    "scs-qpsolvers": {(2, 17)},
}
_REF: dict = {}


def _reference(seed, m, policy):
    key = (seed, m, policy)
    if key not in _REF:
        _REF[key] = _expected(*_batch(seed, 30, m), policy)
    return _REF[key]


@pytest.mark.parametrize("policy", ["slack", "hold"])
@pytest.mark.parametrize("backend", BACKEND_IDS)
def test_every_backend_solves_the_metric_problem_with_a_box(backend, policy, caplog):
    """30 episodes per case with the CBF rows, the bounds and the rate limit active, some
    infeasible (the box forbids the row: RELAXED under "slack", HELD under "hold") and one
    with an empty box (HELD under both): status and v as the reference's.

    Tolerance: 1e-9 relative for the exact backends (above); for the interior-point and
    first-order solvers their accepted accuracy (``optimality_tol``, the relative KKT
    residual the verification allows: v is accurate to about that). Clarabel reaches a
    stationarity residual of only ~1e-5 on 1 or 2 relaxed episodes per case, which the
    verification rejects (its tolerance is 1e-6), SCS a hard-row violation just above
    feasibility_tol on one: those are HELD, the policy's fallback (RELAXED_MAY_HOLD)."""
    caplog.set_level(logging.ERROR)
    make = dict(BACKENDS)[backend]
    f = make(**BOX, on_infeasible=policy)
    tol = 1e-9 if backend in EXACT else f.optimality_tol
    seen = set()
    for seed, m in CASES:
        P, d, G_h, eta, th = _batch(seed, 30, m)
        res = f.solve(d, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=th, gain=GAIN, metric=P)
        for b, (v, st) in enumerate(_reference(seed, m, policy)):
            seen.add(int(st))
            got = int(res.status[b])
            may_hold = (seed, b) in RELAXED_MAY_HOLD.get(backend, set())
            if got == FilterStatus.HELD and st == FilterStatus.RELAXED and may_hold:
                v = d[b]  # rejected by the verification: held
            else:
                assert got == st, (seed, b)
            if got == FilterStatus.HELD:
                np.testing.assert_array_equal(res.v[b], d[b])  # exactly: θ̂ stays
            assert np.abs(res.v[b] - v).max() <= tol * (1.0 + np.abs(v).max()), (seed, b)
    assert seen >= {FilterStatus.OK, FilterStatus.HELD} | (
        {FilterStatus.RELAXED} if policy == "slack" else set()
    )


def test_raise_policy_names_the_first_infeasible_episode():
    P, d, G_h, eta, th = _batch(1, 30, 1)
    first = next(b for b, (_, st) in enumerate(_reference(1, 1, "hold")) if st != FilterStatus.OK)
    f = QPFilter(**BOX, on_infeasible="raise")
    with pytest.raises(InfeasibleError, match=f"episode {first} .*hard rows"):
        f.solve(d, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=th, gain=GAIN, metric=P)


def test_the_box_holds_after_the_step():
    """Δθ̂ = κ(−d + v) keeps θ̂ inside the bounds and each |Δθ̂_i| ≤ max_step, to rounding
    (1e-12 of the bound: the hard rows hold to the verification's 1e-9·(1 + |ℓ|) in v, and
    the exact backend's rows to rounding; κ = 0.1 maps v's units to θ's)."""
    P, d, G_h, eta, th = _batch(2, 30, 2)
    th[0] = 0.0  # no empty box here
    res = QPFilter(**BOX).solve(d, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=th, gain=GAIN, metric=P)
    step = GAIN * (res.v - d)
    ok = res.status == FilterStatus.OK
    assert ok.sum() >= 5 and (~ok).sum() >= 5  # both kinds occur
    assert np.all(np.abs(step) <= BOX["max_step"] + 1e-12)
    inside = np.all(np.abs(th) <= 1.2 - 0.05, axis=1)  # started inside: stays inside
    assert np.all(np.abs((th + step)[inside]) <= 1.2 + 1e-12)


def test_hard_rows_are_stacked_after_the_cbf_rows_and_never_slackened():
    P, d, G_h, eta, th = _batch(3, 4, 2)
    L = np.linalg.cholesky(P)
    dz = np.linalg.solve(L, d[:, :, None])[:, :, 0]
    q = build_qp_batch(dz, G_h @ L, eta, 1.0, m_plus=M_PLUS, theta_hat=th, gain=GAIN,
                       **BOX, metric_factor=L, nominal=d)  # fmt: skip
    assert q.lb is None and q.hard.shape == (4, 2 * N, N)
    np.testing.assert_array_equal(q.hard[:, :N], L)
    idx = np.arange(4)
    hard, relaxed = stack(q, idx), stack(q, idx, slack_weight=1e6)
    assert hard.m == relaxed.m == 2 + 2 * N and hard.nv == N
    assert relaxed.nv == N + 2  # one slack per CBF row only
    np.testing.assert_array_equal(relaxed.A[:, 2:, N:], 0.0)  # hard rows: no slack column
    np.testing.assert_array_equal(relaxed.A[:, :2, N:], np.broadcast_to(np.eye(2), (4, 2, 2)))


def test_zero_correction_needs_no_solver_call_with_hard_rows():
    """v = 0 satisfies the rows and the box (ℓ ≤ 0 ≤ u): no backend call, v = 0."""

    class Refuses(QPFilter):
        def _finish(self, q, qp, need, why, args, L=None, d=None):
            assert qp is None and not why
            return super()._finish(q, qp, need, why, args, L=L, d=d)

    d = np.zeros((2, N))
    G_h = np.ones((2, 1, N))
    eta = np.ones((2, 1))  # c·η + G_hᵀ(−d) = 1 > 0
    P = np.broadcast_to(np.eye(N) * 2.0, (2, N, N))
    res = Refuses(**BOX).solve(d, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=np.zeros((2, N)),
                               gain=GAIN, metric=P)  # fmt: skip
    np.testing.assert_array_equal(res.v, 0.0)
    assert not res.active.any()


def test_without_a_box_the_metric_is_the_z_transform_bit_for_bit():
    """A filter without bounds keeps the Cholesky change of variables: the same numbers as
    filter.solve(L⁻¹d, G_h·L) mapped by L (what metric_filter computed before issue 11)."""
    P, d, G_h, eta, _ = _batch(1, 8, 1)
    for f in (ClosedFormFilter(), QPFilter(), QPFilter("daqp")):
        L = np.linalg.cholesky(0.5 * (P + np.swapaxes(P, 1, 2)))
        dz = np.linalg.solve(L, d[:, :, None])[:, :, 0]
        z = f.solve(dz, G_h @ L, eta, 1.0, m_plus=M_PLUS, gain=GAIN).v
        got = metric_filter(f, P, d, G_h, eta, 1.0, m_plus=M_PLUS, gain=GAIN).v
        np.testing.assert_array_equal(got, np.einsum("bij,bj->bi", L, z))


def test_bad_metric_and_filters_without_a_metric_are_clear_errors():
    P, d, G_h, eta, th = _batch(1, 2, 1)
    f = QPFilter(**BOX)
    kw = dict(m_plus=M_PLUS, theta_hat=th, gain=GAIN)
    with pytest.raises(ShapeError, match="metric has shape"):
        f.solve(d, G_h, eta, 1.0, metric=P[0], **kw)
    with pytest.raises(ParameterError, match="not positive definite"):
        f.solve(d, G_h, eta, 1.0, metric=-P, **kw)
    with pytest.raises(ParameterError, match="not both"):
        f.solve(d, G_h, eta, 1.0, metric=P, metric_factor=P, **kw)
    with pytest.raises(ParameterError, match="theta_hat"):
        f.solve(d, G_h, eta, 1.0, m_plus=M_PLUS, gain=GAIN, metric=P)

    class Boxed(SafetyFilter):  # a third-party filter with a box it cannot pose in z
        uses_theta = True

        def _solve(self, G_J, G_h, eta_h, c, m_plus, theta_hat, gain) -> FilterResult:
            raise AssertionError("not called")

    with pytest.raises(ParameterError, match="cannot solve its problem in a metric"):
        Boxed().solve(d, G_h, eta, 1.0, metric=P, **kw)


def _newton_run(safety_filter, steps=3000):
    """The barrier θ₁ + θ₂ ≤ 1 of tests/test_newton_rls.py with H = diag(10, 1) and a fixed
    P = H⁻¹, from (−1, −1)."""
    H = np.diag([10.0, 1.0])
    goal = np.array([2.0, 2.0])
    par = NewtonParams(
        dt=0.01, a=0.02, k=0.5, omega_f=1.0, omegas=(8.0, 10.0), c=1.0, m_plus=1e4,
        warmup_steps=200, omega_r=0.0, hessian0=H.tolist(),
    )  # fmt: skip
    es = NewtonSafeES(par, [-1.0, -1.0], safety_filter=safety_filter)
    path = []
    for _ in range(steps):
        th = es.ask()
        es.tell(0.5 * (th - goal) @ H @ (th - goal), 1.0 - th[0] - th[1])
        path.append(es.theta_hat.copy())
    return np.array(path)


def test_newton_safe_es_runs_with_bounds_and_a_rate_limit_in_the_newton_metric():
    """Before issue 11 this raised ("not boxes in the Newton metric"). With a rate limit of
    0.002 per step and the bound θ₁ ≤ 0.3 the run keeps both at every step and ends at the
    constrained optimum of the box: θ₁ = 0.3 (its bound), θ₂ = 0.7 (the barrier), where
    ∇J = λ₁∇h + λ₂e₁ (the Newton metric's fixed point; 1e-2 covers the O(a²) bias)."""
    box = {"lower": [-5.0, -5.0], "upper": [0.3, 5.0], "max_step": 0.002}
    path = _newton_run(QPFilter(**box))
    assert np.all(np.abs(np.diff(path, axis=0)) <= 0.002 + 1e-12)  # rounding of θ̂ + Δθ̂
    assert np.all(path[:, 0] <= 0.3 + 1e-12)
    np.testing.assert_allclose(path[-1], [0.3, 0.7], atol=1e-2)
    # without the box θ₁ passes 0.3 on its way to θ* = (1.727, −0.727): the bound binds
    free = _newton_run(QPFilter())[-1]
    assert free[0] > 1.0


def test_correction_takes_a_metric_for_one_episode():
    P, d, G_h, eta, th = _batch(2, 1, 1)
    f = QPFilter(**BOX)
    v = f.correction(d[0], G_h[0, 0], eta[0, 0], 1.0, theta_hat=th[0], gain=GAIN, metric=P[0])
    ref = f.solve(d, G_h, eta, 1.0, m_plus=f.effective_m_plus(), theta_hat=th, gain=GAIN,
                  metric=P)  # fmt: skip
    np.testing.assert_array_equal(v, ref.v[0])


def test_the_shared_qp_options_keep_each_filters_own_default_and_checks():
    """QPFilter and CvxpyFilter share one keyword list (_CBFQPFilter.__init__), shown in
    their signatures (the run config reads them); each keeps its default solver."""
    import inspect

    from cbf_tune.filters import CvxpyFilter

    for cls, default in ((QPFilter, "batched"), (CvxpyFilter, "CLARABEL")):
        pars = inspect.signature(cls.__init__).parameters
        assert pars["solver"].default == default
        assert {"lower", "upper", "max_step", "on_infeasible", "solver_options"} <= set(pars)
    assert CvxpyFilter().solver == "CLARABEL" and QPFilter().solver == "batched"
    with pytest.raises(ParameterError, match="fast=False applies to QPFilter only"):
        CvxpyFilter(fast=False)

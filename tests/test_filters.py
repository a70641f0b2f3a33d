"""Safety filters: closed form vs every installed QP backend, the CBF inequality, policies."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cbf_tune import ESParams, SafeES
from cbf_tune.errors import InfeasibleError, ParameterError, ShapeError, SolverNotFoundError
from cbf_tune.filters import (
    ClosedFormFilter,
    CvxpyFilter,
    FilterStatus,
    QPFilter,
    available_solvers,
    cross_check,
    random_states,
)

SOLVERS = available_solvers()
M_PLUS = 1e4

# Tolerance of QP-vs-closed-form agreement. The issue asks for 1e-8 wherever
# ‖G_h‖² ≥ 1/M⁺; active-set backends are exact to rounding (~1e-15), interior-point and
# first-order ones at HIGH_ACCURACY reach ~1e-10 relative (SCS, measured 1.5e-9 on
# magnitudes up to 10, hence the relative part).
AGREE = 1e-8
# Clarabel (an interior-point method, via qpsolvers and via cvxpy) has an absolute floor
# of about 3e-7 on v where the active row's multiplier is tiny (r̂ ≲ 1e-5): its gap
# tolerance on the objective ‖v‖² ≈ 1e-17 bounds v only to ~sqrt(tol); tighter settings
# make it stop with AlmostSolved (measured, see the issue note). Elsewhere it meets 1e-8.
# HiGHS's QP solver stops with optimality errors up to ~1e-7 (its fixed internal
# tolerances; primal/dual tolerance settings did not change it, measured 6e-8 on a row
# with entries ~6e-8), so it gets the same floor.
IPM_FLOOR = 1e-6
LOOSE = {"qp:clarabel", "cvxpy:clarabel", "qp:highs"}


def _agree_tol(v_ref, name=""):
    floor = IPM_FLOOR if name in LOOSE else 0.0
    return max(AGREE * (1.0 + np.abs(v_ref).max()), floor)


# zero, or magnitudes in [1e-6, 10]: products of smaller values reach the subnormal range,
# where relative rounding checks are meaningless (the law itself stays finite there)
finite = st.one_of(st.just(0.0), st.floats(1e-6, 10.0), st.floats(-10.0, -1e-6))
vec = arrays(np.float64, 4, elements=finite)


@st.composite
def states(draw):
    G_J = draw(vec)
    G_h = draw(vec)
    scale = draw(st.sampled_from([1.0, 1e-1, 1e-2, 1e-3, 1e-5]))
    eta = draw(finite)
    return G_J, G_h * scale, eta


def _all_filters():
    fs = [QPFilter(s, fast=True) for s in ("osqp", "daqp") if s in SOLVERS]
    fs += [QPFilter(s, fast=False) for s in SOLVERS]
    fs.append(CvxpyFilter("CLARABEL"))
    return fs


FILTERS = _all_filters()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(states(), st.sampled_from([0.1, 1.0, 5.0]))
def test_every_backend_agrees_with_closed_form(state, c):
    """Every backend either agrees with the closed form, or reports that it failed.

    A failure (HiGHS, e.g., reports no solution on some rows with r̂ ~ 1e-4 and tiny
    objective) must show in the status and be handled by the policy (here the default
    slack, then hold): never a silent wrong v, never the nominal step.
    """
    G_J, G_h, eta = state
    v_cf = ClosedFormFilter(m_plus=M_PLUS).correction(G_J, G_h, eta, c)
    assert np.all(np.isfinite(v_cf))
    for f in FILTERS:
        res = f.solve(G_J[None], G_h[None, None], np.array([[eta]]), c, m_plus=M_PLUS)
        v = res.v[0]
        assert np.all(np.isfinite(v)), f.name
        if res.status[0] == FilterStatus.HELD:
            np.testing.assert_array_equal(v, G_J)  # θ̂ held: Δθ̂ = 0
            continue
        assert res.status[0] == FilterStatus.OK, f.name
        np.testing.assert_allclose(v, v_cf, rtol=0, atol=_agree_tol(v_cf, f.name), err_msg=f.name)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(vec, vec, finite, st.sampled_from([0.1, 1.0, 5.0]))
def test_every_backend_solves_regular_states(G_J, G_h, eta, c):
    """On well-posed states (‖G_h‖ ≥ 0.1, the row clearly active or clearly not) every
    installed backend must succeed and agree to 1e-8 (relative to |v| ≤ ~100; HiGHS and
    Clarabel to their floors, see LOOSE)."""
    gg = G_h @ G_h
    r = G_J @ G_h - c * eta
    if gg < 1e-2 or abs(r) / np.sqrt(gg) < 1e-3:
        return
    v_cf = ClosedFormFilter(m_plus=M_PLUS).correction(G_J, G_h, eta, c)
    for f in FILTERS:
        res = f.solve(G_J[None], G_h[None, None], np.array([[eta]]), c, m_plus=M_PLUS)
        assert res.status[0] == FilterStatus.OK, f.name
        np.testing.assert_allclose(
            res.v[0], v_cf, rtol=0, atol=_agree_tol(v_cf, f.name), err_msg=f.name
        )


@settings(max_examples=200, deadline=None)
@given(states(), st.sampled_from([0.1, 1.0, 5.0]))
def test_closed_form_satisfies_cbf_inequality_and_is_minimal(state, c):
    G_J, G_h, eta = state
    v = ClosedFormFilter(m_plus=M_PLUS).correction(G_J, G_h, eta, c)
    gg = G_h @ G_h
    r = G_J @ G_h - c * eta
    if r <= 0:
        np.testing.assert_array_equal(v, 0.0)  # the nominal step is already safe
        return
    if gg * M_PLUS >= 1.0:
        # the filtered direction satisfies c·η_h + G_hᵀ(−G_J + v) ≥ 0 (to rounding)
        assert c * eta + G_h @ (-G_J + v) >= -1e-9 * (1 + abs(r))
        # and v is the minimum-norm correction: a multiple of G_h with ‖v‖ = r/‖G_h‖
        # (atol: values near 1e-300 underflow to 0, which is not an error of the law)
        np.testing.assert_allclose(np.linalg.norm(v), r / np.sqrt(gg), rtol=1e-12, atol=1e-290)
    else:  # M⁺ branch: finite, bounded by M⁺·r·‖G_h‖
        # (‖G_h‖² itself may underflow to 0 for ‖G_h‖ < 1e-154: allow that rounding)
        assert np.linalg.norm(v) <= M_PLUS * r * np.sqrt(gg) * (1 + 1e-12) + 1e-150


@settings(max_examples=40, deadline=None)
@given(
    arrays(np.float64, (5, 3), elements=finite),
    arrays(np.float64, (5, 3), elements=finite),
    arrays(np.float64, 5, elements=finite),
)
def test_batched_filter_equals_single(G_J, G_h, eta):
    for f in (ClosedFormFilter(m_plus=M_PLUS), QPFilter("daqp", m_plus=M_PLUS)):
        vb = f.correction(G_J, G_h, eta, 1.0)
        for b in range(5):
            np.testing.assert_allclose(vb[b], f.correction(G_J[b], G_h[b], eta[b], 1.0), atol=1e-12)


def test_tiny_gradient_never_inf_or_nan():
    G_J = np.array([1.0, -2.0, 0.5])
    for G_h in (np.zeros(3), np.full(3, 1e-200), np.array([1e-8, 0, 0])):
        for f in (
            [ClosedFormFilter(m_plus=M_PLUS)]
            + FILTERS
            + [QPFilter("daqp", m_plus=M_PLUS, m_plus_cap=False)]
        ):
            v = f.solve(G_J[None], G_h[None, None], np.array([[-1.0]]), 1.0, m_plus=M_PLUS).v
            assert np.all(np.isfinite(v)), (f.name, G_h)


def test_uncapped_qp_differs_only_where_gradient_is_tiny():
    """QP1–QP2 verbatim (no M⁺ cap) departs from the closed form only where ‖G_h‖² < 1/M⁺."""
    rep = cross_check(
        *random_states(4, 400, rng=3),
        c=1.0,
        m_plus=M_PLUS,
        filters=[QPFilter("daqp", m_plus_cap=False)],
    )
    row = rep.rows[0]
    assert row.n_regular_differ == 0 and row.max_diff_regular < AGREE * 10
    assert row.n_differ > 0  # and it does differ below the cap (by design)
    # G_h = 0 with r > 0 is infeasible without the cap: reported, relaxed, never nominal
    f = QPFilter("daqp", m_plus_cap=False)
    res = f.solve(np.ones((1, 3)), np.zeros((1, 1, 3)), np.array([[-1.0]]), 1.0, m_plus=M_PLUS)
    assert res.status[0] == FilterStatus.RELAXED and res.slack[0, 0] > 0
    np.testing.assert_array_equal(res.v, 0.0)


def test_cross_check_report_all_backends():
    rep = cross_check(*random_states(4, 150, rng=1), c=1.0, m_plus=M_PLUS)
    assert rep.n_active > 20 and rep.n_tiny > 5
    names = [r.backend for r in rep.rows]
    assert any("osqp (fast)" in n for n in names) and any("cvxpy" in n for n in names)
    for r in rep.rows:
        if "no M⁺ cap" in r.backend or "highs" in r.backend:
            continue  # HiGHS may report failures on tiny rows (handled, see above)
        ipm = "clarabel" in r.backend
        assert r.max_diff <= (IPM_FLOOR if ipm else AGREE * 11), r  # |v| up to 10: relative 1e-8
        assert r.n_relaxed_or_held == 0
    text = str(rep)
    assert "| backend |" in text and "µs per solve" in text


# ----------------------------------------------------------- what only the QP can do
def _two_rows():
    G_J = np.array([[1.0, 1.0]])
    G_h = np.array([[[1.0, 0.0], [0.0, 1.0]]])  # two constraints, each wants its own axis
    eta = np.array([[0.2, 0.1]])
    return G_J, G_h, eta


@pytest.mark.parametrize("solver", ["osqp", "daqp", "quadprog", "clarabel"])
def test_two_constraints_both_held(solver):
    if solver not in SOLVERS:
        pytest.skip(f"{solver} not installed")
    G_J, G_h, eta = _two_rows()
    f = QPFilter(solver)
    res = f.solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS)
    v = res.v[0]
    assert res.status[0] == FilterStatus.OK
    # every row: c·η_j + G_h,jᵀ(−G_J + v) ≥ 0 (to the solver tolerance)
    lhs = eta[0] + G_h[0] @ (-G_J[0] + v)
    assert np.all(lhs >= -1e-8)
    # the minimum-norm v for these rows is (0.8, 0.9): both rows active
    np.testing.assert_allclose(v, [0.8, 0.9], atol=1e-8)
    vc = CvxpyFilter().solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS).v[0]
    np.testing.assert_allclose(v, vc, atol=1e-7)


def test_bounds_and_rate_limit_hold():
    n = 3
    p = ESParams(dt=0.01, a=0.05, k=0.5, omega_f=2.0, omegas=[9.0, 13.0, 17.0])
    f = QPFilter("daqp", lower=[-0.2, -0.2, -0.2], upper=[0.25, 0.25, 0.25], max_step=1e-3)
    es = SafeES(p, np.zeros(n), safety_filter=f)
    goal = np.array([1.0, 1.0, -1.0])
    prev = es.theta_hat
    for _ in range(2000):
        th = es.ask()
        info = es.tell(float(np.sum((th - goal) ** 2)), 10.0)  # h far from its barrier
        assert info.status == FilterStatus.OK
        now = es.theta_hat
        assert np.all(np.abs(now - prev) <= 1e-3 * (1 + 1e-9))
        assert np.all(now <= 0.25 + 1e-9) and np.all(now >= -0.2 - 1e-9)
        prev = now
    np.testing.assert_allclose(es.theta_hat, [0.25, 0.25, -0.2], atol=1e-3)


@pytest.mark.parametrize("policy", ["slack", "hold", "raise"])
def test_infeasible_policies_never_take_the_nominal_step(policy):
    """A CBF row that demands a step the bounds forbid: the QP is infeasible."""
    G_J = np.array([[0.0, 0.0]])
    G_h = np.array([[[1.0, 0.0]]])
    eta = np.array([[-1.0]])  # unsafe: the row wants v₁ ≥ 1
    theta = np.array([[0.0, 0.0]])
    gain = 0.1  # Δθ̂ = 0.1·v, the bound allows Δθ̂₁ ≤ 0.05 → v₁ ≤ 0.5
    f = QPFilter("daqp", upper=[0.05, 1.0], on_infeasible=policy)
    if policy == "raise":
        with pytest.raises(InfeasibleError, match="on_infeasible"):
            f.solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=theta, gain=gain)
        return
    res = f.solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=theta, gain=gain)
    if policy == "slack":
        assert res.status[0] == FilterStatus.RELAXED
        np.testing.assert_allclose(res.v[0], [0.5, 0.0], atol=1e-8)  # as far as the bound allows
        np.testing.assert_allclose(res.slack[0, 0], 0.5, atol=1e-8)
    else:
        assert res.status[0] == FilterStatus.HELD
        np.testing.assert_array_equal(res.v[0], G_J[0])  # Δθ̂ = 0


def test_solver_garbage_is_rejected(monkeypatch):
    """A backend returning NaN (or a point violating the rows) is not used: policy applies."""
    f = QPFilter("daqp", on_infeasible="hold")

    class Garbage:
        def __init__(self, x):
            self.x, self.iterations, self.infeasible = x, 1, False

    def patch(x):  # both the general and the one-row in-loop entry points
        monkeypatch.setattr(f._backend, "solve", lambda *a, **k: Garbage(x))
        monkeypatch.setattr(f._backend, "solve_one", lambda *a, **k: Garbage(x))

    patch(np.array([np.nan, 0.0]))
    res = f.solve(
        np.array([[1.0, 0.0]]), np.array([[[1.0, 0.0]]]), np.array([[0.0]]), 1.0, m_plus=M_PLUS
    )
    assert res.status[0] == FilterStatus.HELD
    patch(np.array([0.1, 0.0]))
    res = f.solve(
        np.array([[1.0, 0.0]]), np.array([[[1.0, 0.0]]]), np.array([[0.0]]), 1.0, m_plus=M_PLUS
    )
    assert res.status[0] == FilterStatus.HELD  # 0.1 < required 1.0: violates the row


def test_status_reaches_step_info():
    p = ESParams(dt=0.01, a=0.05, k=0.5, omega_f=2.0, omegas=[9.0, 13.0])
    es = SafeES(
        p, np.zeros(2), safety_filter=QPFilter("daqp", upper=[0.0, 0.0], on_infeasible="hold")
    )
    for _ in range(3):
        es.tell(0.0, 1.0)
    # fake an estimator state that demands an impossible step
    st_ = es.get_state()
    es.set_state(
        type(st_)(
            st_.step,
            st_.theta_hat,
            np.zeros((1, 2)),
            st_.eta_J,
            np.array([[[1.0, 0.0]]]),
            np.array([[-1.0]]),
            True,
        )
    )
    info = es.tell(0.0, -1.0)
    assert info.status == FilterStatus.HELD and info.filter_result is not None


def test_held_steps_reach_the_run_summary():
    """An unsafe start whose escape the rate limit forbids: the QP is infeasible every step,
    the policy holds θ̂, and the run summary counts and prints the held steps."""
    from cbf_tune import RunConfig, run

    cfg = RunConfig(
        plant="quadratic", filter="qp", solver="daqp", steps=300,
        filter_options={"max_step": 1e-9, "on_infeasible": "hold"},
        theta0=[1.0, 1.0],  # h = (1 − 2)/√2 < 0: the CBF row demands a step back
    )  # fmt: skip
    summary = run(cfg, progress=False).summary()
    e = summary.episodes[0]
    assert e.steps_held + e.steps_relaxed > 0 and "held" in str(summary)


def test_filter_errors():
    with pytest.raises(SolverNotFoundError, match="pip install"):
        QPFilter("gurobi")
    with pytest.raises(ImportError):
        QPFilter("no-such-solver")
    with pytest.raises(ParameterError, match="on_infeasible"):
        QPFilter("daqp", on_infeasible="ignore")
    with pytest.raises(ShapeError):
        ClosedFormFilter().correction(np.ones(3), np.ones(4), 0.0, 1.0)
    with pytest.raises(ParameterError, match="theta_hat"):
        QPFilter("daqp", upper=[1.0, 1.0]).correction(np.ones(2), np.ones(2), -5.0, 1.0)
    with pytest.raises(TypeError):
        QPFilter("daqp", bounds=(0, 1))  # unknown keyword

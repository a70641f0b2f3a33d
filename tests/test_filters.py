"""Safety filters: closed form vs every installed QP backend, the CBF inequality, policies."""

import numpy as np
import pytest
from filter_cases import BACKEND_IDS, BACKENDS, SOLVERS, all_filters
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cbf_tune import ESParams, SafeES
from cbf_tune.errors import InfeasibleError, ParameterError, ShapeError, SolverNotFoundError
from cbf_tune.filters import (
    ClosedFormFilter,
    CvxpyFilter,
    FilterStatus,
    QPFilter,
    cross_check,
    random_states,
)
from cbf_tune.filters.problem import ZERO_RHS

M_PLUS = 1e4


def _agree_tol(f, v_ref):
    """How far an accepted v may be from the exact one-row solution v* = r̂·ĝ.

    Verification (cbf_tune.filters.verify) accepts v only if its stationarity residual
    2(v − (ĝᵀv)ĝ) is within tol·(1 + 2‖v‖∞) (so the part of v off the row's normal is
    within tol·(½ + ‖v‖)) and the row holds with equality to max(tol, feasibility_tol)·
    (1 + |r̂|) (complementarity and feasibility; |r̂| = ‖v*‖): together at most
    2·max(tol, feasibility_tol)·(1 + ‖v*‖). ZERO_RHS: for 0 < r̂ ≤ 1e-10 the filters
    return v = 0 without a solver call (problem module). tol is the backend's default
    optimality_tol, measured (tests/filter_floors.py): 1e-9 for the exact methods, 1e-5
    for HiGHS and ProxQP, 1e-6 for Clarabel, 1e-7 for SCS.
    """
    tol = max(f.optimality_tol, f.feasibility_tol)
    return 2.0 * tol * (1.0 + np.linalg.norm(v_ref)) + ZERO_RHS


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


FILTERS = all_filters()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(states(), st.sampled_from([0.1, 1.0, 5.0]))
# found by Hypothesis (issue 10, item 17): HiGHS was off by 1.33e-6 and 1.36e-6 here
@example((np.array([-4.0, 0, 0, 0]), np.array([-3.0, 1e-6, 1e-6, 1e-6]), 0.0), 0.1)
@example((np.array([0.0, 3, 0, 0]), np.array([1e-6, 2.0, 3, 2]), 1.0), 0.1)
def test_every_backend_agrees_with_closed_form(state, c):
    """Every installed backend solves every one-row state (all are feasible: the row is
    dropped where G_h = 0) with a verified v that agrees with the closed form.

    A backend that holds or relaxes here fails the test: with one row and no box the QP
    is never infeasible, so anything but OK is a solver failure.
    """
    G_J, G_h, eta = state
    v_cf = ClosedFormFilter(m_plus=M_PLUS).correction(G_J, G_h, eta, c)
    assert np.all(np.isfinite(v_cf))
    for f in FILTERS:
        res = f.solve(G_J[None], G_h[None, None], np.array([[eta]]), c, m_plus=M_PLUS)
        assert res.status[0] == FilterStatus.OK, f.name
        np.testing.assert_allclose(res.v[0], v_cf, rtol=0, atol=_agree_tol(f, v_cf), err_msg=f.name)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(vec, vec, finite, st.sampled_from([0.1, 1.0, 5.0]))
def test_every_backend_solves_regular_states(G_J, G_h, eta, c):
    """On well-posed states (‖G_h‖ ≥ 0.1, the row clearly active or clearly not) every
    installed backend must succeed and agree (to what its verification guarantees)."""
    gg = G_h @ G_h
    r = G_J @ G_h - c * eta
    if gg < 1e-2 or abs(r) / np.sqrt(gg) < 1e-3:
        return
    v_cf = ClosedFormFilter(m_plus=M_PLUS).correction(G_J, G_h, eta, c)
    for f in FILTERS:
        res = f.solve(G_J[None], G_h[None, None], np.array([[eta]]), c, m_plus=M_PLUS)
        assert res.status[0] == FilterStatus.OK, f.name
        np.testing.assert_allclose(res.v[0], v_cf, rtol=0, atol=_agree_tol(f, v_cf), err_msg=f.name)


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
    # regular states: DAQP is exact to rounding; 1e-8 on |v| up to ~100 (relative 1e-10)
    assert row.n_regular_differ == 0 and row.max_diff_regular < 1e-8
    assert row.n_differ > 0  # and it does differ below the cap (by design)
    # G_h = 0 with r > 0 is infeasible without the cap: reported, relaxed, never nominal
    f = QPFilter("daqp", m_plus_cap=False)
    res = f.solve(np.ones((1, 3)), np.zeros((1, 1, 3)), np.array([[-1.0]]), 1.0, m_plus=M_PLUS)
    assert res.status[0] == FilterStatus.RELAXED and res.slack[0, 0] > 0
    np.testing.assert_array_equal(res.v, 0.0)


def test_cross_check_report_all_backends():
    states = random_states(4, 150, rng=1)
    rep = cross_check(*states, c=1.0, m_plus=M_PLUS)
    assert rep.n_active > 20 and rep.n_tiny > 5
    names = [r.backend for r in rep.rows]
    assert any("osqp (fast)" in n for n in names) and any("cvxpy" in n for n in names)
    v_max = np.abs(ClosedFormFilter(m_plus=M_PLUS).correction(*states[:3], 1.0)).max()
    tols = {f.name: f for f in FILTERS}
    for r in rep.rows:
        if "no M⁺ cap" in r.backend:
            continue
        assert r.n_relaxed_or_held == 0, r  # every backend solves every state
        f = tols[r.backend.split(" ")[0]]  # "qp:highs (qpsolvers)" → the qp:highs filter
        assert r.max_diff <= _agree_tol(f, np.array([v_max])), r
    text = str(rep)
    assert "| backend |" in text and "µs per solve" in text


# ----------------------------------------------------------- what only the QP can do
def _two_rows():
    G_J = np.array([[1.0, 1.0]])
    G_h = np.array([[[1.0, 0.0], [0.0, 1.0]]])  # two constraints, each wants its own axis
    eta = np.array([[0.2, 0.1]])
    return G_J, G_h, eta


@pytest.mark.parametrize("make", [m for _, m in BACKENDS], ids=BACKEND_IDS)
def test_two_constraints_both_held(make):
    G_J, G_h, eta = _two_rows()
    f = make()
    res = f.solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS)
    v = res.v[0]
    assert res.status[0] == FilterStatus.OK
    # every row: c·η_j + G_h,jᵀ(−G_J + v) ≥ 0, to the feasibility tolerance 1e-9·(1 + |r̂|)
    lhs = eta[0] + G_h[0] @ (-G_J[0] + v)
    assert np.all(lhs >= -2e-9)
    # the minimum-norm v for these rows is (0.8, 0.9): both rows active; the accepted v is
    # within 2·tol·(1 + ‖v‖) of it (tol: the backend's verified accuracy, see _agree_tol)
    np.testing.assert_allclose(v, [0.8, 0.9], atol=2 * f.optimality_tol * (1 + 1.3))


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_bounds_and_rate_limit_hold(solver):
    n = 3
    p = ESParams(dt=0.01, a=0.05, k=0.5, omega_f=2.0, omegas=[9.0, 13.0, 17.0])
    f = QPFilter(solver, lower=[-0.2, -0.2, -0.2], upper=[0.25, 0.25, 0.25], max_step=1e-3)
    es = SafeES(p, np.zeros(n), safety_filter=f)
    goal = np.array([1.0, 1.0, -1.0])
    prev = es.theta_hat
    for _ in range(2000):
        th = es.ask()
        info = es.tell(float(np.sum((th - goal) ** 2)), 10.0)  # h far from its barrier
        assert info.status == FilterStatus.OK
        now = es.theta_hat
        # the box holds to the feasibility tolerance 1e-9 relative (v up to ~1e2: κ = 0.01)
        assert np.all(np.abs(now - prev) <= 1e-3 * (1 + 1e-9))
        assert np.all(now <= 0.25 + 1e-9) and np.all(now >= -0.2 - 1e-9)
        prev = now
    np.testing.assert_allclose(es.theta_hat, [0.25, 0.25, -0.2], atol=1e-3)


def _infeasible_case():
    """A CBF row that demands a step the bounds forbid: the QP is infeasible."""
    G_J = np.array([[0.0, 0.0]])
    G_h = np.array([[[1.0, 0.0]]])
    eta = np.array([[-1.0]])  # unsafe: the row wants v₁ ≥ 1
    theta = np.array([[0.0, 0.0]])
    gain = 0.1  # Δθ̂ = 0.1·v, the bound allows Δθ̂₁ ≤ 0.05 → v₁ ≤ 0.5
    return G_J, G_h, eta, theta, gain


@pytest.mark.parametrize("make", [m for _, m in BACKENDS], ids=BACKEND_IDS)
@pytest.mark.parametrize("policy", ["slack", "hold", "raise"])
def test_infeasible_policies_never_take_the_nominal_step(policy, make):
    """Every backend: "slack" relaxes (never holds), "hold" holds, "raise" raises."""
    G_J, G_h, eta, theta, gain = _infeasible_case()
    f = make(upper=[0.05, 1.0], on_infeasible=policy)
    if policy == "raise":
        with pytest.raises(InfeasibleError, match="on_infeasible"):
            f.solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=theta, gain=gain)
        return
    res = f.solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=theta, gain=gain)
    if policy == "slack":
        assert res.status[0] == FilterStatus.RELAXED
        # the relaxed optimum v = (0.5, 0) (as far as the bound allows), verified to the
        # backend's tolerance: within 2·tol·(1 + ‖x‖) with x = (v, s), ‖x‖ ≈ 0.7
        atol = 2 * max(f.optimality_tol, f.feasibility_tol) * 1.7
        np.testing.assert_allclose(res.v[0], [0.5, 0.0], atol=atol)
        # the slack of the ρ = 1e6 problem: 0.5 − 1/(2ρ)·… ≈ 0.5 (the penalty moves it 5e-7)
        np.testing.assert_allclose(res.slack[0, 0], 0.5, atol=1e-6)
    else:
        assert res.status[0] == FilterStatus.HELD
        np.testing.assert_array_equal(res.v[0], G_J[0])  # Δθ̂ = 0


def test_solver_garbage_is_rejected(monkeypatch):
    """A backend returning NaN, a point violating the row, or a feasible point that is not
    the optimum is not used: the policy applies."""
    from cbf_tune.filters.backends import SolveStatus

    f = QPFilter("daqp", on_infeasible="hold")
    args = (np.array([[1.0, 0.0]]), np.array([[[1.0, 0.0]]]), np.array([[0.0]]), 1.0)
    # the row is v₁ ≥ 1; the optimum is v = (1, 0)
    for x in ([np.nan, 0.0], [0.1, 0.0], [2.0, 0.0], [1.0, 0.5]):
        monkeypatch.setattr(
            f.backend, "solve_episode", lambda *a, x=x: (np.array(x), SolveStatus.SOLVED, 1)
        )
        monkeypatch.setattr(f.backend, "one_row", lambda *a, x=x: (list(x), 1))  # in-loop path
        res = f.solve(*args, m_plus=M_PLUS)
        assert res.status[0] == FilterStatus.HELD, x
        np.testing.assert_array_equal(res.v[0], [1.0, 0.0])  # v = G_J: θ̂ held
    monkeypatch.setattr(
        f.backend, "solve_episode", lambda *a: (np.array([1.0, 0.0]), SolveStatus.SOLVED, 1)
    )
    monkeypatch.setattr(f.backend, "one_row", lambda *a: ([1.0, 0.0], 1))
    assert f.solve(*args, m_plus=M_PLUS).status[0] == FilterStatus.OK  # the optimum passes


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


_RUN_SOLVERS = [
    (s, fast) for s in SOLVERS for fast in ((True, False) if s in ("osqp", "daqp") else (False,))
]


@pytest.mark.parametrize(
    ("solver", "fast"),
    _RUN_SOLVERS,
    ids=[f"{s}-{'fast' if f else 'qpsolvers'}" for s, f in _RUN_SOLVERS],
)
@pytest.mark.parametrize("policy", ["hold", "slack"])
def test_held_or_relaxed_steps_reach_the_run_summary(policy, solver, fast):
    """An unsafe start whose escape the rate limit forbids: the QP is infeasible at every
    adapting step. "hold" holds θ̂ (no step relaxed), "slack" relaxes every one of them
    (no step held) on every backend, and the run summary counts and prints them."""
    from cbf_tune import RunConfig, run

    cfg = RunConfig(
        plant="quadratic", filter="qp", solver=solver, steps=300,
        filter_options={"max_step": 1e-9, "on_infeasible": policy, "fast": fast},
        theta0=[1.0, 1.0],  # h = (1 − 2)/√2 < 0: the CBF row demands a step back
    )  # fmt: skip
    summary = run(cfg, progress=False).summary()
    e = summary.episodes[0]
    if policy == "hold":
        assert e.steps_held > 0 and e.steps_relaxed == 0 and "held" in str(summary)
    else:
        assert e.steps_relaxed > 0 and e.steps_held == 0 and "relaxed" in str(summary)


@pytest.mark.parametrize(
    ("solver", "fast"),
    _RUN_SOLVERS,
    ids=[f"{s}-{'fast' if f else 'qpsolvers'}" for s, f in _RUN_SOLVERS],
)
def test_slack_relaxes_at_the_rate_limit_on_every_backend(solver, fast):
    """Issue 10, item 5: the quadratic plant from the unsafe start (0.8, 0.8) with
    max_step = 2e-4. The relaxed problem (ρ = 1e6) used to hit OSQP's iteration limit, so
    OSQP held θ̂ inside the unsafe region; every backend must relax instead."""
    from cbf_tune import RunConfig, run

    cfg = RunConfig(
        plant="quadratic", filter="qp", solver=solver, steps=400, theta0=[0.8, 0.8],
        filter_options={"max_step": 2e-4, "fast": fast},
    )  # fmt: skip
    res = run(cfg, progress=False)
    e = res.summary().episodes[0]
    assert e.steps_relaxed > 0 and e.steps_held == 0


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


def test_bad_solver_names_and_options_are_clear_errors():
    """Issue 10, item 6: CvxpyFilter(None) and bad solver_options gave raw backend errors."""
    with pytest.raises(ParameterError, match="cvxpy solver must be a name"):
        CvxpyFilter(None)
    with pytest.raises(ParameterError, match="solver must be a qpsolvers name"):
        QPFilter(None)
    with pytest.raises(SolverNotFoundError, match="not installed"):
        CvxpyFilter("NO_SUCH_SOLVER")
    for make, opts in [
        (lambda o: QPFilter("osqp", solver_options=o), {"no_such_setting": 1}),
        (lambda o: QPFilter("osqp", solver_options=o), {"eps_abs": "tight"}),
        (lambda o: QPFilter("daqp", solver_options=o), {"no_such_setting": 1}),
        (lambda o: QPFilter("clarabel", fast=False, solver_options=o), {"no_such_setting": 1}),
        (lambda o: CvxpyFilter("CLARABEL", solver_options=o), {"no_such_setting": 1}),
    ]:
        with pytest.raises(ParameterError, match="rejected solver_options") as err:
            make(opts)
        assert "no_such_setting" in str(err.value) or "tight" in str(err.value)
    with pytest.raises(ParameterError, match="solver_options must be a dict"):
        QPFilter("daqp", solver_options=[("max_iter", 3)])
    # good options pass the trial solve and reach the backend
    f = QPFilter("osqp", solver_options={"max_iter": 5000})
    assert f.backend.options["max_iter"] == 5000

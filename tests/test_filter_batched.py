"""The batched exact solver (QPFilter's default) and the block-diagonal OSQP backend:
exactness against DAQP, infeasibility per episode under each policy, batched == per
episode, the compiled one-row path, the vectorized verification, agreement with the
hand-written Safe ES loop."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference import reference_run

from cbf_tune import ESParams, SafeES
from cbf_tune.errors import InfeasibleError, ParameterError
from cbf_tune.filters import ClosedFormFilter, FilterStatus, QPFilter, compiled, make_filter
from cbf_tune.filters.backends import SolveStatus, make_backend
from cbf_tune.filters.backends.batched import solve_batch
from cbf_tune.filters.problem import StackedQP, build_qp_batch, pose_rows_batch, stack
from cbf_tune.filters.verify import verify

M_PLUS = 1e4
N = 4
#: Both are exact methods (the KKT system of the final active set, solved directly), so
#: they agree to rounding (measured ≤ 1e-14 relative: comparisons/bench_qp.py); 1e-9
#: relative to 1 + ‖x‖∞ is the agreement issue 15 asks for, five decades above that.
EXACT = 1e-9

magnitude = st.sampled_from([1e-3, 1e-2, 0.1, 1.0, 10.0])


@st.composite
def qp_states(draw, *, box: bool | None = None):
    """A batch of 6 episodes: m rows (1–3) of random gradients over four decades,
    optionally bounds on θ̂ and a rate limit, and whether to pose the relaxed problem."""
    m = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    B = 6
    G_J = rng.standard_normal((B, N)) * draw(magnitude)
    G_h = rng.standard_normal((B, m, N)) * 10 ** rng.uniform(-3, 1, (B, m, 1))
    G_h[rng.random((B, m)) < 0.1] = 0.0  # zero rows occur (dropped with the M⁺ cap)
    eta = rng.standard_normal((B, m)) * draw(magnitude)
    kw = {}
    with_box = draw(st.booleans()) if box is None else box
    if with_box:
        kw["theta_hat"] = rng.uniform(-1, 1, (B, N))
        kw["gain"] = draw(st.sampled_from([0.01, 0.1, 1.0]))
        kind = draw(st.sampled_from(["bounds", "rate", "both"]))
        if kind in ("bounds", "both"):
            kw["lower"], kw["upper"] = np.full(N, -1.2), np.full(N, 1.2)
        if kind in ("rate", "both"):
            kw["max_step"] = np.full(N, draw(st.sampled_from([1e-3, 0.05, 0.5])))
    cap = draw(st.booleans())
    relaxed = draw(st.booleans())
    q = build_qp_batch(G_J, G_h, eta, 1.0, m_plus=M_PLUS if cap else None, **kw)
    idx = np.flatnonzero(~(q.zero_ok | q.box_empty))
    return stack(q, idx, slack_weight=1e6 if relaxed else None), idx


def _agree(x, y):
    return np.abs(x - y).max(axis=1) <= EXACT * (1.0 + np.abs(y).max(axis=1))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(qp_states())
def test_batched_solver_is_exact_against_daqp(state):
    """On every episode: the same status as DAQP, and where solved the same x to 1e-9;
    every solution passes the shared verification (feasibility and KKT optimality)."""
    qp, idx = state
    if qp.k == 0:
        return
    mine = solve_batch(qp)
    ref = make_backend("daqp").solve(qp, idx)
    np.testing.assert_array_equal(mine.status, ref.status)
    ok = mine.status == SolveStatus.SOLVED
    assert np.all(_agree(mine.x[ok], ref.x[ok])), np.abs(mine.x - ref.x)[ok].max()
    ver = verify(qp, mine.x, feasibility_tol=1e-9, optimality_tol=1e-9)
    assert np.all(ver.ok[ok]), (ver.primal[ok], ver.dual[ok])
    assert np.all(np.isnan(mine.x[~ok]))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(qp_states())
def test_block_osqp_agrees_with_daqp(state):
    """The same statuses as DAQP; every solution the filter's verification accepts equals
    DAQP's to 1e-9 (polished OSQP solves the KKT system of its active set). Every solution
    of the hard problem is accepted; of the relaxed one (‖v‖²/ρ + ‖s‖², P spanning six
    decades) OSQP, stacked or per episode, sometimes stops off the optimum (seeded states:
    up to 2e-4 for both): verification rejects those, and the filter's policy applies."""
    qp, idx = state
    if qp.k == 0:
        return
    mine = make_backend("osqp-block").solve(qp, idx)
    ref = make_backend("daqp").solve(qp, idx)
    np.testing.assert_array_equal(mine.status, ref.status)
    ok = mine.status == SolveStatus.SOLVED
    ver = verify(qp, mine.x, feasibility_tol=1e-9, optimality_tol=1e-9).ok
    if not qp.relaxed:
        assert np.all(ver[ok])
    good = ok & ver
    assert np.all(_agree(mine.x[good], ref.x[good])), np.abs(mine.x - ref.x)[good].max()


def test_block_osqp_zero_row_with_small_rhs_is_infeasible():
    """A zero row 0ᵀx ≥ r̂ with r̂ below a loose ADMM tolerance (here 1e-3, the one-row
    setting, given explicitly on two rows): ADMM stops "solved" inside the tolerance and the
    polished point keeps the residual r̂; the backend must solve again at the tight
    tolerance and report INFEASIBLE, as DAQP. (The case hypothesis found for
    test_block_osqp_agrees_with_daqp when two-row problems took the one-row settings.)"""
    A = np.array(
        [
            [[-0.22740981, 0.77245146, 0.30658243, 0.50755368],
             [-0.36050871, -0.0714665, 0.43226923, 0.82344965]],
            [[-0.50166196, 0.60320766, 0.53625049, 0.31130565],
             [0.10675237, -0.12672071, 0.58855684, 0.79129428]],
            [[0.0, 0.0, 0.0, 0.0],
             [-0.19857997, -0.53226506, 0.7914201, -0.22564158]],
        ]
    )  # fmt: skip
    A /= np.maximum(np.linalg.norm(A, axis=2, keepdims=True), 1e-300)  # unit rows (or zero)
    rhs = np.array([[-0.00102018, 0.00793897], [0.00103443, -0.00018971], [0.00016429, 0.00537281]])
    qp = StackedQP(np.ones(N), A, rhs, None, None, N)
    loose = make_backend("osqp-block", rho=2.0, alpha=1.0, eps_abs=1e-3, eps_rel=1e-3)
    mine = loose.solve(qp, [1, 2, 4])
    ref = make_backend("daqp").solve(qp, [1, 2, 4])
    np.testing.assert_array_equal(ref.status, [0, 0, SolveStatus.INFEASIBLE])
    np.testing.assert_array_equal(mine.status, ref.status)
    assert np.all(_agree(mine.x[:2], ref.x[:2]))


def test_osqp_per_episode_solves_where_admm_stalls():
    """bench_qp part 2's batch (2 rows, bounds, rate limit, seed 309) holds an episode (22)
    where OSQP's ADMM hits max_iter at 1e-9 (two rows and three bounds active, no ρ
    update): the backend's retry without scaling polishes it, so the filter reports the
    same statuses as DAQP (before the retry that episode was relaxed) and the same v."""
    rng = np.random.default_rng(309)  # comparisons/bench_qp.py random_multi(2, 100, 309)
    G_J = rng.standard_normal((100, N))
    G_h = rng.standard_normal((100, 2, N)) * 10 ** rng.uniform(-2, 1, (100, 2, 1))
    eta, th = rng.standard_normal((100, 2)), rng.uniform(-1.0, 1.0, (100, N))
    box = {"lower": np.full(N, -1.2), "upper": np.full(N, 1.2), "max_step": np.full(N, 0.05)}
    args = (G_J, G_h, eta, 1.0)
    r = QPFilter("osqp", **box).solve(*args, m_plus=M_PLUS, theta_hat=th, gain=0.1)
    d = QPFilter("daqp", **box).solve(*args, m_plus=M_PLUS, theta_hat=th, gain=0.1)
    np.testing.assert_array_equal(r.status, d.status)
    assert np.all(_agree(r.v, d.v))


@pytest.mark.parametrize("solver", ["batched", "osqp-block"])
def test_filters_agree_with_daqp_on_several_rows_and_boxes(solver):
    """Filter level, seeded batches: two and three rows, bounds and a rate limit, the
    policy's relaxed problem where the box forbids the row (statuses and v as DAQP's)."""
    rng = np.random.default_rng(11)
    box = {"lower": np.full(N, -1.2), "upper": np.full(N, 1.2), "max_step": np.full(N, 0.05)}
    seen = set()
    for m in (1, 2, 3):
        for kw in ({}, box):
            f, ref = QPFilter(solver, **kw), QPFilter("daqp", **kw)
            for _ in range(3):
                G_J = rng.standard_normal((50, N))
                G_h = rng.standard_normal((50, m, N)) * 10 ** rng.uniform(-2, 1, (50, m, 1))
                eta, th = rng.standard_normal((50, m)), rng.uniform(-1, 1, (50, N))
                args = (G_J, G_h, eta, 1.0)
                r = f.solve(*args, m_plus=M_PLUS, theta_hat=th, gain=0.1)
                d = ref.solve(*args, m_plus=M_PLUS, theta_hat=th, gain=0.1)
                np.testing.assert_array_equal(r.status, d.status)
                assert np.all(_agree(r.v, d.v))
                seen.update(np.unique(r.status).tolist())
    assert {FilterStatus.OK, FilterStatus.RELAXED} <= seen  # both cases occurred


# ------------------------------------------------------------------ infeasibility
def _mixed_batch():
    """Four episodes: 0 and 2 feasible, 1 and 3 infeasible (the row wants v₁ ≥ 1, the
    bound allows v₁ ≤ 0.5), plus episode 2 with two rows."""
    G_J = np.zeros((4, 2))
    G_h = np.array([[[1.0, 0.0], [0.0, 1.0]]] * 4)
    eta = np.array([[-0.2, 0.5], [-1.0, 0.5], [-0.3, -0.1], [-2.0, 0.5]])
    return G_J, G_h, eta, np.zeros((4, 2)), 0.1  # Δθ̂ = 0.1·v, upper 0.05: v₁ ≤ 0.5


@pytest.mark.parametrize("solver", ["batched", "osqp-block"])
def test_infeasibility_is_reported_per_episode(solver):
    G_J, G_h, eta, th, gain = _mixed_batch()
    q = build_qp_batch(
        G_J, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=th, gain=gain, upper=np.array([0.05, 1.0])
    )
    idx = np.flatnonzero(~(q.zero_ok | q.box_empty))
    sol = make_backend(solver).solve(stack(q, idx), idx)
    status = dict(zip(idx.tolist(), sol.status.tolist()))
    assert status == {0: SolveStatus.SOLVED, 1: SolveStatus.INFEASIBLE,
                      2: SolveStatus.SOLVED, 3: SolveStatus.INFEASIBLE}  # fmt: skip


@pytest.mark.parametrize("solver", ["batched", "osqp-block"])
@pytest.mark.parametrize("policy", ["slack", "hold", "raise"])
def test_each_policy_applies_to_the_infeasible_episodes_only(solver, policy):
    G_J, G_h, eta, th, gain = _mixed_batch()
    f = QPFilter(solver, upper=[0.05, 1.0], on_infeasible=policy)
    ref = QPFilter("daqp", upper=[0.05, 1.0], on_infeasible=policy)
    args = (G_J, G_h, eta, 1.0)
    if policy == "raise":
        with pytest.raises(InfeasibleError, match="episode 1 "):
            f.solve(*args, m_plus=M_PLUS, theta_hat=th, gain=gain)
        return
    r = f.solve(*args, m_plus=M_PLUS, theta_hat=th, gain=gain)
    d = ref.solve(*args, m_plus=M_PLUS, theta_hat=th, gain=gain)
    bad = FilterStatus.RELAXED if policy == "slack" else FilterStatus.HELD
    np.testing.assert_array_equal(r.status, [FilterStatus.OK, bad, FilterStatus.OK, bad])
    assert np.all(_agree(r.v, d.v))
    if policy == "hold":
        np.testing.assert_array_equal(r.v[[1, 3]], G_J[[1, 3]])  # Δθ̂ = 0
    else:  # the relaxed optimum: v₁ = 0.5 (the bound), the row violated by the slack
        np.testing.assert_allclose(r.v[[1, 3], 0], 0.5, atol=1e-9)
        assert np.all(r.slack[[1, 3], 0] > 0.4) and np.all(r.slack[[0, 2]] == 0)


@pytest.mark.parametrize("policy", ["slack", "hold"])
def test_in_loop_path_infeasible_zero_row(policy):
    """Without the M⁺ cap, G_h = 0 with r > 0 is infeasible: the compiled one-row path
    hands the step to the general path, which applies the policy to that episode only."""
    f = QPFilter(m_plus_cap=False, on_infeasible=policy)
    G_J = np.array([[1.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
    G_h = np.array([[[0.0, 0.0]], [[1.0, 0.0]], [[0.0, 0.0]]])
    eta = np.array([[-1.0], [0.0], [5.0]])  # episode 0: 0ᵀv ≥ 1; 1: v₁ ≥ 1; 2: r < 0
    r = f.solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS)
    bad = FilterStatus.RELAXED if policy == "slack" else FilterStatus.HELD
    np.testing.assert_array_equal(r.status, [bad, FilterStatus.OK, FilterStatus.OK])
    np.testing.assert_allclose(r.v[1], [1.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(r.v[2], 0.0)


# ------------------------------------------------------------------ batched == per episode
@pytest.mark.parametrize("solver", ["batched", "osqp-block"])
@pytest.mark.parametrize("box", [False, True])
def test_batched_equals_per_episode(solver, box):
    """B episodes in one call give what B calls of one episode give (1e-12: the same
    formulas; numpy may sum the dot products in another order for another shape)."""
    rng = np.random.default_rng(3)
    B, m = 12, 2 if box else 1
    G_J = rng.standard_normal((B, N))
    G_h = rng.standard_normal((B, m, N))
    eta, th = rng.standard_normal((B, m)), rng.uniform(-1, 1, (B, N))
    kw = {"upper": np.full(N, 1.0), "max_step": np.full(N, 0.05)} if box else {}
    f = QPFilter(solver, **kw)
    whole = f.solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS, theta_hat=th, gain=0.1)
    for b in range(B):
        sl = slice(b, b + 1)
        one = QPFilter(solver, **kw).solve(
            G_J[sl], G_h[sl], eta[sl], 1.0, m_plus=M_PLUS, theta_hat=th[sl], gain=0.1
        )
        assert one.status[0] == whole.status[b]
        np.testing.assert_allclose(one.v[0], whole.v[b], rtol=0, atol=1e-12)


def test_compiled_one_row_path_equals_the_numpy_path():
    """pose, check and fused (compiled, mapped over B) against pose_rows_batch, the
    batched solver and verify(): the same rows and x bit for bit (both sum the dot
    products left to right), the same verdicts."""
    rng = np.random.default_rng(8)
    B = 40
    G_J = rng.standard_normal((B, N))
    G_h = rng.standard_normal((B, 1, N)) * 10 ** rng.uniform(-4, 1, (B, 1, 1))
    eta = rng.standard_normal((B, 1))
    for capped in (True, False):
        path = compiled.OneRowPath(B, N, capped)
        path.pose(G_J, G_h, eta, 1.0, M_PLUS)
        need, qp, infeasible = pose_rows_batch(
            G_J, G_h, eta, 1.0, m_plus=M_PLUS if capped else None
        )
        np.testing.assert_array_equal(np.flatnonzero(path.pose_code == compiled.SOLVE), need)
        assert infeasible.size == 0
        np.testing.assert_array_equal(path.ghat[need], qp.A[:, 0])
        np.testing.assert_array_equal(path.rhat[need], qp.rhs[:, 0])
        sol = solve_batch(qp)
        path.fused(G_J, G_h, eta, 1.0, M_PLUS, 1e-9, 1e-9)
        assert np.all(path.code[need] == compiled.OK)
        np.testing.assert_array_equal(path.v[need], sol.x)
        np.testing.assert_array_equal(np.delete(path.v, need, axis=0), 0.0)
        # check() rejects what verify() rejects: x off the row's normal by 1e-6
        x = np.zeros((B, N))
        x[need] = sol.x + 1e-6 * rng.standard_normal(sol.x.shape)
        path.check(x, 1e-9, 1e-9)
        ver = verify(qp, x[need], feasibility_tol=1e-9, optimality_tol=1e-9)
        np.testing.assert_array_equal(path.code[need] == compiled.OK, ver.ok)
        # the residual is a difference of terms of order ‖x‖ ≤ 10: rounding ~1e-15 absolute
        np.testing.assert_allclose(path.dual[need], ver.dual, rtol=0, atol=1e-14)


def test_numpy_rows_are_the_float_rows_bit_for_bit():
    """pose_rows_batch (numpy, dot products summed left to right) poses exactly the rows of
    pose_rows (Python floats), so any backend may take either: the filters study's
    numbers do not depend on which one the batch size picked."""
    from cbf_tune.filters.problem import pose_rows

    rng = np.random.default_rng(4)
    for cap in (M_PLUS, None):
        for n in (1, 3, 4, 7):
            B = 300
            G_J = rng.standard_normal((B, n)) * 10 ** rng.uniform(-3, 2, (B, 1))
            G_h = rng.standard_normal((B, 1, n)) * 10 ** rng.uniform(-7, 1, (B, 1, 1))
            G_h[::17] = 0.0
            eta = rng.standard_normal((B, 1))
            a = pose_rows(G_J, G_h, eta, 0.7, m_plus=cap)
            b = pose_rows_batch(G_J, G_h, eta, 0.7, m_plus=cap)
            assert list(a[0]) == b[0].tolist() and list(a[2]) == b[2].tolist()
            np.testing.assert_array_equal(a[1].A, b[1].A)
            np.testing.assert_array_equal(a[1].rhs, b[1].rhs)


# ------------------------------------------------------------------ verification
def test_vectorized_certificate_and_nnls_give_the_same_verdicts():
    """verify() fits the multipliers of rows and bounds by vectorized least squares and
    tries NNLS only where that fit leaves a residual: the verdicts are those of NNLS
    alone (the optimum moved by 1e-17 … 1e-9 in random directions)."""
    import cbf_tune.filters.verify as vf

    rng = np.random.default_rng(2)
    B = 300
    q = build_qp_batch(
        rng.standard_normal((B, N)), rng.standard_normal((B, 2, N)), rng.standard_normal((B, 2)),
        1.0, m_plus=M_PLUS, theta_hat=rng.uniform(-1, 1, (B, N)), gain=0.1,
        upper=np.full(N, 1.0), lower=np.full(N, -1.0), max_step=np.full(N, 0.05),
    )  # fmt: skip
    idx = np.flatnonzero(~(q.zero_ok | q.box_empty))
    qp = stack(q, idx, slack_weight=1e6)  # always feasible: rows, slacks and the box
    x = solve_batch(qp).x
    x = x + rng.standard_normal(x.shape) * 10 ** rng.uniform(-17, -9, (qp.k, 1))
    fast = verify(qp, x, feasibility_tol=1e-9, optimality_tol=1e-9)
    orig = vf._certificate
    try:  # NNLS alone: a certificate that never passes
        vf._certificate = lambda *a: (np.full(a[0].shape[0], np.inf), np.zeros(a[0].shape[0]))
        slow = verify(qp, x, feasibility_tol=1e-9, optimality_tol=1e-9)
    finally:
        vf._certificate = orig
    assert 0.2 * qp.k < fast.ok.sum() < 0.95 * qp.k  # both verdicts occur
    np.testing.assert_array_equal(fast.ok, slow.ok)


def test_one_row_verification_equals_the_general_one():
    """The one-row check (Python floats, numpy, CasADi) against the general
    _violation/_stationarity on the same points: a box of ±∞ takes the general path."""
    rng = np.random.default_rng(5)
    k = 200
    q = build_qp_batch(
        rng.standard_normal((k, 3)), rng.standard_normal((k, 1, 3)), rng.standard_normal((k, 1)),
        1.0, m_plus=M_PLUS,
    )  # fmt: skip
    qp = stack(q, np.arange(k))
    x = np.maximum(qp.rhs[:, 0], 0.0)[:, None] * qp.A[:, 0]
    x = x + rng.standard_normal((k, 3)) * 10 ** rng.uniform(-12, -7, (k, 1))
    one = verify(qp, x, feasibility_tol=1e-9, optimality_tol=1e-9)
    inf = np.full((k, 3), np.inf)
    gen = verify(StackedQP(qp.weights, qp.A, qp.rhs, -inf, inf, 3), x,
                 feasibility_tol=1e-9, optimality_tol=1e-9)  # fmt: skip
    assert 30 < one.ok.sum() < k - 30
    np.testing.assert_array_equal(one.ok, gen.ok)
    np.testing.assert_allclose(one.dual, gen.dual, rtol=1e-12, atol=1e-300)


# ------------------------------------------------------------------ controller
@pytest.mark.parametrize("solver", ["batched", "osqp-block"])
def test_safe_es_with_batched_filters_agrees_with_hand_written_loop(solver):
    """tests/reference.py's loop (the paper's equations, closed form) and SafeES with the
    QP filter, on tests/test_es.py's problem (a non-quadratic J whose barrier becomes
    active): the QP gives the closed-form step to ~1e-15 per step; over 4000 steps θ̂
    stays within 1e-9 (what tests/test_es.py requires of the other QP backends)."""
    goal = np.array([2.0, 1.0, 0.5])
    kw = dict(dt=0.01, a=0.05, k=0.05, omega_f=2.0, omegas=[9.0, 13.0, 17.0], c=1.0,
              m_plus=M_PLUS)  # fmt: skip
    J = lambda th: float(np.log(1 + np.sum((th - goal) ** 2)) + 0.1 * np.sin(th[0]))  # noqa: E731
    h = lambda th: float(1.0 - th @ th / 4 - 0.2 * np.cos(th[1]))  # noqa: E731
    theta0 = [0.1, 0.2, 0.3]
    _, final = reference_run(J, h, theta0, warmup=100, steps=4000, **kw)
    es = SafeES(ESParams(**kw, warmup_steps=100), theta0, safety_filter=QPFilter(solver))
    active = 0
    for _ in range(4000):
        th = es.ask()
        active += int(es.tell(J(th), h(th)).safety_active)
    assert active > 500  # the filter acted
    np.testing.assert_allclose(es.theta_hat, final[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(es.G_h, final[3], rtol=1e-8, atol=1e-9)


# ------------------------------------------------------------------ names and defaults
def test_default_and_names():
    assert QPFilter().solver == "batched" and QPFilter().backend.name == "batched"
    assert make_filter("qp").solver == "batched"
    assert QPFilter("osqp").backend.name == "osqp"  # the per-episode OSQP, as before
    assert QPFilter("osqp-block").backend.name == "osqp-block"
    with pytest.raises(ParameterError, match="no qpsolvers route"):
        QPFilter("batched", fast=False)
    with pytest.raises(ParameterError, match="did you mean 'max_iter'"):
        QPFilter(solver_options={"max_iters": 5})
    assert QPFilter(solver_options={"max_iter": 7}).backend.options["max_iter"] == 7


def test_in_loop_qp_is_the_closed_form():
    """The in-loop QP is the closed form where ‖G_h‖² ≥ 1/M⁺ and below (the M⁺ cap):
    QPFilter() equals ClosedFormFilter to rounding on states over seven decades."""
    rng = np.random.default_rng(0)
    G_J = rng.standard_normal((500, N)) * 10 ** rng.uniform(-3, 1, (500, 1))
    G_h = rng.standard_normal((500, 1, N)) * 10 ** rng.uniform(-6, 1, (500, 1, 1))
    eta = rng.standard_normal((500, 1))
    v = QPFilter().solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS).v
    ref = ClosedFormFilter().solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS).v
    assert np.all(_agree(v, ref))
    np.testing.assert_allclose(v, ref, rtol=1e-13, atol=1e-300)

"""The filters' structure: one safety law, dispatch by capability, backends, verification,
quiet solvers."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest
from filter_cases import BACKEND_IDS, BACKENDS
from reference import reference_run

from cbf_tune import ESParams, SafeES
from cbf_tune.errors import SolverNotFoundError, UnknownNameError
from cbf_tune.filters import ClosedFormFilter, FilterResult, FilterStatus, QPFilter, law
from cbf_tune.filters import backends as bk
from cbf_tune.filters.backends import QPSolution, SolveStatus
from cbf_tune.filters.problem import build_qp_batch, stack
from cbf_tune.filters.verify import verify

M_PLUS = 1e4


def _states(count=400, n=4, seed=0):
    rng = np.random.default_rng(seed)
    G_J = rng.standard_normal((count, n))
    G_h = rng.standard_normal((count, n)) * 10 ** rng.uniform(-4, 1, (count, 1))
    eta = rng.standard_normal(count)
    return G_J, G_h, eta


# ---------------------------------------------------------------- one safety law
def _seq_dot(a, b):
    """a·b summed left to right (the order CasADi's SX evaluates a dot product in)."""
    s = a[0] * b[0]
    for i in range(1, len(a)):
        s = s + a[i] * b[i]
    return s


def test_casadi_law_is_the_reference_formula_bit_for_bit_and_numpy_to_rounding():
    """The law written once: in CasADi (the compiled step) it is bit for bit the
    hand-written formula of tests/reference.py with a left-to-right dot product; in numpy
    (ClosedFormFilter) the same up to the summation order of einsum. A sum of n = 4
    products in any order is within (n − 1)·ε·Σ|terms| of the exact one (ε = 2⁻⁵³), so two
    orders differ by at most 6ε·Σ|terms| in r (and relatively 6ε in ‖G_h‖²)."""
    import casadi as ca

    G_J, G_h, eta = _states()
    c = 0.7
    v_np, _ = law.correction(G_J, G_h, eta, c, M_PLUS)
    gj, gh, eh = ca.SX.sym("gj", 4), ca.SX.sym("gh", 4), ca.SX.sym("eh")
    v_sx = law.correction(gj, gh, eh, c, M_PLUS, law.casadi_ops())[0]
    f = ca.Function("law", [gj, gh, eh], [v_sx])
    small = 0
    for b in range(G_J.shape[0]):
        gg = _seq_dot(G_h[b], G_h[b])
        small += gg * M_PLUS <= 1.0
        inv = M_PLUS if gg * M_PLUS <= 1.0 else 1.0 / gg  # reference.py, verbatim
        v_ref = inv * max(_seq_dot(G_J[b], G_h[b]) - c * eta[b], 0.0) * G_h[b]
        np.testing.assert_array_equal(np.array(f(G_J[b], G_h[b], eta[b])).ravel(), v_ref)
        eps = np.finfo(float).eps / 2
        terms = np.abs(G_J[b] * G_h[b]).sum() + c * abs(eta[b])
        atol = 6 * eps * inv * terms * np.abs(G_h[b]) + 2 * 6 * eps * np.abs(v_ref)
        assert np.all(np.abs(v_np[b] - v_ref) <= atol), b
    assert 20 < small < 380  # both branches exercised


def test_qp_row_is_posed_with_the_law():
    """The QP's normalized row for m = 1 has the law's solution: r̂·ĝ = A·G_h."""
    G_J, G_h, eta = _states()
    q = build_qp_batch(G_J, G_h[:, None], eta[:, None], 1.0, m_plus=M_PLUS)
    v_qp = np.maximum(q.rhs[:, 0], 0.0)[:, None] * q.rows[:, 0]
    v_cf, _ = law.correction(G_J, G_h, eta, 1.0, M_PLUS)
    np.testing.assert_allclose(v_qp, v_cf, rtol=1e-14, atol=1e-300)  # rounding only


# ---------------------------------------------------------------- dispatch
class HalfClosedForm(ClosedFormFilter):
    """A subclass that changes the law: half the closed-form correction."""

    calls = 0

    def solve(self, G_J, G_h, eta_h, c, *, m_plus, theta_hat=None, gain=None):
        type(self).calls += 1
        res = super().solve(G_J, G_h, eta_h, c, m_plus=m_plus)
        return FilterResult(v=0.5 * res.v, active=res.active, status=res.status, solver="half")


def _goal_run(safety_filter, steps=600):
    p = ESParams(dt=0.01, a=0.05, k=0.05, omega_f=2.0, omegas=[9.0, 13.0], warmup_steps=10)
    es = SafeES(p, [0.0, 0.0], safety_filter=safety_filter)
    for _ in range(steps):
        th = es.ask()
        es.tell(float(np.sum((th - 2.0) ** 2)), float(1.0 - th.sum()))  # barrier θ₁ + θ₂ ≤ 1
    return es


def test_subclass_overriding_solve_is_called_not_the_compiled_law():
    """Issue 9: SafeES chose the compiled path with isinstance(…, ClosedFormFilter), so
    this subclass's solve was silently ignored."""
    assert ClosedFormFilter().kernel_law == "closed-form"
    assert HalfClosedForm().kernel_law is None
    HalfClosedForm.calls = 0
    half = _goal_run(HalfClosedForm())
    assert HalfClosedForm.calls == 600 - 10  # every adapting step
    full = _goal_run(ClosedFormFilter())
    assert np.abs(half.theta_hat - full.theta_hat).max() > 1e-3  # its law took effect


def test_subclass_keeping_solve_uses_the_compiled_law_and_matches_reference():
    class Named(ClosedFormFilter):
        name = "named"

    assert Named().kernel_law == "closed-form"
    kw = dict(dt=0.01, a=0.05, k=0.05, omega_f=2.0, omegas=[9.0, 13.0], c=1.0, m_plus=M_PLUS)
    J = lambda th: float(np.sum((th - 2.0) ** 2))  # noqa: E731
    h = lambda th: float(1.0 - th.sum())  # noqa: E731
    _, final = reference_run(J, h, [0.0, 0.0], warmup=10, steps=600, **kw)
    es = _goal_run(Named())
    # the compiled step is the reference formula (tests/test_es.py: 1e-12 allows a
    # different compiler's rounding)
    np.testing.assert_allclose(es.theta_hat, final[0], rtol=0, atol=1e-12)


def test_preconditioned_nominal_direction():
    """A Newton-type ES passes d = Γ̂·G_J for G_J: the filtered direction −d + v satisfies
    every row, the box holds, and v is minimal (the QP equals the law for one row)."""
    rng = np.random.default_rng(4)
    for _ in range(50):
        G_J, G_h, eta = rng.standard_normal(3), rng.standard_normal(3), rng.standard_normal()
        L = rng.standard_normal((3, 3))
        d = (L @ L.T + np.eye(3)) @ G_J  # Γ̂ symmetric positive definite
        v_cf = ClosedFormFilter(m_plus=M_PLUS).correction(d, G_h, eta, 1.0)
        v_qp = QPFilter("daqp").correction(d, G_h, eta, 1.0)
        # the row: c·η_h + G_hᵀ(−d + v) ≥ 0 to rounding (|d| up to ~30)
        assert eta + G_h @ (-d + v_cf) >= -1e-12 * (1 + abs(G_h @ d))
        np.testing.assert_allclose(v_qp, v_cf, rtol=0, atol=1e-9 * (1 + np.abs(v_cf).max()))


# ---------------------------------------------------------------- backends
def test_registry_lists_only_backends_that_import(monkeypatch):
    assert {"osqp", "daqp", "qpsolvers", "cvxpy"} <= set(bk.available_backends())
    monkeypatch.setitem(bk._REGISTRY, "fake", ("no_such_module", "X", "fakepkg", "fake-pkg"))
    assert "fake" not in bk.available_backends()
    with pytest.raises(SolverNotFoundError, match="pip install fake-pkg"):
        bk.backend_class("fake")
    with pytest.raises(UnknownNameError, match="registered"):
        bk.backend_class("nope")


@pytest.mark.parametrize("make", [m for _, m in BACKENDS], ids=BACKEND_IDS)
def test_every_backend_returns_one_result_type(make):
    f = make()
    q = build_qp_batch(
        np.zeros((3, 2)), np.ones((3, 1, 2)), np.array([[-1.0], [-2.0], [5.0]]), 1.0, m_plus=M_PLUS
    )
    qp = stack(q, np.arange(3))
    sol = f.backend.solve(qp, np.arange(3))
    assert isinstance(sol, QPSolution)
    assert sol.x.shape == (3, 2) and sol.status.shape == (3,) and sol.iterations.shape == (3,)
    assert np.all(sol.status == SolveStatus.SOLVED)
    # the rows are (v₁ + v₂)/√2 ≥ 1/√2, 2/√2 (and an inactive one): v = (½, ½), (1, 1), 0
    np.testing.assert_allclose(sol.x, [[0.5, 0.5], [1.0, 1.0], [0.0, 0.0]], atol=1e-5)


# ---------------------------------------------------------------- verification
def _two_row_box():
    """Two rows and a box, solved exactly by DAQP (active-set, exact to rounding)."""
    q = build_qp_batch(
        np.array([[0.3, -0.2, 0.1]]),
        np.array([[[1.0, 0.5, 0.0], [0.0, 1.0, -1.0]]]),
        np.array([[-0.8, -0.5]]),
        1.0,
        m_plus=M_PLUS,
        theta_hat=np.zeros((1, 3)),
        gain=1.0,
        upper=np.array([0.25, 2.0, 2.0]),
        lower=np.array([-2.0, -2.0, -0.1]),
    )
    qp = stack(q, np.array([0]))
    x = QPFilter("daqp").backend.solve(qp, np.array([0])).x
    return qp, x


def test_verification_accepts_the_optimum_and_rejects_other_feasible_points():
    qp, x = _two_row_box()
    ok = lambda y: verify(qp, y, feasibility_tol=1e-9, optimality_tol=1e-9).ok[0]  # noqa: E731
    assert ok(x)
    g = qp.A[0]
    # rows active and a bound active at the optimum: the test covers the general (NNLS) path
    assert np.sum(g @ x[0] - qp.rhs[0] <= 1e-9) >= 1 and np.any(np.isclose(x[0], qp.hi[0]))
    for dx in ([1e-6, 0, 0], [0, 1e-6, 0], [0, 0, -1e-6], [0.1, 0.1, 0.1]):
        y = x + np.array([dx])
        in_box = np.all(y[0] <= qp.hi[0]) and np.all(y[0] >= qp.lo[0])
        feas = np.all(g @ y[0] >= qp.rhs[0]) and in_box
        if feas:  # feasible but not the minimizer: stationarity or complementarity fails
            assert not ok(y), dx
    assert not ok(np.full_like(x, np.nan))
    assert not ok(x - 1e-3)  # infeasible


def test_verification_needs_a_nonnegative_combination_of_active_rows():
    """For one row ĝᵀv ≥ r̂: v = λĝ with λ ≥ 0 and the row active; a v parallel to ĝ but
    longer (row inactive: complementarity fails) or with a part off ĝ is rejected."""
    q = build_qp_batch(
        np.array([[1.0, 0.0]]), np.array([[[1.0, 0.0]]]), np.zeros((1, 1)), 1.0, m_plus=M_PLUS
    )
    qp = stack(q, np.array([0]))
    ok = lambda y: verify(qp, np.array([y]), feasibility_tol=1e-9, optimality_tol=1e-9).ok[0]  # noqa: E731
    assert ok([1.0, 0.0])
    assert not ok([1.0 + 1e-6, 0.0])  # row inactive by 1e-6 with λ > 0
    assert not ok([1.0, 1e-6])  # a part off the row's normal
    assert ok([1.0 + 1e-10, 1e-10])  # within the 1e-9 tolerance


# ---------------------------------------------------------------- quiet
def test_no_backend_prints_in_a_fresh_process():
    """Issue 15, item 3: HiGHS printed its banner once per process (so only a fresh
    process shows it) and OSQP 1.1 "Polishing not needed"; a filter solve with any backend
    writes nothing to stdout."""
    code = textwrap.dedent(
        """
        import sys
        sys.path.insert(0, "tests")
        import numpy as np
        from filter_cases import BACKENDS
        args = (np.array([[1.0, 0.0]]), np.array([[[1.0, 0.5]]]), np.array([[0.0]]), 1.0)
        for _, make in BACKENDS:
            make().solve(*args, m_plus=1e4)
            make(upper=[0.0, 0.0], on_infeasible="slack").solve(
                *args, m_plus=1e4, theta_hat=np.zeros((1, 2)), gain=0.1
            )
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    )
    assert out.stdout == "", out.stdout


def test_osqp_polish_message_is_silenced(capfd):
    """OSQP 1.1 prints "Polishing not needed" from C when it detects no active constraint:
    here, warm-started persistent problems on rows with r̂ just above 1e-10 (seeded: the
    old code printed at two of these states)."""
    rng = np.random.default_rng(0)
    f = QPFilter("osqp")
    for _ in range(100):
        g = rng.standard_normal(4) * 10 ** rng.uniform(-3, 1)
        r = 10 ** rng.uniform(-10.5, -4) * np.linalg.norm(g)
        res = f.solve((g / (g @ g) * r)[None], g[None, None], np.zeros((1, 1)), 1.0, m_plus=M_PLUS)
        assert res.status[0] == FilterStatus.OK
    out, _ = capfd.readouterr()
    assert out == ""


def test_float_and_vectorized_verification_agree():
    """verify() evaluates a few one-row, box-free episodes in Python floats and larger
    batches with numpy: the same conditions, so the same verdicts. Points: the optimum,
    and perturbations along and across the row's normal straddling the tolerance."""
    rng = np.random.default_rng(5)
    k = 400
    G_h = rng.standard_normal((k, 1, 3)) * 10 ** rng.uniform(-3, 1, (k, 1, 1))
    q = build_qp_batch(
        rng.standard_normal((k, 3)), G_h, rng.standard_normal((k, 1)), 1.0, m_plus=M_PLUS
    )
    qp = stack(q, np.arange(k))
    x = np.maximum(qp.rhs[:, 0], 0.0)[:, None] * qp.A[:, 0]  # the optimum r̂⁺·ĝ
    x = x + rng.standard_normal((k, 3)) * 10 ** rng.uniform(-12, -7, (k, 1))
    x[::50] = np.nan
    batch = verify(qp, x, feasibility_tol=1e-9, optimality_tol=1e-9)  # vectorized (k > 4)
    assert 50 < batch.ok.sum() < 350  # both verdicts occur
    for j in range(k):
        one = verify(_take_one(qp, j), x[j : j + 1], feasibility_tol=1e-9, optimality_tol=1e-9)
        assert one.ok[0] == batch.ok[j], j
        # the dot products are summed in another order: the measures agree to rounding
        for a, b in ((one.primal, batch.primal), (one.dual, batch.dual)):
            assert a[0] == b[j] or abs(a[0] - b[j]) <= 1e-12 * (1 + abs(b[j])), j


def _take_one(qp, j):
    from cbf_tune.filters.problem import StackedQP

    return StackedQP(qp.weights, qp.A[j : j + 1], qp.rhs[j : j + 1], None, None, qp.n)


def test_lean_one_row_verdict_is_verifys():
    """The in-loop path's own check (qp._verified_row, a few episodes in floats) gives
    verify()'s verdict on every point: the optimum and perturbations straddling both
    tolerances (the same points as the float/vectorized test above)."""
    from cbf_tune.filters.qp import _verified_row

    rng = np.random.default_rng(6)
    k = 400
    G_h = rng.standard_normal((k, 1, 3)) * 10 ** rng.uniform(-3, 1, (k, 1, 1))
    q = build_qp_batch(
        rng.standard_normal((k, 3)), G_h, rng.standard_normal((k, 1)), 1.0, m_plus=M_PLUS
    )
    qp = stack(q, np.arange(k))
    x = np.maximum(qp.rhs[:, 0], 0.0)[:, None] * qp.A[:, 0]
    x = x + rng.standard_normal((k, 3)) * 10 ** rng.uniform(-12, -7, (k, 1))
    x[::50] = np.nan
    ok = verify(qp, x, feasibility_tol=1e-9, optimality_tol=1e-9).ok
    assert 50 < ok.sum() < 350  # both verdicts occur
    for j in range(k):
        a, rhs = qp.A[j, 0].tolist(), float(qp.rhs[j, 0])
        assert _verified_row(x[j].tolist(), a, rhs, 1e-9, 1e-9) == ok[j], j


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_in_loop_path_gives_the_general_paths_solution(solver):
    """One episode per call (the lean one-row path) and eight in one call (the general
    path: posed and verified with numpy) give the same corrections: bit for bit with DAQP
    (the same call on the same data); OSQP's persistent problems are warm-started from
    different histories, so to its polished accuracy (1e-9 relative, its optimality_tol)."""
    rng = np.random.default_rng(3)
    B, n = 8, 4
    G_J = rng.standard_normal((B, n))
    G_h = rng.standard_normal((B, 1, n))
    eta = rng.standard_normal((B, 1)) - 1.0  # mostly active rows
    batch = QPFilter(solver).solve(G_J, G_h, eta, 1.0, m_plus=M_PLUS)
    one = QPFilter(solver)
    each = np.vstack(
        [one.solve(G_J[b : b + 1], G_h[b : b + 1], eta[b : b + 1], 1.0, m_plus=M_PLUS).v
         for b in range(B)]
    )  # fmt: skip
    assert (batch.status == FilterStatus.OK).all() and batch.active.sum() >= 4
    if solver == "daqp":
        np.testing.assert_array_equal(each, batch.v)
    else:
        np.testing.assert_allclose(each, batch.v, rtol=1e-9, atol=1e-9)

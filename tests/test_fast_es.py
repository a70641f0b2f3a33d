"""Γ-compensated and Newton-based Safe ES: agreement with hand-written loops, gains, validation."""

import numpy as np
import pytest
from reference_fast import reference_fast

from cbf_tune import ESParams
from cbf_tune.core.demod import (
    check_frequencies,
    demod_gain,
    hessian_gain,
    non_resonant_ratios,
)
from cbf_tune.core.fast_es import CompensatedSafeES, NewtonParams, NewtonSafeES, NewtonState
from cbf_tune.errors import NonFiniteError, ParameterError, ShapeError
from cbf_tune.filters import QPFilter

GOAL = np.array([2.0, 1.0, 0.5])


def J_test(th):
    return np.log(1 + np.sum((th - GOAL) ** 2)) + 0.1 * np.sin(th[0])


def h_test(th):
    return 1.0 - th @ th / 4 - 0.2 * np.cos(th[1])


# (4, 5, 7)·2: collision-free for the Hessian demodulation; ω·dt ≤ 0.14
KW = dict(dt=0.01, a=0.05, k=0.05, omega_f=1.0, omegas=[8.0, 10.0, 14.0], c=1.0, m_plus=1e4)
THETA0 = [0.1, 0.2, 0.3]


def _run(es, steps):
    traj = []
    for _ in range(steps):
        th = es.ask()
        st = es.get_state()
        traj.append((th.copy(), st.theta_hat[0].copy(), st.G_J[0].copy()))
        es.tell(J_test(th), h_test(th))
    return traj


def _compare(traj, ref):
    out, _ = ref
    # same floating-point operations up to their order: agreement to 1e-9 over thousands
    # of steps (the differences are rounding, amplified by the closed loop)
    for (th, th_hat, gj), o in zip(traj, out):
        np.testing.assert_allclose(th, o[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(th_hat, o[1], rtol=0, atol=1e-9)
        np.testing.assert_allclose(gj, o[2], rtol=0, atol=1e-8)


def test_compensated_agrees_with_hand_written_loop():
    steps, warm = 3000, 200
    ref = reference_fast(J_test, h_test, THETA0, warmup=warm, steps=steps, **KW)
    es = CompensatedSafeES(ESParams(**KW, warmup_steps=warm), THETA0)
    traj = _run(es, steps)
    _compare(traj, ref)
    # the run moved θ̂ and the filter acted (the test exercises the whole law)
    assert np.linalg.norm(traj[-1][1] - THETA0) > 0.1


#: The paper's estimators with the Euclidean filter: the Newton step of phase A.
DEMOD = dict(estimator="demod", filter_metric="euclidean", max_speed=np.inf)


@pytest.mark.parametrize(
    "extra",
    [
        dict(omega_h=0.5, omega_r=0.5),  # P from the warm-up's estimate, Riccati on
        dict(omega_h=0.5, omega_r=0.2, hessian0=[[2.0, 0.1, 0], [0.1, 1.5, 0], [0, 0, 1.0]]),
        dict(omega_r=0.0, hessian0=[[2.0, 0.0, 0], [0.0, 1.5, 0], [0, 0, 1.0]]),  # fixed P
    ],
)
def test_newton_demod_agrees_with_hand_written_loop(extra):
    steps, warm = 2000, 400
    ref = reference_fast(
        J_test, h_test, THETA0, warmup=warm, steps=steps, newton=True, floor=0.05, kappa=50.0,
        **{**KW, "k": 0.02}, **extra,
    )  # fmt: skip
    par = NewtonParams(**{**KW, "k": 0.02}, warmup_steps=warm, curvature_floor=0.05,
                       max_condition=50.0, **DEMOD, **extra)  # fmt: skip
    es = NewtonSafeES(par, THETA0)
    traj = _run(es, steps)
    _compare(traj, ref)
    assert np.linalg.norm(traj[-1][1] - THETA0) > 0.05


@pytest.mark.parametrize(
    "extra",
    [
        # least squares, Newton metric, the trust region binding early on
        dict(omega_r=0.0, hessian0=[[2.0, 0.1, 0], [0.1, 1.5, 0], [0, 0, 1.0]], max_speed=0.5),
        # least squares with the Hessian fitted too (quadratic model), Riccati on, no cap
        dict(omega_h=0.5, omega_r=0.5, max_speed=np.inf),
        # least squares, the Euclidean filter
        dict(omega_r=0.0, hessian0=np.eye(3).tolist(), filter_metric="euclidean"),
        # the paper's estimators in the Newton metric
        dict(omega_r=0.0, hessian0=np.eye(3).tolist(), estimator="demod"),
    ],
)
def test_newton_agrees_with_hand_written_loop(extra):
    """The default Newton Safe ES (least squares, Newton metric, trust region) against the
    reference, which solves the weighted normal equations afresh at every step."""
    steps, warm = 700, 150
    # k = 0.2, c = 0.1: fast enough that θ̂ reaches the region where the filter acts
    # within 700 steps in every case (asserted below)
    kw = {**KW, "k": 0.2, "c": 0.1}
    opts = {"estimator": "rls", "filter_metric": "newton", "max_speed": 1.0, **extra}
    rest = {k: v for k, v in extra.items() if k not in opts or k in ("hessian0", "omega_h",
                                                                       "omega_r")}  # fmt: skip
    ref = reference_fast(
        J_test, h_test, THETA0, warmup=warm, steps=steps, newton=True, floor=0.05, kappa=50.0,
        **kw, estimator=opts["estimator"], metric=opts["filter_metric"],
        max_speed=opts["max_speed"], **rest,
    )  # fmt: skip
    par = NewtonParams(**kw, warmup_steps=warm, curvature_floor=0.05, max_condition=50.0, **opts)
    es = NewtonSafeES(par, THETA0)
    traj, active = [], []
    for _ in range(steps):
        th = es.ask()
        st = es.get_state()
        traj.append((th.copy(), st.theta_hat[0].copy(), st.G_J[0].copy()))
        active.append(bool(es.tell(J_test(th), h_test(th)).safety_active))
    _compare(traj, ref)
    # the run moved θ̂ and the filter acted (the test exercises the whole law)
    assert np.linalg.norm(traj[-1][1] - THETA0) > 0.05 and any(active)


def test_batched_equals_single_and_state_roundtrip():
    par = NewtonParams(**KW, warmup_steps=50, omega_h=0.5)
    starts = np.array([[0.1, 0.2, 0.3], [0.0, -0.2, 0.1]])
    es_b = NewtonSafeES(par, starts)
    singles = [NewtonSafeES(par, s) for s in starts]
    for _ in range(300):
        th = es_b.ask()
        es_b.tell([J_test(x) for x in th], [h_test(x) for x in th])
        for s in singles:
            x = s.ask()
            s.tell(J_test(x), h_test(x))
    # batching only vectorizes the same arithmetic: equal to rounding
    for b, s in enumerate(singles):
        np.testing.assert_allclose(es_b.theta_hat[b], s.theta_hat, rtol=0, atol=1e-12)
    st = es_b.get_state()
    assert isinstance(st, NewtonState) and st.P_ready
    other = NewtonSafeES(par, starts)
    other.set_state(st)
    for _ in range(50):
        th1, th2 = es_b.ask(), other.ask()
        np.testing.assert_array_equal(th1, th2)
        J = [J_test(x) for x in th1]
        h = [h_test(x) for x in th1]
        es_b.tell(J, h)
        other.tell(J, h)
    np.testing.assert_array_equal(es_b.P, other.P)


def test_qp_filter_gives_the_closed_form_law():
    steps, warm = 1500, 200
    par = ESParams(**KW, warmup_steps=warm)
    a = _run(CompensatedSafeES(par, THETA0), steps)
    b = _run(CompensatedSafeES(par, THETA0, safety_filter=QPFilter("osqp", m_plus_cap=True)), steps)
    # OSQP solves the same one-row QP to its tolerance (eps 1e-10 in QPFilter's fast path)
    np.testing.assert_allclose(a[-1][1], b[-1][1], rtol=0, atol=1e-6)


def test_demodulation_gains_match_frozen_estimates():
    """At k = 0 the estimators average to Γ⊙∇J and Γ_H⊙∇²J on a quadratic (exactly)."""
    g = np.array([0.3, -0.2, 0.5])
    H = np.array([[2.0, 0.4, -0.3], [0.4, 1.0, 0.2], [-0.3, 0.2, 3.0]])
    par = NewtonParams(dt=0.01, a=0.02, k=0.0, omega_f=3.0, omegas=(8.0, 10.0, 14.0), omega_h=3.0,
                       **DEMOD)  # fmt: skip
    es = NewtonSafeES(par, np.zeros(3))
    T0 = 2 * np.pi / 2.0  # the fundamental of (8, 10, 14): 2 rad/s
    n_tr, n_win = 2000, round(10 * T0 / 0.01)
    GJ, HH = [], []
    for i in range(n_tr + n_win):
        th = es.ask()
        if i >= n_tr:
            GJ.append(es.G_J.copy())
            HH.append(es._H[0].copy())
        es.tell(g @ th + 0.5 * th @ H @ th, 1.0)
    # window of 10 whole fundamental periods: ripple averages out to ~1e-3 of the signal
    np.testing.assert_allclose(
        np.mean(GJ, axis=0), demod_gain(par.omegas, 3.0, 0.01) * g, rtol=2e-3
    )
    np.testing.assert_allclose(np.mean(HH, axis=0), hessian_gain(par.omegas, 3.0, 0.01) * H,
                               rtol=5e-3, atol=5e-3)  # fmt: skip


def test_frequency_conditions():
    paper = check_frequencies([5, 7, 11, 13], 0.012)
    assert paper.ok() and not paper.ok(hessian=True)  # 7−5 = 13−11, 5+13 = 7+11, ...
    assert not check_frequencies([5, 7, 12], 0.01).ok()  # 12 = 5 + 7: first-order collision
    assert check_frequencies([4, 5, 7], 0.01).ok(hessian=True)
    assert check_frequencies([1, 2.0], 2.0).aliased  # 2ω·dt ≥ π
    for n in (2, 3, 4):
        r = non_resonant_ratios(n)
        assert check_frequencies(r, 1e-3).ok(hessian=True)
        assert check_frequencies(r, 1e-3).min_gap >= 1 - 1e-9
    assert non_resonant_ratios(3) == (4, 5, 7)
    with pytest.raises(ParameterError, match="collide"):
        NewtonSafeES(NewtonParams(**{**KW, "omegas": [3.0, 5.0, 7.0]}, warmup_steps=10), THETA0)


def test_validation():
    with pytest.raises(ParameterError, match="Riccati"):
        NewtonParams(**KW, omega_r=250.0)
    with pytest.raises(ParameterError, match="hessian0"):
        NewtonSafeES(NewtonParams(**KW), THETA0)  # neither a start Hessian nor a warm-up
    with pytest.raises(ParameterError, match="omega_r = 0"):
        NewtonSafeES(NewtonParams(**KW, warmup_steps=5, omega_r=0.0), THETA0)
    with pytest.raises(ShapeError):
        NewtonSafeES(NewtonParams(**KW, warmup_steps=5), THETA0, initial_hessian=np.eye(2))
    with pytest.raises(TypeError, match="NewtonParams"):
        NewtonSafeES(ESParams(**KW), THETA0)
    with pytest.raises(ParameterError, match="demodulation gain"):
        CompensatedSafeES(ESParams(**{**KW, "omega_f": 60.0}), THETA0)
    es = CompensatedSafeES(ESParams(**KW), THETA0)
    es.tell(1.0, 0.5)
    before = es.get_state()
    with pytest.raises(NonFiniteError):
        es.tell(float("nan"), 0.5)
    np.testing.assert_array_equal(es.get_state().theta_hat, before.theta_hat)
    assert es.step == 1


@pytest.mark.parametrize("cls", [CompensatedSafeES, NewtonSafeES])
def test_shared_constructor_options(cls):
    """The options these controllers share with SafeES are checked by the one base
    constructor: the policy name, the filter's type, a one-row filter with m > 1, and no
    hold of a batch's NaN episode (it raises; the batch does not move)."""
    par = NewtonParams(**KW, warmup_steps=5) if cls is NewtonSafeES else ESParams(**KW)
    with pytest.raises(ParameterError, match="on_nonfinite"):
        cls(par, THETA0, on_nonfinite="skip")
    with pytest.raises(TypeError, match="SafetyFilter"):
        cls(par, THETA0, safety_filter="closed-form")
    with pytest.raises(ParameterError, match="one safety constraint"):
        cls(par, THETA0, n_constraints=2)
    es = cls(par, np.stack([THETA0, THETA0]), on_nonfinite="hold")
    es.tell(np.ones(2), np.full(2, 0.5))
    before = es.get_state()
    with pytest.raises(NonFiniteError):
        es.tell(np.array([1.0, np.nan]), np.full(2, 0.5))
    np.testing.assert_array_equal(es.get_state().theta_hat, before.theta_hat)


def test_newton_is_faster_than_gradient_on_an_ill_conditioned_quadratic():
    """With the true Hessian as P₀, the Newton step converges along the soft direction."""
    H = np.diag([50.0, 0.5])
    x_star = np.array([1.0, 1.0])

    def J(th):
        return 0.5 * (th - x_star) @ H @ (th - x_star)

    def run(es, steps=3000):
        for _ in range(steps):
            th = es.ask()
            es.tell(J(th), 100.0)  # far from any barrier
        return np.linalg.norm(es.theta_hat - x_star)

    x0 = [0.9, 0.0]  # ∇J = (−5, −0.5): the error is almost all along the soft direction
    base = dict(dt=0.01, a=0.01, omega_f=1.0, omegas=(20.0, 25.0), warmup_steps=300)
    # both at about the same speed of θ̂ along ∇J (the design rules' speed limit binds):
    # gradient k = 0.05 (k·ω_f·‖∇J‖/(a·ω_min) = 1.25), Newton with P₀ = H⁻¹ and k = ¼
    # (k·ω_f·∇JᵀP∇J/(‖∇J‖·a·ω_min) = 1.25). Averaged loops: the gradient's soft mode decays
    # as e^{−2.5e-4·2700} ≈ 0.5, Newton's as e^{−2.5e-3·2700} ≈ 1e-3.
    grad = run(CompensatedSafeES(ESParams(**base, k=0.05), x0))
    newton = run(NewtonSafeES(NewtonParams(**base, k=0.25, omega_r=0.0,
                                           hessian0=((50.0, 0.0), (0.0, 0.5))), x0))  # fmt: skip
    assert grad > 0.3
    assert newton < 0.05 * grad

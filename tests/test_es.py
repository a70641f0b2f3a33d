"""Safe ES / Classical ES controllers: agreement with the paper's equations, shapes, bad input."""

import math
import warnings

import numpy as np
import pytest
from reference import reference_run

from cbf_tune import ClassicalES, ESParams, SafeES
from cbf_tune.errors import (
    CBFTuneError,
    CBFTuneWarning,
    NonFiniteError,
    ParameterError,
    ShapeError,
    UnknownOptionError,
)
from cbf_tune.filters import ClosedFormFilter, QPFilter

# A non-quadratic problem whose barrier becomes active (the filter switches on) and
# stays practically safe with these gains: see test_reference_problem_exercises_the_filter.
GOAL = np.array([2.0, 1.0, 0.5])


def J_test(th):
    return np.log(1 + np.sum((th - GOAL) ** 2)) + 0.1 * np.sin(th[0])


def h_test(th):
    return 1.0 - th @ th / 4 - 0.2 * np.cos(th[1])


KW = dict(dt=0.01, a=0.05, k=0.05, omega_f=2.0, omegas=[9.0, 13.0, 17.0], c=1.0, m_plus=1e4)
THETA0 = [0.1, 0.2, 0.3]
STEPS = 4000
WARMUP = 100


@pytest.fixture(scope="module")
def reference_safe():
    return reference_run(J_test, h_test, THETA0, warmup=WARMUP, steps=STEPS, **KW)


def _run(es, steps=STEPS, f=J_test, g=h_test):
    traj = []
    for _ in range(steps):
        th = es.ask()
        traj.append((th.copy(), es.theta_hat, es.G_J, es.eta_J, es.G_h, es.eta_h))
        es.tell(f(th), g(th))
    return traj


def test_reference_problem_exercises_the_filter(reference_safe):
    out, _ = reference_safe
    hs = np.array([o[7] for o in out])
    # the run reaches the barrier (final h small) and stays practically safe (min h > -a)
    assert abs(hs[-1]) < 0.02
    assert hs.min() > -KW["a"]
    assert hs[WARMUP:].max() > 0.2  # and it started well inside


@pytest.mark.parametrize("jit", ["1", "0"], ids=["jit", "vm"])
def test_safe_es_agrees_with_hand_written_loop(reference_safe, jit, monkeypatch):
    """Closed form: the library must reproduce the hand-written loop to rounding.

    The kernel evaluates the same floating-point expressions in the same order, so the
    agreement is exact here; 1e-12 allows a different compiler's rounding.
    """
    monkeypatch.setenv("CBF_TUNE_JIT", jit)
    out, final = reference_safe
    es = SafeES(ESParams(**KW, warmup_steps=WARMUP), THETA0)
    traj = _run(es)
    for i in (0, 1, WARMUP, WARMUP + 1, STEPS // 2, STEPS - 1):
        th, th_hat, G_J, eta_J, G_h, eta_h = traj[i]
        r = out[i]
        np.testing.assert_allclose(th, r[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(th_hat, r[1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(G_J, r[2], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(G_h, r[4], rtol=1e-12, atol=1e-12)
        if i > 0:  # before the first tell the library's η are 0, the loop's already J_0, h_0
            np.testing.assert_allclose(eta_J, r[3], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(eta_h, r[5], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(es.theta_hat, final[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("solver", ["osqp", "daqp", "quadprog"])
def test_safe_es_with_qp_filter_agrees_with_loop(reference_safe, solver):
    """A QP filter gives the closed-form step to ~1e-13 per step; over 4000 steps of a
    stable run the trajectories stay within 1e-9 (measured: about 1e-11)."""
    _, final = reference_safe
    es = SafeES(ESParams(**KW, warmup_steps=WARMUP), THETA0, safety_filter=QPFilter(solver))
    _run(es)
    np.testing.assert_allclose(es.theta_hat, final[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(es.G_h, final[3], rtol=1e-8, atol=1e-9)


def test_classical_es_agrees_with_loop():
    _, final = reference_run(J_test, h_test, THETA0, warmup=WARMUP, steps=STEPS, safe=False, **KW)
    es = ClassicalES(ESParams(**KW, warmup_steps=WARMUP), THETA0)
    for _ in range(STEPS):
        th = es.ask()
        es.tell(J_test(th))
    np.testing.assert_allclose(es.theta_hat, final[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(es.G_J, final[1], rtol=1e-12, atol=1e-12)


def test_classical_penalty_descends_penalized_cost():
    w = 0.3
    _, final = reference_run(
        J_test, h_test, THETA0, warmup=WARMUP, steps=1000, safe=False, penalty=w, **KW
    )
    es = ClassicalES(ESParams(**KW, warmup_steps=WARMUP, penalty=w), THETA0)
    for _ in range(1000):
        th = es.ask()
        es.tell(J_test(th), h_test(th))
    np.testing.assert_allclose(es.theta_hat, final[0], rtol=0, atol=1e-12)
    with pytest.raises(ParameterError, match="needs h"):
        es.tell(1.0)


def test_batched_equals_single():
    """B episodes advance together exactly as B separate controllers."""
    p = ESParams(**KW, warmup_steps=10)
    starts = np.array([[0.1, 0.2, 0.3], [0.5, -0.2, 0.0], [-0.3, 0.1, 0.4]])
    batch = SafeES(p, starts)
    singles = [SafeES(p, s) for s in starts]
    for _ in range(400):
        thb = batch.ask()
        batch.tell(np.array([J_test(t) for t in thb]), np.array([h_test(t) for t in thb]))
        for es in singles:
            th = es.ask()
            es.tell(J_test(th), h_test(th))
    for b, es in enumerate(singles):
        np.testing.assert_allclose(batch.theta_hat[b], es.theta_hat, rtol=0, atol=1e-13)
        np.testing.assert_allclose(batch.G_h[b], es.G_h, rtol=0, atol=1e-12)


def test_first_step_and_warmup_semantics():
    p = ESParams(**KW, warmup_steps=5)
    es = SafeES(p, THETA0)
    np.testing.assert_array_equal(es.ask(), THETA0)  # sin(0) = 0
    info = es.tell(3.0, 0.5)
    assert es.eta_J == pytest.approx(3.0) and es.eta_h == pytest.approx(0.5)
    np.testing.assert_array_equal(es.G_J, 0.0)  # J − η_J = 0 and M(0) = 0 at step 0
    assert info.step == 0 and info.t == 0.0 and not info.adapting
    for _ in range(4):
        th = es.ask()
        es.tell(J_test(th), h_test(th))
    np.testing.assert_array_equal(es.theta_hat, THETA0)  # k = 0 during warm-up
    th = es.ask()
    info = es.tell(J_test(th), h_test(th))
    assert info.adapting and info.step == 5
    assert es.step == 6 and es.t == pytest.approx(6 * KW["dt"])


def test_shapes_single_batch_multi():
    p = ESParams(**KW)
    es = SafeES(p, THETA0)
    assert es.theta_hat.shape == (3,) and es.G_h.shape == (3,) and np.shape(es.eta_h) == ()
    es = SafeES(p, np.zeros((4, 3)))
    es.tell(np.ones(4), np.ones(4))
    assert es.G_J.shape == (4, 3) and es.G_h.shape == (4, 3) and es.eta_h.shape == (4,)
    es = SafeES(p, np.zeros((4, 3)), safety_filter=QPFilter("daqp"))
    es.tell(np.ones(4), np.ones((4, 2)))
    assert es.G_h.shape == (4, 2, 3) and es.eta_h.shape == (4, 2)
    es = SafeES(p, THETA0, safety_filter=QPFilter("daqp"))
    es.tell(1.0, [1.0, 2.0])
    assert es.G_h.shape == (2, 3) and es.eta_h.shape == (2,)


def test_vector_amplitude():
    p = ESParams(**{**KW, "a": [0.05, 0.1, 0.02]})
    es = SafeES(p, THETA0)
    es.tell(1.0, 1.0)
    np.testing.assert_allclose(
        es.ask() - es.theta_hat, [0.05, 0.1, 0.02] * np.sin(np.array(KW["omegas"]) * KW["dt"])
    )


def test_tell_rejects_bad_input_and_keeps_state():
    es = SafeES(ESParams(**KW), THETA0)
    es.tell(1.0, 0.5)
    before = es.get_state()
    for J, h, err in [
        (math.nan, 0.5, NonFiniteError),
        (1.0, math.inf, NonFiniteError),
        (np.array([1.0, 2.0]), 0.5, ShapeError),
        (1.0, np.ones((2, 2)), ShapeError),
        (1.0, [0.5, 0.6], ShapeError),  # m fixed to 1 by the first tell
        ("abc", 0.5, (ShapeError, ValueError)),
    ]:
        with pytest.raises(err):
            es.tell(J, h)
    after = es.get_state()
    assert after.step == before.step
    np.testing.assert_array_equal(after.theta_hat, before.theta_hat)
    np.testing.assert_array_equal(after.G_h, before.G_h)
    batch = SafeES(ESParams(**KW), np.zeros((3, 3)))
    with pytest.raises(ShapeError, match=r"\(3,\)"):
        batch.tell(np.ones(2), np.ones(3))
    with pytest.raises(NonFiniteError, match="index"):
        batch.tell(np.array([1.0, np.nan, 2.0]), np.ones(3))


def test_closed_form_rejects_several_constraints():
    es = SafeES(ESParams(**KW), THETA0)
    with pytest.raises(ParameterError, match="QPFilter"):
        es.tell(1.0, [1.0, 2.0])
    with pytest.raises(ParameterError, match="QPFilter"):
        SafeES(ESParams(**KW), THETA0, n_constraints=2)
    with pytest.raises(ParameterError, match="one safety constraint"):
        ClosedFormFilter().correction(np.ones(3), np.ones((2, 3)), np.ones(2), 1.0)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": -1.0}, "dt"),
        ({"a": 0.0}, "a"),
        ({"a": [0.1, -0.1, 0.1]}, r"a\[1\]"),
        ({"k": -0.1}, "k"),
        ({"omega_f": 0.0}, "omega_f"),
        ({"omegas": [9.0, 9.0, 17.0]}, "distinct"),
        ({"omegas": [9.0, -1.0, 17.0]}, r"omegas\[1\]"),
        ({"omegas": []}, "omegas"),
        ({"c": 0.0}, "c"),
        ({"m_plus": float("nan")}, "m_plus"),
        ({"dt": float("inf")}, "dt"),
        ({"warmup_steps": -1}, "warmup_steps"),
        ({"warmup_steps": 1.5}, "warmup_steps"),
        ({"dt": 0.2}, "aliases"),  # 17 rad/s · 0.2 s = 3.4 >= π
        # issue 10, item 1: the estimators diverge at ω_f·dt >= 2 (2.4 here; 2 exactly too)
        ({"omega_f": 240.0}, "ω_f·dt"),
        ({"omega_f": 200.0}, "ω_f·dt"),
        ({"warmup_steps": math.nan}, "warmup_steps"),
        ({"warmup_steps": math.inf}, "warmup_steps"),
        ({"omegas": [9.0, 9.0 + 1e-12, 17.0]}, "resolvable"),
        ({"omegas": [9.0, 13.0, 13.1]}, "resolvable"),  # 0.1 < 1 % of 13.1
        ({"dt": True}, "dt must be a number"),
        ({"k": "0.05"}, "k must be a number"),
        ({"a": [0.05, True, 0.05]}, r"a\[1\] must be a number"),
        ({"omega_f": "2"}, "omega_f must be a number"),
        ({"omegas": [9.0, "13", 17.0]}, r"omegas\[1\] must be a number"),
        ({"omegas": "9,13,17"}, "sequence"),
        ({"omegas": [[9.0, 13.0, 17.0]]}, "sequence"),
        ({"c": False}, "c must be a number"),
        ({"m_plus": "1e4"}, "m_plus must be a number"),
        ({"penalty": True}, "penalty must be a number"),
        ({"warmup_steps": True}, "warmup_steps"),
    ],
)
def test_esparams_validation(change, match):
    with pytest.raises(ParameterError, match=match):
        ESParams(**{**KW, **change})


def test_esparams_k_zero_allowed_and_coarse_dt_warns():
    ESParams(**{**KW, "k": 0.0})
    with pytest.warns(CBFTuneWarning, match="samples per dither period"):
        ESParams(**{**KW, "dt": 0.1})  # 17·0.1 = 1.7 > 1


def test_esparams_omega_f_dt_warns_above_one():
    """1 < ω_f·dt < 2: stable but the estimators alternate in sign (factor 1 − ω_f·dt < 0)."""
    with pytest.warns(CBFTuneWarning, match="ω_f·dt = 1.5 > 1"):
        ESParams(**{**KW, "omega_f": 150.0})  # 150 · 0.01 = 1.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # exactly 1: no warning
        ESParams(**{**KW, "omega_f": 100.0})


def test_resolvable_frequencies_accept_the_paper_sets():
    """The 1 % criterion keeps every frequency set of the paper and the studies."""
    for om in ([5, 7, 11, 13], [5, 7, 12, 13], [5, 7, 11, 13, 17, 19], [1.0, 1.375, 1.75]):
        ESParams(dt=0.01, a=0.01, k=0.01, omega_f=1.0, omegas=om)
    ESParams(**{**KW, "omegas": [9.0, 13.0, 13.14]})  # 0.14 > 1 % of 13.14


def test_from_mapping_checks_sequences():
    """`--set omegas=7,11` reaches from_mapping as the string '7,11' (issue 10, item 10)."""
    with pytest.raises(ParameterError, match="sequence"):
        ESParams.from_mapping({**KW, "omegas": "9,13,17"})
    with pytest.raises(ParameterError, match="a must be a number"):
        ESParams.from_mapping({**KW, "a": "0.05"})
    p = ESParams.from_mapping({**KW, "omegas": np.array([9.0, 13.0, 17.0]), "a": [0.1] * 3})
    assert p.omegas == (9.0, 13.0, 17.0) and p.a == (0.1, 0.1, 0.1)
    assert ESParams.from_mapping({**KW, "omegas": 9.0}).omegas == (9.0,)


def test_frequency_count_checked_by_controller():
    with pytest.raises(ParameterError, match="3 frequencies but there are 4"):
        SafeES(ESParams(**KW), np.zeros(4))
    with pytest.raises(ParameterError, match="3 amplitudes"):
        SafeES(ESParams(**{**KW, "a": [0.1, 0.1, 0.1]}), np.zeros(4))


def test_errors_share_one_hierarchy_and_builtins():
    with pytest.raises(CBFTuneError):
        ESParams(**{**KW, "dt": 0})
    with pytest.raises(ValueError):
        ESParams(**{**KW, "dt": 0})
    with pytest.raises(UnknownOptionError, match="valid ES parameters are"):
        ESParams.from_mapping({**KW, "gain": 1})
    with pytest.raises(TypeError):
        ESParams.from_mapping({**KW, "gain": 1})
    with pytest.raises(TypeError):
        SafeES(ESParams(**KW), THETA0, filter="qp")  # unknown keyword


def test_theta0_validation():
    with pytest.raises(ShapeError):
        SafeES(ESParams(**KW), np.zeros((2, 2, 3)))
    with pytest.raises(NonFiniteError):
        SafeES(ESParams(**KW), [0.0, np.nan, 0.0])
    with pytest.raises(TypeError, match="ESParams"):
        SafeES(dict(KW), THETA0)


def test_state_roundtrip_continues_identically():
    p = ESParams(**KW, warmup_steps=20)
    a, b = SafeES(p, THETA0), SafeES(p, THETA0)
    for _ in range(200):
        th = a.ask()
        a.tell(J_test(th), h_test(th))
    b.set_state(a.get_state())
    for _ in range(200):
        for es in (a, b):
            th = es.ask()
            es.tell(J_test(th), h_test(th))
    np.testing.assert_array_equal(a.theta_hat, b.theta_hat)


def test_classical_es_converges_on_quadratic():
    """Classical ES on J = ‖θ − g‖²: θ̂ → g within O(a²)-bias + dither-ripple, here 1e-2."""
    g = np.array([0.3, -0.2])
    p = ESParams(dt=0.01, a=0.02, k=0.05, omega_f=2.0, omegas=[7.0, 11.0], warmup_steps=100)
    es = ClassicalES(p, [1.0, 0.5])
    for _ in range(6000):
        th = es.ask()
        es.tell(float(np.sum((th - g) ** 2)))
    assert np.linalg.norm(es.theta_hat - g) < 1e-2


def test_safe_es_practically_safe_on_teaching_problem():
    """Safe ES on the quadratic teaching plant: practically safe, and ends near θ*_c.

    The measured h includes the dither: h(θ̂ + S) = h(θ̂) − nᵀS, and |nᵀS| ≤ ‖n‖₁·a = √2·a,
    so at the barrier the measured h dips to −√2·a; the practical-safety claim is that the
    centre θ̂ stays safe up to a small O(a²) + O(k) margin (0.005 here; measured 0.0006).
    """
    from cbf_tune.plants.quadratic import QuadraticPlant, constrained_optimum

    plant = QuadraticPlant()
    p = ESParams(dt=0.01, a=0.05, k=0.05, omega_f=2.0, omegas=[7.0, 11.0], warmup_steps=100)
    es = SafeES(p, plant.default)
    h_meas, h_centre = np.inf, np.inf
    for _ in range(8000):
        m = plant.measure(es.ask())
        es.tell(float(m.J), m.h)
        h_meas = min(h_meas, float(m.h[0]))
        h_centre = min(h_centre, float(plant.values(es.theta_hat)[1][0]))
    theta_c, _ = constrained_optimum()
    assert h_meas > -np.sqrt(2) * p.a - 0.005
    assert h_centre > -0.005
    assert np.linalg.norm(es.theta_hat - theta_c) < 0.01  # measured 2e-4


def test_classical_es_ignores_several_safety_metrics():
    """Classical ES validates h but ignores it, whatever m is (regression: m was fixed to 1)."""
    es = ClassicalES(ESParams(**KW), THETA0)
    for _ in range(3):
        es.tell(1.0, [0.5, 0.7])
    assert es.step == 3

"""Safe ES / Classical ES controllers: agreement with the paper's equations, shapes, bad input."""

import dataclasses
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
    SolverError,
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
        ("abc", 0.5, ShapeError),  # issue 10, item 10: was a raw ValueError
        (1.0, "abc", ShapeError),
        (None, 0.5, ShapeError),
        (True, 0.5, ShapeError),  # a bool is not a measurement
        (1.0, [0.5, "x"], ShapeError),
        ([[1.0], [2.0, 3.0]], 0.5, ShapeError),  # ragged
    ]:
        with pytest.raises(err):
            es.tell(J, h)
    after = es.get_state()
    assert after.step == before.step
    np.testing.assert_array_equal(after.theta_hat, before.theta_hat)
    np.testing.assert_array_equal(after.G_h, before.G_h)
    batch = SafeES(ESParams(**KW), np.zeros((3, 3)), on_nonfinite="stop")
    with pytest.raises(ShapeError, match=r"\(3,\)"):
        batch.tell(np.ones(2), np.ones(3))
    with pytest.raises(NonFiniteError, match="index"):
        batch.tell(np.array([1.0, np.nan, 2.0]), np.ones(3))
    assert batch.step == 0 and batch.n_constraints is None
    with pytest.raises(ParameterError, match="on_nonfinite"):
        SafeES(ESParams(**KW), THETA0, on_nonfinite="skip")


class _Raising(ClosedFormFilter):
    """A filter solved outside the kernel that fails on chosen calls."""

    def __init__(self, fail_on: set[int]):
        super().__init__()
        self.calls, self.fail_on = 0, fail_on

    def solve(self, *args, **kwargs):
        self.calls += 1
        if self.calls in self.fail_on:
            raise SolverError("backend crashed")
        return super().solve(*args, **kwargs)


def _state_equal(a, b):
    assert a.step == b.step and a.initialized == b.initialized
    for name in ("theta_hat", "G_J", "eta_J", "G_h", "eta_h"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("fail_on", [{1}, {3}], ids=["first tell", "fourth tell"])
def test_rejected_tell_leaves_everything_untouched(fail_on):
    """Issue 10, item 2: the filter raising (first tell or later) leaves no trace: η_J, η_h,
    m, the step are as before, and the run goes on exactly as one that never failed."""
    filt = _Raising(fail_on)
    es = SafeES(ESParams(**KW), THETA0, safety_filter=filt)
    ref = SafeES(ESParams(**KW), THETA0, safety_filter=_Raising(set()))
    es._mode = ref._mode = "external"  # the correction computed by the filter object
    for _ in range(6):
        th = es.ask()
        before = es.get_state()
        m_before = es.n_constraints
        try:
            es.tell(J_test(th), h_test(th))
        except SolverError:
            _state_equal(es.get_state(), before)
            assert es.n_constraints == m_before
            np.testing.assert_array_equal(es.ask(), th)
            es.tell(J_test(th), h_test(th))  # the same measurement, told again
        ref.tell(J_test(th), h_test(th))
        _state_equal(es.get_state(), ref.get_state())


def test_set_state_validates():
    """Issue 10, item 3: set_state refuses a bad state and keeps the controller as it was."""
    es = SafeES(ESParams(**KW), np.zeros((2, 3)))
    es.tell(np.ones(2), np.ones(2))
    good = es.get_state()
    bad_G_h = good.G_h.copy()
    bad_G_h[0, 0, 1] = np.nan
    for change, err, match in [
        (dict(G_h=bad_G_h), NonFiniteError, "state.G_h"),
        (dict(step=-1), ParameterError, "state.step"),
        (dict(step=2.5), ParameterError, "state.step"),
        (dict(theta_hat=np.zeros((3, 3))), ShapeError, "state.theta_hat"),
        (dict(G_J=np.zeros((2, 4))), ShapeError, "state.G_J"),
        (dict(eta_J=np.zeros(3)), ShapeError, "state.eta_J"),
        (dict(G_h=np.zeros((2, 3))), ShapeError, "state.G_h"),
        (dict(G_h=np.zeros((2, 2, 3)), eta_h=np.zeros((2, 2))), ShapeError, "2 safety metric"),
        (dict(eta_h=np.zeros((2, 2))), ShapeError, "state.eta_h"),
        (dict(eta_J=np.array([1.0, np.inf])), NonFiniteError, "state.eta_J"),
        (dict(initialized="yes"), ParameterError, "initialized"),
        (dict(pending=np.ones(3, dtype=bool)), ShapeError, "pending"),
    ]:
        with pytest.raises(err, match=match):
            es.set_state(dataclasses.replace(good, **change))
        _state_equal(es.get_state(), good)
    with pytest.raises(ParameterError, match="ESState"):
        es.set_state({"step": 0})
    two = dataclasses.replace(good, G_h=np.zeros((2, 2, 3)), eta_h=np.zeros((2, 2)))
    with pytest.raises(ParameterError, match="QPFilter"):  # m not fixed yet: the filter decides
        SafeES(ESParams(**KW), np.zeros((2, 3))).set_state(two)
    es.set_state(good)
    _state_equal(es.get_state(), good)


def _batch_run(es, steps, poison):
    """Run a 3-episode batch; ``poison(i)`` gives the episodes whose J is NaN at step i.
    Returns each step's StepInfo and the state before it."""
    infos, states = [], []
    for i in range(steps):
        thb = es.ask()
        J = np.array([J_test(t) for t in thb])
        h = np.array([h_test(t) for t in thb])
        J[list(poison(i))] = np.nan
        states.append(es.get_state())
        infos.append(es.tell(J, h))
    return infos, states


@pytest.mark.parametrize("first", [False, True], ids=["mid-run", "at the first tell"])
def test_nonfinite_episode_is_held_and_the_others_go_on(first):
    """Issue 10, item 4: a NaN from episode 1 holds that episode (θ̂ and its estimators
    frozen, the measurement unused); episodes 0 and 2 are exactly as if alone."""
    p = ESParams(**KW, warmup_steps=10)
    starts = np.array([[0.1, 0.2, 0.3], [0.5, -0.2, 0.0], [-0.3, 0.1, 0.4]])
    bad = range(40) if first else range(200, 240)
    es = SafeES(p, starts)
    infos, states = _batch_run(es, 400, lambda i: [1] if i in bad else [])
    for b in (0, 2):
        alone = SafeES(p, starts[b])
        _run(alone, 400)
        np.testing.assert_array_equal(es.theta_hat[b], alone.theta_hat)
        np.testing.assert_array_equal(es.G_h[b], alone.G_h)
    held = np.array([info.nonfinite for info in infos])
    assert held[:, 1].tolist() == [i in bad for i in range(400)]
    assert not held[:, [0, 2]].any()
    # while held, episode 1 did not move: its state after the bad steps is the one before
    before, after = states[bad[0]], states[bad[-1] + 1]
    for name in ("theta_hat", "G_J", "G_h"):
        np.testing.assert_array_equal(getattr(after, name)[1], getattr(before, name)[1])
    assert not np.any([infos[i].correction[1] for i in bad])
    if first:  # its estimators start at its first finite measurement, as a late start
        assert after.pending.tolist() == [False, True, False] and after.eta_J[1] == 0.0
        assert states[bad[-1] + 2].pending is None
        k = bad[-1] + 1  # η_J ← J_k, and the Euler step keeps it: η_J + dt·ω_f·(J_k − η_J)
        th = after.theta_hat[1] + KW["a"] * np.sin(np.array(KW["omegas"]) * k * KW["dt"])
        # 1e-12: the kernel's sin and numpy's may differ in the last bit
        assert states[k + 1].eta_J[1] == pytest.approx(J_test(th), rel=1e-12)
    else:
        assert after.pending is None and after.eta_J[1] == before.eta_J[1]
    assert np.isfinite(es.theta_hat).all() and np.isfinite(es.G_J).all()
    assert np.any(es.theta_hat[1] != starts[1])  # and it went on afterwards


def test_held_state_round_trips_and_classical_holds_too():
    p = ESParams(**KW, warmup_steps=10)
    es = SafeES(p, np.zeros((3, 3)))
    _batch_run(es, 5, lambda i: [2])
    assert es.get_state().pending.tolist() == [False, False, True]
    copy = SafeES(p, np.zeros((3, 3)))
    copy.set_state(es.get_state())
    _batch_run(es, 5, lambda i: [])
    _batch_run(copy, 5, lambda i: [])
    _state_equal(es.get_state(), copy.get_state())
    cl = ClassicalES(p, np.zeros((3, 3)))
    infos = []
    for _ in range(30):
        thb = cl.ask()
        J = np.array([J_test(t) for t in thb])
        J[0] = np.inf
        infos.append(cl.tell(J))
    assert all(info.nonfinite.tolist() == [True, False, False] for info in infos)
    np.testing.assert_array_equal(cl.theta_hat[0], 0.0)
    assert np.isfinite(cl.G_J).all() and np.any(cl.theta_hat[1] != 0.0)
    with pytest.raises(NonFiniteError):
        ClassicalES(p, np.zeros((3, 3)), on_nonfinite="stop").tell(np.array([1, np.nan, 1]))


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

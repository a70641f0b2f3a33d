"""The trust region and the dither margin (cbf_tune.core.trust) in every controller.

The paper's law must stay exactly reachable with both off; with them on, the library
must agree with the hand-written reference loop (tests/reference.py), which implements
them independently.
"""

import math

import numpy as np
import pytest
from reference import reference_run
from test_es import KW, STEPS, THETA0, WARMUP, J_test, h_test

from cbf_tune import ClassicalES, ESParams, SafeES
from cbf_tune.core.demod import demod_gain
from cbf_tune.core.fast_es import CompensatedSafeES, NewtonSafeES
from cbf_tune.core.newton import NewtonParams
from cbf_tune.core.trust import cap_step, dither_margin
from cbf_tune.errors import ParameterError
from cbf_tune.filters import QPFilter

# the reference problem's steps are 0.4e-3 (median) to 1.4e-3 (largest) long after the
# warm-up (measured with tests/reference.py), so this radius is hit often
RHO = 3e-4
#: SafeES weighs the paper's G_h (≈ Γ⊙∇h) by a ⊘ Γ in the dither margin
MW = KW["a"] / demod_gain(np.array(KW["omegas"]), KW["omega_f"], KW["dt"])


def _run(es, steps=STEPS):
    th_hats, infos, hs = [es.theta_hat], [], []
    for _ in range(steps):
        th = es.ask()
        hv = h_test(th)
        infos.append(es.tell(J_test(th), hv))
        th_hats.append(es.theta_hat)
        hs.append(hv)
    return np.array(th_hats), infos, np.array(hs)


def _steps(th_hats):
    return np.linalg.norm(np.diff(th_hats, axis=0), axis=1)


@pytest.mark.parametrize("jit", ["1", "0"], ids=["jit", "vm"])
def test_cap_off_is_the_papers_law_exactly(jit, monkeypatch):
    """trust_radius = inf and dither_margin = 0, set explicitly: the hand-written loop of
    the paper's law to rounding (1e-12, as in test_es: the same expressions in the same
    order, so in practice bit for bit)."""
    monkeypatch.setenv("CBF_TUNE_JIT", jit)
    _, final = reference_run(J_test, h_test, THETA0, warmup=WARMUP, steps=STEPS, **KW)
    p = ESParams(**KW, warmup_steps=WARMUP, trust_radius=math.inf, dither_margin=0.0)
    es = SafeES(p, THETA0)
    _, infos, _ = _run(es)
    np.testing.assert_allclose(es.theta_hat, final[0], rtol=0, atol=1e-12)
    assert not any(i.capped for i in infos)


@pytest.mark.parametrize("jit", ["1", "0"], ids=["jit", "vm"])
def test_cap_matches_reference_and_bounds_every_step(jit, monkeypatch):
    monkeypatch.setenv("CBF_TUNE_JIT", jit)
    out, final = reference_run(
        J_test, h_test, THETA0, warmup=WARMUP, steps=STEPS, trust_radius=RHO, **KW
    )
    free = _steps(np.array([o[1] for o in reference_run(
        J_test, h_test, THETA0, warmup=WARMUP, steps=STEPS, **KW)[0]]))  # fmt: skip
    assert free.max() > 2 * RHO  # without the cap, steps are longer than the radius
    es = SafeES(ESParams(**KW, warmup_steps=WARMUP, trust_radius=RHO), THETA0)
    th_hats, infos, _ = _run(es)
    # the cap is σ·Δ with σ = ρ/‖Δ‖: its length is ρ up to a few ulps of ρ
    assert _steps(th_hats).max() <= RHO * (1 + 1e-12) + 1e-14
    # rounding of the same expressions (1e-12 as above); the capped trajectory is a
    # different one from the free trajectory, so this also checks the cap is the reference's
    np.testing.assert_allclose(es.theta_hat, final[0], rtol=0, atol=1e-12)
    n_capped = sum(bool(i.capped) for i in infos)
    ref_capped = int(
        (_steps(np.array([o[1] for o in out] + [final[0]])) >= RHO * (1 - 1e-12)).sum()
    )
    assert n_capped == ref_capped > 100


def test_dither_margin_matches_reference_and_keeps_the_measured_h_up():
    """κ = 1: the measured h (at θ̂ + dither) stays ≥ 0 on the reference problem, where the
    paper's law measures h down to −0.025 (measured: −0.0248 vs +0.0275)."""
    _, final = reference_run(
        J_test,
        h_test,
        THETA0,
        warmup=WARMUP,
        steps=STEPS,
        dither_margin=1.0,
        margin_weights=MW,
        **KW,
    )
    es = SafeES(ESParams(**KW, warmup_steps=WARMUP, dither_margin=1.0), THETA0)
    _, _, hs = _run(es)
    np.testing.assert_allclose(es.theta_hat, final[0], rtol=0, atol=1e-12)
    assert hs.min() > 0.0
    paper = SafeES(ESParams(**KW, warmup_steps=WARMUP), THETA0)
    _, _, hs0 = _run(paper)
    assert hs0.min() < -0.01
    # an allowance δ: the barrier is loosened by δ (never beyond the paper's) and the
    # library still agrees with the reference loop
    _, final = reference_run(
        J_test, h_test, THETA0, warmup=WARMUP, steps=STEPS, dither_margin=1.0,
        dip_allowance=0.01, margin_weights=MW, **KW,
    )  # fmt: skip
    es = SafeES(ESParams(**KW, warmup_steps=WARMUP, dither_margin=1.0, dip_allowance=0.01), THETA0)
    _, _, hs1 = _run(es)
    np.testing.assert_allclose(es.theta_hat, final[0], rtol=0, atol=1e-12)
    assert hs0.min() < hs1.min() < hs.min()


def test_qp_filter_gets_the_tightened_barrier_and_the_cap():
    """The QP path (filter outside the compiled step) applies the same margin and cap: it
    agrees with the closed form to the QP's accuracy (1e-9 over the run, as test_es)."""
    p = ESParams(**KW, warmup_steps=WARMUP, dither_margin=1.0, trust_radius=RHO)
    a = SafeES(p, THETA0)
    b = SafeES(p, THETA0, safety_filter=QPFilter("osqp"))
    _run(a)
    _, infos, _ = _run(b)
    np.testing.assert_allclose(b.theta_hat, a.theta_hat, rtol=0, atol=1e-9)
    assert sum(bool(i.capped) for i in infos) > 100


def test_classical_and_penalty_are_capped():
    for penalty in (0.0, 0.5):
        p = ESParams(**KW, warmup_steps=WARMUP, penalty=penalty, trust_radius=RHO)
        th_hats, infos, _ = _run(ClassicalES(p, THETA0))
        assert _steps(th_hats).max() <= RHO * (1 + 1e-12) + 1e-14
        assert sum(bool(i.capped) for i in infos) > 100
        free, _, _ = _run(ClassicalES(p.replace(trust_radius=math.inf), THETA0))
        assert _steps(free).max() > 2 * RHO


@pytest.mark.parametrize("cls", [CompensatedSafeES, NewtonSafeES])
def test_numpy_controllers_are_capped(cls):
    P = NewtonParams if cls is NewtonSafeES else ESParams
    # non-resonant frequencies for the Newton Hessian estimate (9, 13, 17 collide)
    kw = {**KW, "omegas": [9.0, 13.0, 19.0]} if cls is NewtonSafeES else KW
    p = P(**kw, warmup_steps=WARMUP, trust_radius=RHO)
    th_hats, infos, _ = _run(cls(p, THETA0), steps=1500)
    assert _steps(th_hats).max() <= RHO * (1 + 1e-12) + 1e-14
    assert sum(bool(i.capped) for i in infos) > 10
    free, _, _ = _run(cls(p.replace(trust_radius=math.inf), THETA0), steps=1500)
    assert _steps(free).max() > RHO


def test_batched_cap_is_per_episode():
    th0 = np.array([THETA0, THETA0])
    p = ESParams(**KW, warmup_steps=WARMUP, trust_radius=RHO)
    es = SafeES(p, th0)
    for _ in range(WARMUP + 50):
        th = es.ask()
        info = es.tell(np.array([J_test(t) for t in th]), np.array([h_test(t) for t in th]))
    assert info.capped.shape == (2,)


def test_helpers():
    step = np.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    capped, hit = cap_step(step, 1.0)
    np.testing.assert_allclose(capped, [[0.6, 0.8], [0.3, 0.4], [0.0, 0.0]], rtol=1e-15)
    assert hit.tolist() == [True, False, False]
    same, hit = cap_step(step, math.inf)
    assert same is step and not hit.any()
    Gh = np.array([[[1.0, -2.0]]])
    np.testing.assert_allclose(dither_margin(Gh, np.array([0.1, 0.2]), 2.0), [[1.0]])
    np.testing.assert_allclose(dither_margin(Gh, np.array([0.1, 0.2]), 2.0, 0.25), [[0.75]])
    np.testing.assert_allclose(dither_margin(Gh, np.array([0.1, 0.2]), 2.0, 5.0), [[0.0]])
    assert dither_margin(Gh, np.array([0.1, 0.2]), 0.0) == 0.0


@pytest.mark.parametrize(
    "change",
    [
        {"trust_radius": 0.0},
        {"trust_radius": -1.0},
        {"trust_radius": math.nan},
        {"trust_radius": True},
        {"trust_radius": "1"},
        {"dither_margin": -0.1},
        {"dither_margin": math.inf},
        {"dip_allowance": -1.0},
    ],
)
def test_params_validate_cap_and_margin(change):
    with pytest.raises(ParameterError, match=next(iter(change))):
        ESParams(**KW, **change)


def test_params_round_trip():
    p = ESParams(**KW, trust_radius=0.01, dither_margin=1.0, dip_allowance=0.01)
    assert ESParams.from_mapping(p.to_dict()) == p
    assert ESParams(**KW).trust_radius == math.inf

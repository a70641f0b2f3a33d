"""Γ compensation and Theorem 2's rate (issue 11): the controlled loop of the tuning study,
the estimator's exact response R_i, and the two corrections of CompensatedSafeES.

All on the teaching plant ``quadratic`` (J = ‖θ − (2, 2)‖², h linear), noise-free."""

from __future__ import annotations

import numpy as np
import pytest
from cbf_tune.comparisons.studies.tuning.gamma import (
    AVERAGED,
    Effects,
    controlled_loop,
    decay_rate,
    fit_rate,
    ripple_rate,
)

from cbf_tune import ESParams, SafeES, default_params, make_plant, tune
from cbf_tune.core.decoding import min_response, unit_response
from cbf_tune.core.demod import demod_gain
from cbf_tune.core.fast_es import CompensatedSafeES
from cbf_tune.errors import ParameterError
from cbf_tune.filters import law

COMMON = dict(dt=0.01, a=0.05, k=0.03, omega_f=7.0, c=1.0, warmup_steps=250)
CLOSE = ESParams(**COMMON, omegas=(7.0, 11.0))  # |ω₁ − ω₂| = 4 < ω_f
FAR = ESParams(**COMMON, omegas=(7.0, 40.0))


@pytest.fixture(scope="module")
def plant():
    return make_plant("quadratic")


def _ratio(plant, par, steps, **kw) -> float:
    res = tune(plant, CompensatedSafeES(par, plant.default, **kw), steps, progress=False,
               record_exact=True)  # fmt: skip
    return decay_rate(res)[0] / (par.c * par.k * par.omega_f)


def test_controlled_loop_with_every_effect_is_the_controllers(plant):
    """Every effect on, the rebuilt loop is SafeES / CompensatedSafeES. Tolerance 1e-9: the
    two differ only in the summation order of the dot products (law module docstring, a
    few ulps a step); measured 2e-13 over 1,500 steps."""
    steps = 1500
    run = controlled_loop(plant, FAR, plant.default, steps, [Effects(), Effects()], [False, True])
    for b, cls in enumerate((SafeES, CompensatedSafeES)):
        res = tune(plant, cls(FAR, plant.default), steps, progress=False, record_exact=True)
        assert np.abs(res.h_exact[:, 0, 0] - run.h[:, b]).max() < 1e-9
        assert (res.safety_active[:, 0] == run.active[:, b]).all()


def test_averaged_compensated_rate_is_theorem_2s(plant):
    """Averaged estimates divided by Γ are the exact gradients; on a linear barrier the
    active law then gives h_{i+1} = (1 − c·g)·h_i exactly (g = dt·k·ω_f), so the fitted rate
    is −ln(1 − c·g)/dt to rounding (1e-9 relative). Uncompensated, the averaged loop decays
    faster by more than 25 % (the issue's premise; measured 1.48× and 1.71×)."""
    for par in (FAR, CLOSE):
        run = controlled_loop(plant, par, plant.default, 2000, [AVERAGED] * 2, [False, True])
        comp = fit_rate(run.t, run.h[:, 1], run.active[:, 1])[0]
        g = par.dt * par.k * par.omega_f
        assert comp == pytest.approx(-np.log(1 - par.c * g) / par.dt, rel=1e-9)
        raw = fit_rate(run.t, run.h[:, 0], run.active[:, 0])[0]
        assert raw > 1.25 * par.c * par.k * par.omega_f


def test_averaged_law_step_matches_the_derivation(plant):
    """The module docstring's averaged rate: with G_J = Γ⊙∇J, G_h = Γ⊙∇h, η = h (active),
    ∇hᵀ(v − G_J) = −c·h·(∇hᵀΓ∇h)/(∇hᵀΓ²∇h) + T, T = −∇hᵀΓ∇J + (∇hᵀΓ∇h)(∇JᵀΓ²∇h)/(∇hᵀΓ²∇h).
    Exact algebra: 1e-12 relative to the terms' size."""
    gam = demod_gain(CLOSE.frequencies(2), CLOSE.omega_f, CLOSE.dt)
    rng = np.random.default_rng(3)
    th = rng.uniform(-2, 0, size=(20, 2))
    ex = plant.exact(th)
    gJ, gh, h = ex.grad_J, ex.grad_h[:, 0], ex.h[:, 0]
    v, A = law.correction(gam * gJ, gam * gh, h, 1.0, 1e4)
    assert (A > 0).all()
    lhs = np.einsum("bi,bi->b", gh, v - gam * gJ)
    q1 = np.einsum("bi,bi->b", gh, gam * gh)
    q2 = np.einsum("bi,bi->b", gh, gam**2 * gh)
    tilt = -np.einsum("bi,bi->b", gh, gam * gJ) + q1 * np.einsum("bi,bi->b", gJ, gam**2 * gh) / q2
    rhs = -h * q1 / q2 + tilt
    assert np.allclose(lhs, rhs, rtol=1e-12, atol=1e-12 * np.abs(tilt).max())


def test_unit_response_decodes_a_linear_signal_exactly(plant):
    """With k = 0, the paper's G_h of the linear barrier is R_i·∇h exactly (linearity of the
    estimator), so instantaneous decoding returns ∇h to rounding (1e-10), while dividing
    by Γ leaves the ripple (more than 0.1 of ‖∇h‖ = 1 at some step for ω_f = 7)."""
    par = ESParams(**{**COMMON, "k": 0.0, "warmup_steps": 100}, omegas=(7.0, 40.0))
    inst = CompensatedSafeES(par, plant.default, decoding="instantaneous")
    mean = CompensatedSafeES(par, plant.default)
    gh = plant.exact(plant.default).grad_h[0]
    R = unit_response(par, 2, 400)
    err_i, err_m = [], []
    for i in range(400):
        for c in (inst, mean):
            m = plant.measure(c.ask())
            c.tell(m.J, m.h)
        assert np.allclose(np.ravel(inst.G_h), R[i + 1][0] @ gh, atol=1e-12)
        if i >= 100:
            err_i.append(np.abs(inst.estimates()[1][0, 0] - gh).max())
            err_m.append(np.abs(mean.estimates()[1][0, 0] - gh).max())
    assert max(err_i) < 1e-10
    assert max(err_m) > 0.1


def test_mean_of_the_response_is_gamma():
    """R_i's mean over the dither is diag Γ (demod_gain): averaged over 200 s the ripple's
    mean is below 1e-3 (its slowest beat, 2ω₁ − ... ≥ 7 rad/s, averages to O(1/(T·gap)))."""
    R = np.array([r for r, _ in unit_response(FAR, 2, 20_000)[500:]])
    gam = demod_gain(FAR.frequencies(2), FAR.omega_f, FAR.dt)
    assert np.allclose(R.mean(axis=0), np.diag(gam), atol=1e-3)


def test_close_frequencies_are_refused():
    """ω_f = 7 above |ω₁ − ω₂| = 4: R_i comes within 0.014 of singular, so both corrections
    are refused with an error naming the fix; the far pair (σ_min 0.15) is accepted."""
    assert min_response(CLOSE, 2) < 0.05 < min_response(FAR, 2)
    for kw in ({"decoding": "instantaneous"}, {"track_reference": True}):
        with pytest.raises(ParameterError, match="lower ω_f"):
            CompensatedSafeES(CLOSE, [-1.5, -1.0], **kw)
        CompensatedSafeES(FAR, [-1.5, -1.0], **kw)
    with pytest.raises(ParameterError, match="decoding must be"):
        CompensatedSafeES(FAR, [-1.5, -1.0], decoding="exact")


def test_state_round_trip_with_both_corrections(plant):
    """get_state/set_state mid-run: the restored controller (R_i recomputed from the step
    count) continues bit for bit like the original."""
    kw = {"decoding": "instantaneous", "track_reference": True}
    a = CompensatedSafeES(FAR, plant.default, **kw)
    for _ in range(400):
        m = plant.measure(a.ask())
        a.tell(m.J, m.h)
    b = CompensatedSafeES(FAR, plant.default, **kw)
    b.set_state(a.get_state())
    for _ in range(200):
        for c in (a, b):
            m = plant.measure(c.ask())
            c.tell(m.J, m.h)
    assert np.array_equal(a.theta_hat, b.theta_hat)


def test_both_corrections_give_theorem_2s_rate(plant):
    """The Must-show on ω = 7, 40, ω_f = 7 (Γ = 0.50, 1.00): plain compensation is outside
    25 % of c·k·ω_f (measured 0.59 at 2,000 steps), both corrections within 5 % (measured
    1.001; 5 % leaves room for the Euler factor −ln(1 − c·g)/(c·g) = 1.001 and the O(a)
    curvature of J the decoding does not remove)."""
    assert abs(_ratio(plant, FAR, 2000) - 1) > 0.25
    both = _ratio(plant, FAR, 2000, decoding="instantaneous", track_reference=True)
    assert abs(both - 1) < 0.05


def test_ripple_rate_predicts_the_demodulation_bias(plant):
    """With the moving reference (motion ripple removed), compensated SafE ES decays at
    ⟨ρ⟩·c·k·ω_f, ⟨ρ⟩ computed from the design constants alone: plant defaults ⟨ρ⟩ = 1.12
    against measured 1.11. Tolerance 0.03: the prediction neglects the filter's
    switching, the lag and J's curvature (measured gap 0.008); ⟨ρ⟩ = 1 (no bias) would fail."""
    par = default_params(plant)
    rho = ripple_rate(par, plant.exact(plant.default).grad_h[0])
    assert rho > 1.05
    assert _ratio(plant, par, 4000, track_reference=True) == pytest.approx(rho, abs=0.03)

"""The gain designer: the rules' formulas, the probe estimators, a designed run end to end."""

import math
import tomllib

import numpy as np
import pytest
from cbf_tune.comparisons.studies.steering import detuned_start
from cbf_tune.plants.steering import SteeringPlant
from hypothesis import given
from hypothesis import strategies as st

from cbf_tune import ESParams, make_plant, tune
from cbf_tune.core.fast_es import CompensatedSafeES
from cbf_tune.core.scaling import ScaledController, Scaling
from cbf_tune.design import DesignLimits, averaged_run, design_from_model, evaluate, hessians
from cbf_tune.design.probe import (
    ProbeModel,
    design_from_probe,
    estimate_from_record,
    estimate_probe,
    significant,
    simulate_probe,
)
from cbf_tune.design.rules import dip_room, dither_dip, max_amplitude
from cbf_tune.errors import ParameterError


@given(st.floats(0.01, 1.9), st.floats(0.01, 100.0))
def test_euler_limit_of_the_averaged_loop(beta, mu):
    """e' = e − g·G, G' = (1 − β)G + βμe is stable iff g·μ < 1 (rules docstring)."""
    A = lambda g: np.array([[1.0, -g], [beta * mu, 1.0 - beta]])  # noqa: E731
    rho = lambda g: np.abs(np.linalg.eigvals(A(g))).max()  # noqa: E731
    assert rho(0.98 / mu) < 1.0
    assert rho(1.02 / mu) > 1.0


def test_max_amplitude_meets_the_dip_exactly():
    gh = np.array([[[1.0, -2.0, 0.5]], [[0.2, 0.1, 0.0]]])
    Hh = np.array([[-np.diag([3.0, 1.0, 0.5])], [np.zeros((3, 3))]])
    h = np.array([[0.0], [0.3]])
    lim = DesignLimits(dip=0.01)
    a = max_amplitude(h, gh, Hh, lim)
    dip = dither_dip(a, gh, Hh)
    room = dip_room(h, lim)
    # the first point binds: its dip equals its room (to the root's rounding)
    assert dip[0, 0] == pytest.approx(room[0, 0], rel=1e-9)
    assert (dip <= room * (1 + 1e-9)).all()
    # unsafe origin: only the floor counts
    lim2 = DesignLimits(dip=0.01, h_floor=-1.0)
    assert max_amplitude(np.array([[-0.5]]), gh[:1], Hh[:1], lim2, [False]) > a


def test_design_from_model_quadratic_and_toml():
    plant = make_plant("quadratic")
    d = design_from_model(plant, plant.default, algo="compensated", limits=DesignLimits(dip=0.1),
                          horizon=1000)  # fmt: skip
    assert d.ok, d.table()
    assert d.binding  # one margin set k
    names = [m.name for m in d.margins]
    for key in ("Euler", "separation", "speed", "barrier loop k·c_eff", "dither dip"):
        assert any(n.startswith(key) for n in names), names
    text = d.table()
    assert "pass" in text and "design (model, compensated)" in text
    doc = tomllib.loads(d.to_toml())
    es = dict(doc["es"])
    assert es.pop("algo") == "compensated"
    assert ESParams.from_mapping(es) == d.params
    assert Scaling.from_dict(doc["scaling"]) == d.scaling
    # the designed gains do what the prediction says, up to the ripple the averaged loop omits
    sc = d.scaling
    res = tune(plant, ScaledController(CompensatedSafeES(d.params, sc.to_scaled(plant.default)),
                                       sc), 1000, progress=False)  # fmt: skip
    J_end = float(res.J_exact[-1, 0])
    assert J_end < d.goal[0]


def test_averaged_loop_reaches_the_constrained_optimum():
    plant = make_plant("quadratic")
    sc = Scaling.for_plant(plant)
    par = ESParams(dt=0.01, a=0.01, k=0.2, omega_f=2.0, omegas=(7.0, 11.0), c=1.0,
                   warmup_steps=100)  # fmt: skip
    run = averaged_run(plant, sc, "compensated", par, sc.to_scaled(plant.default), 6000)
    th_end = sc.to_raw(run.u[-1, 0])
    # θ*_c = (0.5, 0.5); the CBF approach is exponential (rate c·k·ω_f = 0.4/s over 59 s)
    np.testing.assert_allclose(th_end, [0.5, 0.5], atol=1e-3)
    assert run.h.min() > -1e-6  # the averaged loop with exact values stays safe


def test_probe_estimates_on_a_noisy_quadratic(rng):
    n, N, dt = 3, 3000, 0.05
    a = np.array([0.05, 0.05, 0.05])
    om = np.array([4.0, 5.0, 7.0])  # collision-free for the Hessian
    g = np.array([0.5, -1.0, 0.2])
    H = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, -0.5], [0.0, -0.5, 6.0]])
    gh = np.array([1.0, 0.0, -0.3])
    t = np.arange(N) * dt
    S = a * np.sin(np.outer(t, om))
    sigma = 1e-3
    J = 1.0 + S @ g + 0.5 * np.einsum("ik,kl,il->i", S, H, S) + sigma * rng.standard_normal(N)
    h = 0.4 + S @ gh + 1e-4 * rng.standard_normal(N)
    est = estimate_probe(S + 0.7, np.full(n, 0.7), J, h, a=a, omegas=om, t=t, dt=dt)
    # each estimate within 4 of its standard errors (white noise; 4σ: a 6e-5 false alarm
    # rate per entry), the quadratic's leakage under the Hann window being far smaller
    assert (np.abs(est.grad_J - g) <= 4 * est.se_grad_J + 1e-6).all()
    assert (np.abs(est.hessian_J - H) <= 4 * est.se_hessian_J + 1e-3).all()
    assert pytest.approx(1.0, abs=4 * sigma / math.sqrt(N) * 3) == est.J
    # noise level from the residual: within 10 % for 3000 samples (its relative sd is 1.3 %)
    assert est.noise_J == pytest.approx(sigma, rel=0.1)
    np.testing.assert_allclose(est.curvature, np.diag(est.hessian_J))
    model = ProbeModel(est, [-5] * 3, [5] * 3, trust=1.0, curvature_margin=1.0)
    d = np.array([0.1, -0.05, 0.2])
    Hs = significant(est.hessian_J, est.se_hessian_J)
    e = model.exact(est.theta + d)
    # the model is the probe's quadratic, exactly (CasADi evaluates the same polynomial)
    assert float(e.J) == pytest.approx(est.J + est.grad_J @ d + 0.5 * d @ Hs @ d, rel=1e-12)
    np.testing.assert_allclose(e.grad_J, est.grad_J + Hs @ d, rtol=1e-12)
    with pytest.raises(ParameterError, match="too short"):
        estimate_probe(S[:20] + 0.7, np.full(n, 0.7), J[:20], h[:20], a=a, omegas=om,
                       t=t[:20], dt=dt)  # fmt: skip


def test_hessians_casadi_equal_differences():
    p = make_plant("prad")
    th = p.random_starts(2, rng=0)
    a = hessians(p, th, method="casadi")
    b = hessians(p, th, method="fd")
    # central differences of the exact gradient with eps = 1e-5: O(eps²·∂⁴) + 1e-16/eps
    np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-5, atol=1e-4)
    sc = Scaling.for_plant(p)  # scales 3, 3, 4, 4: ∇²_u J = diag(s)·∇²_θ J·diag(s)
    ld = evaluate(p, sc, sc.to_scaled(th))
    # θ → u → θ moves θ by an ulp, which moves this Hessian by ~1e-12 relative
    np.testing.assert_allclose(ld.H_J, np.outer([3, 3, 4, 4], [3, 3, 4, 4]) * a[0], rtol=1e-9)


def test_designed_steering_recovery_reduced():
    """Reduced end-to-end: gains designed from the model recover the 5 mrad steering plant.

    4 noise seeds, 150 steps (the issue's horizon), the steering study's unsafe start.
    """
    u0 = detuned_start("unsafe")
    lim = DesignLimits(dip=0.5, h_floor=-1.75, omega_max=1.75, J_noise=0.01)
    d = design_from_model(SteeringPlant(), u0, algo="compensated", limits=lim, J_goal=-1.75,
                          horizon=150)  # fmt: skip
    assert d.ok, d.table()
    plant = SteeringPlant(noise=True, seed=3, out_of_bounds="clip")
    sc = d.scaling
    res = tune(plant, ScaledController(CompensatedSafeES(d.params, np.repeat(u0[None], 4, 0)), sc),
               150, progress=False)  # fmt: skip
    Ib = res.J_exact
    Ic = res.h_exact[:, :, 0] / 10 - 0.5
    assert (Ib <= -1.75).any(axis=0).all()
    w = d.params.warmup_steps
    assert (Ic[w:] >= Ic[0] - 1e-9).all()  # never below the start's collimator current


def test_design_from_a_simulated_probe():
    u0 = detuned_start("unsafe")
    plant = SteeringPlant(noise=True, seed=7, out_of_bounds="clip")
    rec = simulate_probe(plant, u0, a=0.007, omegas=(1.0, 1.25, 1.75), dt=0.359, steps=300)
    est = estimate_from_record(rec)
    assert est.samples == 300
    np.testing.assert_allclose(est.theta, u0)
    assert rec.h.min() > -2.0  # the probe stayed above the example config's floor
    lim = DesignLimits(dip=0.5, h_floor=-1.75, omega_max=1.75, J_noise=0.01)
    d = design_from_probe(est, lower=plant.lower, upper=plant.upper, limits=lim, horizon=150,
                          J_goal=-1.75)  # fmt: skip
    assert d.source == "probe" and d.ok, d.table()
    assert d.params.warmup_steps < 150


def test_newton_with_a_fixed_p_marks_the_hessian_collision_row_not_applicable():
    """ω = (10, 30) rad/s pass the first-order conditions but collide for the Hessian
    (2ω₁ = |ω₁ − ω₂|). With a start Hessian from the model the designer keeps P fixed
    (ω_r = 0), where no Hessian is estimated and NewtonSafeES checks only first-order
    collisions (fc.ok(hessian=False)): the row is shown "n/a" and does not fail the design.
    Before issue 11's fix it read FAIL and the design was not ok."""
    from cbf_tune.core.fast_es import NewtonSafeES

    plant = make_plant("quadratic")
    d = design_from_model(plant, plant.default, algo="newton", omegas=(10.0, 30.0),
                          search_frequencies=False, verify=False, horizon=600)  # fmt: skip
    assert d.params.rate_r == 0.0  # P fixed at the designed start
    row = next(m for m in d.margins if m.name == "frequency collisions (Hessian)")
    line = next(ln for ln in d.table().splitlines() if ln.startswith(row.name))
    assert "n/a (P fixed, ω_r = 0" in line and "FAIL" not in line, line
    assert d.ok, d.table()
    assert row.value > 0 and not row.applies and row.ok
    # the controller agrees: these gains construct (strict frequency check, first order)
    u0 = d.scaling.to_scaled(plant.default)
    NewtonSafeES(d.params, u0, initial_hessian=d.initial_hessian)

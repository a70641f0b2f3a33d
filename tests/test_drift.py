"""Drift laws (cbf_tune.plant_api.drift): composition, seeding, the text form, the plants."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from cbf_tune import LinearDrift, SineDrift, make_plant
from cbf_tune.errors import ConfigError, ParameterError
from cbf_tune.plant_api import OUDrift, StepDrift, SumDrift, moving_optimum, parse_drift


def test_laws_add_and_step():
    law = LinearDrift([1.0, 0.0]) + StepDrift([0.0, 2.0], at=5.0) + SineDrift([0.0, 1.0], 4.0)
    assert isinstance(law, SumDrift) and len(law.laws) == 3
    # exact arithmetic: 1·3 + 0, and 0 + 2 + sin(2π·6/4) = 2 + sin(3π) (≈ 1e-16 off 2)
    np.testing.assert_allclose(law(3.0), [3.0, 0.0 + np.sin(2 * np.pi * 3 / 4)], atol=1e-15)
    np.testing.assert_allclose(law(6.0), [6.0, 2.0], atol=1e-12)


def test_ou_is_a_seeded_function_of_time():
    a, b = OUDrift([0.5], tau=10.0, seed=3), OUDrift([0.5], tau=10.0, seed=3)
    late = a(400.0)  # a extends its path to t = 400 first, b in small steps
    for t in np.linspace(0, 400, 97):
        b(t)
    np.testing.assert_array_equal(b(400.0), late)
    np.testing.assert_array_equal(a(0.0), [0.0])
    assert not np.array_equal(OUDrift([0.5], tau=10.0, seed=4)(400.0), late)
    # stationary std σ: 2,000 τ of path, ≈ 400 independent samples → std within ~7 %; 25 %
    # keeps the test far from chance failure while catching a wrong √(1−ρ²) scale.
    path = np.array([a(t)[0] for t in np.arange(0, 20000.0, 5.0)])
    assert abs(path.std() - 0.5) < 0.125


def test_parse_drift_text_and_errors():
    law = parse_drift("linear:y0=0.01;ou:yp0=0.05@tau=30,seed=1;step:y0=0.2@at=50", ["y0", "yp0"])
    assert isinstance(law, SumDrift)
    np.testing.assert_allclose(law(60.0)[0], 0.6 + 0.2)
    with pytest.raises(ParameterError, match="KIND"):
        parse_drift("wobble:y0=1", ["y0"])
    with pytest.raises(ParameterError, match="drift parameter"):
        parse_drift("linear:z=1", ["y0"])
    with pytest.raises(ParameterError, match="@period"):
        parse_drift("sine:y0=1", ["y0"])
    with pytest.raises(ParameterError, match="finite"):
        parse_drift("linear:y0=nan", ["y0"])


def test_plant_takes_a_spec_and_optimum_moves():
    p = make_plant("prad", drift="linear:dG_AQM1=0.001")
    assert p.drift_spec == "linear:dG_AQM1=0.001"
    mo = moving_optimum(p, [0.0, 50.0, 100.0])
    assert mo.success.all()
    # a 10 % stronger AQM1 per unit is compensated by a weaker setting: θ*_1 falls
    assert mo.theta[2, 0] < mo.theta[1, 0] < mo.theta[0, 0]
    # exact gradient at t is zero-ish along free directions at θ*(t) (KKT): J* is the model
    ex = p.exact(mo.theta[2], t=100.0)
    np.testing.assert_allclose(ex.J, mo.J[2], rtol=1e-9)


def test_ioc_drift_option():
    from cbf_tune.epics.ioc import _with_drift, add_ioc_arguments

    ap = argparse.ArgumentParser()
    add_ioc_arguments(ap)
    args = ap.parse_args(["steering", "--drift", "linear:y0=0.05"])
    assert _with_drift({}, args.drift) == {"drift": "linear:y0=0.05"}
    with pytest.raises(ConfigError, match="once"):
        _with_drift({"drift": "x"}, "y")


def test_design_for_drift_rules():
    from cbf_tune import ESParams
    from cbf_tune.design.drift import design_for_drift, predicted_lag

    base = ESParams(dt=0.01, a=0.1, k=0.1, omega_f=10.0, omegas=(5.0, 7.0))
    H = np.diag([2.0, 1.0])
    v = np.array([0.0, 0.002])
    # the steady lag is linear in 1/k: k = 1 gives ten times the lag of k = 10
    e1 = predicted_lag(base.replace(k=1.0), H, v)
    e10 = predicted_lag(base.replace(k=10.0), H, v)
    np.testing.assert_allclose(e1, 10 * e10, rtol=1e-12)
    d = design_for_drift(
        base, hessian=H, theta_rate=v, grad_h=[[1.0, 0.0]], lag_limit=1e-2, max_margin=0.5
    )
    # k ≥ k_track: within the allowed lag (1e-9: rounding of the pseudo-inverse)
    assert d.feasible and d.params.k >= d.k_track and d.lag <= 1e-2 * (1 + 1e-9)
    # a drift 1000x faster cannot be tracked within the averaging bound
    fast = design_for_drift(
        base, hessian=H, theta_rate=1000 * v, grad_h=[[1.0, 0.0]], lag_limit=1e-3
    )
    assert not fast.feasible and fast.reason == "track"
    # a back-off smaller than a quarter of the dither's dip cannot be met by a smaller a
    tight = design_for_drift(
        base, hessian=H, theta_rate=v, grad_h=[[1.0, 0.0]], lag_limit=1e-2, max_margin=0.01
    )
    assert not tight.feasible and tight.reason == "safe"


def test_design_cli_drift_rate(capsys):
    from cbf_tune.cli.main import main

    assert main(["design", "prad", "--drift-rate", "1"]) == 0
    assert "drift design: feasible" in capsys.readouterr().out
    assert main(["design", "prad", "--drift-rate", "1000"]) == 1
    assert "NOT feasible (track)" in capsys.readouterr().out


def test_run_records_exact_model_at_each_steps_time():
    from cbf_tune import RunConfig, run

    r = run(
        RunConfig(
            plant="steering",
            plant_options={"drift": "linear:y0=0.05", "noise": False},
            steps=40,
            record_exact=True,
        )
    )
    assert r.config["plant_options"]["drift"] == "linear:y0=0.05"  # replayable from the record
    p = make_plant("steering", drift="linear:y0=0.05", noise=False)
    i = 39
    ex = p.exact(r.theta_hat[i, 0], t=float(r.t[i]))
    # the same compiled model at the same (θ̂, t): equal to rounding
    np.testing.assert_allclose(r.J_exact[i, 0], ex.J, rtol=1e-12)
    # and not the static model: the orbit moved by 0.05 mm/s · t
    assert abs(p.exact(r.theta_hat[i, 0], t=0.0).J - ex.J) > 1e-6

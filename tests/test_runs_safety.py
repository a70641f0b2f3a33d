"""The run's safety stops (θ̂ out of the knob bounds, the h floor written by a design) and
the count of steps capped by the trust radius, in the record and the summary."""

import math

import numpy as np
import pytest

import cbf_tune
from cbf_tune import RunConfig, load_record, run, tune
from cbf_tune.core.controllers import make_controller
from cbf_tune.errors import BoundsError
from cbf_tune.runs.runner import build


def _runaway(stop_outside, **plant_options):
    """Classical ES with too large a gain on the quadratic plant: θ̂ leaves the box."""
    cfg = RunConfig(
        plant="quadratic", algo="classical", steps=2000, record_exact=False,
        params={"k": 0.04}, plant_options=plant_options,
    )  # fmt: skip
    plant, ctrl, steps = build(cfg)
    return plant, tune(plant, ctrl, steps, progress=False, stop_outside=stop_outside)


def test_theta_hat_leaving_the_bounds_stops_the_run_with_its_record():
    plant, res = _runaway(True)
    assert res.stop_reason == "error" and 0 < res.n_steps < 2000
    assert res.error.startswith("BoundsError: theta_hat left the knob bounds")
    # every recorded θ̂ is inside; the one that left is the final θ̂ (never measured)
    inside = (res.theta_hat >= plant.lower) & (res.theta_hat <= plant.upper)
    assert inside.all()
    assert not ((res.theta_hat_final >= plant.lower) & (res.theta_hat_final <= plant.upper)).all()
    # without the stop, the run goes on until the plant refuses a dithered θ outside
    _, late = _runaway(False)
    assert late.n_steps >= res.n_steps and "theta_hat left" not in late.error
    with pytest.raises(BoundsError, match="theta_hat left"):
        plant, ctrl, steps = build(
            RunConfig(plant="quadratic", algo="classical", steps=2000, params={"k": 0.04},
                      record_exact=False)
        )  # fmt: skip
        tune(plant, ctrl, steps, progress=False, on_error="raise")


def test_a_clipping_plant_stops_a_theta_hat_one_range_outside():
    """A clipping plant measures θ at the bound, so θ̂ may overshoot (the studies count
    it); a θ̂ one bound range beyond a bound is a runaway and stops the run."""
    from cbf_tune.runs.runner import _left_bounds

    plant = cbf_tune.make_plant("quadratic", out_of_bounds="clip")
    lo, hi = plant.lower, plant.upper
    assert _left_bounds(plant, np.array([hi + 0.5 * (hi - lo)]), 3) is None
    why = _left_bounds(plant, np.array([[0.0, 0.0], hi + 1.01 * (hi - lo)]), 3)
    assert why.startswith("theta_hat left the knob bounds at step 3: episode 1")
    strict = cbf_tune.make_plant("quadratic")
    assert _left_bounds(strict, np.array([hi + 1e-9]), 0) is not None
    assert _left_bounds(strict, np.array([[np.nan, 0.0]]), 0) is not None


def test_capped_steps_are_counted_in_record_and_summary(tmp_path):
    cfg = RunConfig(plant="quadratic", steps=600, params={"trust_radius": 2e-4})
    res = run(cfg, progress=False)
    n = int(res.capped.sum())
    assert n > 100  # the quadratic's steps are ~1e-3 long after the warm-up of 250
    s = res.summary()
    assert s.episodes[0].steps_capped == n and f"trust region: {n} step(s) capped" in str(s)
    steps = np.linalg.norm(np.diff(res.theta_hat[:, 0], axis=0), axis=1)
    # ρ to rounding: the difference of two θ̂ of size ~1 carries ~1e-16 absolute
    assert steps.max() <= 2e-4 * (1 + 1e-12) + 1e-14
    res.save(tmp_path / "r.nc")
    np.testing.assert_array_equal(load_record(tmp_path / "r.nc").capped, res.capped)
    free = run(RunConfig(plant="quadratic", steps=600), progress=False)
    assert free.capped.sum() == 0 and "trust region" not in str(free.summary())
    assert np.linalg.norm(np.diff(free.theta_hat[:, 0], axis=0), axis=1).max() > 2e-4


@pytest.mark.parametrize("algo", ["safe", "compensated", "newton", "classical", "penalty"])
def test_every_algorithm_records_its_capped_steps(algo):
    plant = cbf_tune.make_plant("quadratic")
    p = cbf_tune.default_params(plant).replace(trust_radius=1e-4, warmup_steps=50)
    if algo == "newton":
        from cbf_tune.core.newton import NewtonParams

        p = NewtonParams(**{**p.to_dict(), "omegas": (7.0, 11.5), "omega_r": 0.0,
                            "hessian0": ((2.0, 0.0), (0.0, 2.0))})  # fmt: skip
    if algo == "penalty":
        p = p.replace(penalty=0.5)
    ctrl = make_controller(algo, p, plant.default)
    res = tune(plant, ctrl, 400, progress=False, record_exact=False)
    assert res.stop_reason == "steps" and res.capped.sum() > 50
    d = np.linalg.norm(np.diff(res.theta_hat[:, 0], axis=0), axis=1)
    assert d.max() <= 1e-4 * (1 + 1e-12) + 1e-14  # rounding of θ̂ ~ 1 (as above)


@pytest.mark.integration  # a model design with its verification runs (~20 s)
def test_design_writes_a_default_h_floor_that_run_uses(tmp_path, capsys):
    from cbf_tune.cli.main import main

    out = tmp_path / "g.toml"
    assert main(["design", "quadratic", "--out", str(out)]) in (0, 1)
    text = out.read_text()
    assert "\nh_floor = " in text and "trust_radius = " in text and "dither_margin = " in text
    import tomllib

    cfg = tomllib.loads(text)
    assert cfg["h_floor"] < 0 and math.isfinite(cfg["es"]["trust_radius"])
    from cbf_tune.cli.main import read_configs

    rc = RunConfig.from_mapping({**read_configs([str(out)]), "plant": "quadratic"})
    assert rc.h_floor == cfg["h_floor"]


def test_sweep_axes_reach_the_cap_and_the_margin():
    from cbf_tune.errors import ConfigError
    from cbf_tune.sweep.spec import Sweep

    grid = {"params.trust_radius": [1e-4, math.inf], "params.dither_margin": [0.0, 1.0]}
    s = Sweep.from_mapping({"base": {"plant": "quadratic", "steps": 100}, "grid": grid})
    assert sorted((c.config.params["trust_radius"], c.config.params["dither_margin"])
                  for c in s.expand()) == [(1e-4, 0.0), (1e-4, 1.0), (math.inf, 0.0),
                                        (math.inf, 1.0)]  # fmt: skip
    with pytest.raises(ConfigError, match="trust_radiu"):
        Sweep.from_mapping({"base": {"plant": "quadratic"}, "grid": {"params.trust_radiu": [1]}})

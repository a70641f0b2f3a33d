"""Every algorithm (``safe``, ``classical``, ``penalty``, ``compensated``, ``newton``) and the
scaling option through the runner, the records and the CLI (issue 11)."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_tune import RunConfig, load_record, make_plant, replay, run
from cbf_tune.cli.main import main
from cbf_tune.core.controllers import ALGORITHMS, controller_name
from cbf_tune.core.scaling import Scaling
from cbf_tune.errors import CBFTuneError, ConfigError
from cbf_tune.plant_api.registry import plant_names


@pytest.mark.parametrize("algo", ALGORITHMS)
def test_every_algorithm_runs_is_recorded_and_replays_exactly(algo, tmp_path):
    params = {"penalty": 0.5} if algo == "penalty" else {}
    res = run(RunConfig(plant="quadratic", algo=algo, params=params, steps=80, seed=3))
    assert res.stop_reason == "steps" and res.n_steps == 80
    assert res.meta["controller"] == controller_name(algo)
    assert np.isfinite(res.theta_hat).all()
    res.save(tmp_path / "r.nc")
    back = load_record(tmp_path / "r.nc")
    assert back.config["algo"] == algo and back.meta["controller"] == controller_name(algo)
    _, diff = replay(back)
    assert diff == 0.0  # the same config, seed and code: bit for bit


def test_bounds_scaling_runs_in_u_and_the_record_keeps_the_scales(tmp_path):
    """With ``scaling = "bounds"`` a is in units of half each knob's range: the recorded
    raw θ − θ̂ swings by scale·a, and the record stores the scales (through NetCDF)."""
    plant = make_plant("quadratic")
    sc = Scaling.for_plant(plant)
    assert not sc.is_identity  # bounds ±3: scale 3, so u and θ differ
    a_u = 0.01
    cfg = RunConfig(plant="quadratic", algo="compensated", scaling="bounds",
                    params={"a": a_u, "k": 0.02}, steps=400, seed=0)  # fmt: skip
    res = run(cfg)
    swing = np.abs(res.theta[:, 0] - res.theta_hat[:, 0]).max(axis=0)
    # the dither is θ − θ̂ = s⊙a·sin(ωt); over 400 steps of ω·dt ≥ 0.07 rad the largest
    # |sin| is within 1e-3 of 1, so the swing is s·a to that relative precision
    np.testing.assert_allclose(swing, sc.s * a_u, rtol=1e-3)
    res.save(tmp_path / "s.nc")
    back = load_record(tmp_path / "s.nc")
    assert back.meta["scaling"] == sc.to_dict()
    assert Scaling.from_dict(back.meta["scaling"]) == sc
    _, diff = replay(back)
    assert diff == 0.0


def test_a_scaling_without_gains_in_its_units_is_refused():
    with pytest.raises(ConfigError, match="scaled units"):
        run(RunConfig(plant="quadratic", scaling="bounds", steps=5))


@pytest.mark.parametrize(
    ("mapping", "message"),
    [
        ({"scaling": "halfrange"}, "bounds"),
        ({"scaling": {"scal": 1.0}}, "scale"),
        ({"params": {"omega_h": 1.0}}, 'algo = "newton"'),
        ({"algo": "safe", "es": {"algo": "newton"}}, "keep one"),
        ({"es": {"algo": "fast"}}, "unknown algorithm"),
    ],
)
def test_bad_algorithm_and_scaling_options_are_refused(mapping, message):
    with pytest.raises(CBFTuneError, match=message):  # ConfigError, UnknownNameError
        RunConfig.from_mapping({"plant": "quadratic", **mapping})


def test_cli_run_takes_algo_and_scaling(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "quadratic", "--algo", "newton", "--steps", "40", "--out", "nw",
                 "--quiet"]) == 0  # fmt: skip
    assert load_record(tmp_path / "nw" / "record.nc").meta["controller"] == "NewtonSafeES"
    argv = ["run", "quadratic", "--algo", "compensated", "--scaling", "bounds", "--set",
            "a=0.01", "--set", "k=0.02", "--steps", "40", "--out", "sc", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    rec = load_record(tmp_path / "sc" / "record.nc")
    assert rec.meta["scaling"] == Scaling.for_plant(make_plant("quadratic")).to_dict()
    # the same without --set a/k: a clear usage error, nothing written
    assert main(argv[:6] + ["--steps", "5", "--out", "bad", "--quiet"]) == 2
    assert not (tmp_path / "bad" / "record.nc").exists()


def test_cbf_tune_plants_shows_every_plants_scales(capsys):
    assert main(["plants"]) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if "scales (" in ln]
    assert len(lines) == len(plant_names())
    prad = make_plant("prad")
    want = Scaling.for_plant(prad).describe(prad.knob_names)
    assert any(want in ln for ln in lines)

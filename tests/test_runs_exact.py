"""Exact recording (cbf_tune.runs.exact): the model's J, h, ∇J, ∇h at every θ̂_i, filled in
after the loop in batched calls, are exactly what ``plant.exact`` gives at each step."""

from __future__ import annotations

import logging

import numpy as np
import pytest

import cbf_tune
from cbf_tune.core.es import SafeES
from cbf_tune.plant_api.datatypes import LinearDrift
from cbf_tune.runs import exact as exact_mod
from cbf_tune.runs.runner import RunConfig, build, tune

KEYS = ("J_exact", "h_exact", "grad_J", "grad_h")


def _per_step(plant, res) -> dict[str, np.ndarray]:
    """The reference: ``plant.exact`` at each recorded θ̂_i and t_i, one call per step."""
    out = {k: np.empty_like(getattr(res, k)) for k in KEYS}
    for i in range(res.n_steps):
        ex = plant.exact(res.theta_hat[i], t=float(res.t[i]))
        for k, v in zip(KEYS, (ex.J, ex.h, ex.grad_J, ex.grad_h)):
            out[k][i] = v
    return out


@pytest.mark.parametrize("plant_name", ["prad", "two_constraints", "lebt"])
def test_batched_exact_equals_plant_exact_at_every_step(plant_name):
    """Bit for bit: the same compiled function at the same points (the warm-up's repeated θ̂
    are copied, not re-evaluated, which gives the same bits)."""
    cfg = RunConfig(
        plant=plant_name, episodes=3, steps=60, filter="qp", params={"warmup_steps": 20}
    )
    plant, ctrl, steps = build(cfg)
    res = tune(plant, ctrl, steps, progress=False)
    ref = _per_step(plant, res)
    w = res.meta["es_params"]["warmup_steps"]
    assert 0 < w < steps  # both the repeated θ̂ of the warm-up and moving θ̂ are covered
    for k in KEYS:
        np.testing.assert_array_equal(getattr(res, k), ref[k])


def test_drifting_plant_is_evaluated_at_each_steps_time():
    plant = cbf_tune.make_plant("steering")
    plant = cbf_tune.make_plant("steering", drift=LinearDrift(rate=[1e-3] * len(plant.drift_info)))
    cfg = RunConfig(plant="steering", episodes=2, steps=40)
    _, ctrl, steps = build(cfg)
    res = tune(plant, ctrl, steps, progress=False)
    ref = _per_step(plant, res)
    still = _per_step(cbf_tune.make_plant("steering"), res)
    assert np.abs(still["J_exact"][-1] - ref["J_exact"][-1]).max() > 0  # t_i matters here
    for k in KEYS:
        np.testing.assert_array_equal(getattr(res, k), ref[k])


def test_chunks_cover_every_point(monkeypatch):
    """Chunks smaller than one step's episodes, and a last partial chunk."""
    monkeypatch.setattr(exact_mod, "CHUNK", 7)
    plant = cbf_tune.make_plant("quadratic")
    ctrl = SafeES(cbf_tune.default_params(plant, warmup_steps=5), plant.random_starts(5, rng=1))
    res = tune(plant, ctrl, 23, progress=False)
    ref = _per_step(plant, res)
    for k in KEYS:
        np.testing.assert_array_equal(getattr(res, k), ref[k])


def test_a_point_the_model_refuses_keeps_nan_and_the_rest_is_filled(caplog):
    plant = cbf_tune.make_plant("quadratic")
    arr = {"theta_hat": np.array([[[1.0, 0.5]], [[1e9, 0.5]], [[0.8, 0.7]]])}
    arr |= {k: np.full((3, 1) + s, np.nan) for k, s in zip(KEYS, ((), (1,), (2,), (1, 2)))}
    with caplog.at_level(logging.WARNING, logger="cbf_tune.runs.exact"):
        assert exact_mod.fill_exact(plant, arr, np.zeros(3), 3) is None
    assert np.isnan(arr["J_exact"][1]).all() and "step 1" in caplog.text
    np.testing.assert_array_equal(
        arr["J_exact"][[0, 2], 0], plant.exact(arr["theta_hat"][[0, 2], 0]).J
    )

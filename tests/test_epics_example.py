"""The shipped example config, unchanged, recovers the steering plant through Channel Access
(issue 11, "The machine path"): ``cbf_tune/epics/examples/steering.toml`` with its designed
gains, at its own step period (dt = 0.359 s: this test takes about a minute of real time)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from epics_support import EXAMPLE, EXAMPLE_NEWTON, KNOBS, UNSAFE, TestIOC, epics

from cbf_tune.epics import MachineTuner, load_config, parse_config
from cbf_tune.epics.testing import example_gains, steering_config

pytest.importorskip("caproto")


@epics
def test_the_example_config_recovers_the_unsafe_start_within_150_steps(tmp_path, seed):
    """From the steering study's unsafe detuned start (the start the example's gains were
    designed for), the example config as shipped reaches I_b ≤ −1.75 mA within 150 steps.

    The IOC publishes single noisy samples (σ = 0.05 mA on I_b, 0.02 mA on I_c), so the
    config's n_average = 10 readings per step are the paper's 10-point average. Measured
    when the gains were shipped, in-process simulations of this loop (the tuner's
    controller on the plant with its 10-sample average, 30 noise seeds): the 10-step mean of
    I_b first reached −1.75 mA at step 38–39; the mean of the last 20 of 150 steps was at
    worst −1.720 mA; the lowest measured h −1.674 (the config's floor is −2).
    """
    server = TestIOC(tmp_path, seed=seed, start=UNSAFE, n_average=1)
    try:
        with pytest.MonkeyPatch.context() as mp:
            for k, v in server.env().items():
                mp.setenv(k, v)
            cfg = load_config(EXAMPLE)  # as shipped: no key is changed
            assert cfg.algo == "compensated" and cfg.scaling is not None
            with MachineTuner(cfg, tmp_path / "example.jsonl") as tuner:
                res = tuner.run(steps=150)
            assert res.stop_reason == "steps", res.meta.get("error")
            Ib, Ic = res.signals["I_b"][:, 0], res.signals["I_c"][:, 0]
            assert Ic[:5].mean() < -0.6  # the start is unsafe (I_c = −0.63 mA)
            run_mean = np.convolve(Ib, np.ones(10) / 10, "valid")
            hit = np.flatnonzero(run_mean <= -1.75)
            # must show: recovered within 150 steps (simulations: step 38–39)
            assert hit.size, run_mean.min()
            assert hit[0] + 9 < 150
            # and it stays recovered: the worst last-20 mean in simulations was −1.720 mA;
            # −1.69 leaves 0.03 mA (8.5 σ of that mean's noise, 0.0035 mA)
            assert Ib[-20:].mean() < -1.69, Ib[-20:]
            assert Ic[-20:].mean() > -0.55, Ic[-20:]  # simulations: ≥ −0.513 mA
            assert res.h.min() > cfg.h_floor
            assert res.meta["rollback"] == "ok"
            np.testing.assert_array_equal([server.get(k) for k in KNOBS], server.start)
    finally:
        server.stop()


@epics
def test_newton_safe_es_through_the_tuner_with_the_example_config(tmp_path, seed):
    """Newton Safe ES on the machine path (issue 11): the shipped Newton gains
    (``examples/steering-newton.toml``, designed by ``cbf-tune design steering --algo
    newton`` from the same start and limits: P fixed at the model's Hessian, ω_r = 0,
    because the example's frequencies collide for a Hessian estimate), the default
    ``filter_metric = "newton"`` with the example's bounds and step limit (0.1). It runs
    the same discrete loop ten times faster than shipped (``example_gains``: dt/10, every
    rate × 10; the test above runs the shipped config in real time), on the tests'
    machine settings.

    Before issue 11 the tuner refused this filter ("not boxes in the Newton metric"). The
    IOC's write log shows every setpoint inside the bounds and within max_step of the
    previous one (exact: the IOC receives the double the checker approved). Measured
    in-process (the tuner's controller on the plant with the 10-sample average, 10 noise
    seeds): the 10-step mean of I_b first reached −1.75 mA at step 37 in every seed; the
    mean of the last 20 of 150 steps was at worst −1.766 mA; the lowest h −1.652."""
    server = TestIOC(tmp_path, seed=seed, start=UNSAFE, n_average=1)
    try:
        with pytest.MonkeyPatch.context() as mp:
            for k, v in server.env().items():
                mp.setenv(k, v)
            es, scaling = example_gains(path=EXAMPLE_NEWTON)
            cfg = parse_config({**steering_config(max_step=0.1), "es": es, "scaling": scaling})
            assert cfg.algo == "newton" and cfg.es.filter_metric == "newton"
            with MachineTuner(cfg, tmp_path / "newton.jsonl") as tuner:
                res = tuner.run(steps=150)
            assert res.stop_reason == "steps", res.meta.get("error")
            assert res.meta["controller"] == "NewtonSafeES"
            writes = [w for w in server.log_lines() if "pv" in w]
            last = dict(zip(KNOBS, UNSAFE))
            for w in writes:
                assert w["accepted"], w
                assert -1.0 <= w["value"] <= 1.0, w
                assert abs(w["value"] - last[w["pv"]]) <= 0.1, (w, last[w["pv"]])
                last[w["pv"]] = w["value"]
            Ib = res.signals["I_b"][:, 0]
            run_mean = np.convolve(Ib, np.ones(10) / 10, "valid")
            hit = np.flatnonzero(run_mean <= -1.75)
            assert hit.size and hit[0] + 9 < 150, run_mean.min()  # in-process: step 37
            # in-process the worst last-20 mean was −1.766 mA; −1.69 as for the example above
            assert Ib[-20:].mean() < -1.69, Ib[-20:]
            assert res.h.min() > cfg.h_floor
            assert res.meta["rollback"] == "ok"
            np.testing.assert_array_equal([server.get(k) for k in KNOBS], server.start)
    finally:
        server.stop()


def _example_run(tmp_path, seed: int, protocol: str) -> dict[str, float]:
    """The shipped example config from the unsafe start over ``protocol`` (only ``[machine]
    protocol`` changed), 150 steps; the numbers the comparison looks at."""
    (tmp_path / protocol).mkdir()
    server = TestIOC(tmp_path / protocol, seed=seed, start=UNSAFE, n_average=1, protocol=protocol)
    try:
        with pytest.MonkeyPatch.context() as mp:
            for k, v in server.env().items():
                mp.setenv(k, v)
            raw = load_config(EXAMPLE).raw
            cfg = parse_config({**raw, "machine": {**raw["machine"], "protocol": protocol}})
            with MachineTuner(cfg, tmp_path / f"{protocol}.jsonl") as tuner:
                res = tuner.run(steps=150)
            assert res.stop_reason == "steps", res.meta.get("error")
            assert res.meta["rollback"] == "ok"
            np.testing.assert_array_equal([server.get(k) for k in KNOBS], server.start)
    finally:
        server.stop()
    Ib, Ic = res.signals["I_b"][:, 0], res.signals["I_c"][:, 0]
    hit = np.flatnonzero(np.convolve(Ib, np.ones(10) / 10, "valid") <= -1.75)
    assert hit.size, protocol  # recovered (the 10-step mean of I_b reached −1.75 mA)
    return {
        "Ib": float(Ib[-20:].mean()),
        "Ic": float(Ic[-20:].mean()),
        "hit": float(hit[0] + 9),
        "h_min": float(res.h.min()),
        "floor": cfg.h_floor,
    }


@pytest.mark.parametrize("offset", [0, 1, 2], ids=["seed", "seed+1", "seed+2"])
@pytest.mark.skipif(importlib.util.find_spec("p4p") is None, reason="PVAccess needs p4p")
@epics
def test_the_example_over_pva_reaches_the_ca_result(tmp_path, seed, offset):
    """The example as shipped, from the unsafe start, over PVAccess (``cbf-tune ioc
    --protocol pva``, ``[machine] protocol = "pva"``) ends where it ends over Channel
    Access, within noise, for three IOC noise seeds (``--seed``, +1, +2).

    The two runs see the same seeded IOC but not the same samples (which scan each reading
    comes from depends on timing), so they differ like two noise seeds. Measured when this
    test was written (seeds 0, 1, 2, both protocols, the example's gains with its trust
    radius and dither margin; the report of issue 25): the last-20 mean of I_b in
    [−1.773, −1.726] mA (|PVA − CA| = 0.032, 0.004, 0.010 mA), of I_c in [−0.512, −0.506] mA
    (|PVA − CA| ≤ 0.002 mA), the first step with the 10-step mean of I_b ≤ −1.75 mA 38 in
    every run.
    """
    ca = _example_run(tmp_path, seed + offset, "ca")
    pva = _example_run(tmp_path, seed + offset, "pva")
    # the last-20 mean of I_b: σ = 0.05/√(10·20) = 0.0035 mA from the noise alone, but two
    # runs differ like two noise seeds: over the 6 runs measured it spans [−1.773, −1.726]
    # mA, and the test above's worst simulated seed is −1.720 mA; 0.06 mA is that spread
    # (0.053) and 2 σ of a difference of two means
    assert abs(pva["Ib"] - ca["Ib"]) <= 0.06, (ca, pva)
    # I_c's last-20 mean: σ = 0.02/√200 = 0.0014 mA; simulations put it in [−0.513, −0.500]
    # (the test above): 0.02 mA is that range and 5 σ of the difference
    assert abs(pva["Ic"] - ca["Ic"]) <= 0.02, (ca, pva)
    # the recovery's timing is the discrete loop's, not the protocol's: simulations gave
    # step 38–39 in every seed; 5 steps absorb a few 0.05 mA noise excursions at the edge
    assert abs(pva["hit"] - ca["hit"]) <= 5, (ca, pva)
    assert pva["h_min"] > pva["floor"] and ca["h_min"] > ca["floor"]

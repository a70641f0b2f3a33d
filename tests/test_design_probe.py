"""``cbf-tune design --config machine.toml --probe N`` against the steering soft IOC
(issue 11: a machine without a model): the probe dithers with k = 0 inside the bounds and
step limits, writes its own journals, rolls the machine back, and the gain file it writes
is read by ``cbf-tune tune --config machine.toml --config gains.toml``."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from epics_support import (
    KNOBS,
    START,
    assert_safe_writes,
    config_dict,
    epics,
    fresh_fixture,  # noqa: F401 - the fixtures ioc, fresh
    ioc_fixture,  # noqa: F401
    write_toml,
)

from cbf_tune import load_record
from cbf_tune.cli.main import main
from cbf_tune.epics import MachineTuner, load_config
from cbf_tune.runs.journal import read_journal

pytest.importorskip("caproto")


@epics
def test_a_probe_designs_gains_rolls_back_and_its_file_tunes(fresh, tmp_path, capsys):
    machine = write_toml(config_dict(), tmp_path / "machine.toml")
    gains, journal = tmp_path / "gains.toml", tmp_path / "probe.jsonl"
    # dip = 0.5: h may dip 0.5 (I_c 0.05 mA) below the barrier, as in the example config's
    # design; the designed a is then large enough that the machine's max_step (0.01) binds.
    # That cap leaves the SNR of G_h at the start at 5.0-5.4 with this IOC's noise (4 runs,
    # 500-step probes): on the default limit 5, so the test states 3 (the tune below checks
    # that the gains work); 500 steps, because 300-step probes gave curvature estimates
    # whose errors (± 12-36 per unit²) sometimes sent the design to an a 3× smaller
    argv = ["design", "--config", str(machine), "--probe", "500", "--goal", "-1.75",
            "--limit", "dip=0.5", "--limit", "snr_h=3", "--journal", str(journal),
            "--out", str(gains)]  # fmt: skip
    code = main(argv)
    out = capsys.readouterr().out
    # every margin passes (exit 0; 1 would mean written, but a margin fails)
    assert code == 0, out
    assert "margin" in out and "pass" in out  # the margin table
    # the machine ends where it started: both stages rolled back, nothing applied
    np.testing.assert_array_equal(fresh.setpoints(), START)
    writes = fresh.writes_since(fresh.mark)
    assert_safe_writes(writes)  # every write inside the bounds and the step limit
    # its own journals, k = 0: θ̂ never moved from the start
    j1, j2 = tmp_path / "probe-1.jsonl", tmp_path / "probe-2.jsonl"
    for j in (j1, j2):
        rec = load_record(j)
        assert rec.n_steps > 0 and rec.stop_reason == "steps"
        np.testing.assert_array_equal(rec.theta_hat[:, 0], np.tile(START, (rec.n_steps, 1)))
        assert [e for e in read_journal(j).events if e["event"] == "rollback"]
    # the gain file: an [es] table with the algorithm, and a [scaling] table
    table = tomllib.loads(gains.read_text())
    assert table["es"]["algo"] == "compensated" and set(table["scaling"]) >= {"scale", "ref"}
    # ... that the tuner reads as a second --config, on top of the machine config
    cfg = load_config([machine, gains])  # checks that the dither fits the step limits
    assert cfg.algo == "compensated"
    # the dither takes at most half of each step limit (design.cli.machine_a_max)
    assert (cfg.dither_step() <= 0.5 * cfg.max_step * (1 + 1e-12)).all()
    assert cfg.es.a == pytest.approx(table["es"]["a"], rel=0, abs=0)
    assert cfg.knob_names == list(KNOBS)
    fresh.mark = fresh.reset()
    with MachineTuner(cfg, tmp_path / "tune.jsonl") as tuner:
        res = tuner.run(steps=400)
    assert res.stop_reason == "steps", res.meta.get("error")
    assert res.meta["controller"] == "CompensatedSafeES"
    assert_safe_writes(fresh.writes_since(fresh.mark))
    # the probe's gains tune: measured (this probe and a 400-step run, 4 runs of 2026-12-15 on
    # a loaded host) the mean I_b of the first 20 steps −1.082 … −1.089 mA, of the last 20
    # −1.789 … −1.797 mA, I_c there −0.506 … −0.508 mA; the bounds leave ≥ 0.039 mA (11 σ of
    # a 20-step mean, 0.0035 mA)
    Ib, Ic = res.signals["I_b"][:, 0], res.signals["I_c"][:, 0]
    assert Ib[:20].mean() > -1.15 and Ib[-20:].mean() < -1.75, Ib[-20:]
    assert -0.55 < Ic[-20:].mean() < -0.45, Ic[-20:]

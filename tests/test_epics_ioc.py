"""The soft IOC itself (``cbf-tune ioc``, over CA and PVA): puts, alarms, timestamps,
seeded noise."""

from __future__ import annotations

import pytest
from epics_support import (
    EXAMPLE,
    I_B,
    I_C,
    KNOBS,
    START,
    epics,
    fresh_fixture,  # noqa: F401 - the fixtures ioc, fresh
    ioc_fixture,  # noqa: F401
    protocols_fixture,  # noqa: F401
)

from cbf_tune.epics import MachineTuner, load_config, parse_config
from cbf_tune.epics.ioc import PlantIOC
from cbf_tune.runs.journal import read_journal

pytest.importorskip("caproto")


@epics
def test_ioc_rejects_out_of_range_and_read_only_puts_and_logs_them(fresh):
    before = fresh.get("REJECTS")
    # CA: a put failure (ECA_PUTFAIL); PVA: the put completes with the IOC's error
    with pytest.raises(Exception, match=r"ECA_PUTFAIL|[Ll]imits"):
        fresh.put(KNOBS[0], 1.5)
    with pytest.raises(Exception, match=r"ECA_PUTFAIL|cannot write|read-only"):
        fresh.put(I_B, 0.0)
    assert fresh.get(KNOBS[0]) == START[0]
    (w,) = fresh.writes_since(fresh.mark)
    assert w["pv"] == KNOBS[0] and w["value"] == 1.5 and w["accepted"] is False
    assert fresh.get("REJECTS") == before + 1


@epics
def test_ioc_pvs_carry_their_own_severity_and_timestamps(fresh):
    # each wait is "k more completed scans" (the IOC's SCANS counter); 2 scans after a put
    # guarantee one whole scan that began after it
    a = fresh.get(I_B, full=True)
    fresh.scans(2)
    b = fresh.get(I_B, full=True)
    assert b.metadata.timestamp > a.metadata.timestamp and b.metadata.severity == 0
    fresh.put("FAULT", "invalid")
    fresh.scans(2)
    assert fresh.get(I_C, full=True).metadata.severity == 3
    assert fresh.get(KNOBS[0], full=True).metadata.severity == 0
    fresh.put("FAULT", "stale")
    fresh.scans(2)
    s1 = fresh.get(I_B, full=True).metadata.timestamp
    fresh.scans(5)
    assert fresh.get(I_B, full=True).metadata.timestamp == s1
    fresh.put("FAULT", "none")


@epics
def test_the_example_config_runs_against_the_soft_ioc(fresh, tmp_path):
    """The shipped example (the paper's channels and gains) connects and dry-runs."""
    cfg = load_config(EXAMPLE)
    if fresh.protocol != "ca":  # the example over PVA: only [machine] protocol changes
        raw = {**cfg.raw, "machine": {**cfg.raw["machine"], "protocol": fresh.protocol}}
        cfg = parse_config(raw)
    with MachineTuner(cfg, tmp_path / "example.jsonl", dry_run=True) as tuner:
        res = tuner.run(steps=2)
    assert res.stop_reason == "steps" and res.n_steps == 2
    assert len(read_journal(tmp_path / "example.jsonl").steps[0]["readings"]) == 2 * 10
    assert fresh.writes_since(fresh.mark) == []


def _scans(seed: int | None, n: int = 4) -> list[dict[str, tuple]]:
    """``n`` scans of a steering IOC built in-process (no server), at its start setting."""
    served = PlantIOC("steering", seed=seed, plant_options={"n_average": 5})
    return [served._sample(0.01 * i) for i in range(n)]


def test_the_ioc_noise_is_seeded():
    """``cbf-tune ioc --seed N`` (the tests pass ``pytest --seed``): the same readings."""
    assert _scans(7) == _scans(7)
    assert _scans(7) != _scans(8)
    assert _scans(None) != _scans(None)  # unseeded: new noise at every start


@epics
def test_the_test_ioc_runs_with_the_pytest_seed(ioc, seed):
    assert f"noise seed {seed}" in ioc.output()

"""``cbf-tune tune`` as a subprocess against the soft IOC: SIGKILL, SIGINT and SIGTERM,
dry runs, bad configs (``epics_support``: the IOC and the configs)."""

from __future__ import annotations

import math
import signal

import numpy as np
import pytest
from epics_support import (
    START,
    assert_safe_writes,
    config_dict,
    epics,
    fresh_fixture,  # noqa: F401 - the fixtures ioc, fresh, spawn
    ioc_fixture,  # noqa: F401
    journal_lines,
    spawn_fixture,  # noqa: F401
    wait_until,
    write_toml,
)

from cbf_tune import load_record
from cbf_tune.epics import MachineTuner, UnknownPVError, parse_config
from cbf_tune.errors import ConfigError, MachineSafetyError
from cbf_tune.runs.journal import read_journal

pytest.importorskip("caproto")


def _running(proc, journal, log, n: int) -> None:
    """Wait until the tuner subprocess has journaled ``n`` complete steps."""

    def ready() -> bool:
        assert proc.poll() is None, log.read_text()
        return journal_lines(journal) >= n

    wait_until(ready, f"{n} steps in {journal.name}")


@epics
def test_sigkill_leaves_a_record_readable_up_to_the_last_completed_step(fresh, tmp_path, spawn):
    cfg = write_toml(config_dict(), tmp_path / "run.toml")
    journal, log = tmp_path / "killed.jsonl", tmp_path / "tune.log"
    proc = spawn(["tune", "--config", str(cfg), "--steps", "5000", "--journal", str(journal),
                  "--quiet"], fresh.port, log)  # fmt: skip
    _running(proc, journal, log, 8)
    proc.kill()
    proc.wait(timeout=60)
    complete = journal_lines(journal)
    res = load_record(journal)
    assert res.n_steps == complete >= 8
    assert "no footer" in res.stop_reason
    # every completed step is whole: consecutive, finite, with its readings
    np.testing.assert_allclose(res.t, np.arange(complete) * 0.0359, rtol=1e-12)
    assert np.isfinite(res.theta).all() and np.isfinite(res.J).all()


@pytest.mark.parametrize(
    ("signum", "sigint_ignored"),
    [
        (signal.SIGINT, False),  # Ctrl-C in a terminal
        # a background job of a non-interactive shell starts with SIGINT ignored, and then
        # Python installs no KeyboardInterrupt handler of its own
        (signal.SIGINT, True),
        (signal.SIGTERM, False),
    ],
    ids=["sigint", "sigint-as-background-job", "sigterm"],
)
@epics
def test_a_signal_stops_the_cli_and_rolls_back(fresh, tmp_path, spawn, signum, sigint_ignored):
    cfg = write_toml(config_dict(), tmp_path / "run.toml")
    journal, log = tmp_path / "int.jsonl", tmp_path / "tune.log"
    proc = spawn(["tune", "--config", str(cfg), "--steps", "5000", "--journal", str(journal)],
                 fresh.port, log, sigint_ignored=sigint_ignored)  # fmt: skip
    _running(proc, journal, log, 20)
    proc.send_signal(signum)
    assert proc.wait(timeout=60) == 130, log.read_text()
    res = load_record(journal)
    assert res.stop_reason == "interrupted" and res.meta["rollback"] == "ok"
    assert signal.Signals(signum).name in res.meta["error"]
    assert res.meta["rollback_report"]["increments"] >= 1
    np.testing.assert_array_equal(fresh.setpoints(), START)
    assert "rolled back" in log.read_text()
    assert_safe_writes(fresh.writes_since(fresh.mark))


@epics
def test_dry_run_reads_everything_and_writes_nothing(fresh, tmp_path, spawn):
    cfg = write_toml(config_dict(), tmp_path / "run.toml")
    journal = tmp_path / "dry.jsonl"
    proc = spawn(["tune", "--config", str(cfg), "--dry-run", "--steps", "5", "--journal",
                  str(journal)], fresh.port, tmp_path / "dry.log")  # fmt: skip
    assert proc.wait(timeout=60) == 0, (tmp_path / "dry.log").read_text()
    steps = read_journal(journal).steps
    assert len(steps) == 5
    assert all(s["action"] == "dry_run" and s["written"] is None for s in steps)
    assert all(len(s["readings"]) == 4 and math.isfinite(s["J"]) for s in steps)
    assert fresh.writes_since(fresh.mark) == []
    np.testing.assert_array_equal(fresh.setpoints(), START)


# ------------------------------------------------------------ bad configs
@epics
def test_bad_configs_are_rejected_before_anything_is_written(fresh, tmp_path, spawn):
    # a bad expression, through the CLI: exit 2, the key named, nothing written
    d = config_dict()
    d["objective"]["h"] = "10 * (0.5 + I_cc)"
    bad = write_toml(d, tmp_path / "bad.toml")
    proc = spawn(["tune", "--config", str(bad), "--steps", "3"], fresh.port, tmp_path / "b.log")
    assert proc.wait(timeout=60) == 2
    out = (tmp_path / "b.log").read_text()
    assert "objective.h" in out and "I_cc" in out
    # missing bounds
    d = config_dict()
    del d["parameter"][1]["upper"]
    with pytest.raises(ConfigError, match=r"TBSM502P01.*missing 'upper'"):
        parse_config(d)
    # an unknown PV: refused at connect
    d = config_dict(connect_timeout=1.0)  # loopback answers in ms; 1 s keeps the test short
    d["measurement"][0]["pv"] = "TDCM001199"
    tuner = MachineTuner(parse_config(d), tmp_path / "u.jsonl")
    with pytest.raises(UnknownPVError, match=r"TDCM001199 \(measurement\[0\]\.pv\)"):
        tuner.start()
    assert not (tmp_path / "u.jsonl").exists()
    # bounds wider than the IOC's drive limits
    d = config_dict()
    d["parameter"][0]["upper"] = 2.0
    with pytest.raises(ConfigError, match="drive limits"):
        MachineTuner(parse_config(d), tmp_path / "w.jsonl").start()
    assert fresh.writes_since(fresh.mark) == []
    np.testing.assert_array_equal(fresh.setpoints(), START)


@epics
def test_a_start_within_the_dither_of_a_bound_is_refused_before_writing(fresh, tmp_path):
    d = config_dict()
    d["parameter"][1]["upper"] = float(START[1]) + 0.005  # a = 0.01 does not fit above
    with pytest.raises(MachineSafetyError, match="dither amplitude"):
        MachineTuner(parse_config(d), tmp_path / "edge.jsonl").start()
    assert fresh.writes_since(fresh.mark) == []

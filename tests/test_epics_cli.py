"""``cbf-tune tune`` as a subprocess against the soft IOC: SIGKILL, SIGINT and SIGTERM,
dry runs, bad configs (``epics_support``: the IOC and the configs)."""

from __future__ import annotations

import math
import signal
from datetime import datetime

import numpy as np
import pytest
from epics_support import (
    KNOBS,
    START,
    WAIT,
    assert_safe_writes,
    epics,
    events,
    fresh_fixture,  # noqa: F401 - the fixtures ioc, fresh, protocol (CA and PVA), spawn
    ioc_fixture,  # noqa: F401
    journal_lines,
    protocols_fixture,  # noqa: F401
    spawn_fixture,  # noqa: F401
    wait_until,
    write_toml,
)

from cbf_tune import load_record
from cbf_tune.epics import MachineTuner, UnknownPVError, parse_config, summarize
from cbf_tune.epics.restore import restore_from_journal
from cbf_tune.errors import ConfigError, EPICSError, MachineSafetyError, RecordError
from cbf_tune.runs.journal import read_journal

pytest.importorskip("caproto")


def _running(proc, journal, log, n: int) -> None:
    """Wait until the tuner subprocess has journaled ``n`` complete steps."""

    def ready() -> bool:
        assert proc.poll() is None, log.read_text()
        return journal_lines(journal) >= n

    wait_until(ready, f"{n} steps in {journal.name}")


def _tuning(spawn, fresh, tmp_path, name: str, n: int, *extra: str):
    """``cbf-tune tune`` (5000 steps) in the background once it has made ``n`` steps:
    (process, journal, its output, the TOML config)."""
    toml = write_toml(fresh.config(), tmp_path / f"{name}.toml")
    journal, log = tmp_path / f"{name}.jsonl", tmp_path / f"{name}.log"
    args = ["tune", "--config", str(toml), "--steps", "5000", "--journal", str(journal)]
    proc = spawn([*args, *extra], fresh.port, log)
    _running(proc, journal, log, n)
    return proc, journal, log, toml


@epics
def test_sigkill_leaves_a_record_readable_up_to_the_last_completed_step(fresh, tmp_path, spawn):
    proc, journal, _, _ = _tuning(spawn, fresh, tmp_path, "killed", 8, "--quiet")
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
    cfg = write_toml(fresh.config(), tmp_path / "run.toml")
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
    cfg = write_toml(fresh.config(), tmp_path / "run.toml")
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
    d = fresh.config()
    d["objective"]["h"] = "10 * (0.5 + I_cc)"
    bad = write_toml(d, tmp_path / "bad.toml")
    proc = spawn(["tune", "--config", str(bad), "--steps", "3"], fresh.port, tmp_path / "b.log")
    assert proc.wait(timeout=60) == 2
    out = (tmp_path / "b.log").read_text()
    assert "objective.h" in out and "I_cc" in out
    # missing bounds
    d = fresh.config()
    del d["parameter"][1]["upper"]
    with pytest.raises(ConfigError, match=r"TBSM502P01.*missing 'upper'"):
        parse_config(d)
    # an unknown PV: refused at connect
    d = fresh.config(connect_timeout=1.0)  # loopback answers in ms; 1 s keeps the test short
    d["measurement"][0]["pv"] = "TDCM001199"
    tuner = MachineTuner(parse_config(d), tmp_path / "u.jsonl")
    with pytest.raises(UnknownPVError, match=r"TDCM001199 \(measurement\[0\]\.pv\)"):
        tuner.start()
    assert not (tmp_path / "u.jsonl").exists()
    # bounds wider than the IOC's drive limits
    d = fresh.config()
    d["parameter"][0]["upper"] = 2.0
    with pytest.raises(ConfigError, match="drive limits"):
        MachineTuner(parse_config(d), tmp_path / "w.jsonl").start()
    assert fresh.writes_since(fresh.mark) == []
    np.testing.assert_array_equal(fresh.setpoints(), START)


@epics
def test_a_start_within_the_dither_of_a_bound_is_refused_before_writing(fresh, tmp_path):
    d = fresh.config()
    d["parameter"][1]["upper"] = float(START[1]) + 0.005  # a = 0.0136 does not fit above
    with pytest.raises(MachineSafetyError, match="dither amplitude"):
        MachineTuner(parse_config(d), tmp_path / "edge.jsonl").start()
    assert fresh.writes_since(fresh.mark) == []


# --------------------------------------------------------------- restore
def _per_pv(values: list[list[float]]) -> dict[str, list[float]]:
    return {k: [v[i] for v in values] for i, k in enumerate(KNOBS)}


@epics
def test_after_kill_9_restore_ramps_back_to_the_start_from_the_journal(fresh, tmp_path, spawn):
    proc, journal, _, toml = _tuning(spawn, fresh, tmp_path, "k9", 30, "--quiet")
    proc.kill()
    proc.wait(timeout=60)
    left = fresh.setpoints()
    assert np.abs(left - START).max() > 1e-4  # the dither moved them (a = 0.0136)
    # the summary of the killed run says what to do
    killed = summarize(load_record(journal), journal=journal)
    assert f"cbf-tune restore --journal {journal}" in killed
    # every write was journaled as an intent before it was sent: the IOC received, per
    # PV, the journal's intended values in order (all of them, or all but the last, whose
    # puts the kill may have stopped), each after its intent line (one host clock; 1 ms
    # for the millisecond resolution of the journal's time)
    intents = events(journal, "intent")
    assert intents and all(e["purpose"] == "step" for e in intents)
    writes = fresh.writes_since(fresh.mark)
    got = {k: [w["value"] for w in writes if w["pv"] == k] for k in KNOBS}
    want = _per_pv([e["values"] for e in intents])
    for k in KNOBS:
        assert got[k] in (want[k], want[k][:-1]), k
    sent = {k: [w["t"] for w in writes if w["pv"] == k] for k in KNOBS}
    t_intent = [datetime.fromisoformat(e["time"]).timestamp() for e in intents]
    for k in KNOBS:
        assert all(t_w >= t_i - 1e-3 for t_w, t_i in zip(sent[k], t_intent)), k
    # so each setpoint is at the last intended value or the one before (exact doubles)
    for i in range(3):
        assert left[i] in (intents[-1]["values"][i], intents[-2]["values"][i]), i

    # the dry run shows the ramp and writes nothing
    mark = len(fresh.log_lines())
    out = tmp_path / "dry.log"
    assert (
        spawn(["restore", "--journal", str(journal), "--dry-run"], fresh.port, out).wait(
            timeout=WAIT
        )
        == 0
    ), out.read_text()
    assert "dry run: would ramp" in out.read_text()
    assert fresh.writes_since(mark) == []

    # the restore: back to START exactly (the last increment writes θ₀ itself), every
    # put within max_step of the one before, each journaled as a restore intent
    out = tmp_path / "restore.log"
    assert spawn(["restore", "--journal", str(journal), "--config", str(toml)], fresh.port,
                 out).wait(timeout=WAIT) == 0, out.read_text()  # fmt: skip
    assert "restored the run's start values" in out.read_text()
    np.testing.assert_array_equal(fresh.setpoints(), START)
    np.testing.assert_array_equal(fresh.readbacks(), START)
    assert_safe_writes(fresh.writes_since(fresh.mark))
    (ev,) = events(journal, "restore")
    assert ev["ok"] is True and ev["increments"] >= 1
    assert (
        len([e for e in events(journal, "intent") if e["purpose"] == "restore"]) == ev["increments"]
    )
    res = load_record(journal)  # still a readable record, with the restore in its events
    assert res.n_steps >= 30 and "no footer" in res.stop_reason
    # done: a second restore has nothing to do
    again = restore_from_journal(journal)
    assert again.ok and again.increments == [] and "nothing to do" in again.message


@epics
def test_restore_refuses_when_the_journal_and_the_machine_do_not_match(fresh, tmp_path):
    # a run that kept its result (no rollback): restore undoes it, if the machine matches
    journal = tmp_path / "run.jsonl"
    with MachineTuner(parse_config(fresh.config()), journal, rollback=False) as tuner:
        tuner.run(steps=20)
    mark = len(fresh.log_lines())
    # a config that differs from the journal's (another step limit)
    d = fresh.config()
    d["parameter"][1]["max_step"] = 0.02
    other = write_toml(d, tmp_path / "other.toml")
    with pytest.raises(ConfigError, match=r"TBSM502P01 max_step = 0.02 \(config\) vs 0.01"):
        restore_from_journal(journal, config=other)
    # a setpoint moved by something else since the run stopped
    fresh.put(KNOBS[2], 0.5)
    with pytest.raises(MachineSafetyError, match=r"TBSM602P01 = 0.5 \(the journal knows"):
        restore_from_journal(journal)
    assert [w["value"] for w in fresh.writes_since(mark)] == [0.5]  # only the manual put
    # put back where the run left it, it matches again: restored
    fresh.put(KNOBS[2], events(journal, "intent")[-1]["values"][2])
    assert restore_from_journal(journal, pause=0.0).ok
    np.testing.assert_array_equal(fresh.setpoints(), START)
    # not a machine journal
    bogus = tmp_path / "bogus.jsonl"
    bogus.write_text('{"kind": "header", "format_version": 1}\n')
    with pytest.raises(RecordError, match=r"not the journal of a machine run|header's 'knob'"):
        restore_from_journal(bogus)


@epics
def test_restore_refuses_while_the_run_is_still_going(fresh, tmp_path, spawn):
    proc, journal, _, _ = _tuning(spawn, fresh, tmp_path, "live", 3, "--quiet")
    with pytest.raises(EPICSError, match=rf"process {proc.pid} .* is still running"):
        restore_from_journal(journal)
    assert proc.poll() is None
    proc.terminate()
    assert proc.wait(timeout=WAIT) == 130
    assert load_record(journal).meta["rollback"] == "ok"


@epics
def test_tune_algo_overrides_the_configs_es_algo(fresh, tmp_path, capsys):
    """``cbf-tune tune --algo safe`` runs the config's [es] gains (designed for compensated)
    with the paper's Safe ES, and the journal records it; ``--algo newton`` with these
    frequencies (they collide for the Hessian estimate) is refused before any write."""
    from cbf_tune.cli.main import main

    toml = write_toml(fresh.config(), tmp_path / "run.toml")  # [es] algo = "compensated"
    journal = tmp_path / "safe.jsonl"
    argv = ["tune", "--config", str(toml), "--steps", "30", "--quiet"]
    assert main([*argv, "--algo", "safe", "--journal", str(journal)]) == 0, capsys.readouterr()
    rec = load_record(journal)
    assert rec.meta["controller"] == "SafeES" and rec.n_steps == 30
    assert_safe_writes(fresh.writes_since(fresh.mark))
    np.testing.assert_array_equal(fresh.setpoints(), START)  # rolled back
    mark = fresh.mark = fresh.reset()
    assert main([*argv, "--algo", "newton", "--journal", str(tmp_path / "n.jsonl")]) == 2
    assert "collide for the Hessian" in capsys.readouterr().err
    assert fresh.writes_since(mark) == []
    with pytest.raises(SystemExit):  # argparse: not a safe algorithm (usage error, exit 2)
        main([*argv, "--algo", "classical"])

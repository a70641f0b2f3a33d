"""MachineTuner and Machine against the soft IOC over Channel Access: the recovery, the
rollback, the safety layer for any optimizer, and every fault (``epics_support``: the IOC,
the configs, why these gains)."""

from __future__ import annotations

import math
import threading
from datetime import datetime
from typing import Any

import numpy as np
import pytest
from epics_support import (
    I_B,
    I_C,
    KNOBS,
    START,
    TestIOC,
    assert_safe_writes,
    epics,
    events,
    fresh_fixture,  # noqa: F401 - the fixtures ioc, fresh, protocol (CA and PVA)
    ioc_fixture,  # noqa: F401
    journal_lines,
    protocols_fixture,  # noqa: F401
    wait_until,
)

from cbf_tune import load_record
from cbf_tune.epics import Machine, MachineTuner, SafetyViolationError, parse_config
from cbf_tune.errors import BadReadingError, MachineSafetyError, ReadbackError
from cbf_tune.runs.journal import read_journal

pytest.importorskip("caproto")


@pytest.fixture
def started(fresh, tmp_path):
    """``started(name, steps=3, **machine)``: a tuner that made ``steps`` steps; every one
    is closed (rolled back) when the test ends, whatever happened."""
    made: list[MachineTuner] = []

    def make(name: str, steps: int = 3, **machine: Any) -> MachineTuner:
        tuner = MachineTuner(parse_config(fresh.config(**machine)), tmp_path / f"{name}.jsonl")
        made.append(tuner)
        tuner.start()
        for _ in range(steps):
            tuner.step()
        return tuner

    try:
        yield make
    finally:
        for tuner in made:
            tuner.close()


# ------------------------------------------------------------ the recovery
@epics
def test_safe_es_recovers_the_detuned_steering_plant_through_ca(fresh, tmp_path):
    """The detuned start of ``epics_support`` recovers in 300 steps through CA, with the
    example config's designed gains (ten times faster, ``steering_config``).

    Measured when these gains were shipped: in-process simulations of this exact loop
    (``cbf_tune.epics.setup.build_controller`` on the plant with its 10-sample average, 26
    noise seeds) ended (mean of the last 20 steps of 300) at I_b ∈ [−1.780, −1.752] mA,
    I_c ∈ [−0.507, −0.500] mA, with the lowest 10-sample I_c at −0.554 mA; the 10-step mean
    of I_b first reached −1.75 mA at steps 113–186.
    """
    cfg = parse_config(fresh.config())
    journal = tmp_path / "recover.jsonl"
    I_b0 = fresh.get(I_B)
    with MachineTuner(cfg, journal) as tuner:
        res = tuner.run(steps=300)
    assert res.stop_reason == "steps", res.meta.get("error")
    assert res.n_steps == 300
    assert res.meta["controller"] == "CompensatedSafeES" and res.meta["scaling"] is not None
    Ib, Ic = res.signals["I_b"][:, 0], res.signals["I_c"][:, 0]
    # start: the detune costs ~40 % of the beam (−1.06 mA against −1.80 at the optimum);
    # over the warm-up (22 steps, θ̂ at the start) the dither swings I_b by ±0.3 mA and its
    # mean was −1.083 … −1.091 mA in simulations
    assert Ib[:22].mean() > -1.15, Ib[:22]
    assert I_b0 > -1.2
    # end, mean of the last 20 steps: simulations of this loop gave [−1.780, −1.752] mA and
    # [−0.507, −0.500] mA over 26 seeds; the bounds leave ≥ 0.02 mA (6 σ of the 20-step
    # mean's noise, 0.0035 mA) beyond the worst of them
    assert Ib[-20:].mean() < -1.73, Ib[-20:]
    assert -0.53 < Ic[-20:].mean() < -0.47, Ic[-20:]
    # practical safety: the lowest 10-sample I_c in simulations was −0.554 mA; 0.046 mA more
    # is 7 σ of one 10-sample I_c (0.0063 mA)
    assert Ic.min() > -0.60, Ic.min()
    # the run record has every schema variable, every reading with severity and timestamp
    assert res.theta.shape == (300, 1, 3) and res.G_h.shape == (300, 1, 1, 3)
    assert np.isfinite(res.theta_hat).all() and np.isfinite(res.h).all()
    steps = read_journal(journal).steps
    assert all(s["action"] == "applied" and len(s["readings"]) == 4 for s in steps)
    r = steps[100]["readings"][0]
    assert set(r) >= {"pv", "value", "severity", "timestamp"} and r["severity"] == 0
    assert steps[100]["written"] == steps[100]["proposal"] == steps[100]["theta"]
    # IOC side: every put accepted, inside the bounds, within the step limit
    assert_safe_writes(fresh.writes_since(fresh.mark))
    # the run ended with a rollback to the start values (exact: the last ramp increment
    # writes the start value itself)
    assert res.meta["rollback"] == "ok"
    np.testing.assert_array_equal(fresh.setpoints(), START)
    np.testing.assert_array_equal(fresh.readbacks(), START)


# ----------------------------------------------------------------- rollback
@epics
def test_rollback_restores_the_start_setpoints_or_is_skipped_when_asked(fresh, tmp_path):
    cfg = parse_config(fresh.config())
    with MachineTuner(cfg, tmp_path / "a.jsonl") as tuner:
        for _ in range(60):
            tuner.step()
        moved = fresh.setpoints()
        assert np.abs(moved - START).max() > 1e-4  # the dither moved them (a = 0.0136)
        rep = tuner.rollback()
    assert rep.ok and rep.increments >= 1
    np.testing.assert_array_equal(fresh.setpoints(), START)
    assert_safe_writes(fresh.writes_since(fresh.mark))
    ev = [e for e in read_journal(tmp_path / "a.jsonl").events if e["event"] == "rollback"]
    assert ev and ev[0]["ok"] is True

    # no readback PVs in the config: the setpoints themselves are read back (the example
    # config's way), and no rollback when asked
    mark = fresh.reset()
    d = fresh.config()
    for p in d["parameter"]:
        del p["readback"]
    with MachineTuner(parse_config(d), tmp_path / "b.jsonl", rollback=False) as tuner:
        tuner.run(steps=20)
    res = load_record(tmp_path / "b.jsonl")
    assert res.meta["rollback"] == "disabled"
    left = fresh.setpoints()
    np.testing.assert_array_equal(
        left, np.array(read_journal(tmp_path / "b.jsonl").steps[-1]["written"])
    )
    assert_safe_writes(fresh.writes_since(mark))


@epics
def test_any_optimizer_can_drive_the_machine_through_the_safety_layer(fresh):
    """Machine.evaluate: the same checks for a script or an optimizer other than Safe ES."""
    cfg = parse_config(fresh.config())
    with Machine(cfg) as m:
        np.testing.assert_array_equal(m.initial, START)
        first = m.evaluate(START + [0.005, -0.005, 0.0])
        second = m.evaluate(START + [0.01, -0.01, 0.005])
        with pytest.raises(MachineSafetyError, match="max_step"):
            m.evaluate(START + [0.05, 0.0, 0.0])
        rep = m.restore()
    # back by 0.01 = max_step: floor(1) + 1 = 2 increments, each strictly below max_step
    assert rep.ok and rep.increments == 2
    for out in (first, second):
        assert math.isfinite(out.J) and out.h.shape == (1,) and len(out.readings) == 4
        # h is the config's expression of the averaged I_c
        assert out.h[0] == pytest.approx(10 * (0.5 + out.values["I_c"]), rel=1e-12)
    writes = fresh.writes_since(fresh.mark)
    assert len(writes) == 3 * (2 + 2)  # two evaluations and the two restore increments
    assert_safe_writes(writes)
    np.testing.assert_array_equal(fresh.setpoints(), START)


# ------------------------------------------------------------------ faults
@pytest.mark.parametrize(
    ("fault", "reason"),
    [("nan", "nan"), ("invalid", "invalid"), ("stale", "stale")],
)
@epics
def test_bad_readings_hold_then_stop_and_roll_back(fresh, started, fault, reason):
    tuner = started(fault)
    fresh.put("FAULT", fault)
    with pytest.raises(BadReadingError, match=reason):
        tuner.step()
    holds = events(tuner.journal_path, "hold")
    assert len(holds) == 4  # max_retries = 3: the first attempt and 3 retries, all held
    assert all(reason in h["reason"] and h["action"] == "held" for h in holds)
    if fault == "stale":
        # no fresh update comes, so each retry waits max_age = 0.5 s after the attempt
        # before: a stale signal is held through for about (max_retries + 1)·max_age;
        # 2 ms less for the millisecond resolution of the two journal times
        t = np.array([datetime.fromisoformat(h["time"]).timestamp() for h in holds])
        assert np.diff(t).min() >= 0.5 - 0.002, np.diff(t)
    assert read_journal(tuner.journal_path).steps[-1]["step"] == 2  # nothing fed to ES
    written = fresh.writes_since(fresh.mark)
    assert len(written) == 4 * 3  # 3 steps + the held one: one write each, no re-write
    fresh.put("FAULT", "none")
    tuner.close(stop_reason="bad_readings")
    np.testing.assert_array_equal(fresh.setpoints(), START)
    assert_safe_writes(fresh.writes_since(fresh.mark))


@epics
def test_a_transient_bad_reading_holds_the_step_then_it_completes(fresh, started):
    # the fault is cleared once the first held attempt is journaled (a condition, not a
    # timer); max_retries 1000 holds through any delay of that on a loaded machine
    tuner = started("transient", max_retries=1000)
    fresh.put("FAULT", "nan")

    def clear() -> None:
        wait_until(lambda: journal_lines(tuner.journal_path, "event", "hold"), "a held attempt")
        fresh.put("FAULT", "none")

    clearer = threading.Thread(target=clear, daemon=True)
    clearer.start()
    try:
        out = tuner.step()
    finally:
        clearer.join(timeout=60)
    assert out.holds >= 1 and out.action == "applied" and math.isfinite(out.J)
    line = read_journal(tuner.journal_path).steps[3]
    assert line["holds"] == out.holds and "held" in line["reason"]


@epics
def test_beam_off_is_a_safety_violation_and_stops(fresh, started):
    tuner = started("beam_off")
    fresh.put("FAULT", "beam_off")
    with pytest.raises(SafetyViolationError, match="MAJOR"):
        tuner.step()
    (v,) = events(tuner.journal_path, "violation")
    assert I_C in v["reason"] and v["action"] == "stopped"
    # beam off: only the monitor's noise, σ = 0.02/√5 mA per IOC sample on I_c; 0.1 mA is
    # 11 σ, and 4 σ below the smallest |I_c| with beam (0.23 mA, the plant's docstring)
    assert any(
        r["pv"] == I_C and r["severity"] == 2 and abs(r["value"]) < 0.1 for r in v["readings"]
    )
    fresh.put("FAULT", "none")
    tuner.close(stop_reason="safety_violation")
    np.testing.assert_array_equal(fresh.setpoints(), START)


@epics
def test_readback_that_does_not_follow_stops_the_run(fresh, started):
    tuner = started("rb")
    fresh.put("FAULT", "readback_stuck")
    with pytest.raises(ReadbackError, match="did not agree"):
        tuner.step()
    tuner.close(stop_reason="readback")
    res = load_record(tuner.journal_path)
    # the rollback's own readback check fails too, and the record says so
    assert res.meta["rollback"].startswith("FAILED") and res.meta["set_by_hand"]
    assert_safe_writes(fresh.writes_since(fresh.mark))


@epics
def test_refused_proposals_are_never_written(fresh, tmp_path):
    class Proposer:
        """Proposes a fixed sequence; the last one jumps by more than max_step."""

        def __init__(self) -> None:
            self.todo = [START, START + [0.005, 0, 0], START + [0.5, 0, 0]]

        def ask(self):
            return self.todo[0]

        def tell(self, J, h):
            self.todo.pop(0)

    cfg = parse_config(fresh.config())
    tuner = MachineTuner(cfg, tmp_path / "refused.jsonl", controller=Proposer())
    tuner.start()
    try:
        tuner.step()
        tuner.step()
        with pytest.raises(MachineSafetyError, match="more than max_step"):
            tuner.step()
        m = tuner.machine
        with pytest.raises(MachineSafetyError, match="outside"):
            m.check([1.5, 0.0, 0.0])
        with pytest.raises(MachineSafetyError, match="not finite"):
            m.check([math.nan, 0.0, 0.0])
    finally:
        tuner.close(stop_reason="refused")
    (ev,) = events(tuner.journal_path, "refused")
    assert ev["written"] is None and ev["action"] == "refused"
    writes = fresh.writes_since(fresh.mark)
    # accepted moves were 0 and 0.005 (+ float rounding); the refused one, 0.5, never came
    assert max(abs(w["value"] - START[0]) for w in writes if w["pv"] == KNOBS[0]) < 0.01
    assert_safe_writes(writes)


@epics
def test_an_ioc_that_dies_is_a_disconnect_and_the_failed_rollback_is_reported(
    tmp_path, monkeypatch, seed, protocol
):
    server = TestIOC(tmp_path, seed=seed, prefix="D:", protocol=protocol)
    try:
        for k, v in server.env().items():
            monkeypatch.setenv(k, v)
        cfg = parse_config(server.config(prefix="D:", write_timeout=0.5))
        tuner = MachineTuner(cfg, tmp_path / "dead.jsonl")
        tuner.start()
        try:
            for _ in range(3):
                tuner.step()
            # the IOC dies after the 4th step's write was verified: its readings meet the
            # dead IOC (a condition: the real acquire runs once the process is gone)
            acquire = tuner.machine.acquire

            def acquire_after_death(**kw: Any):
                server.proc.kill()
                server.proc.wait(timeout=60)
                return acquire(**kw)

            tuner.machine.acquire = acquire_after_death
            with pytest.raises(BadReadingError, match="disconnected"):
                tuner.step()
        finally:
            tuner.close(stop_reason="bad_readings")
    finally:
        server.stop()
    res = load_record(tmp_path / "dead.jsonl")
    assert res.n_steps == 3
    assert res.meta["rollback"].startswith("FAILED")
    assert "D:TBSM402P01 = " in res.meta["set_by_hand"]

"""One vocabulary of stop reasons: the enum, its detail, old records' free text, exit codes."""

import signal

import numpy as np
import pytest

from cbf_tune import RunConfig, load_record, run
from cbf_tune.errors import (
    BadReadingError,
    HardFloorError,
    NonFiniteError,
    ReadbackError,
    SafetyViolationError,
)
from cbf_tune.runs.stop import Stop, StopReason, reason_for


@pytest.mark.parametrize(
    ("old", "reason"),
    [  # what records and journals wrote before the enum (runner, tuner, loader)
        ("steps", StopReason.STEPS),
        ("interrupted (SIGTERM)", StopReason.INTERRUPTED),
        ("interrupted (Ctrl-C)", StopReason.INTERRUPTED),
        ("interrupted", StopReason.INTERRUPTED),
        ("interrupted (no footer: the run did not finish)", StopReason.UNFINISHED),
        ("h below floor -0.5 at step 1201", StopReason.H_FLOOR),
        ("goal J <= 10 reached at step 1715", StopReason.GOAL),
        ("h_floor", StopReason.H_FLOOR),
        ("bad_readings", StopReason.BAD_READINGS),
        ("error", StopReason.ERROR),
        ("", StopReason.UNKNOWN),
        ("something else", StopReason.UNKNOWN),
    ],
)
def test_old_free_text_reasons_map_to_the_enum(old, reason):
    assert StopReason.parse(old) is reason


def test_an_old_record_loads_with_its_reason_mapped_and_its_text_kept(tmp_path):
    rec = run(RunConfig(plant="quadratic", steps=20), progress=False)
    rec.meta["stop_reason"] = "interrupted (SIGTERM)"  # as the runner wrote it before
    rec.meta.pop("stop_detail", None)
    rec.save(tmp_path / "old.nc")
    back = load_record(tmp_path / "old.nc")
    assert back.stop_reason is StopReason.INTERRUPTED
    assert back.stop_detail == "interrupted (SIGTERM)"  # the old text, where nothing newer is
    assert "stop: interrupted" in str(back.summary())


def test_errors_map_to_the_machine_reasons_and_exit_codes():
    assert reason_for(HardFloorError("x")) is StopReason.H_FLOOR
    assert reason_for(SafetyViolationError("x")) is StopReason.SAFETY_VIOLATION
    assert reason_for(BadReadingError("x")) is StopReason.BAD_READINGS
    assert reason_for(ReadbackError("x")) is StopReason.READBACK
    assert reason_for(NonFiniteError("x")) is StopReason.ERROR
    assert reason_for(KeyError("x")) is StopReason.ERROR  # a bug in a plant or a hook
    assert Stop(StopReason.STEPS).exit_code == 0 and Stop(StopReason.GOAL).exit_code == 0
    assert Stop(StopReason.H_FLOOR).exit_code == 1
    sigterm = Stop(StopReason.INTERRUPTED, signum=signal.SIGTERM)
    assert sigterm.exit_code == 128 + signal.SIGTERM


def test_a_finished_run_records_no_detail_and_its_bytes_keep_the_old_meta():
    rec = run(RunConfig(plant="quadratic", steps=20), progress=False)
    assert rec.stop_reason == "steps" and rec.stop_detail == ""
    assert "stop_detail" not in rec.meta  # the meta of a finished run is as it was
    assert np.isfinite(rec.J).all()

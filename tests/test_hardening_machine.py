"""Hardening, second round, on the machine side (the steering soft IOC): input that should
be refused is refused before any write — the IOC's write log stays empty — and the refusal
names the flag (issue 22, items 3, 6, 7, 12, 13, 18, 19)."""

from __future__ import annotations

import numpy as np
import pytest
from epics_support import (
    START,
    config_dict,
    fresh_fixture,  # noqa: F401 - the fixtures ioc, fresh
    ioc_fixture,  # noqa: F401
    write_toml,
)

from cbf_tune.cli.main import main

pytest.importorskip("caproto")

pytestmark = [pytest.mark.epics, pytest.mark.integration]


def _refused(fresh, argv, capsys, *words) -> None:
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "internal error" not in err and all(w in err for w in words), err
    assert fresh.writes_since(fresh.mark) == []  # nothing was written to the machine
    np.testing.assert_array_equal(fresh.setpoints(), START)


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--probe-amplitude=1e9"], ["--probe-amplitude", "at most"]),  # item 3: no clamp
        (["--probe-amplitude=-1"], ["--probe-amplitude must be > 0"]),  # item 20: its message
        (["--limit", "omega_max=0"], ["--limit omega_max"]),  # item 6
        (["--limit", "ripple=0"], ["--limit ripple"]),
        (["--goal", "nan"], ["--goal"]),  # item 7
        (["--limit", "h_floor=nan"], ["--limit h_floor"]),
    ],
    ids=["amplitude 1e9", "amplitude -1", "omega_max 0", "ripple 0", "goal nan", "floor nan"],
)
def test_bad_probe_input_is_refused_before_any_write(fresh, tmp_path, capsys, flags, words):
    machine = write_toml(config_dict(), tmp_path / "machine.toml")
    argv = ["design", "--config", str(machine), "--probe", "80", "--journal",
            str(tmp_path / "p.jsonl"), *flags]  # fmt: skip
    _refused(fresh, argv, capsys, *words)
    assert not (tmp_path / "p-1.jsonl").exists()


def test_tune_steps_0_is_refused_before_connecting(fresh, tmp_path, capsys):
    # item 12: it connected and wrote a journal (header, start, rollback, footer) first
    cfg = write_toml(config_dict(), tmp_path / "run.toml")
    j = tmp_path / "t.jsonl"
    _refused(fresh, ["tune", "--config", str(cfg), "--steps", "0", "--journal", str(j)],
             capsys, "--steps")  # fmt: skip
    assert not j.exists()


def test_tune_journal_that_exists_or_is_not_jsonl_is_refused_first(fresh, tmp_path, capsys):
    # item 13: Python's "pass overwrite=True"; x.txt tuned the machine, then failed
    cfg = write_toml(config_dict(), tmp_path / "run.toml")
    old = tmp_path / "old.jsonl"
    old.write_text("earlier run\n")
    _refused(fresh, ["tune", "--config", str(cfg), "--steps", "3", "--journal", str(old)],
             capsys, "--overwrite")  # fmt: skip
    assert old.read_text() == "earlier run\n"
    _refused(fresh, ["tune", "--config", str(cfg), "--steps", "3", "--journal",
                     str(tmp_path / "x.txt")], capsys, ".jsonl")  # fmt: skip


def test_tune_dry_run_writes_nothing(fresh, tmp_path, capsys, monkeypatch):
    # item 19: the README says a dry run writes nothing; it wrote runs/tune-*.jsonl
    cfg = write_toml(config_dict(), tmp_path / "run.toml")
    monkeypatch.chdir(tmp_path)
    rc = main(["tune", "--config", str(cfg), "--dry-run", "--steps", "3", "--quiet"])
    assert rc == 0, capsys.readouterr()
    assert not (tmp_path / "runs").exists()
    assert fresh.writes_since(fresh.mark) == []


def test_restore_while_the_ioc_is_down_exits_1_as_its_help_says(
    fresh, tmp_path, capsys, monkeypatch
):
    # item 18: a journal of a (dry) run, then nobody answers on the port: refused, exit 1
    cfg = write_toml(config_dict(connect_timeout=1.0), tmp_path / "run.toml")  # loopback: ms
    j = tmp_path / "j.jsonl"
    assert main(["tune", "--config", str(cfg), "--dry-run", "--steps", "2", "--quiet",
                 "--journal", str(j)]) == 0  # fmt: skip
    capsys.readouterr()
    monkeypatch.setenv("EPICS_CA_SERVER_PORT", "1")  # nothing serves Channel Access there
    rc = main(["restore", "--journal", str(j)])
    err = capsys.readouterr().err
    assert rc == 1 and "internal error" not in err, err
    assert fresh.writes_since(fresh.mark) == []

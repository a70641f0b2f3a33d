"""Hardening, second round: each reproduction of the fault list as a test.

The CLI cases call ``cbf_tune.cli.main`` in this process where that runs the same path as
the command (cheap, fast tier); the ones about a real process (a signal at start-up) run
``cbf-tune`` in a child process, marked ``integration``.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from run_helpers import cli_process

from cbf_tune.cli.main import main
from cbf_tune.runs import runner
from cbf_tune.runs.records import RunResult, load_record


def _run(args: list[str], capsys) -> tuple[int, str, str]:
    rc = main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# ------------------------------------------------------------- 1: signals at start-up
def test_sigint_while_the_record_is_allocated_stops_the_run_before_its_first_step(
    tmp_path, monkeypatch, capsys
):
    # the signal arrives before the run's own guard is armed (issue 22, item 1): it must be
    # handed on and honoured, not remembered while all 3000 steps run
    real = runner.allocate

    def allocate(*a, **kw):
        signal.raise_signal(signal.SIGINT)
        return real(*a, **kw)

    monkeypatch.setattr(runner, "allocate", allocate)
    out = tmp_path / "o"
    rc, _, err = _run(["run", "quadratic", "--steps", "3000", "--quiet", "--out", str(out)], capsys)
    assert rc == 130
    assert "after 0 completed step(s)" in err and not (out / "record.nc").exists()


def test_sigterm_before_any_command_runs_exits_143(monkeypatch, capsys):
    # a signal while the parser is built: owned by main's guard from its first line
    cli = sys.modules["cbf_tune.cli.main"]  # the package re-exports main()

    real = cli.build_parser

    def build():
        signal.raise_signal(signal.SIGTERM)
        return real()

    monkeypatch.setattr(cli, "build_parser", build)
    rc, _, err = _run(["plants"], capsys)
    assert rc == 143 and "SIGTERM" in err


@pytest.mark.integration
@pytest.mark.parametrize("sigint_ignored", [False, True])
def test_a_ctrl_c_at_start_up_stops_a_long_run(tmp_path, sigint_ignored):
    # the reproduction: a long run signalled while it starts; whenever the signal lands,
    # the run stops early (a lost signal ran all 1,000,000 steps)
    out = tmp_path / "o"
    args = ["run", "quadratic", "--steps", "1000000", "--quiet", "--out", str(out)]
    with cli_process(args, env={}, sigint_ignored=sigint_ignored) as proc:
        import time

        time.sleep(0.3)  # somewhere in start-up; the outcome must not depend on where
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=600)
    assert proc.returncode == 130, err
    done = int(re.search(r"after (\d+) completed", err).group(1))
    assert done < 1_000_000
    if done:
        assert load_record(out / "record.nc").n_steps == done


# ------------------------------------------------------------- 2: record write fails
def test_a_record_that_cannot_be_written_goes_to_a_named_fallback(tmp_path, monkeypatch, capsys):
    out = tmp_path / "o"
    real = RunResult.save

    def save(self, path, **kw):
        if Path(path).parent == out:
            from cbf_tune.errors import RecordError

            raise RecordError(f"cannot write record {path}: [Errno 13] Permission denied")
        return real(self, path, **kw)

    monkeypatch.setattr(RunResult, "save", save)
    rc, _, err = _run(["run", "quadratic", "--steps", "40", "--quiet", "--out", str(out)], capsys)
    assert rc == 1
    m = re.search(r"the 40 completed step\(s\) are saved in (\S+) instead", err)
    assert m, err
    rescue = Path(m.group(1))
    try:
        assert load_record(rescue).n_steps == 40
    finally:
        rescue.unlink(missing_ok=True)


# ------------------------------------------------------------- 4: memory of the record
def test_a_record_larger_than_half_the_memory_is_refused_before_allocation(
    tmp_path, monkeypatch, capsys
):
    from cbf_tune.cli import checks

    monkeypatch.setattr(checks, "available_memory", lambda: 2**30)  # a 1 GiB host
    allocated = []
    monkeypatch.setattr(runner, "allocate", lambda *a, **kw: allocated.append(a))
    out = tmp_path / "o"
    rc, _, err = _run(["run", "quadratic", "--steps", "20000000", "--out", str(out)], capsys)
    assert rc == 2 and "--force" in err and "GiB" in err
    assert not allocated and not out.exists()


def test_the_record_estimate_is_the_allocation():
    from cbf_tune.cli.checks import record_bytes
    from cbf_tune.runs.schema import allocate

    for exact in (False, True):
        arr = allocate(7, 3, 2, 2, exact=exact)
        assert record_bytes(7, 3, 2, 2, exact=exact) == sum(a.nbytes for a in arr.values()) + 56


# ------------------------------------------------------------- helper: subprocess CLI
def cli(*args: str, timeout: float = 300, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``cbf-tune ARGS`` in a child process (killed by ``run`` on the timeout)."""
    return subprocess.run(
        [sys.executable, "-m", "cbf_tune.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )

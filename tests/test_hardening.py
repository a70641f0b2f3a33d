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

from cbf_tune.cli.main import main
from cbf_tune.runs import sinks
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
    real = sinks.allocate  # the record's arrays are the run loop's sink

    def allocate(*a, **kw):
        signal.raise_signal(signal.SIGINT)
        return real(*a, **kw)

    monkeypatch.setattr(sinks, "allocate", allocate)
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
    monkeypatch.setattr(sinks, "allocate", lambda *a, **kw: allocated.append(a))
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


# ------------------------------------------------------------- 5, 11: the checked loader
@pytest.fixture(scope="module")
def nc_record(tmp_path_factory):
    from cbf_tune import RunConfig, run

    res = run(RunConfig(plant="quadratic", steps=30), progress=False)
    return res.save(tmp_path_factory.mktemp("rec") / "rec.nc")


def test_corrupted_records_through_plot_exit_2_never_an_internal_error(nc_record, tmp_path, capsys):
    # 40 single-bit flips spread over the file (the fuzz runs more): plot either draws the
    # record (a flip in padding the checksum does not cover) or refuses it with exit 2
    import numpy as np

    data = nc_record.read_bytes()
    rng = np.random.default_rng(22)
    for k, off in enumerate(rng.choice(len(data), 40, replace=False)):
        bad = bytearray(data)
        bad[off] ^= 1 << int(rng.integers(8))
        path = tmp_path / f"flip{k}.nc"
        path.write_bytes(bytes(bad))
        rc = main(["plot", str(path), "--out", str(tmp_path / f"f{k}")])
        err = capsys.readouterr().err
        assert rc in (0, 2) and "internal error" not in err, (off, err)
        if rc == 2:
            assert str(path) in err


def test_a_record_whose_parse_does_not_end_is_refused_after_the_time_bound(nc_record, monkeypatch):
    # the parse runs in a forked child: a parser stuck in a loop (here: a sleep, as the
    # h5netcdf loop on a damaged file was) is killed and reported, not waited for
    import time

    from cbf_tune.errors import RecordError
    from cbf_tune.runs.bounded import load_bounded

    monkeypatch.setattr(RunResult, "load", classmethod(lambda cls, p: time.sleep(3600)))
    with pytest.raises(RecordError, match="took longer than 1 s"):
        load_bounded(nc_record, timeout=1.0)


JOURNAL_HEADER = (
    '{"kind":"header","format_version":2,"config":{"plant":"x"},"knob":["a","b"],'
    '"constraint":["h"],"theta0":[0.0,0.0]}'
)


def _step(i, t=None, **kw):
    import json

    line = {"kind": "step", "step": i, "t": 0.1 * i if t is None else t, "theta": [0.0, 0.0],
            "J": 1.0, "h": [1.0], **kw}  # fmt: skip
    return json.dumps(line)


@pytest.mark.parametrize(
    "lines, line, words",
    [
        ([_step(0, J=None).replace('"J": null', '"J": 1e999999')], 2, "'J'"),
        (['{"kind":"step","step":0,"J":1.0}'], 2, "without 'theta'"),
        ([_step(0), _step(0).replace('"step": 0', '"step": 1.5')], 3, "step = 1.5"),
        ([_step(0).replace('"step": 0', '"step": -5')], 2, "step = -5"),
        ([_step(0), _step(0)], 3, "expected 1"),
        ([_step(1), _step(0)], 2, "expected 0"),
        ([_step(0), _step(1, t=0.0)], 3, "does not increase"),
        ([_step(0), '{"kind":"surprise"}'], 3, "kind 'surprise'"),
        (
            [_step(0), '{"kind":"event","event":"x","v":' + "[" * 100_000 + "]" * 100_000 + "}"],
            3,
            "nested deeper",
        ),
    ],
    ids=[
        "J inf",
        "no theta",
        "step 1.5",
        "step -5",
        "duplicate",
        "reversed",
        "t back",
        "unknown kind",
        "nested 100k",
    ],
)
def test_damaged_journal_lines_are_refused_naming_the_line(tmp_path, capsys, lines, line, words):
    path = tmp_path / "j.jsonl"
    path.write_text("\n".join([JOURNAL_HEADER, *lines]) + "\n", encoding="utf-8")
    for argv in (["plot", str(path)], ["restore", "--journal", str(path), "--dry-run"]):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and f"{path}:{line}:" in err and words in err, (argv, err)
        assert "internal error" not in err


@pytest.mark.parametrize(
    "change, words",
    [('"config":{"plant":"x"}', '"config":"x"'), ('"theta0":[0.0,0.0]', '"theta0":[0.0]')],
    ids=["config a string", "theta0 short"],
)
def test_a_damaged_journal_header_is_refused_by_plot_and_restore(tmp_path, capsys, change, words):
    path = tmp_path / "j.jsonl"
    head = JOURNAL_HEADER.replace(change, words)
    path.write_text(head + "\n" + _step(0) + "\n", encoding="utf-8")
    for argv in (["plot", str(path)], ["restore", "--journal", str(path), "--dry-run"]):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and f"{path}:1:" in err and "internal error" not in err, (argv, err)


def test_a_good_journal_still_loads(tmp_path):
    path = tmp_path / "j.jsonl"
    path.write_text("\n".join([JOURNAL_HEADER, _step(0), _step(1)]) + "\n", encoding="utf-8")
    assert load_record(path).n_steps == 2


# ------------------------------------------------------------- 6-9: run and design input
@pytest.mark.parametrize(
    "flags, words",
    [
        (["--filter", "qp", "--filter-option", "fast=no"], "fast is a flag"),  # item 8
        (["--filter", "qp", "--filter-option", "m_plus_cap=no"], "m_plus_cap is a flag"),
        (["--filter", "qp", "--filter-option", "m_plus_cap=nan"], "m_plus_cap is a flag"),
        (["--filter", "qp", "--filter-option", "m_plus_cap=-1"], "m_plus_cap is a flag"),
        (["--filter", "qp", "--filter-option", "lower=[1,1,1]"], "2 numbers"),  # item 9
        (["--theta0=5,5"], "no room for the dither"),
    ],
    ids=["fast=no", "cap=no", "cap=nan", "cap=-1", "lower of 3", "theta0 on the bound"],
)
def test_bad_run_options_are_refused_before_the_run_files(tmp_path, capsys, flags, words):
    out = tmp_path / "o"
    rc, _, err = _run(["run", "quadratic", "--steps", "20", "--quiet", "--out", str(out),
                       *flags], capsys)  # fmt: skip
    assert rc == 2 and words in err, err
    assert not out.exists()


def test_a_ragged_toml_theta0_is_a_config_error(tmp_path, capsys):
    cfg = tmp_path / "r.toml"
    cfg.write_text('plant = "quadratic"\ntheta0 = [[1, 2], [1]]\n')
    rc, _, err = _run(["run", "--config", str(cfg), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "different lengths" in err and "internal error" not in err


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--limit", "omega_max=0"], "--limit omega_max"),  # item 6
        (["--limit", "ripple=0"], "--limit ripple"),
        (["--goal", "nan"], "--goal"),  # item 7
        (["--goal", "inf"], "--goal"),
        (["--limit", "h_floor=nan"], "--limit h_floor"),
        (["--limit", "h_floor=inf"], "--limit h_floor"),
        (["--limit", "dip=true"], "--limit dip"),
        (["--limit", "min_gamma=-1"], "--limit min_gamma"),
        (["--limit", "J_noise=-1"], "--limit J_noise"),
        (["--episodes", "0"], "--episodes"),
        (["--J-scale", "0"], "--J-scale"),
        (["--horizon", "0"], "--horizon"),
        (["--horizon", "-5"], "--horizon"),
        (["--horizon", "1000000000000"], "--horizon"),
    ],
)
def test_bad_design_input_is_refused_before_the_design(tmp_path, capsys, flags, words):
    out = tmp_path / "g.toml"
    rc, _, err = _run(["design", "quadratic", "--out", str(out), *flags], capsys)
    assert rc == 2 and words in err and "internal error" not in err, err
    assert not out.exists()


# ------------------------------------------------------------- 10, 17: cbf-tune ioc
@pytest.mark.parametrize(
    "flags, words",
    [
        (["--port", "70000"], "0..65535"),
        (["--port", "-1"], "0..65535"),
        (["--interface", "999.1.1.1"], "not an IP address"),
        (["--write-log", "/proc/no-such-dir/w.jsonl"], "--write-log"),
        (["--alias", "I_b=TBSM402P01"], "already a PV"),  # item 10: a setpoint's name
    ],
    ids=["port 70000", "port -1", "interface", "write log", "alias a setpoint"],
)
def test_bad_ioc_options_are_refused_before_serving(capsys, flags, words):
    pytest.importorskip("caproto")
    rc, out, err = _run(["ioc", "steering", *flags], capsys)
    assert rc == 2 and words in err and "serving on" not in out, (out, err)


@pytest.mark.integration
def test_an_ioc_on_a_port_another_server_holds_is_refused(tmp_path):
    # item 10: it served anyway on a random TCP port, and reads alternated between the two
    import socket

    pytest.importorskip("caproto")
    with socket.socket() as other:
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        r = cli("ioc", "steering", "--port", str(port), timeout=120)  # killed on timeout
    assert r.returncode == 2 and "already in use" in r.stderr and "serving on" not in r.stdout


# ------------------------------------------------------------- 16: out and theta0
def test_a_toml_out_is_used_and_an_empty_out_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "r.toml"
    cfg.write_text(f'plant = "quadratic"\nsteps = 20\nout = "{tmp_path / "from-toml"}"\n')
    rc, _, err = _run(["run", "--config", str(cfg), "--quiet"], capsys)
    assert rc == 0 and (tmp_path / "from-toml" / "record.nc").exists(), err
    rc, _, err = _run(["run", "quadratic", "--steps", "20", "--out", ""], capsys)
    assert rc == 2 and "--out is empty" in err
    assert not (tmp_path / "record.nc").exists()


def test_plot_out_a_folder_writes_inside_it(tmp_path, nc_record, capsys):
    folder = tmp_path / "figs"
    folder.mkdir()
    rc, _, _ = _run(["plot", str(nc_record), "--out", str(folder)], capsys)
    assert rc == 0 and (folder / "rec.png").exists() and not (tmp_path / "figs.png").exists()


def test_theta0_with_an_empty_item_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "quadratic", "--theta0=1,,2", "--out", str(tmp_path / "o")])
    assert exc.value.code == 2 and "empty item" in capsys.readouterr().err


# ------------------------------------------------------------- 7, 20: messages and values
def test_design_says_what_it_does_before_the_long_part(capsys, monkeypatch):
    # item 7: `cbf-tune design lebt` printed nothing for 500 s
    from cbf_tune.design import designer

    def stop(*a, **kw):
        raise KeyboardInterrupt  # the long part starts: what was printed before it?

    monkeypatch.setattr(designer, "design_from_model", stop)
    rc = main(["design", "quadratic"])
    assert rc == 130 and "designing compensated gains for 'quadratic'" in capsys.readouterr().err


@pytest.mark.parametrize(
    "change, words",
    [
        ({"dt": 1e-300}, "dt = 1e-300 s is below"),
        ({"a": 1e-300}, "a = 1e-300 is below"),
        ({"warmup_steps": 10**20}, "warmup_steps = 100000000000000000000 is above"),
        ({"omegas": [314.16, 11.0]}, "Use dt < 0.00999998 s"),  # not "< 0.01", the dt given
    ],
)
def test_es_parameters_out_of_any_real_range_are_refused(change, words):
    from cbf_tune.core.params import ESParams
    from cbf_tune.errors import ParameterError

    p = ESParams(dt=0.01, a=0.05, k=1.0, omega_f=4.0, omegas=[7.0, 11.0])
    with pytest.raises(ParameterError, match=re.escape(words)):
        p.replace(**change)


def test_a_start_of_booleans_is_refused():
    from cbf_tune.core.es import SafeES
    from cbf_tune.core.params import ESParams
    from cbf_tune.errors import ShapeError

    p = ESParams(dt=0.01, a=0.05, k=1.0, omega_f=4.0, omegas=[7.0, 11.0])
    with pytest.raises(ShapeError, match="numeric"):
        SafeES(p, [True, False])


# ------------------------------------------------------------- 15: sweep workers
def _children(pid: int) -> set[int]:
    """Live processes whose parent is ``pid`` (from /proc)."""
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.add(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.integration
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and PDEATHSIG")
def test_a_sweep_killed_with_sigkill_leaves_no_orphan_workers(tmp_path):
    import time

    from run_helpers import wait_for

    spec = tmp_path / "s.toml"
    spec.write_text('[base]\nplant = "quadratic"\nsteps = 400000\n[grid]\nseed = [0, 1, 2, 3]\n')
    proc = subprocess.Popen(
        [sys.executable, "-m", "cbf_tune.cli", "sweep", str(spec), "--out", str(tmp_path / "o"),
         "--processes", "2", "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    kids: set[int] = set()
    try:
        # the two workers and the resource tracker (generous: the spawn imports cbf_tune)
        wait_for(lambda: len(_children(proc.pid)) >= 3, 300, "the pool's processes")
        time.sleep(1.0)  # let the workers finish their initializer (no timing is asserted)
        kids = _children(proc.pid)
        proc.kill()
        proc.wait(timeout=60)
        wait_for(lambda: not any(_alive(k) for k in kids), 120, "the workers to end")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=60)
        for k in kids:
            if _alive(k):
                os.kill(k, signal.SIGKILL)


# ------------------------------------------------------------- found by the fuzz
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_signal_swallowed_under_mains_guard_is_raised_by_the_runs_guard():
    # the fuzz: SIGINT landed in a __del__ while main's guard was armed; its raise was
    # dropped ("Exception ignored") and the run went on to its end
    from cbf_tune.signals import RunInterrupted, SignalGuard

    class _SignalOnDelete:
        def __del__(self) -> None:
            signal.raise_signal(signal.SIGINT)
            _ = sum(range(10))  # a few bytecodes for the handler to run in

    with SignalGuard():
        obj = _SignalOnDelete()
        del obj  # the handler's raise is dropped here
        with SignalGuard(armed=False) as run_guard, pytest.raises(RunInterrupted):
            run_guard.armed = True


def test_tune_journal_in_a_folder_that_cannot_be_made_is_refused_first(capsys):
    # the fuzz: an internal FileNotFoundError after connecting
    rc, _, err = _run(["tune", "--config", "none.toml", "--steps", "3", "--journal",
                       "/proc/no-such-dir/j.jsonl"], capsys)  # fmt: skip
    assert rc == 2 and "cannot write into its folder" in err and "internal error" not in err

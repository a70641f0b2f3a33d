"""A seeded fuzz of the ``cbf-tune`` commands and the record/journal loader.

Run::

    nice python -m cbf_tune.comparisons.fuzz_cli --seed 0 --out fuzz-report.json

It draws cases from a seeded :class:`numpy.random.Generator`, in six families:

* ``run``: ``cbf-tune run`` with 1-4 flags drawn from pools of good and bad values
  (``--set``, ``--filter-option``, ``--option``, ``--theta0``, ``--steps``, TOML files ...);
* ``design``: ``cbf-tune design PLANT`` with bad flags and limits;
* ``record``: a NetCDF record damaged (bit flips, truncation, garbage) read by ``plot``,
  ``crosscheck --record`` and ``load_record``;
* ``journal``: a journal damaged line by line, read by ``plot``, ``restore --dry-run`` and
  ``load_record``;
* ``signal``: a run sent SIGINT or SIGTERM at a random moment of its life, or whose record
  cannot be written (the save fails);
* ``machine``: ``tune``, ``design --probe`` and ``restore`` against the steering soft IOC
  with input that must be refused.

Each command runs in a forked child of this process (machine cases: a fresh ``cbf-tune``
process) under a time bound, and is judged:

* **internal error**: ``internal error`` or ``Traceback`` on stderr, an exit status other
  than 0, 1, 2, 130, 143, or (loader) an exception that is not a ``RecordError``;
* **hang**: the case did not end within its bound (it is killed);
* **lost steps**: the command said N >= 1 steps completed, and no record (in ``--out`` or
  the fallback it names) holds N steps;
* **refused-input writes**: a machine case (all of whose inputs are bad) that made the soft
  IOC log a setpoint write.

The counts, per family, are printed and written to ``--out`` as JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import math
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("cbf_tune.comparisons.fuzz_cli")

#: Time bound of one case [s]: the slowest good case (a model design) takes ~25 s on a
#: loaded 2-core machine; four times that is a hang.
CASE_TIMEOUT = 120.0
OK_EXITS = {0, 1, 2, 130, 143}


@dataclass
class Outcome:
    family: str
    argv: list[str]
    rc: int | None
    out: str = ""
    err: str = ""
    hang: bool = False
    internal: bool = False
    lost: bool = False
    writes: int = 0
    refused_writes: bool = False
    note: str = ""


@dataclass
class Report:
    outcomes: list[Outcome] = field(default_factory=list)

    def counts(self) -> dict[str, Any]:
        fam = Counter(o.family for o in self.outcomes)
        by = {
            f: {
                "cases": fam[f],
                "exit": dict(Counter(str(o.rc) for o in self.outcomes if o.family == f)),
            }
            for f in fam
        }
        return {
            "cases": len(self.outcomes),
            "internal_errors": sum(o.internal for o in self.outcomes),
            "hangs": sum(o.hang for o in self.outcomes),
            "lost_steps": sum(o.lost for o in self.outcomes),
            "refused_input_writes": sum(o.refused_writes for o in self.outcomes),
            "families": by,
        }

    def failures(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.internal or o.hang or o.lost or o.refused_writes]


# ------------------------------------------------------------------ running one case
def _child(fn: Callable[[], int], conn: Any) -> None:  # pragma: no cover - in the child
    out, err = io.StringIO(), io.StringIO()
    rc: int | None
    logging.root.handlers.clear()  # main's logging.basicConfig writes to the captured stderr
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = int(fn() or 0)
        except SystemExit as exc:  # argparse: bad usage
            rc = exc.code if isinstance(exc.code, int) else 2
        except KeyboardInterrupt:  # a signal before main's guard was installed
            rc = 130
        except BaseException as exc:
            print(f"Traceback (fuzz child): {type(exc).__name__}: {exc}", file=sys.stderr)
            rc = -1
    with contextlib.suppress(BrokenPipeError, OSError):
        conn.send((rc, out.getvalue()[-20000:], err.getvalue()[-20000:]))
    conn.close()
    os._exit(0)


def forked(
    fn: Callable[[], int], *, timeout: float = CASE_TIMEOUT, signal_after: tuple | None = None
) -> tuple[int | None, str, str, bool]:
    """``fn()`` in a forked child: (exit status, stdout, stderr, hung). ``signal_after``:
    (seconds, signum) sent to the child while it runs."""
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(fn, send))
    proc.start()
    send.close()
    try:
        if signal_after is not None:
            time.sleep(signal_after[0])
            if proc.is_alive():
                os.kill(proc.pid, signal_after[1])
        if not recv.poll(timeout):
            return None, "", "", True
        try:
            rc, out, err = recv.recv()
        except (EOFError, OSError):
            proc.join(timeout=30)
            if signal_after is not None and proc.exitcode == -signal_after[1]:
                # killed by the signal before main() owned it (the interpreter's start-up
                # of a real process): nothing had run, so nothing is lost
                return 128 + signal_after[1], "", "killed before main", False
            return -1, "", "the child died without a result", False
        return rc, out, err, False
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(timeout=30)
        recv.close()


def cli_main(argv: list[str]) -> Callable[[], int]:
    def call() -> int:
        from cbf_tune.cli.main import main

        return main(argv)

    return call


def judge_cli(o: Outcome) -> Outcome:
    if o.hang:
        return o
    text = o.err + o.out
    o.internal = "internal error" in text or "Traceback" in text or o.rc not in OK_EXITS
    return o


_COMPLETED = re.compile(r"after (\d+) completed step\(s\)")
_RESCUE = re.compile(r"are saved in (\S+) instead")


def judge_steps(o: Outcome, out_dir: Path) -> Outcome:
    """Lost steps: N >= 1 completed steps said, and no record with N steps where it says."""
    from cbf_tune.runs.records import load_record

    m = _COMPLETED.findall(o.err)
    if not m:
        return o
    n = int(m[-1])
    if n == 0:
        return o
    rescue = _RESCUE.search(o.err)
    path = Path(rescue.group(1)) if rescue else out_dir / "record.nc"
    try:
        rec = load_record(path)
        o.lost = rec.n_steps != n
        o.note = f"record {path}: {rec.n_steps} steps, said {n}"
    except Exception as exc:
        o.lost = True
        o.note = f"said {n} completed steps; {path}: {type(exc).__name__}: {exc}"
    if rescue:
        Path(rescue.group(1)).unlink(missing_ok=True)
    return o


# ------------------------------------------------------------------ value pools
BAD_NUMBERS = ["nan", "inf", "-inf", "-1", "0", "1e-300", "1e300", "true", '"x"', "[]", "[1,2]"]
SET_KEYS = ["a", "k", "c", "dt", "omega_f", "m_plus", "warmup_steps", "omegas", "bogus"]
SET_GOOD = {"a": "0.05", "k": "0.5", "c": "1.0", "warmup_steps": "5", "m_plus": "1e4"}
FILTER_OPTS = [
    "fast=no", "fast=true", "fast=false", "m_plus_cap=no", "m_plus_cap=nan", "m_plus_cap=-1",
    "m_plus_cap=true", "max_step=-1", "max_step=0", "max_step=0.01", "max_step=nan",
    "lower=[1,1,1]", "lower=[-5,-5]", "upper=[5,5]", "on_infeasible=x", "on_infeasible=hold",
    "slack_weight=0", "slack_weight=nan", "feasibility_tol=-1", "nope=1", "m_plus=0",
]  # fmt: skip
OPTIONS = ["noise=0", "noise=nan", "noise=-1", "seed=-1", "seed=1.5", "bogus=1", "noise"]
THETA0 = ["5,5", "1,,2", "0,0", "nan,0", "1", "1,2,3", "inf,1", "0.5,-0.5", "4.99,0", ","]
TOML_SNIPPETS = [
    "steps = 20", "steps = 0", 'steps = "x"', "episodes = true", "episodes = 2",
    "theta0 = [[1, 2], [1]]", "theta0 = [1, 2]", 'theta0 = "x"', "theta0 = [nan, 1]",
    'out = ""', "out = 5", "goal = nan", "h_floor = inf", 'params = "x"', "params = {a = nan}",
    "params = {k = 0.2}", "filter_options = {fast = 1}", 'es = "x"', "es = {algo = 3}",
    'filter = "qp"', "respect_bounds = 1", 'start = "random"', "spread = 2.0", "seed = -3",
    'scaling = "nope"', "scaling = {scale = [0, 1]}", "unknown_key = 1", "[params]\na = -1",
    "= broken toml",
]  # fmt: skip
PLANTS = ["quadratic", "nonconvex", "two_constraints"]


def _pick(rng: np.random.Generator, seq: list[Any]) -> Any:
    return seq[int(rng.integers(len(seq)))]


def run_case(rng: np.random.Generator, tmp: Path, i: int) -> tuple[list[str], Path]:
    out = tmp / f"run{i}"
    argv = ["run"]
    flags: list[str] = []
    use_toml = rng.random() < 0.2
    if use_toml:
        lines = [f'plant = "{_pick(rng, PLANTS)}"'] if rng.random() < 0.8 else []
        lines += [_pick(rng, TOML_SNIPPETS) for _ in range(int(rng.integers(1, 4)))]
        cfg = tmp / f"run{i}.toml"
        cfg.write_text("\n".join(lines) + "\n", encoding="utf-8")
        flags += ["--config", str(cfg)]
    else:
        argv.append(_pick(rng, [*PLANTS, "nope"]) if rng.random() < 0.97 else "prad")
    for _ in range(int(rng.integers(1, 5))):
        kind = int(rng.integers(10))
        if kind == 0:
            flags += ["--steps", _pick(rng, ["0", "-1", "1", "7", "x", "100000000000"])]
        elif kind == 1:
            key = _pick(rng, SET_KEYS)
            val = SET_GOOD.get(key, "1") if rng.random() < 0.3 else _pick(rng, BAD_NUMBERS)
            flags += ["--set", f"{key}={val}" if rng.random() < 0.95 else key]
        elif kind == 2:
            flags += ["--filter", _pick(rng, ["qp", "closed-form", "x"])]
            flags += ["--filter-option", _pick(rng, FILTER_OPTS)]
        elif kind == 3:
            flags.append("--theta0=" + _pick(rng, THETA0))
        elif kind == 4:
            flags += ["--option", _pick(rng, OPTIONS)]
        elif kind == 5:
            flags += [_pick(rng, ["--goal", "--h-floor"]), _pick(rng, ["nan", "inf", "-1", "0.5"])]
        elif kind == 6:
            flags += ["--episodes", _pick(rng, ["0", "1", "2", "-3"])]
        elif kind == 7:
            flags += ["--spread", _pick(rng, ["-1", "0.5", "2", "nan"]), "--start", "random"]
        elif kind == 8:
            flags += ["--algo", _pick(rng, ["safe", "classical", "penalty", "compensated"])]
        else:
            flags += ["--seed", _pick(rng, ["-1", "0", "3"])]
    if "--steps" not in flags and not use_toml:
        flags += ["--steps", str(int(rng.integers(5, 40)))]
    if rng.random() < 0.05:
        flags += ["--out", _pick(rng, ["", "/proc/no-such/x"])]
    else:
        flags += ["--out", str(out)]
    return [*argv, *flags, "--quiet"], out


LIMITS = ["euler", "separation", "speed", "barrier_damping", "dip", "h_floor", "J_noise",
          "a_max", "omega_dt", "omega_max", "min_gamma", "ripple", "settle", "m_plus_factor",
          "snr_h", "hessian_ripple", "bogus"]  # fmt: skip


def design_case(rng: np.random.Generator, tmp: Path, i: int) -> list[str]:
    argv = ["design", _pick(rng, ["quadratic", "two_constraints"])]
    bad = [
        lambda: ["--limit", f"{_pick(rng, LIMITS)}={_pick(rng, BAD_NUMBERS)}"],
        lambda: ["--goal", _pick(rng, ["nan", "inf", "-inf"])],
        lambda: ["--horizon", _pick(rng, ["0", "-5", "1000000000000"])],
        lambda: [_pick(rng, ["--J-scale", "--h-scale"]), _pick(rng, ["0", "-1", "nan"])],
        lambda: ["--episodes", _pick(rng, ["0", "-1"])],
        lambda: ["--spread", _pick(rng, ["nan", "-1"])],
        lambda: ["--theta0=" + _pick(rng, ["nan,0", "1,,2", "1,2,3"])],
        lambda: ["--scale=" + _pick(rng, ["0,1", "-1,1", "nan,1"])],
        lambda: ["--probe-amplitude", _pick(rng, ["-1", "0.1"])],
        lambda: ["--probe", _pick(rng, ["0", "-1", "5"])],
        lambda: ["--option", _pick(rng, OPTIONS)],
    ]
    for _ in range(int(rng.integers(1, 3))):
        argv += bad[int(rng.integers(len(bad)))]()
    return [*argv, "--out", str(tmp / f"design{i}.toml")]


# ------------------------------------------------------------------ records, journals
def _flip(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    how = int(rng.integers(6))
    if how <= 1:  # 1-3 single-bit flips
        for _ in range(int(rng.integers(1, 4))):
            off = int(rng.integers(len(b)))
            b[off] ^= 1 << int(rng.integers(8))
    elif how == 2:  # truncated
        b = b[: int(rng.integers(len(b)))]
    elif how == 3:  # a block of random bytes
        off = int(rng.integers(len(b)))
        n = int(rng.integers(1, 512))
        b[off : off + n] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    elif how == 4:  # a block zeroed
        off = int(rng.integers(len(b)))
        b[off : off + int(rng.integers(1, 4096))] = b"\0" * 4096
    else:  # garbage appended
        b += rng.integers(0, 256, int(rng.integers(1, 2000)), dtype=np.uint8).tobytes()
    return bytes(b)


JOURNAL_VALUES = ["1e999999", '"x"', "null", "true", "[]", "{}", "-5", "1.5", "[1]",
                  "[" * 5000 + "]" * 5000, "NaN", "Infinity"]  # fmt: skip


def _journal_text(rng: np.random.Generator) -> str:
    """A journal of a 2-knob, 1-constraint run with a few steps."""
    head = {"kind": "header", "format_version": 2, "config": {"plant": "x"},
            "knob": ["a", "b"], "constraint": ["h"], "theta0": [0.0, 0.0]}  # fmt: skip
    lines = [json.dumps(head)]
    for i in range(int(rng.integers(1, 8))):
        lines.append(json.dumps({"kind": "step", "step": i, "t": 0.1 * i,
                                 "theta": [0.01 * i, 0.0], "theta_hat": [0.0, 0.0],
                                 "J": 1.0 - 0.01 * i, "h": [0.5]}))  # fmt: skip
    lines.append(json.dumps({"kind": "footer", "stop_reason": "steps"}))
    return "\n".join(lines) + "\n"


def _damage_journal(text: str, rng: np.random.Generator) -> str:
    lines = text.splitlines()
    how = int(rng.integers(7))
    k = int(rng.integers(len(lines)))
    if how <= 2:  # a value replaced
        keys = re.findall(r'"(\w+)": ', lines[k])
        if keys:
            key = _pick(rng, keys)
            value = _pick(rng, JOURNAL_VALUES)
            pattern = rf'"{key}": ("[^"]*"|\[[^\]]*\]|[^,}}]+)'
            lines[k] = re.sub(pattern, f'"{key}": {value}', lines[k], count=1)
    elif how == 3:  # a key dropped
        keys = re.findall(r'"(\w+)": ', lines[k])
        if keys:
            key = _pick(rng, keys)
            lines[k] = re.sub(rf'"{key}": ("[^"]*"|\[[^\]]*\]|[^,}}]+), ?', "", lines[k], count=1)
    elif how == 4:  # a line duplicated or two swapped
        j = int(rng.integers(len(lines)))
        if rng.random() < 0.5:
            lines.insert(j, lines[k])
        else:
            lines[j], lines[k] = lines[k], lines[j]
    elif how == 5:  # a line of another kind, or garbage
        lines.insert(k, _pick(rng, ['{"kind":"surprise"}', "\x00\xff", "[1,2]", "{}", "{"]))
    else:  # cut
        return text[: int(rng.integers(len(text)))]
    return "\n".join(lines) + "\n"


def load_case(path: Path) -> Callable[[], int]:
    """The loader's API (the time-bounded reader of the CLI): a RecordError or a record."""

    def call() -> int:
        from cbf_tune.errors import RecordError
        from cbf_tune.runs.bounded import load_bounded

        sys.unraisablehook = lambda u: None  # judged by what it raises, not by __del__ noise
        try:
            load_bounded(path, timeout=60.0)
        except RecordError:
            return 2
        return 0

    return call


# ------------------------------------------------------------------ signals, faults
def signal_case(tmp: Path, i: int, rng: np.random.Generator) -> Outcome:
    out = tmp / f"sig{i}"
    argv = ["run", "quadratic", "--steps", str(int(rng.integers(2000, 200000))), "--quiet",
            "--out", str(out)]  # fmt: skip
    sig = int(_pick(rng, [signal.SIGINT, signal.SIGTERM]))
    delay = float(rng.uniform(0.0, 1.5))
    rc, so, se, hang = forked(cli_main(argv), signal_after=(delay, sig))
    o = judge_cli(Outcome("signal", [*argv, f"<{signal.Signals(sig).name} at {delay:.2f}s>"],
                          rc, so, se, hang))  # fmt: skip
    return judge_steps(o, out)


def save_fault_case(tmp: Path, i: int, rng: np.random.Generator) -> Outcome:
    """The record's save into --out fails (as a read-only folder makes it)."""
    out = tmp / f"fault{i}"
    argv = ["run", _pick(rng, PLANTS), "--steps", str(int(rng.integers(5, 60))), "--quiet",
            "--out", str(out)]  # fmt: skip

    def call() -> int:
        from cbf_tune.cli.main import main
        from cbf_tune.errors import RecordError
        from cbf_tune.runs.records import RunResult

        real = RunResult.save

        def save(self: Any, path: Any, **kw: Any) -> Any:
            if Path(path).parent == out:
                raise RecordError(f"cannot write record {path}: [Errno 13] Permission denied")
            return real(self, path, **kw)

        RunResult.save = save  # type: ignore[method-assign]
        return main(argv)

    rc, so, se, hang = forked(call)
    o = judge_cli(Outcome("signal", [*argv, "<save fails>"], rc, so, se, hang))
    if not hang and rc != 2 and "saved in" not in se:  # 2: refused, nothing ran
        o.lost, o.note = True, "the save failed and no fallback was named"
    return judge_steps(o, out)


# ------------------------------------------------------------------ the machine
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else
                                            "-inf" if v == -math.inf else repr(v))  # fmt: skip
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def write_toml(d: dict[str, Any], path: Path) -> Path:
    path.write_text("".join(f"{k} = {_toml_value(v)}\n" for k, v in d.items()), encoding="utf-8")
    return path


def _bad_machine_config(base: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    d = json.loads(json.dumps(base))
    p = int(rng.integers(len(d["parameter"])))
    how = int(rng.integers(12))
    if how == 0:
        d["parameter"][p]["lower"] = math.nan
    elif how == 1:
        d["parameter"][p]["max_step"] = _pick(rng, [-1.0, 0.0, math.nan])
    elif how == 2:
        d["parameter"][p]["upper"] = 5.0  # wider than the IOC's drive limits
    elif how == 3:
        d["objective"]["h_floor"] = _pick(rng, [math.nan, math.inf])
    elif how == 4:
        d["es"]["a"] = _pick(rng, [math.nan, -1.0, 0.0])
    elif how == 5:
        d["es"]["k"] = _pick(rng, [math.nan, -1.0])
    elif how == 6:
        d["machine"]["n_average"] = _pick(rng, [0, -1])
    elif how == 7:
        d["measurement"][0]["pv"] = "NO_SUCH_PV_22"
    elif how == 8:
        d["objective"]["J"] = _pick(rng, ["I_b +", "__import__('os')", "I_zz"])
    elif how == 9:
        d["es"]["dt"] = _pick(rng, [0.0, -0.1, math.nan])
    elif how == 10:
        del d["parameter"][p]["upper"]
    else:
        d["parameter"][p]["lower"] = 2.0  # lower above upper
    return d


def machine_cases(rng: np.random.Generator, tmp: Path, n: int, report: Report) -> None:
    """``n`` cases of refused input against the steering soft IOC (its write log counted)."""
    from cbf_tune.epics.testing import SoftIOC, ca_env, steering_config

    wlog = tmp / "ioc-writes.jsonl"
    ioc = SoftIOC("steering", args=["--scan", "0.01", "--seed", "0", "--write-log", str(wlog)])
    env = {**os.environ, **ca_env(ioc.port)}
    try:
        base = steering_config(connect_timeout=5.0)
        good = write_toml(base, tmp / "machine.toml")
        dry = tmp / "dry.jsonl"
        subprocess.run([sys.executable, "-m", "cbf_tune.cli", "tune", "--config", str(good),
                        "--dry-run", "--steps", "2", "--quiet", "--journal", str(dry)],
                       env=env, capture_output=True, timeout=CASE_TIMEOUT, check=False)  # fmt: skip
        existing = tmp / "existing.jsonl"
        existing.write_text("an earlier run\n")
        for i in range(n):
            argv = _machine_argv(rng, tmp, i, base, good, dry, existing)
            before = _writes(wlog)
            try:
                cmd = [sys.executable, "-m", "cbf_tune.cli", *argv]
                r = subprocess.run(
                    cmd, env=env, capture_output=True, text=True, timeout=CASE_TIMEOUT
                )
                o = judge_cli(Outcome("machine", argv, r.returncode, r.stdout, r.stderr))
            except subprocess.TimeoutExpired:
                o = Outcome("machine", argv, None, hang=True)
            o.writes = _writes(wlog) - before
            o.refused_writes = o.writes > 0
            report.outcomes.append(o)
    finally:
        ioc.stop()


def _writes(wlog: Path) -> int:
    if not wlog.exists():
        return 0
    return sum('"pv"' in line for line in wlog.read_text(encoding="utf-8").splitlines())


def _machine_argv(rng, tmp, i, base, good, dry, existing) -> list[str]:
    how = int(rng.integers(6))
    j = str(tmp / f"m{i}.jsonl")
    if how == 0:
        return ["tune", "--config", str(good), "--steps", _pick(rng, ["0", "-3"]), "--journal", j]
    if how == 1:
        bad_j = _pick(rng, [str(existing), str(tmp / "x.txt"), "/proc/no-such/j.jsonl", str(tmp)])
        return ["tune", "--config", str(good), "--steps", "3", "--journal", bad_j]
    if how == 2:
        cfg = write_toml(_bad_machine_config(base, rng), tmp / f"bad{i}.toml")
        return ["tune", "--config", str(cfg), "--steps", "3", "--journal", j]
    if how == 3:
        flag = _pick(rng, [
            ["--probe-amplitude=1e9"], ["--probe-amplitude=-1"], ["--probe-amplitude=nan"],
            ["--limit", "omega_max=0"], ["--limit", "ripple=0"], ["--goal", "nan"],
            ["--limit", "h_floor=nan"], ["--horizon", "0"], ["--limit", "bogus=1"],
        ])  # fmt: skip
        n = _pick(rng, ["80", "80", "0", "5"])
        return ["design", "--config", str(good), "--probe", n, "--journal", j, *flag]
    if how == 4:
        cfg = write_toml(_bad_machine_config(base, rng), tmp / f"badp{i}.toml")
        return ["design", "--config", str(cfg), "--probe", "80", "--journal", j]
    pause = _pick(rng, ["-1", "1e9", "nan", "inf"])
    return ["restore", "--journal", str(dry), "--pause", pause]


# ------------------------------------------------------------------ the driver
def run_fuzz(
    *,
    seed: int = 0,
    n: int = 520,
    machine: int = 60,
    workdir: Path | None = None,
    families: tuple[str, ...] | None = None,
) -> Report:
    """``n`` cases (``machine`` of them against a soft IOC; 0: none), drawn from ``seed``;
    ``families``: only these of the others (default all)."""
    from cbf_tune import RunConfig, run

    rng = np.random.default_rng(seed)
    report = Report()
    own = workdir is None
    tmpdir = tempfile.TemporaryDirectory(prefix="cbf-tune-fuzz-") if own else None
    tmp = Path(tmpdir.name) if tmpdir is not None else Path(workdir)
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        recs = [
            run(RunConfig(plant="quadratic", steps=30, episodes=2, start="random"),
                progress=False).save(tmp / "base-quadratic.nc"),
            run(RunConfig(plant="two_constraints", steps=25, filter="qp"),
                progress=False).save(tmp / "base-two.nc"),
        ]  # fmt: skip
        rest = n - machine
        weights = {"run": 0.36, "design": 0.1, "record": 0.26, "journal": 0.2, "signal": 0.08}
        if families is not None:
            weights = {f: w / sum(weights[g] for g in families) for f, w in weights.items()
                       if f in families}  # fmt: skip
        plan = [f for f, w in weights.items() for _ in range(round(w * rest))]
        plan = (plan + [next(iter(weights))] * rest)[:rest]
        rng.shuffle(plan)
        for i, fam in enumerate(plan):
            report.outcomes.append(_one(fam, i, rng, tmp, recs))
            if (i + 1) % 50 == 0:
                log.info("fuzz: %d of %d cases", i + 1, n)
        if machine:
            machine_cases(rng, tmp, machine, report)
    finally:
        if tmpdir is not None:
            tmpdir.cleanup()
    return report


def _one(fam: str, i: int, rng: np.random.Generator, tmp: Path, recs: list[Path]) -> Outcome:
    if fam == "run":
        argv, out = run_case(rng, tmp, i)
        rc, so, se, hang = forked(cli_main(argv))
        return judge_steps(judge_cli(Outcome(fam, argv, rc, so, se, hang)), out)
    if fam == "design":
        argv = design_case(rng, tmp, i)
        rc, so, se, hang = forked(cli_main(argv))
        return judge_cli(Outcome(fam, argv, rc, so, se, hang))
    if fam == "signal":
        return (save_fault_case if rng.random() < 0.3 else signal_case)(tmp, i, rng)
    if fam == "record":
        src = _pick(rng, recs)
        path = tmp / f"bad{i}.nc"
        path.write_bytes(_flip(src.read_bytes(), rng) if rng.random() < 0.95 else b"")
        how = int(rng.integers(3))
    else:
        path = tmp / f"bad{i}.jsonl"
        text = _journal_text(rng)
        for _ in range(int(rng.integers(1, 3))):
            text = _damage_journal(text, rng)
        path.write_text(text, encoding="utf-8", errors="surrogateescape")
        how = int(rng.integers(3))
    if how == 0:
        argv = ["plot", str(path), "--out", str(tmp / f"fig{i}")]
    elif how == 1 and fam == "record":
        argv = ["crosscheck", "--record", str(path), "--states", "20"]
    elif how == 1:
        argv = ["restore", "--journal", str(path), "--dry-run"]
    else:
        rc, so, se, hang = forked(load_case(path))
        return judge_cli(Outcome(fam, ["load_record", str(path)], rc, so, se, hang))
    rc, so, se, hang = forked(cli_main(argv))
    return judge_cli(Outcome(fam, argv, rc, so, se, hang))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n", type=int, default=520, help="cases in all")
    p.add_argument("--machine", type=int, default=60, help="of them against the soft IOC")
    p.add_argument("--out", help="write the counts and the failures here (JSON)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    t0 = time.perf_counter()
    rep = run_fuzz(seed=args.seed, n=args.n, machine=args.machine)
    counts = rep.counts()
    counts["wall_s"] = round(time.perf_counter() - t0, 1)
    counts["command"] = " ".join(
        ["python -m cbf_tune.comparisons.fuzz_cli", *(argv or sys.argv[1:])]
    )
    print(json.dumps(counts, indent=1))
    for o in rep.failures():
        print(f"FAIL {o.family}: {o.argv}\n  rc={o.rc} hang={o.hang} lost={o.lost} "
              f"writes={o.writes} {o.note}\n  {o.err[-600:]}")  # fmt: skip
    if args.out:
        data = {**counts, "failures": [o.__dict__ for o in rep.failures()]}
        Path(args.out).write_text(json.dumps(data, indent=1, default=str) + "\n")
    return 1 if rep.failures() else 0


if __name__ == "__main__":
    sys.exit(main())

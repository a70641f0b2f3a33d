"""Safe ES over real EPICS Channel Access against the soft IOC (issue #6).

Every test here talks Channel Access on loopback to a soft IOC (``cbf-tune ioc
steering``) that the module starts in a subprocess on a free port, with
``EPICS_CA_ADDR_LIST=127.0.0.1``, ``EPICS_CA_AUTO_ADDR_LIST=NO`` and
``EPICS_CA_SERVER_PORT`` set; its output goes to a file. The IOC side is checked
independently of the code under test: through ``caproto.sync.client`` and through the
IOC's own write log (one line per setpoint put it received, accepted or rejected).

Choices for speed, documented here once:

* The IOC scans every 10 ms and publishes 5-sample averages of the plant's noisy currents
  (``--option n_average=5``); the tuner averages 2 of them per step, so each J and h is a
  10-sample average, as in the paper.
* The ES runs with dt = 0.0359 s and every rate ×10 (ω = 10·(1, 1.375, 1.75) rad/s,
  ω_f = 10 rad/s): the Euler dynamics depend only on ω·dt, ω_f·dt and k·ω_f·dt, so this is
  exactly the discrete loop of dt = 0.359 s, ω_f = 1 rad/s, ten times faster.
* Gains and start (the recovery test): the paper's a = 0.1, k = 0.03 are unstable on this
  surrogate (``plants/steering.py``, "Known limit"), and a detune along y (the plant's
  u = 0, the 1.5 mm orbit error) needs thousands of steps. The test uses a = 0.01,
  k = 0.002, max_step = 0.01, and starts from the operators' optimum detuned in angle:
  the setting that puts the beam at y = 0.8 mm, y' = −1.5 mrad at the DTL entrance
  (I_b ≈ −1.06 mA, I_c ≈ −0.46 mA) instead of y* = 0.637 mm, y' = 0 (I_b = −1.80 mA,
  I_c = −0.50 mA). In-process simulations of this exact loop over 6 noise seeds ended
  (mean of the last 20 steps of 300) at I_b ∈ [−1.804, −1.773] mA, I_c ∈ [−0.527,
  −0.490] mA, with the lowest 10-sample I_c at −0.578 mA; 8 runs through CA against this
  IOC gave I_b ∈ [−1.799, −1.771] mA, I_c ∈ [−0.518, −0.481] mA, lowest I_c −0.556 mA.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbf_tune import load_record
from cbf_tune.errors import (
    BadReadingError,
    ConfigError,
    MachineSafetyError,
    ReadbackError,
)
from cbf_tune.runs.journal import read_journal

pytest.importorskip("caproto")

from caproto.sync.client import read as ca_read
from caproto.sync.client import write as ca_write
from cbf_tune.plants.steering import SteeringPlant

from cbf_tune.epics import (
    Machine,
    MachineTuner,
    SafetyViolationError,
    UnknownPVError,
    parse_config,
)

#: Tests that talk Channel Access to a soft IOC; the config tests at the end do not.
epics = pytest.mark.epics

KNOBS = ("TBSM402P01", "TBSM502P01", "TBSM602P01")
I_B, I_C = "TDCM001102", "TDBA001101"
#: The detuned start: the beam at y = 0.8 mm, y' = −1.5 mrad (module docstring).
START = SteeringPlant(noise=False).min_norm_setting(0.8, -1.5)
MAX_STEP = 0.01
#: Seconds to wait for the IOC subprocess to answer: it imports caproto, numpy, casadi and
#: builds the plant, ~3 s alone; 60 s covers a machine loaded by other jobs.
IOC_START_TIMEOUT = 60.0


# ------------------------------------------------------------------ the IOC
def _free_port() -> int:
    """A port free for both UDP and TCP on loopback (CA uses both)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
            t.bind(("127.0.0.1", 0))
            port = t.getsockname()[1]
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
                try:
                    u.bind(("127.0.0.1", port))
                except OSError:
                    continue
        return port
    raise RuntimeError("no free port for both UDP and TCP on 127.0.0.1")


def _ca_env(port: int) -> dict[str, str]:
    return {
        "EPICS_CA_ADDR_LIST": "127.0.0.1",
        "EPICS_CA_AUTO_ADDR_LIST": "NO",
        "EPICS_CA_SERVER_PORT": str(port),
    }


class IOC:
    """A running soft IOC subprocess and independent CA access to it."""

    def __init__(self, tmp: Path, *, prefix: str = "", extra: tuple[str, ...] = ()) -> None:
        self.port = _free_port()
        self.prefix = prefix
        self.log_path = tmp / f"ioc-{self.port}.log"
        self.write_log = tmp / f"ioc-{self.port}-writes.jsonl"
        self.env = {**os.environ, **_ca_env(self.port)}
        cmd = [
            sys.executable, "-m", "cbf_tune.cli", "ioc", "steering",
            "--port", str(self.port), "--prefix", prefix, "--scan", "0.01",
            "--option", "n_average=5", "--write-log", str(self.write_log),
            *[a for k, v in zip(KNOBS, START) for a in ("--set", f"{k}={float(v)!r}")],
            *extra,
        ]  # fmt: skip
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=self.env)
        deadline = time.monotonic() + IOC_START_TIMEOUT
        while True:
            if self.proc.poll() is not None:
                pytest.fail(f"the IOC exited with {self.proc.returncode}:\n{self.log()}")
            try:
                self.get(KNOBS[0], timeout=0.5)
                break
            except Exception:
                if time.monotonic() > deadline:
                    self.stop()
                    pytest.fail(
                        f"the IOC did not answer within {IOC_START_TIMEOUT:g} s:\n{self.log()}"
                    )
                time.sleep(0.2)

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text()

    @contextlib.contextmanager
    def _env(self):
        old = {k: os.environ.get(k) for k in _ca_env(self.port)}
        os.environ.update(_ca_env(self.port))
        try:
            yield
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def get(self, name: str, *, timeout: float = 2.0, full: bool = False) -> Any:
        with self._env():
            r = ca_read(self.prefix + name, data_type="time", timeout=timeout, repeater=False)
        return r if full else r.data[0]

    def put(self, name: str, value: Any) -> None:
        with self._env():
            ca_write(self.prefix + name, value, notify=True, timeout=2.0, repeater=False)

    def setpoints(self) -> np.ndarray:
        return np.array([self.get(k) for k in KNOBS])

    def readbacks(self) -> np.ndarray:
        return np.array([self.get(k + ":RBV") for k in KNOBS])

    def log_lines(self) -> list[dict[str, Any]]:
        if not self.write_log.exists():
            return []
        return [json.loads(line) for line in self.write_log.read_text().splitlines() if line]

    def reset(self) -> int:
        """Setpoints back to START, fault none; return the write-log mark after it."""
        self.put("RESET", 1)
        deadline = time.monotonic() + 5.0
        while not (
            np.array_equal(self.setpoints(), START) and np.array_equal(self.readbacks(), START)
        ):
            assert time.monotonic() < deadline, "RESET did not restore the start values"
            time.sleep(0.01)
        return len(self.log_lines())

    def writes_since(self, mark: int) -> list[dict[str, Any]]:
        return [w for w in self.log_lines()[mark:] if "pv" in w]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._log.close()


@pytest.fixture(scope="module")
def ioc(tmp_path_factory):
    server = IOC(tmp_path_factory.mktemp("ioc"))
    with pytest.MonkeyPatch.context() as mp:
        for k, v in _ca_env(server.port).items():
            mp.setenv(k, v)
        try:
            yield server
        finally:
            server.stop()


@pytest.fixture
def fresh(ioc):
    """The module's IOC, reset to the start; ``fresh.mark`` indexes its write log."""
    ioc.mark = ioc.reset()
    return ioc


def assert_safe_writes(writes: list[dict[str, Any]], *, max_step: float = MAX_STEP) -> None:
    """IOC side: every put accepted, inside [-1, 1], and within max_step of the previous."""
    assert writes, "expected writes"
    last = dict(zip(KNOBS, START))
    for w in writes:
        assert w["accepted"], f"the IOC rejected {w}"
        assert -1.0 <= w["value"] <= 1.0, w
        name = w["pv"]
        # exact: the IOC receives the double the checker approved
        assert abs(w["value"] - last[name]) <= max_step, (w, last[name])
        last[name] = w["value"]


# ------------------------------------------------------------------ configs
def config_dict(prefix: str = "", **machine: Any) -> dict[str, Any]:
    """The test run (module docstring). max_age 0.5 s = 50 scan periods: never reached by
    the live IOC, short enough for the stale test; readback tolerance 1e-9: the readback is
    the double that was written (exact), 1e-9 only absorbs a float32 PV."""
    m = {
        "prefix": prefix,
        "settle": 0.0,
        "n_average": 2,
        "max_age": 0.5,
        "max_retries": 3,
        "connect_timeout": 5.0,
        "write_timeout": 2.0,
        "readback_timeout": 0.5,
    }
    m.update(machine)
    return {
        "machine": m,
        "parameter": [
            {
                "setpoint": k,
                "readback": k + ":RBV",
                "lower": -1.0,
                "upper": 1.0,
                "max_step": MAX_STEP,
                "tolerance": 1e-9,
                "unit": "1",
            }
            for k in KNOBS
        ],
        "measurement": [
            {"name": "I_b", "pv": I_B, "unit": "mA"},
            {"name": "I_c", "pv": I_C, "unit": "mA"},
        ],
        "objective": {"J": "I_b", "h": "10 * (0.5 + I_c)", "h_floor": -3.0, "J_unit": "mA"},
        "es": {
            "dt": 0.0359,
            "a": 0.01,
            "k": 0.002,
            "omega_f": 10.0,
            "omegas": [10.0, 13.75, 17.5],
            "c": 1.0,
            "m_plus": 1e4,
            "warmup_steps": 35,
        },
    }


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)


def write_toml(d: dict[str, Any], path: Path) -> Path:
    lines = []
    for section, val in d.items():
        tables = val if isinstance(val, list) else [val]
        for t in tables:
            lines.append(f"[[{section}]]" if isinstance(val, list) else f"[{section}]")
            lines += [f"{k} = {_toml_value(x)}" for k, x in t.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def cli(args: list[str], port: int, out: Path) -> subprocess.Popen:
    """``cbf-tune`` in a subprocess, output to a file."""
    env = {**os.environ, **_ca_env(port)}
    f = open(out, "w")  # noqa: SIM115 - the child holds it; closed when the test ends
    return subprocess.Popen(
        [sys.executable, "-m", "cbf_tune.cli", *args], stdout=f, stderr=subprocess.STDOUT, env=env
    )


def step_lines(journal: Path) -> int:
    """Complete step lines in a journal file (a torn last line does not count)."""
    if not journal.exists():
        return 0
    n = 0
    for line in journal.read_text().split("\n")[:-1]:  # the piece after the last \n is torn
        with contextlib.suppress(json.JSONDecodeError):
            n += json.loads(line).get("kind") == "step"
    return n


# ------------------------------------------------------------ the recovery
@epics
def test_safe_es_recovers_the_detuned_steering_plant_through_ca(fresh, tmp_path):
    cfg = parse_config(config_dict())
    journal = tmp_path / "recover.jsonl"
    I_b0 = fresh.get(I_B)
    with MachineTuner(cfg, journal) as tuner:
        res = tuner.run(steps=300)
    assert res.stop_reason == "steps", res.meta.get("error")
    assert res.n_steps == 300
    Ib, Ic = res.signals["I_b"][:, 0], res.signals["I_c"][:, 0]
    # start: the detune costs ~40 % of the beam (−1.06 mA against −1.80 at the optimum)
    assert Ib[:10].mean() > -1.15, Ib[:10]
    assert I_b0 > -1.2
    # end, mean of the last 20 steps: simulations of this loop gave [−1.804, −1.773] mA and
    # [−0.527, −0.490] mA over 6 seeds; the bounds leave ≥ 0.03 mA (8 σ of the 20-step
    # mean's noise, 0.0035 mA) beyond the worst of them
    assert Ib[-20:].mean() < -1.74, Ib[-20:]
    assert -0.56 < Ic[-20:].mean() < -0.45, Ic[-20:]
    # practical safety: the lowest 10-sample I_c in simulations was −0.578 mA; 0.04 mA more
    # is 6 σ of one 10-sample I_c (0.0063 mA)
    assert Ic.min() > -0.62, Ic.min()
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
    cfg = parse_config(config_dict())
    with MachineTuner(cfg, tmp_path / "a.jsonl") as tuner:
        for _ in range(60):
            tuner.step()
        moved = fresh.setpoints()
        assert np.abs(moved - START).max() > 1e-4  # the dither moved them (a = 0.01)
        rep = tuner.rollback()
    assert rep.ok and rep.increments >= 1
    np.testing.assert_array_equal(fresh.setpoints(), START)
    assert_safe_writes(fresh.writes_since(fresh.mark))
    ev = [e for e in read_journal(tmp_path / "a.jsonl").events if e["event"] == "rollback"]
    assert ev and ev[0]["ok"] is True

    # no readback PVs in the config: the setpoints themselves are read back (the example
    # config's way), and no rollback when asked
    mark = fresh.reset()
    d = config_dict()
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
    cfg = parse_config(config_dict())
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
def _started(fresh, tmp_path: Path, name: str, steps: int = 3, **machine: Any) -> MachineTuner:
    tuner = MachineTuner(parse_config(config_dict(**machine)), tmp_path / f"{name}.jsonl")
    tuner.start()
    for _ in range(steps):
        tuner.step()
    return tuner


def _events(tuner: MachineTuner, kind: str) -> list[dict[str, Any]]:
    return [e for e in read_journal(tuner.journal_path).events if e["event"] == kind]


@pytest.mark.parametrize(
    ("fault", "reason"),
    [("nan", "nan"), ("invalid", "invalid"), ("stale", "stale")],
)
@epics
def test_bad_readings_hold_then_stop_and_roll_back(fresh, tmp_path, fault, reason):
    tuner = _started(fresh, tmp_path, fault)
    fresh.put("FAULT", fault)
    with pytest.raises(BadReadingError, match=reason):
        tuner.step()
    holds = _events(tuner, "hold")
    assert len(holds) == 4  # max_retries = 3: the first attempt and 3 retries, all held
    assert all(reason in h["reason"] and h["action"] == "held" for h in holds)
    assert read_journal(tuner.journal_path).steps[-1]["step"] == 2  # nothing fed to ES
    written = fresh.writes_since(fresh.mark)
    assert len(written) == 4 * 3  # 3 steps + the held one: one write each, no re-write
    fresh.put("FAULT", "none")
    tuner.close(stop_reason="bad_readings")
    np.testing.assert_array_equal(fresh.setpoints(), START)
    assert_safe_writes(fresh.writes_since(fresh.mark))


@epics
def test_a_transient_bad_reading_holds_the_step_then_it_completes(fresh, tmp_path):
    tuner = _started(fresh, tmp_path, "transient", max_retries=50)
    fresh.put("FAULT", "nan")
    timer = threading.Timer(0.15, fresh.put, ("FAULT", "none"))
    timer.start()
    try:
        out = tuner.step()
    finally:
        timer.join()
        tuner.close()
    assert out.holds >= 1 and out.action == "applied" and math.isfinite(out.J)
    line = read_journal(tuner.journal_path).steps[3]
    assert line["holds"] == out.holds and "held" in line["reason"]


@epics
def test_beam_off_is_a_safety_violation_and_stops(fresh, tmp_path):
    tuner = _started(fresh, tmp_path, "beam_off")
    fresh.put("FAULT", "beam_off")
    with pytest.raises(SafetyViolationError, match="MAJOR"):
        tuner.step()
    (v,) = _events(tuner, "violation")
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
def test_readback_that_does_not_follow_stops_the_run(fresh, tmp_path):
    tuner = _started(fresh, tmp_path, "rb")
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

    cfg = parse_config(config_dict())
    tuner = MachineTuner(cfg, tmp_path / "refused.jsonl", controller=Proposer())
    tuner.start()
    tuner.step()
    tuner.step()
    with pytest.raises(MachineSafetyError, match="more than max_step"):
        tuner.step()
    m = tuner.machine
    with pytest.raises(MachineSafetyError, match="outside"):
        m.check([1.5, 0.0, 0.0])
    with pytest.raises(MachineSafetyError, match="not finite"):
        m.check([math.nan, 0.0, 0.0])
    (ev,) = _events(tuner, "refused")
    assert ev["written"] is None and ev["action"] == "refused"
    tuner.close(stop_reason="refused")
    writes = fresh.writes_since(fresh.mark)
    # accepted moves were 0 and 0.005 (+ float rounding); the refused one, 0.5, never came
    assert max(abs(w["value"] - START[0]) for w in writes if w["pv"] == KNOBS[0]) < 0.01
    assert_safe_writes(writes)


@epics
def test_an_ioc_that_dies_is_a_disconnect_and_the_failed_rollback_is_reported(
    tmp_path, monkeypatch
):
    server = IOC(tmp_path, prefix="D:")
    try:
        for k, v in _ca_env(server.port).items():
            monkeypatch.setenv(k, v)
        # settle 0.3 s: the IOC is killed while the 4th step settles, so the readings
        # (not the write) meet the dead IOC
        cfg = parse_config(config_dict(prefix="D:", write_timeout=0.5, settle=0.3))
        tuner = MachineTuner(cfg, tmp_path / "dead.jsonl")
        tuner.start()
        for _ in range(3):
            tuner.step()
        killer = threading.Timer(cfg.es.dt + 0.15, server.proc.kill)
        killer.start()
        with pytest.raises(BadReadingError, match="disconnected"):
            tuner.step()
        killer.join()
        tuner.close(stop_reason="bad_readings")
    finally:
        server.stop()
    res = load_record(tmp_path / "dead.jsonl")
    assert res.n_steps == 3
    assert res.meta["rollback"].startswith("FAILED")
    assert "D:TBSM402P01 = " in res.meta["set_by_hand"]


# ------------------------------------------------------------- the records
@epics
def test_sigkill_leaves_a_record_readable_up_to_the_last_completed_step(fresh, tmp_path):
    cfg = write_toml(config_dict(), tmp_path / "run.toml")
    journal = tmp_path / "killed.jsonl"
    proc = cli(["tune", "--config", str(cfg), "--steps", "5000", "--journal", str(journal),
                "--quiet"], fresh.port, tmp_path / "tune.log")  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while step_lines(journal) < 8:
            assert proc.poll() is None, (tmp_path / "tune.log").read_text()
            assert time.monotonic() < deadline, "the tuner made no progress"
            time.sleep(0.05)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    complete = step_lines(journal)
    res = load_record(journal)
    assert res.n_steps == complete >= 8
    assert "no footer" in res.stop_reason
    # every completed step is whole: consecutive, finite, with its readings
    np.testing.assert_allclose(res.t, np.arange(complete) * 0.0359, rtol=1e-12)
    assert np.isfinite(res.theta).all() and np.isfinite(res.J).all()


@epics
def test_ctrl_c_stops_the_cli_and_rolls_back(fresh, tmp_path):
    cfg = write_toml(config_dict(), tmp_path / "run.toml")
    journal = tmp_path / "int.jsonl"
    proc = cli(["tune", "--config", str(cfg), "--steps", "5000", "--journal", str(journal)],
               fresh.port, tmp_path / "tune.log")  # fmt: skip
    deadline = time.monotonic() + 60
    while step_lines(journal) < 20:
        assert proc.poll() is None, (tmp_path / "tune.log").read_text()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 130, (tmp_path / "tune.log").read_text()
    res = load_record(journal)
    assert res.stop_reason == "interrupted" and res.meta["rollback"] == "ok"
    assert res.meta["rollback_report"]["increments"] >= 1
    np.testing.assert_array_equal(fresh.setpoints(), START)
    assert "rolled back" in (tmp_path / "tune.log").read_text()
    assert_safe_writes(fresh.writes_since(fresh.mark))


@epics
def test_dry_run_reads_everything_and_writes_nothing(fresh, tmp_path):
    cfg = write_toml(config_dict(), tmp_path / "run.toml")
    journal = tmp_path / "dry.jsonl"
    proc = cli(["tune", "--config", str(cfg), "--dry-run", "--steps", "5", "--journal",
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
def test_bad_configs_are_rejected_before_anything_is_written(fresh, tmp_path):
    # a bad expression, through the CLI: exit 2, the key named, nothing written
    d = config_dict()
    d["objective"]["h"] = "10 * (0.5 + I_cc)"
    bad = write_toml(d, tmp_path / "bad.toml")
    proc = cli(["tune", "--config", str(bad), "--steps", "3"], fresh.port, tmp_path / "b.log")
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


# -------------------------------------------------------------- the IOC
@epics
def test_ioc_rejects_out_of_range_and_read_only_puts_and_logs_them(fresh):
    before = fresh.get("REJECTS")
    with pytest.raises(Exception, match=r"ECA_PUTFAIL|[Ll]imits"):
        fresh.put(KNOBS[0], 1.5)
    with pytest.raises(Exception, match=r"ECA_PUTFAIL|cannot write"):
        fresh.put(I_B, 0.0)
    assert fresh.get(KNOBS[0]) == START[0]
    (w,) = fresh.writes_since(fresh.mark)
    assert w["pv"] == KNOBS[0] and w["value"] == 1.5 and w["accepted"] is False
    assert fresh.get("REJECTS") == before + 1


@epics
def test_ioc_pvs_carry_their_own_severity_and_timestamps(fresh):
    a = fresh.get(I_B, full=True)
    time.sleep(0.05)  # 5 scan periods
    b = fresh.get(I_B, full=True)
    assert b.metadata.timestamp > a.metadata.timestamp and b.metadata.severity == 0
    fresh.put("FAULT", "invalid")
    time.sleep(0.05)
    assert fresh.get(I_C, full=True).metadata.severity == 3
    assert fresh.get(KNOBS[0], full=True).metadata.severity == 0
    fresh.put("FAULT", "stale")
    time.sleep(0.03)
    s1 = fresh.get(I_B, full=True).metadata.timestamp
    time.sleep(0.05)
    assert fresh.get(I_B, full=True).metadata.timestamp == s1
    fresh.put("FAULT", "none")


@epics
def test_the_example_config_runs_against_the_soft_ioc(fresh, tmp_path):
    """The shipped example (the paper's channels and gains) connects and dry-runs."""
    from cbf_tune.epics import load_config

    cfg = load_config(EXAMPLE)
    with MachineTuner(cfg, tmp_path / "example.jsonl", dry_run=True) as tuner:
        res = tuner.run(steps=2)
    assert res.stop_reason == "steps" and res.n_steps == 2
    assert len(read_journal(tmp_path / "example.jsonl").steps[0]["readings"]) == 2 * 10
    assert fresh.writes_since(fresh.mark) == []


# --------------------------------------------------- configs (no Channel Access)
EXAMPLE = Path(__file__).parents[1] / "cbf_tune" / "epics" / "examples" / "steering.toml"


def test_the_example_config_has_the_papers_channels_and_parameters():
    from cbf_tune.epics import load_config

    cfg = load_config(EXAMPLE)
    assert cfg.knob_names == list(KNOBS)
    assert [m.pv for m in cfg.measurements] == [I_B, I_C]
    assert [m.safety for m in cfg.measurements] == [False, True]  # I_c is in h
    es = cfg.es
    assert (es.dt, es.a, es.k, es.omega_f, es.omegas, es.c) == (
        0.359,
        0.1,
        0.03,
        1.0,
        (1.0, 1.375, 1.75),
        1.0,
    )
    assert cfg.J({"I_b": -1.8, "I_c": -0.5}) == -1.8
    assert cfg.h[0]({"I_b": -1.8, "I_c": -0.4}) == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize(
    ("source", "match"),
    [
        ("__import__('os').system('true')", "calling __import__"),
        ("I_b.real", "Attribute"),
        ("(lambda: 1)()", "calling"),
        ("[I_b for I_b in (1,)][0]", "Subscript|ListComp"),
        ("I_b if I_c else 0", "IfExp"),
        ("I_b < 0", "Compare"),
        ("'1' + I_b", "constant"),
        ("True + I_b", "constant"),
        ("I_x + 1", "I_x.*not a measurement"),
        ("sqrt", "needs parentheses"),
        ("min(I_b)", "at least 2"),
        ("sqrt(I_b, I_c)", "exactly 1"),
        ("I_b +", "not a valid expression"),
        ("", "expression in quotes"),
    ],
)
def test_expressions_allow_only_arithmetic_on_the_measurements(source, match):
    d = config_dict()
    d["objective"]["J"] = source
    with pytest.raises(ConfigError, match=match):
        parse_config(d)


def test_expression_arithmetic_failures_are_nan_not_errors_or_hangs():
    from cbf_tune.epics import Expression

    names = ["x"]
    assert math.isnan(Expression.compile("1 / x", names, "k")({"x": 0.0}))
    assert math.isnan(Expression.compile("log(x)", names, "k")({"x": -1.0}))
    t0 = time.perf_counter()
    # every constant is a float: 10 ** 10 ** 10 overflows at once instead of building an int
    assert math.isnan(Expression.compile("10 ** 10 ** 10", names, "k")({"x": 0.0}))
    assert time.perf_counter() - t0 < 1.0
    e = Expression.compile("-abs(x) + max(x, 2) * 3 ** 2", names, "k")
    assert e({"x": -4.0}) == -4.0 + 2 * 9 and e.names == ("x",)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d["parameter"][0].pop("lower"), r"TBSM402P01.*missing 'lower'"),
        (lambda d: d["parameter"][2].pop("max_step"), "missing 'max_step'"),
        (lambda d: d["parameter"][0].pop("tolerance"), "missing 'tolerance'"),
        (lambda d: d["parameter"][0].update(uper=1.0), "did you mean 'upper'"),
        (lambda d: d["machine"].pop("max_age"), "missing 'max_age'"),
        (lambda d: d["objective"].pop("h_floor"), "missing 'h_floor'"),
        (lambda d: d["objective"].update(h_floor=0.5), "must be <= 0"),
        (lambda d: d["parameter"][1].update(lower=2.0), "must be below upper"),
        (lambda d: d["es"].update(omegas=[10.0, 13.75]), "omegas has 2 frequencies"),
        (lambda d: d["es"].pop("k"), r"\[es\]"),
        (lambda d: d["measurement"][1].update(name="I b"), "Python identifier"),
        (lambda d: d.update(extra={}), "unknown key"),
        # the dither alone (2a·sin(ω dt / 2) = 0.0062 for the fastest knob) exceeds it
        (lambda d: d["parameter"][2].update(max_step=0.006), "leaves no room"),
    ],
)
def test_invalid_configs_name_the_key_and_the_fix(edit, match):
    d = config_dict()
    edit(d)
    with pytest.raises(ConfigError, match=match):
        parse_config(d)

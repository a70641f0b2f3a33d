"""Shared pieces of the EPICS tests (``tests/test_epics_*.py``): the soft IOC, configs.

Every test of those files that talks Channel Access does so on loopback to a soft IOC
(``cbf-tune ioc steering``, :class:`cbf_tune.epics.testing.SoftIOC`) started in a
subprocess on a free port, with ``EPICS_CA_ADDR_LIST=127.0.0.1``,
``EPICS_CA_AUTO_ADDR_LIST=NO`` and ``EPICS_CA_SERVER_PORT`` set; its output goes to a
file. The IOC side is checked independently of the code under test: through
``caproto.sync.client`` and through the IOC's own write log (one line per setpoint put it
received, accepted or rejected). The IOC's measurement noise is seeded with ``pytest
--seed`` (the ``seed`` fixture of ``tests/conftest.py``).

A test module imports the fixtures ``ioc_fixture``, ``fresh_fixture``, ``spawn_fixture``
(named ``ioc``, ``fresh``, ``spawn``) from here. The IOC speaks the protocol of the fixture
``protocol``: ``"ca"`` by default (``tests/conftest.py``); a module that also imports
``protocols_fixture`` runs each of its IOC tests over Channel Access and over PVAccess
(``cbf-tune ioc --protocol pva``, p4p; the PVA runs skip where p4p is not installed), the
same test with the config's ``[machine] protocol`` (``fresh.config()``) and the harness's
own checks over the same protocol. Tests that hold on a busy machine: every
subprocess a test starts (the IOC, the CLI) is killed on every path out of the test (the
fixtures), and tests wait on conditions (a journal line, the IOC's scan counter
``SCANS``), never a sleep against a scan period.

Choices for speed, documented here once:

* The IOC scans every 10 ms and publishes 5-sample averages of the plant's noisy currents
  (``--option n_average=5``); the tuner averages 2 of them per step, so each J and h is a
  10-sample average, as in the paper.
* The run (:func:`cbf_tune.epics.testing.steering_config`): the gains of the shipped
  example config (``cbf_tune/epics/examples/steering.toml``, designed by ``cbf-tune design
  steering``) with dt = 0.0359 s and every rate ×10, exactly the example's discrete loop
  of dt = 0.359 s ten times faster; max_step = 0.01 (it does not bind: in-process runs of
  the recovery with 0.01, 0.02 and 0.05 gave the same numbers).
* Start (the recovery test): the operators' optimum detuned in angle: the setting that
  puts the beam at y = 0.8 mm, y' = −1.5 mrad at the DTL entrance (I_b ≈ −1.06 mA,
  I_c ≈ −0.46 mA) instead of y* = 0.637 mm, y' = 0 (I_b = −1.80 mA, I_c = −0.50 mA).
  ``test_epics_example.py`` runs the example config itself, unchanged (real time), from
  the steering study's unsafe detuned start its gains were designed for (:data:`UNSAFE`).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cbf_tune.plants.steering import SteeringPlant

from cbf_tune.epics.testing import STEERING_KNOBS, SoftIOC, epics_env, steering_config
from cbf_tune.runs.journal import read_journal


def epics(test: Callable[..., Any]) -> Callable[..., Any]:
    """Mark a test that talks CA or PVA to a soft IOC: ``epics``, and ``integration``
    (the slow tier: the IOC runs in real time)."""
    return pytest.mark.integration(pytest.mark.epics(test))


try:
    import p4p  # noqa: F401

    _NO_P4P = ""
except ImportError:  # pragma: no cover - p4p is the [pva] extra
    _NO_P4P = "PVAccess needs p4p (pip install 'cbf-tune[pva]')"
#: The protocols the parametrized IOC tests run over.
PROTOCOLS = ["ca", pytest.param("pva", marks=pytest.mark.skipif(bool(_NO_P4P), reason=_NO_P4P))]

KNOBS = STEERING_KNOBS
I_B, I_C = "TDCM001102", "TDBA001101"
#: The detuned start: the beam at y = 0.8 mm, y' = −1.5 mrad (module docstring).
START = SteeringPlant(noise=False).min_norm_setting(0.8, -1.5)
#: The steering study's unsafe detuned start (I_b = −1.33 mA, I_c = −0.63 mA), to 4 digits as
#: the example config's design command writes it.
UNSAFE = np.array([-0.1133, 0.4966, 0.2144])
MAX_STEP = 0.01
#: Seconds a test waits for a condition that takes milliseconds on an idle machine (a
#: journal line, a few IOC scans, a process ending after a signal): far more than any
#: scheduling delay seen beside CPU burners, short enough that a hang fails the test.
WAIT = 60.0
EXAMPLE = Path(__file__).parents[1] / "cbf_tune" / "epics" / "examples" / "steering.toml"
#: The example's Newton Safe ES gains (``--config EXAMPLE --config EXAMPLE_NEWTON``).
EXAMPLE_NEWTON = EXAMPLE.with_name("steering-newton.toml")


def wait_until(cond: Callable[[], Any], what: str, *, timeout: float = WAIT) -> Any:
    """Poll ``cond`` every 10 ms until it is true (returned); fail naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        out = cond()
        if out:
            return out
        if time.monotonic() > deadline:
            pytest.fail(f"waited {timeout:g} s for {what}")
        time.sleep(0.01)


class TestIOC(SoftIOC):
    """The steering soft IOC of the tests: start setting START, 10 ms scans, a write log."""

    __test__ = False  # not a test class

    def __init__(
        self,
        tmp: Path,
        *,
        seed: int,
        prefix: str = "",
        start: np.ndarray = START,
        n_average: int = 5,
        protocol: str = "ca",
    ) -> None:
        self.write_log = tmp / f"ioc-{prefix.strip(':') or 'main'}-writes.jsonl"
        self.start = np.asarray(start, dtype=float)
        args = [
            "--scan", "0.01", "--option", f"n_average={n_average}", "--seed", str(seed),
            "--write-log", str(self.write_log),
            *[a for k, v in zip(KNOBS, self.start) for a in ("--set", f"{k}={float(v)!r}")],
        ]  # fmt: skip
        super().__init__(
            "steering", args=args, prefix=prefix, log=tmp / "ioc.log", protocol=protocol
        )
        self.mark = 0

    def config(self, prefix: str = "", **machine: Any) -> dict:
        """The tests' run config (:func:`config_dict`) over this IOC's protocol."""
        return steering_config(prefix, protocol=self.protocol, **machine)

    def setpoints(self) -> np.ndarray:
        return np.array([self.get(k) for k in KNOBS])

    def readbacks(self) -> np.ndarray:
        return np.array([self.get(k + ":RBV") for k in KNOBS])

    def log_lines(self) -> list[dict[str, Any]]:
        if not self.write_log.exists():
            return []
        return [json.loads(line) for line in self.write_log.read_text().splitlines() if line]

    def reset(self) -> int:
        """Setpoints back to the start, fault none; return the write-log mark after it."""
        self.put("RESET", 1)
        wait_until(
            lambda: (
                np.array_equal(self.setpoints(), self.start)
                and np.array_equal(self.readbacks(), self.start)
            ),
            "RESET to restore the start values",
        )
        return len(self.log_lines())

    def writes_since(self, mark: int) -> list[dict[str, Any]]:
        return [w for w in self.log_lines()[mark:] if "pv" in w]

    def scans(self, n: int) -> None:
        """Wait until the IOC has completed ``n`` more scans (its SCANS counter)."""
        first = self.get("SCANS")
        wait_until(lambda: self.get("SCANS") >= first + n, f"{n} IOC scans")


@pytest.fixture(scope="module", name="protocol", params=PROTOCOLS)
def protocols_fixture(request) -> str:
    """``"ca"``, then ``"pva"``: import it into a module to run its IOC tests over both."""
    return request.param


@pytest.fixture(scope="module", name="ioc")
def ioc_fixture(tmp_path_factory, seed, protocol):
    """One soft IOC per test module (and protocol), its noise seeded with ``--seed``; the
    CA and PVA environment pointed at it."""
    server = TestIOC(tmp_path_factory.mktemp("ioc"), seed=seed, protocol=protocol)
    try:
        with pytest.MonkeyPatch.context() as mp:
            for k, v in server.env().items():
                mp.setenv(k, v)
            yield server
    finally:
        server.stop()


@pytest.fixture(name="fresh")
def fresh_fixture(ioc):
    """The module's IOC, reset to the start; ``fresh.mark`` indexes its write log."""
    ioc.mark = ioc.reset()
    return ioc


class Spawner:
    """Start ``cbf-tune`` subprocesses; every one is killed when the test ends."""

    def __init__(self) -> None:
        self.procs: list[tuple[subprocess.Popen, Any]] = []

    def __call__(
        self, args: list[str], port: int, out: Path, *, sigint_ignored: bool = False
    ) -> subprocess.Popen:
        """``cbf-tune ARGS`` talking to the IOC on ``port``, output to ``out``.

        ``sigint_ignored``: start it as a non-interactive shell starts a background job,
        with SIGINT ignored (inherited through exec).
        """
        env = {**os.environ, **epics_env(port)}
        f = open(out, "w")  # noqa: SIM115 - closed in close()
        pre = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if sigint_ignored else None
        proc = subprocess.Popen(
            [sys.executable, "-m", "cbf_tune.cli", *args],
            stdout=f,
            stderr=subprocess.STDOUT,
            env=env,
            preexec_fn=pre,
        )
        self.procs.append((proc, f))
        return proc

    def close(self) -> None:
        for proc, f in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=WAIT)
            f.close()


@pytest.fixture(name="spawn")
def spawn_fixture() -> Iterator[Spawner]:
    """``spawn(args, port, out)``: a ``cbf-tune`` subprocess killed when the test ends."""
    s = Spawner()
    try:
        yield s
    finally:
        s.close()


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
#: The test run: :func:`cbf_tune.epics.testing.steering_config` (its docstring: why these
#: timeouts, tolerances and gains), ``config_dict(prefix, **machine)``.
config_dict = steering_config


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


def journal_lines(journal: Path, kind: str = "step", event: str | None = None) -> int:
    """Complete lines of a kind (and event) in a journal file; a torn last line is not one."""
    if not journal.exists():
        return 0
    n = 0
    for line in journal.read_text().split("\n")[:-1]:  # the piece after the last \n is torn
        with contextlib.suppress(json.JSONDecodeError):
            obj = json.loads(line)
            n += obj.get("kind") == kind and (event is None or obj.get("event") == event)
    return n


def events(journal: Path, kind: str) -> list[dict[str, Any]]:
    return [e for e in read_journal(journal).events if e["event"] == kind]

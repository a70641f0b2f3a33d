"""A soft IOC in a subprocess on a free loopback port: for tests, benchmarks and dry runs.

>>> with SoftIOC("steering", args=["--scan", "0.01"]) as ioc:       # doctest: +SKIP
...     os.environ.update(ioc.env())      # point this process's CA client at it
...     print(ioc.get("TDCM001102"))

:class:`SoftIOC` starts ``python -m cbf_tune.cli ioc PLANT --port P`` with ``P`` free for
both UDP and TCP on 127.0.0.1 (:func:`free_port`), waits until the IOC answers a read
(Channel Access, or PVAccess with ``protocol="pva"``: ``--protocol pva``), and stops it
(SIGTERM, then SIGKILL) when the ``with`` block ends or
:meth:`SoftIOC.stop` is called — also when starting fails, so no IOC outlives a failed
start. :meth:`SoftIOC.get` and :meth:`SoftIOC.put` talk to it through
``caproto.sync.client`` (or a p4p client context), independently of
:class:`~cbf_tune.epics.client.Machine`.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

from ..errors import EPICSError
from ..signals import terminate
from .ioc import MACHINE_SIGNALS, READBACK_SUFFIX

__all__ = [
    "EXAMPLE_CONFIG",
    "STEERING_KNOBS",
    "TIME_FACTOR",
    "SoftIOC",
    "ca_env",
    "epics_env",
    "example_gains",
    "free_port",
    "pva_env",
    "steering_config",
]

#: Timeout [s] of the harness's own reads and writes (a search and a get or put): an upper
#: bound only, so generous; 2 s timed out once on a loopback search with two test suites
#: and a CPU burner sharing two cores.
SYNC_TIMEOUT = 15.0

#: The steering IOC's setpoint PVs (``cbf-tune ioc steering``), in the order of θ.
STEERING_KNOBS = ("TBSM402P01", "TBSM502P01", "TBSM602P01")


def free_port() -> int:
    """A port free for both UDP and TCP on 127.0.0.1 (Channel Access uses both)."""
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
    raise EPICSError("no port free for both UDP and TCP on 127.0.0.1")


def ca_env(port: int) -> dict[str, str]:
    """The environment of a CA client that talks to an IOC on loopback port ``port``."""
    return {
        "EPICS_CA_ADDR_LIST": "127.0.0.1",
        "EPICS_CA_AUTO_ADDR_LIST": "NO",
        "EPICS_CA_SERVER_PORT": str(port),
    }


def pva_env(port: int) -> dict[str, str]:
    """The environment of a PVA client that talks to an IOC on loopback port ``port``
    (its UDP search port; the IOC's TCP port is found by the search)."""
    return {
        "EPICS_PVA_ADDR_LIST": "127.0.0.1",
        "EPICS_PVA_AUTO_ADDR_LIST": "NO",
        "EPICS_PVA_BROADCAST_PORT": str(port),
        "EPICS_PVA_SERVER_PORT": str(port),
    }


def epics_env(port: int) -> dict[str, str]:
    """:func:`ca_env` and :func:`pva_env` of ``port``: either protocol finds the IOC."""
    return {**ca_env(port), **pva_env(port)}


class SoftIOC:
    """``cbf-tune ioc PLANT`` in a subprocess on a free loopback port (module docstring).

    Parameters
    ----------
    plant : str
        Registered plant to serve.
    args : sequence of str
        Further ``cbf-tune ioc`` options (``--scan``, ``--seed``, ``--set``, ...).
    prefix : str
        ``--prefix`` of every PV.
    log : path-like, optional
        File for the IOC's output (default: discarded).
    start_timeout : float
        Seconds to wait for the IOC to answer [s]. It imports caproto, numpy and CasADi
        and builds the plant (~3 s alone); 60 s covers a machine loaded by other jobs.
    protocol : {"ca", "pva"}
        Serve over Channel Access or PVAccess (``cbf-tune ioc --protocol``).

    Raises
    ------
    EPICSError
        The IOC exited or did not answer within ``start_timeout`` (it is stopped first).
    """

    def __init__(
        self,
        plant: str = "steering",
        *,
        args: Sequence[str] = (),
        prefix: str = "",
        log: str | os.PathLike | None = None,
        start_timeout: float = 60.0,
        protocol: str = "ca",
    ) -> None:
        if protocol not in ("ca", "pva"):
            raise EPICSError(f"protocol must be 'ca' or 'pva', got {protocol!r}")
        self.protocol = protocol
        self._pva: Any = None  # the harness's own p4p client context (made when needed)
        self.port = free_port()
        self.prefix = prefix
        self.log_path = None if log is None else Path(log)
        cmd = [sys.executable, "-m", "cbf_tune.cli", "ioc", plant, "--port", str(self.port)]
        cmd += ["--prefix", prefix, "--protocol", protocol, *args]
        self._log: IO[str] | None = None
        if self.log_path is not None:
            self._log = open(self.log_path, "w", encoding="utf-8")  # noqa: SIM115 - in stop()
        out = self._log if self._log is not None else subprocess.DEVNULL
        self.proc = subprocess.Popen(
            cmd, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, **self.env()}
        )
        try:
            self._wait_until_answering(start_timeout)
        except BaseException:
            self.stop()
            raise

    def _wait_until_answering(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise EPICSError(f"the IOC exited with {self.proc.returncode}:\n{self.output()}")
            try:
                self.get("FAULT", timeout=0.5)
                return
            except Exception as exc:  # not up yet: any CA/PVA failure means "try again"
                if time.monotonic() > deadline:
                    raise EPICSError(
                        f"the IOC did not answer within {timeout:g} s ({exc}):\n{self.output()}"
                    ) from exc
                time.sleep(0.2)

    def env(self) -> dict[str, str]:
        """:func:`epics_env` of this IOC's port (a CA or PVA client finds it)."""
        return epics_env(self.port)

    def output(self) -> str:
        """What the IOC printed so far (empty without ``log``)."""
        if self._log is not None:
            self._log.flush()
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    @contextlib.contextmanager
    def _environ(self) -> Iterator[None]:
        # caproto.sync.client reads the EPICS_CA_* variables at every call
        old = {k: os.environ.get(k) for k in self.env()}
        os.environ.update(self.env())
        try:
            yield
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def get(self, name: str, *, timeout: float = SYNC_TIMEOUT, full: bool = False) -> Any:
        """Read ``prefix + name`` (with its timestamp and severity if ``full``: a response
        with ``data`` and ``metadata``; over PVA a
        :class:`~cbf_tune.epics.pva_client.PVAResponse`)."""
        if self.protocol == "pva":
            from .pva_client import pva_response

            r = pva_response(self._pva_context().get(self.prefix + name, timeout=timeout))
            return r if full else r.data[0]
        from caproto.sync.client import read

        with self._environ():
            r = read(self.prefix + name, data_type="time", timeout=timeout, repeater=False)
        return r if full else r.data[0]

    def put(self, name: str, value: Any, *, timeout: float = SYNC_TIMEOUT) -> None:
        """Write ``prefix + name`` and wait for the put completion."""
        if self.protocol == "pva":
            ctx = self._pva_context()
            if isinstance(value, str):  # an enum (FAULT): its index among the choices
                choices = list(ctx.get(self.prefix + name, timeout=timeout)["value.choices"])
                value = {"value.index": choices.index(value)}
            ctx.put(self.prefix + name, value, timeout=timeout, wait=True, get=False)
            return
        from caproto.sync.client import write

        with self._environ():
            write(self.prefix + name, value, notify=True, timeout=timeout, repeater=False)

    def _pva_context(self) -> Any:
        if self._pva is None:
            from p4p.client.thread import Context

            self._pva = Context("pva", conf=pva_env(self.port), useenv=False, nt=False)
        return self._pva

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 10 s; idempotent."""
        terminate(self.proc, timeout=10)
        if self._pva is not None:
            self._pva.close()
            self._pva = None
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> SoftIOC:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


#: The shipped example config (the paper's channels, designed gains).
EXAMPLE_CONFIG = Path(__file__).parent / "examples" / "steering.toml"

#: Time factor of the tests' loop: every rate × 10 and dt / 10 (module docstring of
#: :func:`steering_config`).
TIME_FACTOR = 10.0


#: The rates [1/s] of an ``[es]`` table that a time factor multiplies (NewtonParams' too).
_RATES = ("omega_f", "omega_h", "omega_r")


def example_gains(
    time_factor: float = TIME_FACTOR, path: str | Path = EXAMPLE_CONFIG
) -> tuple[dict, dict]:
    """The ``[es]`` and ``[scaling]`` tables of an example config (default the shipped
    one; e.g. also ``steering-newton.toml``), ``time_factor`` × faster.

    dt → dt/f, every rate (ω_f, ω, and Newton's ω_H, ω_r) → f·rate; a, k, c, M⁺, the
    warm-up and a designed Hessian unchanged. The explicit Euler loop depends on dt only
    through rate·dt and k·ω_f·dt (and the filter's c·k·ω_f·dt), so this is exactly the
    example's discrete loop, f times faster.
    """
    import tomllib

    with open(path, "rb") as f:
        raw = tomllib.load(f)
    es = dict(raw["es"])
    es["dt"] = es["dt"] / time_factor
    for key in _RATES:
        if key in es:
            es[key] = es[key] * time_factor
    es["omegas"] = [w * time_factor for w in es["omegas"]]
    return es, dict(raw["scaling"])


def steering_config(
    prefix: str = "", *, max_step: float = 0.01, protocol: str = "ca", **machine: Any
) -> dict:
    """A machine config (a mapping for :func:`~cbf_tune.epics.parse_config`) for the
    steering soft IOC, as the tests and ``comparisons/bench_epics.py`` run it.

    ``[machine]``: settle 0, n_average 2, max_age 0.5 s (50 periods of a 10 ms scan: never
    reached by the live IOC, short enough for a stale test), max_retries 3, connect_timeout
    :data:`SYNC_TIMEOUT` (PV searches on a loaded host), the default 2 s write and readback
    timeouts (a put answers in ms; 2 s covers a loaded host);
    ``machine`` overrides any of them; ``protocol`` is ``[machine] protocol`` (every PV
    over it). Parameters: the three steerers in [-1, 1], readback
    tolerance 1e-9 (a double PV reads back the double written; 1e-9 absorbs a float32
    one). J = I_b, h = 10 (0.5 + I_c) [mA], h_floor -3. ES: the example config's designed
    gains (:data:`EXAMPLE_CONFIG`, ``cbf-tune design steering``) ten times faster
    (:func:`example_gains`: dt = 0.0359 s, every rate × 10), the same discrete loop.
    """
    m = {
        "prefix": prefix,
        "settle": 0.0,
        "n_average": 2,
        "max_age": 0.5,
        "max_retries": 3,
        "connect_timeout": SYNC_TIMEOUT,
        "write_timeout": 2.0,
        "readback_timeout": 2.0,
        "protocol": protocol,
        **machine,
    }
    signals = MACHINE_SIGNALS["steering"]
    es, scaling = example_gains()
    return {
        "machine": m,
        "parameter": [
            {
                "setpoint": k,
                "readback": k + READBACK_SUFFIX,
                "lower": -1.0,
                "upper": 1.0,
                "max_step": max_step,
                "tolerance": 1e-9,
                "unit": "1",
            }
            for k in STEERING_KNOBS
        ],
        "measurement": [
            {"name": "I_b", "pv": signals["I_b"], "unit": "mA"},
            {"name": "I_c", "pv": signals["I_c"], "unit": "mA"},
        ],
        "objective": {"J": "I_b", "h": "10 * (0.5 + I_c)", "h_floor": -3.0, "J_unit": "mA"},
        "es": es,
        "scaling": scaling,
    }

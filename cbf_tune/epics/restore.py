r"""Put a machine back to a run's start values from its journal (``cbf-tune restore``).

A tuner that stops in any ordinary way rolls back itself. One killed with SIGKILL (or
by a power cut, or whose rollback was interrupted) leaves the setpoints where the step
in flight put them. Its journal holds everything needed to undo that: the config (PVs,
bounds, step limits, tolerances), the start values θ₀, and an ``intent`` line written
(and fsync'ed) before every write was sent.

:func:`restore_from_journal` connects to the PVs of the journal's config and refuses,
writing nothing, unless the machine matches the journal:

* every PV connects, the IOC's drive limits contain the bounds, the setpoints are
  inside the bounds (:meth:`~cbf_tune.epics.client.Machine.connect`);
* with ``config``, that config has the journal's parameters (PVs, bounds, step limits,
  tolerances);
* the run's process is not running any more (its pid and host are in the header);
* each setpoint is where the journal says it can be: at the value of the last intent
  line or of the one before it (a kill between two puts leaves some PVs at each), or
  at θ₀. Anything else means something other than this run moved it since: set it by
  hand, or find out why.

Then it ramps to θ₀ in equal increments strictly within every ``max_step``, each one
journaled as an intent, checked, written with put completion and read back, one step
period ``dt`` apart, and appends a ``restore`` event with the outcome. A torn last line
(a line the kill cut short, which no reader uses) is dropped before appending. With
``dry_run`` it only reports the plan.
"""

from __future__ import annotations

import logging
import os
import socket
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..errors import ConfigError, EPICSError, MachineSafetyError, RecordError
from ..runs.journal import Journal, read_journal
from ..runs.schema import dumps
from ..validation import number
from .client import Machine
from .config import MachineConfig, config_from_record, load_config
from .readings import RollbackReport

__all__ = ["RestoreResult", "restore_from_journal"]

log = logging.getLogger(__name__)

#: Fields of a parameter that the journal's config and a given config must share.
_MATCH = ("setpoint", "readback", "lower", "upper", "max_step", "tolerance")


@dataclass
class RestoreResult:
    """What :func:`restore_from_journal` found and did.

    Attributes
    ----------
    ok : bool
        The setpoints are at θ₀ (within tolerance): restored, or already there.
    target, current : list of float
        θ₀ and the setpoints found [PV units].
    increments : list of list of float
        The ramp (planned with ``dry_run``, else written).
    dry_run : bool
    report : RollbackReport or None
        The ramp's outcome (None for a dry run or nothing to do).
    message : str
        One line for the operator.
    """

    ok: bool
    target: list[float]
    current: list[float]
    increments: list[list[float]]
    dry_run: bool
    report: RollbackReport | None
    message: str


def _machine_journal(path: Path) -> tuple[Journal, MachineConfig]:
    journal = read_journal(path)
    hd = journal.header
    if "theta0" not in hd or not isinstance(hd.get("config"), dict):
        raise RecordError(
            f"{path} is not the journal of a machine run (cbf-tune tune): its header has no "
            f"config and start values"
        )
    try:
        cfg = config_from_record(hd["config"])
    except ConfigError as exc:
        raise ConfigError(f"{path}: the config stored in the journal is invalid: {exc}") from exc
    return journal, cfg


def _check_config(journal_cfg: MachineConfig, given: MachineConfig) -> None:
    diffs = []
    if given.knob_names != journal_cfg.knob_names:
        diffs.append(f"parameters {given.knob_names} (config) vs {journal_cfg.knob_names}")
    else:
        for a, b in zip(given.parameters, journal_cfg.parameters):
            diffs += [
                f"{a.name} {k} = {getattr(a, k)!r} (config) vs {getattr(b, k)!r} (journal)"
                for k in _MATCH
                if getattr(a, k) != getattr(b, k)
            ]
    if diffs:
        raise ConfigError(
            f"the config {given.source} does not match the journal: {'; '.join(diffs)}. Give "
            f"the config the run used, or none (the journal's own is used). Nothing was written"
        )


def _check_process(journal: Journal) -> None:
    meta = journal.header.get("meta", {})
    pid, host = meta.get("pid"), meta.get("host")
    if journal.footer is not None or pid is None or host != socket.gethostname():
        return
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return
    except PermissionError:
        pass  # it exists (another user's)
    raise EPICSError(
        f"the run's process {pid} on {host} is still running and the journal has no footer: "
        f"stop it (kill -TERM {pid}: it rolls back itself), then restore if needed. If {pid} "
        f"is another process, wait until it ends. Nothing was written"
    )


def _expected(journal: Journal, theta0: np.ndarray) -> list[np.ndarray]:
    """Settings the machine may be at: the last two intents (or step writes), and θ₀."""
    intents = [
        np.asarray(e["values"], dtype=float) for e in journal.events if e.get("event") == "intent"
    ]
    if not intents:  # a journal without intent lines: the last completed write
        intents = [np.asarray(s["written"], dtype=float) for s in journal.steps if s.get("written")]
    return [theta0, *intents[-2:]]


def _check_position(cfg: MachineConfig, current: np.ndarray, expected: list[np.ndarray]) -> None:
    tol = cfg.tolerance
    bad = []
    for i, p in enumerate(cfg.parameters):
        if not any(abs(current[i] - e[i]) <= tol[i] for e in expected):
            known = ", ".join(f"{e[i]:.6g}" for e in expected)
            bad.append(f"{p.setpoint} = {current[i]:.6g} (the journal knows {known})")
    if bad:
        raise MachineSafetyError(
            f"the setpoints do not match the journal: {'; '.join(bad)}. Something other than "
            f"this run moved them after it stopped: set them by hand, or find out why. "
            f"Nothing was written"
        )


class _Appender:
    """Append-only, fsync'ed lines to an existing journal (a torn last line dropped)."""

    def __init__(self, path: Path) -> None:
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            with open(path, "r+b") as f:
                f.truncate(data.rfind(b"\n") + 1)
        self._f: IO[str] = open(path, "a", encoding="utf-8")  # noqa: SIM115 - close()

    def event(self, what: str, **fields: Any) -> None:
        obj = {"kind": "event", "event": what, "time": datetime.now(UTC).isoformat(), **fields}
        self._f.write(dumps(obj) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def _dry_run_message(cfg: MachineConfig, current: Any, theta0: Any, n: int, wait: float) -> str:
    return (
        f"dry run: would ramp {cfg.knob_names} from {np.round(current, 6).tolist()} to "
        f"{np.round(theta0, 6).tolist()} in {n} increment(s) within max_step, "
        f"{wait:g} s apart (~{wait * (n - 1):.3g} s); nothing was written"
    )


def restore_from_journal(
    journal: str | os.PathLike,
    *,
    config: str | os.PathLike | MachineConfig | None = None,
    dry_run: bool = False,
    pause: float | None = None,
) -> RestoreResult:
    """Ramp the machine back to the start values θ₀ of the run in ``journal``.

    Parameters
    ----------
    journal : path-like
        The run's ``.jsonl`` journal.
    config : path-like or MachineConfig, optional
        The config the run used, to check against the journal's (which is used if
        none is given; a given one that matches supplies the timeouts).
    dry_run : bool
        Check and plan only; write nothing.
    pause : float, optional
        Seconds between increments (default the run's step period ``es.dt``).

    Returns
    -------
    RestoreResult

    Raises
    ------
    RecordError, ConfigError
        Not a machine journal, or a config that does not match it.
    UnknownPVError, MachineSafetyError, EPICSError
        The machine does not match the journal, or the run is still going (module
        docstring); nothing was written.
    """
    path = Path(journal)
    jr, cfg = _machine_journal(path)
    if config is not None:
        given = config if isinstance(config, MachineConfig) else load_config(config)
        _check_config(cfg, given)
        cfg = given
    theta0 = np.asarray(jr.header["theta0"], dtype=float)
    expected = _expected(jr, theta0)
    wait = cfg.es.dt if pause is None else number("pause", pause, nonneg=True, error=ConfigError)
    _check_process(jr)
    appender: _Appender | None = None  # opened once the checks have passed

    def intent(values: np.ndarray, previous: np.ndarray | None) -> None:
        assert appender is not None
        prev = None if previous is None else previous.tolist()
        appender.event("intent", purpose="restore", values=values.tolist(), previous=prev)

    machine = Machine(cfg, dry_run=dry_run, on_intent=intent)
    try:
        machine.connect()
        current = machine.initial
        assert current is not None
        _check_position(cfg, current, expected)
        plan = machine.ramp(current, theta0)
        base = {"target": theta0.tolist(), "current": current.tolist(), "dry_run": dry_run}
        steps = [v.tolist() for v in plan]
        if not plan:
            msg = "the setpoints are at the run's start values already: nothing to do"
            return RestoreResult(True, increments=[], report=None, message=msg, **base)
        if dry_run:
            msg = _dry_run_message(cfg, current, theta0, len(plan), wait)
            return RestoreResult(False, increments=steps, report=None, message=msg, **base)
        appender = _Appender(path)
        rep = machine.restore(theta0, pause=wait)
        appender.event("restore", **asdict(rep))
        if rep.ok:
            msg = f"restored the run's start values in {rep.increments} increment(s)"
        else:
            by_hand = ", ".join(f"{p.setpoint} = {v:.6g}" for p, v in zip(cfg.parameters, theta0))
            msg = f"RESTORE FAILED ({rep.error}); set by hand: {by_hand}"
        return RestoreResult(rep.ok, increments=steps, report=rep, message=msg, **base)
    finally:
        machine.close()
        if appender is not None:
            appender.close()

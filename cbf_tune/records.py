"""Run records: one schema, two encodings.

A record holds a run's configuration (enough to replay it), the library and
dependency versions, and every per-step array. The schema (:data:`SCHEMA`)
names each variable, its dimensions and units; both encodings use it:

NetCDF (``.nc``, via xarray + h5netcdf)
    for simulated runs, written once at the end: a standard self-describing
    format (ncdump, xarray, netCDF4, MATLAB and most analysis tools read it).
Journal (``.jsonl``, JSON Lines)
    for runs on a real machine, appended and flushed (``fsync``) after every
    step: the first line is the header (config, versions, coordinates), each
    further line one completed step. A process killed at any moment (even
    SIGKILL) leaves a journal readable up to the last completed step: a torn
    last line is detected and skipped. :func:`load_record` reads both
    encodings into the same :class:`~cbf_tune.runner.RunResult`, and
    :func:`journal_to_netcdf` converts a journal.

Dimensions: ``step`` (i = 0 … N−1), ``episode`` (b = 0 … B−1), ``knob`` (the
plant's channel names), ``constraint`` (the safety metrics' names). All
values in the plant's units (see the variable attributes).
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import IO, Any

import numpy as np

from .errors import RecordError

__all__ = [
    "FORMAT_VERSION",
    "SCHEMA",
    "JournalWriter",
    "VarSpec",
    "journal_to_netcdf",
    "load_record",
    "read_journal",
    "versions",
]

FORMAT_VERSION = 1


@dataclass(frozen=True)
class VarSpec:
    """One recorded variable: dimensions (after ``step``), units and meaning."""

    dims: tuple[str, ...]
    units: str
    description: str
    dtype: str = "float64"
    optional: bool = False


#: Every per-step variable of a run record. Dimensions after ``step``. Units:
#: ``knob`` = the plant's knob units, ``J``/``h`` = those of the cost and safety.
SCHEMA: dict[str, VarSpec] = {
    "t": VarSpec((), "s", "time t_i = i·dt"),
    "theta": VarSpec(("episode", "knob"), "knob", "measured setting θ_i = θ̂_i + S(t_i)"),
    "theta_hat": VarSpec(("episode", "knob"), "knob", "parameter estimate θ̂_i at step i"),
    "J": VarSpec(("episode",), "J", "measured cost J(θ_i)"),
    "h": VarSpec(("episode", "constraint"), "h", "measured safety metric(s) h(θ_i)"),
    "G_J": VarSpec(("episode", "knob"), "J/knob", "estimate G_J of ∇J at step i"),
    "eta_J": VarSpec(("episode",), "J", "estimate η_J of J at step i"),
    "G_h": VarSpec(("episode", "constraint", "knob"), "h/knob", "estimate G_h of ∇h at step i"),
    "eta_h": VarSpec(("episode", "constraint"), "h", "estimate η_h of h at step i"),
    "correction": VarSpec(("episode", "knob"), "J/knob", "safety correction v added to −G_J"),
    "safety_active": VarSpec(("episode",), "1", "the filter changed the nominal step", "bool"),
    "filter_status": VarSpec(
        ("episode",), "1", "FilterStatus: 0 OK, 1 RELAXED, 2 HELD, 3 WARMUP", "int8"
    ),
    "J_exact": VarSpec(("episode",), "J", "exact J(θ̂_i) from the model", optional=True),
    "h_exact": VarSpec(("episode", "constraint"), "h", "exact h(θ̂_i)", optional=True),
    "grad_J": VarSpec(("episode", "knob"), "J/knob", "exact ∇J(θ̂_i)", optional=True),
    "grad_h": VarSpec(("episode", "constraint", "knob"), "h/knob", "exact ∇h(θ̂_i)", optional=True),
}
#: Plant diagnostics are recorded as ``signal_<name>`` with dims (episode,).
SIGNAL_PREFIX = "signal_"


def versions() -> dict[str, str]:
    """Versions of Python, the platform, cbf_tune and its numerical dependencies."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for dist in (
        "cbf-tune",
        "numpy",
        "scipy",
        "casadi",
        "qpsolvers",
        "osqp",
        "daqp",
        "cvxpy",
        "xarray",
        "h5netcdf",
        "caproto",
    ):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else ("nan" if math.isnan(x) else ("inf" if x > 0 else "-inf"))
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _unjson(x: Any) -> Any:
    if isinstance(x, str) and x in ("nan", "inf", "-inf"):
        return float(x)
    if isinstance(x, list):
        return [_unjson(v) for v in x]
    if isinstance(x, dict):
        return {k: _unjson(v) for k, v in x.items()}
    return x


def dumps(obj: Any) -> str:
    """JSON with NaN/inf encoded as strings (strict JSON, readable anywhere)."""
    return json.dumps(_jsonable(obj), separators=(",", ":"), allow_nan=False)


class JournalWriter:
    """Append-only, crash-safe run journal (JSON Lines, one ``fsync`` per step).

    Parameters
    ----------
    path : path-like
        The ``.jsonl`` file (created; an existing file is an error unless
        ``overwrite``).
    header : mapping
        Config, versions, coordinates (``knob``, ``constraint``, ``episodes``),
        plant description; written as the first line.
    fsync : bool
        ``os.fsync`` after every line (default). Without it a power loss can
        lose the steps still in the OS cache; a killed process cannot.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        header: Mapping[str, Any],
        *,
        fsync: bool = True,
        overwrite: bool = False,
    ) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise RecordError(
                f"journal {self.path} exists; choose a new path or pass overwrite=True"
            )
        self.fsync = fsync
        try:
            self._f: IO[str] | None = open(self.path, "w", encoding="utf-8")  # noqa: SIM115
        except OSError as exc:
            raise RecordError(f"cannot create journal {self.path}: {exc}") from exc
        self._write({"kind": "header", "format_version": FORMAT_VERSION, **header})
        self.steps = 0

    def _write(self, obj: Mapping[str, Any]) -> None:
        if self._f is None:
            raise RecordError(f"journal {self.path} is closed")
        self._f.write(dumps(obj) + "\n")
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def append(self, step: Mapping[str, Any]) -> None:
        """Append one completed step (schema variables for this step, plus machine fields)."""
        self._write({"kind": "step", **step})
        self.steps += 1

    def event(self, what: str, **fields: Any) -> None:
        """Append an event line (start, rollback, abort, ...), kept in the record's log."""
        self._write({"kind": "event", "event": what, **fields})

    def close(self, **footer: Any) -> None:
        """Write the footer (stop reason, totals) and close."""
        if self._f is not None:
            self._write({"kind": "footer", **footer})
            self._f.close()
            self._f = None

    def __enter__(self) -> JournalWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


@dataclass
class Journal:
    """A journal read back: header, completed steps, events, footer (None if it was cut short)."""

    header: dict[str, Any]
    steps: list[dict[str, Any]]
    events: list[dict[str, Any]]
    footer: dict[str, Any] | None
    torn_tail: bool


def _lines(path: Path) -> Iterator[tuple[int, str, bool]]:
    with open(path, encoding="utf-8") as f:
        data = f.read()
    lines = data.split("\n")
    complete_tail = data.endswith("\n")
    for i, line in enumerate(lines):
        if not line:
            continue
        last = i == len(lines) - 1
        yield i, line, last and not complete_tail


def read_journal(path: str | os.PathLike) -> Journal:
    """Read a journal; a torn (partially written) last line is skipped and flagged."""
    path = Path(path)
    header: dict[str, Any] | None = None
    steps: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    footer = None
    torn = False
    try:
        for lineno, line, maybe_torn in _lines(path):
            try:
                obj = _unjson(json.loads(line))
            except json.JSONDecodeError as exc:
                if maybe_torn:
                    torn = True
                    break
                raise RecordError(f"{path}:{lineno + 1}: not a journal line ({exc})") from exc
            kind = obj.pop("kind", None)
            if kind == "header":
                header = obj
            elif kind == "step":
                steps.append(obj)
            elif kind == "event":
                events.append(obj)
            elif kind == "footer":
                footer = obj
    except OSError as exc:
        raise RecordError(f"cannot read journal {path}: {exc}") from exc
    if header is None:
        raise RecordError(f"{path} has no journal header line")
    return Journal(header=header, steps=steps, events=events, footer=footer, torn_tail=torn)


def load_record(path: str | os.PathLike):
    """Load a run record (``.nc`` or ``.jsonl``) as a :class:`~cbf_tune.runner.RunResult`."""
    from .runner import RunResult

    path = Path(path)
    if not path.exists():
        raise RecordError(f"no record at {path}")
    if path.suffix == ".jsonl":
        return RunResult.from_journal(read_journal(path))
    return RunResult.load(path)


def journal_to_netcdf(journal: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Convert a machine-run journal into a NetCDF record with the same schema."""
    res = load_record(journal)
    return res.save(out)

"""The JSON-lines journal: the record encoding of runs on a real machine.

Appended and flushed (``fsync``) after every step: the first line is the header (config,
versions, coordinates), each further line one completed step (the :data:`SCHEMA`
variables of :func:`~cbf_tune.runs.schema.step_row` plus the machine's own fields),
event lines (start, hold, rollback, ...) and a footer. A process killed at any moment
(even SIGKILL) leaves a journal readable up to the last completed step: a torn last line
is detected and skipped. :func:`cbf_tune.runs.records.load_record` reads it into the same
:class:`~cbf_tune.runs.records.RunResult` as a NetCDF record.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..errors import RecordError
from .loader import MAX_DEPTH, check_depth, check_journal, check_size
from .schema import FORMAT_VERSION, READABLE_VERSIONS, SCHEMA, STEP_ARRAYS, _unjson, dumps

__all__ = ["Journal", "JournalWriter", "journal_arrays", "read_journal"]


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
    """A journal read back: header, completed steps, events, footer (None if it was cut short).

    ``path`` and the 1-based line numbers of the header (``header_line``), of each step
    (``step_lines``) and of the footer (``footer_line``) let errors name the line. Lines
    of a kind this reader does not know are kept, in order, in ``other``.
    """

    header: dict[str, Any]
    steps: list[dict[str, Any]]
    events: list[dict[str, Any]]
    footer: dict[str, Any] | None
    torn_tail: bool
    path: str = ""
    header_line: int = 1
    step_lines: list[int] = field(default_factory=list)
    footer_line: int | None = None
    other: list[dict[str, Any]] = field(default_factory=list)


def _lines(path: Path) -> Iterator[tuple[int, bytes, bool]]:
    """(1-based line number, raw line, whether it is the last line and unterminated)."""
    with open(path, "rb") as f:
        data = f.read()
    lines = data.split(b"\n")
    complete_tail = data.endswith(b"\n")
    for i, line in enumerate(lines):
        if not line:
            continue
        last = i == len(lines) - 1
        yield i + 1, line, last and not complete_tail


def _names(path: Path, lineno: int, header: Mapping[str, Any], key: str) -> list[str]:
    names = header.get(key)
    if not isinstance(names, list) or not all(isinstance(x, str) for x in names):
        raise RecordError(
            f"{path}:{lineno}: the header's {key!r} must be a list of names (strings), got "
            f"{names!r:.80}"
        )
    return names


def _check_header(path: Path, lineno: int, header: Mapping[str, Any]) -> None:
    version = header.get("format_version")
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise RecordError(
            f"{path}:{lineno}: journal format_version {version!r}; this cbf_tune reads "
            f"versions {', '.join(map(str, READABLE_VERSIONS))}"
        )
    if not _names(path, lineno, header, "knob"):
        raise RecordError(f"{path}:{lineno}: the header's 'knob' list is empty")
    _names(path, lineno, header, "constraint")


def read_journal(path: str | os.PathLike) -> Journal:
    """Read a journal; a torn (partially written) last line is skipped and flagged.

    Raises :class:`~cbf_tune.errors.RecordError` naming the line of anything else that is
    not a journal line: text that is not UTF-8 or not a JSON object, a line without a
    ``kind``, a second header, a header without ``knob``/``constraint`` names or with a
    format version this reader does not know.
    """
    path = Path(path)
    check_size(path)
    header: dict[str, Any] | None = None
    j = Journal(header={}, steps=[], events=[], footer=None, torn_tail=False, path=str(path))
    try:
        for lineno, raw, maybe_torn in _lines(path):
            try:
                obj = json.loads(raw.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                if maybe_torn:
                    j.torn_tail = True
                    break
                raise RecordError(f"{path}:{lineno}: not a journal line ({exc})") from exc
            except RecursionError:
                raise RecordError(
                    f"{path}:{lineno}: values nested deeper than {MAX_DEPTH} levels"
                ) from None
            check_depth(obj, f"{path}:{lineno}")
            obj = _unjson(obj)
            if not isinstance(obj, dict):
                raise RecordError(f"{path}:{lineno}: not a journal line (a JSON object)")
            kind = obj.pop("kind", None)
            if kind == "header":
                if header is not None:
                    raise RecordError(f"{path}:{lineno}: a second header line")
                _check_header(path, lineno, obj)
                header, j.header_line = obj, lineno
            elif header is None:
                raise RecordError(
                    f"{path}:{lineno}: a {kind!r} line before the header: the first line of "
                    f"a journal is its header"
                )
            elif kind == "step":
                j.steps.append(obj)
                j.step_lines.append(lineno)
            elif kind == "event":
                j.events.append(obj)
            elif kind == "footer":
                j.footer, j.footer_line = obj, lineno
            elif isinstance(kind, str):
                j.other.append({"kind": kind, "line": lineno, **obj})
            else:
                raise RecordError(f"{path}:{lineno}: a journal line without a 'kind'")
    except OSError as exc:
        raise RecordError(f"cannot read journal {path}: {exc}") from exc
    if header is None:
        raise RecordError(f"{path} has no journal header line")
    j.header = header
    check_journal(j)  # schema, types, finite values, monotone steps (runs.loader)
    return j


_KIND = {"float64": "fiu", "int8": "iu", "bool": "b"}


def _value(j: Journal, lineno: int | None, name: str, value: Any, shape: tuple, dtype: str):
    """One journal value as an array of the schema's dtype and shape, or a RecordError."""
    arr = np.asarray(value) if value is not None else None
    if arr is None or arr.dtype.kind not in _KIND[dtype] or arr.size != int(np.prod(shape)):
        where = f"{j.path}:{lineno}" if lineno else j.path
        what = {"fiu": "numbers", "iu": "integers", "b": "booleans"}[_KIND[dtype]]
        raise RecordError(
            f"{where}: {name!r} = {value!r:.80} is not {int(np.prod(shape))} {what} "
            f"(shape {shape}): the journal line is damaged"
        )
    return arr.astype(dtype).reshape(shape)


def journal_arrays(j: Journal) -> dict[str, Any]:
    """The per-step arrays of a journal (episode axis of length 1), ``t``, ``signals``,
    ``theta0`` and ``theta_hat_final``, each checked against the schema."""
    hd = j.header
    n, m = len(hd["knob"]), len(hd["constraint"])
    N = len(j.steps)
    sizes = {"knob": n, "constraint": m}
    out: dict[str, Any] = {}
    for name in STEP_ARRAYS:
        spec = SCHEMA[name]
        if spec.optional:
            continue
        shape = tuple(sizes[d] for d in spec.dims[1:])
        arr = np.full((N, 1, *shape), spec.fill, dtype=spec.dtype)
        for i, (step, line) in enumerate(zip(j.steps, j.step_lines)):
            if step.get(name) is not None:
                arr[i, 0] = _value(j, line, name, step[name], shape, spec.dtype)
        out[name] = arr
    t = np.full(N, np.nan)
    for i, (step, line) in enumerate(zip(j.steps, j.step_lines)):
        if "t" in step:
            t[i] = _value(j, line, "t", step["t"], (), "float64")
    out["t"] = t
    sig_names = hd.get("signals", [])
    if not isinstance(sig_names, list) or not all(isinstance(x, str) for x in sig_names):
        raise RecordError(f"{j.path}:{j.header_line}: the header's 'signals' must be names")
    signals = {nm: np.full((N, 1), np.nan) for nm in sig_names}
    for i, (step, line) in enumerate(zip(j.steps, j.step_lines)):
        values = step.get("signals", {})
        if not isinstance(values, dict):
            raise RecordError(f"{j.path}:{line}: 'signals' must be a mapping of name to value")
        for nm in sig_names:
            if values.get(nm) is not None:
                signals[nm][i, 0] = _value(j, line, f"signals.{nm}", values[nm], (), "float64")
    out["signals"] = signals
    if hd.get("theta0") is not None:
        out["theta0"] = _value(j, j.header_line, "theta0", hd["theta0"], (1, n), "float64")
    if j.footer and j.footer.get("theta_hat_final") is not None:
        out["theta_hat_final"] = _value(
            j, j.footer_line, "theta_hat_final", j.footer["theta_hat_final"], (1, n), "float64"
        )
    return out

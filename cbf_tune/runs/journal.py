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
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from ..errors import RecordError
from .schema import FORMAT_VERSION, _unjson, dumps

__all__ = ["Journal", "JournalWriter", "read_journal"]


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

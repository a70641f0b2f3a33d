"""One checked loader for run records (NetCDF) and journals (JSON lines).

Every way a record is read — :func:`~cbf_tune.runs.records.load_record`, ``cbf-tune plot``,
``crosscheck --record``, ``restore`` (through
:func:`~cbf_tune.runs.journal.read_journal`) — ends in these checks, so a damaged or forged
file is a :class:`~cbf_tune.errors.RecordError` naming the file (and, for a journal, the
line), never an internal error, a silently wrong record, or a hang:

* **size and time bounds**: a file above :data:`MAX_BYTES` is refused unread; a NetCDF
  parse can run in a child process (:func:`cbf_tune.runs.bounded.load_bounded`, used by
  the CLI) that is killed after ``timeout`` seconds (a damaged HDF5 file can send the
  parser into a CPU-bound loop, which no in-process timer can interrupt);
* **depth**: a JSON value nested deeper than :data:`MAX_DEPTH` is refused;
* **schema and types** (journals): every step line has ``theta`` (n numbers), ``J`` (a
  number), ``h`` (m numbers) and ``t`` (a number), all finite; ``step``, where given, is an
  integer counting 0, 1, 2, ... (none missing, repeated or reversed); ``t`` increases;
  only the kinds ``header``, ``step``, ``event`` and ``footer`` occur; the header's
  ``config``, ``meta`` and ``units`` are tables and its ``theta0`` has n finite numbers;
* **shapes and finite values** (both): the per-step arrays agree on the step, episode,
  knob and constraint axes, ``t`` is finite and increases, ``theta_hat`` holds no inf.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RecordError

__all__ = [
    "JOURNAL_KINDS",
    "MAX_BYTES",
    "MAX_DEPTH",
    "check_depth",
    "check_journal",
    "check_result",
]

#: The largest record or journal file read [bytes] (4 GiB).
MAX_BYTES = 4 * 2**30
#: The deepest nesting of JSON values in a journal line (the schema's deepest is 4).
MAX_DEPTH = 32
#: The kinds of journal line.
JOURNAL_KINDS = ("header", "step", "event", "footer")


def check_size(path: Path) -> None:
    """Refuse a file above :data:`MAX_BYTES` (or a missing one)."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise RecordError(f"cannot read record {path}: {exc}") from exc
    if size > MAX_BYTES:
        raise RecordError(
            f"{path} is {size / 2**30:.3g} GiB, above the {MAX_BYTES / 2**30:g} GiB a record "
            f"may have; it is not a record this library wrote"
        )


def check_depth(obj: Any, where: str, limit: int = MAX_DEPTH) -> None:
    """Refuse lists and objects nested deeper than ``limit`` (iteratively: no recursion)."""
    stack = [(obj, 1)]
    while stack:
        x, d = stack.pop()
        if isinstance(x, dict | list):
            if d > limit:
                raise RecordError(f"{where}: values nested deeper than {limit} levels")
            items = x.values() if isinstance(x, dict) else x
            stack.extend((v, d + 1) for v in items if isinstance(v, dict | list))


def _finite_numbers(value: Any, count: int | None) -> bool:
    """``value`` is ``count`` finite real numbers (a number, or a flat list of them)."""
    items = value if isinstance(value, list) else [value]
    ok = all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in items
    )
    return ok and (count is None or len(items) == count)


def _check_header(j: Any) -> None:
    hd, where = j.header, f"{j.path}:{j.header_line}"
    for key in ("config", "meta", "units"):
        if key in hd and not isinstance(hd[key], Mapping):
            raise RecordError(
                f"{where}: the header's {key!r} must be a table (a JSON object), got "
                f"{hd[key]!r:.60}"
            )
    n = len(hd["knob"])
    if hd.get("theta0") is not None and not _finite_numbers(hd["theta0"], n):
        raise RecordError(
            f"{where}: the header's theta0 = {hd['theta0']!r:.80} is not {n} finite numbers "
            f"(one per knob {hd['knob']})"
        )


def check_journal(j: Any) -> None:
    """The checks of the module docstring on a journal read by ``read_journal``."""
    _check_header(j)
    for other in j.other:
        raise RecordError(
            f"{j.path}:{other['line']}: a line of kind {other['kind']!r:.40}; a journal has "
            f"only {', '.join(JOURNAL_KINDS)} lines"
        )
    n, m = len(j.header["knob"]), len(j.header["constraint"])
    want = {"theta": n, "J": 1, "h": m, "t": 1}
    t_last = -math.inf
    for i, (step, line) in enumerate(zip(j.steps, j.step_lines)):
        where = f"{j.path}:{line}"
        for key, count in want.items():
            if key not in step:
                raise RecordError(f"{where}: a step line without {key!r} (a journal step has "
                                  f"theta, J, h and t)")  # fmt: skip
            if not _finite_numbers(step[key], count):
                raise RecordError(
                    f"{where}: {key!r} = {step[key]!r:.80} is not {count} finite number(s): "
                    f"the journal line is damaged"
                )
        if "step" in step:
            s = step["step"]
            if isinstance(s, bool) or not isinstance(s, int) or s != i:
                raise RecordError(
                    f"{where}: step = {s!r:.40}, expected {i} (steps count 0, 1, 2, ... with "
                    f"none missing, repeated or reversed)"
                )
        t = float(step["t"])
        if not t > t_last:
            raise RecordError(f"{where}: t = {t!r} does not increase (the step before: "
                              f"t = {t_last!r})")  # fmt: skip
        t_last = t


def check_result(res: Any, path: str | os.PathLike) -> None:
    """Shapes and finite values of a loaded :class:`~cbf_tune.runs.records.RunResult`."""
    N = res.t.shape[0] if np.ndim(res.t) == 1 else -1
    n, m = len(res.knob_names), len(res.constraint_names)
    if N < 0 or res.J.ndim != 2 or res.J.shape[0] != N:
        raise RecordError(f"{path}: t and J disagree on the number of steps")
    B = res.J.shape[1]
    shapes = {"theta": (N, B, n), "theta_hat": (N, B, n), "h": (N, B, m)}
    for name, shape in shapes.items():
        if getattr(res, name).shape != shape:
            raise RecordError(
                f"{path}: {name} has shape {getattr(res, name).shape}, expected {shape} "
                f"(steps, episodes, {'knobs' if name != 'h' else 'constraints'})"
            )
    if not np.all(np.isfinite(res.t)) or (N > 1 and not np.all(np.diff(res.t) > 0)):
        raise RecordError(f"{path}: the step times t are not finite and increasing")
    if np.isinf(res.theta_hat).any():
        raise RecordError(f"{path}: theta_hat holds inf (θ̂ is finite, or NaN: not recorded)")
    if not isinstance(res.config, Mapping) or not isinstance(res.meta, Mapping):
        raise RecordError(f"{path}: its config and meta must be tables")

"""A record read under a time bound: :func:`load_bounded` parses a NetCDF record in a forked
child that is killed after its bound (a damaged HDF5 file can make the parser loop).

Above :mod:`cbf_tune.runs.records` (it calls ``load_record``) and :mod:`cbf_tune.runs.loader`
(the size check), so neither of them imports the other through it.
"""

from __future__ import annotations

import multiprocessing
import os
from pathlib import Path
from typing import Any

from ..errors import RecordError
from .loader import check_size

__all__ = ["load_bounded"]


def _child(path: str, conn: Any, other: Any) -> None:  # pragma: no cover - in the child
    from .records import load_record

    try:
        if other is not None and other(path):
            conn.send(("other", None))
            return
        conn.send(("ok", load_record(path)))
    except RecordError as exc:
        conn.send(("error", str(exc)))
    except BaseException as exc:
        conn.send(("error", f"cannot read record {path}: {type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def load_bounded(path: str | os.PathLike, *, timeout: float = 120.0, other: Any = None) -> Any:
    """:func:`~cbf_tune.runs.records.load_record` under a time bound: a NetCDF record is
    parsed in a child process (forked, so nothing is imported again) that is killed after
    ``timeout`` seconds; a journal (pure Python, linear in its size) is read here.

    ``other``: a test ``other(path) -> bool`` run first in the child (``cbf-tune plot``:
    "is it a sweep?"); if it holds, None is returned and nothing is loaded.

    The bound is generous: the library's largest records parse in seconds, and a parse
    that runs for minutes is a damaged file's loop, not a slow disk.
    """
    from .records import load_record

    path = Path(path)
    if path.suffix == ".jsonl" or "fork" not in multiprocessing.get_all_start_methods():
        return None if other is not None and other(path) else load_record(path)
    check_size(path)
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(str(path), send, other), daemon=True)
    proc.start()
    send.close()
    try:
        if not recv.poll(timeout):
            raise RecordError(
                f"{path}: reading it took longer than {timeout:g} s (a damaged HDF5 file "
                f"can make the parser loop); it is not read"
            )
        try:
            status, value = recv.recv()
        except (EOFError, OSError) as exc:
            raise RecordError(f"cannot read record {path}: the reader died ({exc})") from exc
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(timeout=10)
        recv.close()
    if status == "error":
        raise RecordError(value)
    return value

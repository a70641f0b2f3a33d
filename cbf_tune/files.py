"""Small file helpers shared by the CLI commands (a bottom-layer module)."""

from __future__ import annotations

import os
from pathlib import Path

from .errors import RecordError

__all__ = ["write_text_atomic"]


def write_text_atomic(path: Path, text: str) -> None:
    """Write a text file atomically (``NAME.part``, then renamed); a RecordError if it fails."""
    tmp = path.with_name(path.name + ".part")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RecordError(f"cannot write {path}: {exc}") from exc

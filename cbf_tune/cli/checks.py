"""The CLI's validation pass: every command's inputs checked before any connection, file or
allocation.

One set of rules serves every way a value reaches a command — ``--set``, a TOML config,
``--limit``, ``--option`` and ``--filter-option``:

* a number is a real number (not a bool, not a string), finite unless the key allows inf,
  and inside the key's range (:func:`check_number`);
* a flag is ``true``/``false`` (TOML) or one of ``true false yes no on off 1 0`` on the
  command line, never a truthy string such as ``"no"`` (:func:`check_flag`);
* a list of numbers has the right length and finite entries (:func:`check_vector`);
* the memory the run's record will take is estimated and refused above
  :data:`MEMORY_FRACTION` of the available memory unless ``--force``
  (:func:`check_record_memory`).

Every refusal is a :class:`~cbf_tune.errors.ConfigError` naming the flag or key, the value,
the expected form and the fix (exit status 2, nothing touched).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigError

__all__ = [
    "MEMORY_FRACTION",
    "available_memory",
    "check_flag",
    "check_number",
    "check_record_memory",
    "check_vector",
    "record_bytes",
]

#: A run whose record would take more than this fraction of the available memory is
#: refused (``--force`` runs it anyway).
MEMORY_FRACTION = 0.5

_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0"}


def check_number(
    where: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    allow_inf: bool = False,
    fix: str = "",
) -> float:
    """``value`` as a float in ``[low, high]`` (``(low, high]`` with ``low_open``); finite
    unless ``allow_inf``. ``where`` names it (``--limit omega_max``, ``[es] c``, ...)."""
    tail = f"; {fix}" if fix else ""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{where} must be a number, got {value!r:.60}{tail}")
    x = float(value)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise ConfigError(f"{where} must be a finite number, got {value!r}{tail}")
    if low is not None and (x <= low if low_open else x < low):
        rel = ">" if low_open else ">="
        raise ConfigError(f"{where} must be {rel} {low:g}, got {value!r}{tail}")
    if high is not None and x > high:
        raise ConfigError(f"{where} must be <= {high:g}, got {value!r}{tail}")
    return x


def check_flag(where: str, value: Any) -> bool:
    """``value`` as a bool: a bool, or one of ``true false yes no on off 1 0`` (any case)."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int | np.integer) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
        return value.strip().lower() in _TRUE
    raise ConfigError(
        f"{where} is a flag: give true or false (also yes/no, on/off, 1/0), got {value!r:.60}"
    )


def check_vector(where: str, value: Any, n: int | None = None) -> np.ndarray:
    """``value`` as a 1-D float array of ``n`` finite numbers (any length if ``n`` is None)."""
    items = list(value) if isinstance(value, list | tuple | np.ndarray) else None
    if items is None or any(
        isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating)
        for v in items
    ):
        raise ConfigError(f"{where} must be a list of numbers, got {value!r:.60}")
    arr = np.asarray(items, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where} must hold finite numbers, got {value!r:.60}")
    if n is not None and arr.size != n:
        raise ConfigError(f"{where} must hold {n} numbers (one per knob), got {arr.size}")
    return arr


def check_table(where: str, table: Any) -> Mapping[str, Any]:
    """A TOML table (a mapping with string keys)."""
    if not isinstance(table, Mapping) or not all(isinstance(k, str) for k in table):
        raise ConfigError(f"{where} must be a table of KEY = VALUE, got {table!r:.60}")
    return table


# ---------------------------------------------------------------- memory
def record_bytes(steps: int, B: int, n: int, m: int, *, exact: bool) -> int:
    """Bytes of the per-step arrays :func:`cbf_tune.runs.schema.allocate` makes for a run."""
    from ..runs.schema import SCHEMA, STEP_ARRAYS

    sizes = {"episode": B, "knob": n, "constraint": m}
    total = steps * 8  # t
    for name in STEP_ARRAYS:
        spec = SCHEMA[name]
        if spec.optional and not exact:
            continue
        total += steps * math.prod(sizes[d] for d in spec.dims) * np.dtype(spec.dtype).itemsize
    return int(total)


def available_memory() -> int | None:
    """Available memory in bytes (Linux ``MemAvailable``, else free pages), None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_record_memory(
    steps: int, B: int, n: int, m: int, *, exact: bool, force: bool = False
) -> int:
    """Refuse a run whose record would take more than :data:`MEMORY_FRACTION` of the
    available memory (unless ``force``); return the estimate in bytes."""
    need = record_bytes(steps, B, n, m, exact=exact)
    have = available_memory()
    if not force and have is not None and need > MEMORY_FRACTION * have:
        raise ConfigError(
            f"the record of {steps} step(s) x {B} episode(s) would take {need / 2**30:.3g} GiB, "
            f"more than {MEMORY_FRACTION:.0%} of the {have / 2**30:.3g} GiB available; run "
            f"fewer --steps or --episodes (or --no-exact), or pass --force to run it anyway"
        )
    return need

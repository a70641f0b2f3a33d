"""Input checks shared by the public API: shapes, finiteness, keywords.

Every check raises from :mod:`cbf_tune.errors` with a message that names the
value, the expected form and the fix.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from .errors import NonFiniteError, ParameterError, ShapeError, UnknownOptionError


def _short(value: Any, limit: int = 80) -> str:
    """A compact repr of ``value`` for error messages."""
    text = np.array2string(value, threshold=8) if isinstance(value, np.ndarray) else repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def as_float_array(name: str, value: Any) -> np.ndarray:
    """Convert ``value`` to a float64 array or raise a :class:`ShapeError`/``TypeError``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(
            f"{name} must be numeric (a float or an array of floats), got {_short(value)}"
        ) from exc
    return arr


def require_finite(name: str, arr: np.ndarray, *, hint: str = "") -> None:
    """Raise :class:`NonFiniteError` if ``arr`` holds NaN or inf, naming where."""
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(np.atleast_1d(arr)))
        where = ", ".join(str(tuple(int(i) for i in idx)) for idx in bad[:4])
        more = "" if len(bad) <= 4 else f" and {len(bad) - 4} more"
        raise NonFiniteError(
            f"{name} contains NaN or inf at index {where}{more}: {_short(arr)}."
            + (f" {hint}" if hint else " Pass finite values.")
        )


def finite_array(name: str, value: Any, *, hint: str = "") -> np.ndarray:
    """:func:`as_float_array` followed by :func:`require_finite`."""
    arr = as_float_array(name, value)
    require_finite(name, arr, hint=hint)
    return arr


def positive(name: str, value: Any, *, allow_zero: bool = False, hint: str = "") -> float:
    """Return ``value`` as a float, checking it is finite and > 0 (or >= 0)."""
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name} must be a real number, got {_short(value)}") from exc
    ok = x >= 0 if allow_zero else x > 0
    if not np.isfinite(x) or not ok:
        relation = ">= 0" if allow_zero else "> 0"
        raise ParameterError(
            f"{name} must be a finite number {relation}, got {_short(value)}."
            + (f" {hint}" if hint else "")
        )
    return x


def theta_batch(name: str, theta: Any, n: int) -> tuple[np.ndarray, bool]:
    """Return ``theta`` as a C-contiguous ``(B, n)`` array and whether it was batched.

    Accepts shape ``(n,)`` (one setting) or ``(B, n)`` (B settings).
    """
    arr = as_float_array(name, theta)
    if arr.ndim == 1 and arr.shape[0] == n:
        out, batched = arr[None, :], False
    elif arr.ndim == 2 and arr.shape[1] == n and arr.shape[0] >= 1:
        out, batched = arr, True
    else:
        raise ShapeError(
            f"{name} must have shape ({n},) for one setting or (B, {n}) for B settings, "
            f"got shape {arr.shape}"
        )
    require_finite(name, out)
    return np.ascontiguousarray(out), batched


def reject_unknown(kind: str, given: Iterable[str], valid: Iterable[str]) -> None:
    """Raise :class:`UnknownOptionError` listing the valid names if any key is unknown."""
    valid = list(valid)
    unknown = [k for k in given if k not in valid]
    if unknown:
        raise UnknownOptionError(
            f"unknown {kind} {', '.join(repr(u) for u in unknown)}; "
            f"valid {kind}s are: {', '.join(valid)}"
        )

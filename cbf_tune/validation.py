"""Input checks shared by the public API: shapes, finiteness, keywords.

Every check raises from :mod:`cbf_tune.errors` with a message that names the
value, the expected form and the fix.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from .errors import (
    CBFTuneError,
    ConfigError,
    NonFiniteError,
    ParameterError,
    ShapeError,
    UnknownOptionError,
)

__all__ = [
    "as_float_array",
    "finite_array",
    "float_list",
    "integer",
    "number",
    "parse_pairs",
    "parse_value",
    "positive",
    "reject_unknown",
    "require_finite",
    "rng_from_seed",
    "theta_batch",
]


def _short(value: Any, limit: int = 80) -> str:
    """A compact repr of ``value`` for error messages."""
    text = np.array2string(value, threshold=8) if isinstance(value, np.ndarray) else repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def as_float_array(name: str, value: Any) -> np.ndarray:
    """Convert ``value`` to a float64 array or raise a :class:`ShapeError`/``TypeError``."""
    try:
        if isinstance(value, bool | np.bool_) or np.asarray(value).dtype == np.bool_:
            raise TypeError("booleans are not numbers here")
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


def number(
    name: str,
    value: Any,
    *,
    positive: bool = False,
    nonneg: bool = False,
    allow_inf: bool = False,
    fix: str = "",
    error: type[CBFTuneError] = ParameterError,
) -> float:
    """``value`` as a float: a real number (not a bool or a string), finite unless
    ``allow_inf``, and > 0 (``positive``) or >= 0 (``nonneg``) if asked.

    Raises ``error`` (default :class:`ParameterError`) naming ``name``, the value and ``fix``.
    """
    tail = f"; {fix}" if fix else ""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise error(f"{name} must be a number, got {_short(value)}{tail}")
    x = float(value)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise error(f"{name} must be finite, got {_short(value)}{tail}")
    if positive and not x > 0:
        raise error(f"{name} must be > 0, got {_short(value)}{tail}")
    if nonneg and not x >= 0:
        raise error(f"{name} must be >= 0, got {_short(value)}{tail}")
    return x


def integer(
    name: str,
    value: Any,
    *,
    minimum: int | None = None,
    fix: str = "",
    error: type[CBFTuneError] = ParameterError,
) -> int:
    """``value`` as an int: an integer (an integral float such as 3.0 is accepted; a bool,
    a string, NaN/inf or 2.5 is not), at least ``minimum`` if given.

    Raises ``error`` (default :class:`ParameterError`) naming ``name``, the value and ``fix``.
    """
    tail = f"; {fix}" if fix else ""
    what = "an integer" if minimum is None else f"an integer >= {minimum}"
    ok = not isinstance(value, bool) and isinstance(value, int | float | np.integer | np.floating)
    if ok and isinstance(value, float | np.floating):
        ok = math.isfinite(value) and float(value).is_integer()
    if not ok or (minimum is not None and value < minimum):
        raise error(f"{name} must be {what}, got {_short(value)}{tail}")
    return int(value)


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


def reject_unknown(
    kind: str,
    given: Iterable[str],
    valid: Iterable[str],
    *,
    error: type[CBFTuneError] = UnknownOptionError,
) -> None:
    """Raise ``error`` (default :class:`UnknownOptionError`) if any key is unknown, naming
    each with the closest valid name (“did you mean …?”) and listing the valid ones."""
    valid = list(valid)
    unknown = [k for k in given if k not in valid]
    if unknown:
        hints = []
        for k in unknown:
            close = difflib.get_close_matches(str(k), [str(v) for v in valid], n=1)
            hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        raise error(f"unknown {kind} {', '.join(hints)}; valid {kind}s are: {', '.join(valid)}")


def parse_value(text: str) -> Any:
    """A ``KEY=VALUE`` value read as TOML (numbers, lists, booleans, quoted strings), else
    the text itself as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_pairs(items: Sequence[str] | None, what: str) -> dict[str, Any]:
    """``["k=0.04", "omegas=[5,7]"]`` → ``{"k": 0.04, "omegas": [5, 7]}``.

    Raises :class:`~cbf_tune.errors.ConfigError` naming the option ``what`` for an item
    without ``=``.
    """
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(
                f"{what} takes KEY=VALUE (e.g. k=0.04 or omegas=[5,7,11,13]), got {item!r}"
            )
        key, val = item.split("=", 1)
        out[key.strip()] = parse_value(val.strip())
    return out


def rng_from_seed(name: str, seed: Any) -> np.random.Generator:
    """A :class:`numpy.random.Generator` from ``seed``: None (fresh entropy), an integer
    >= 0, or a Generator (used as is). A bool, a string, a float or a negative number
    raises :class:`ParameterError` naming ``name``."""
    if seed is None or isinstance(seed, np.random.Generator):
        return np.random.default_rng(seed)
    return np.random.default_rng(
        integer(name, seed, minimum=0, fix="give an integer >= 0, a numpy Generator or None")
    )


def float_list(text: str) -> list[float]:
    """``X,Y,...`` → floats (an argparse type: a bad value is a usage error, exit 2)."""
    import argparse

    items = text.split(",")
    if any(not x.strip() for x in items):
        raise argparse.ArgumentTypeError(
            f"{text!r} has an empty item; give numbers separated by single commas (e.g. 1,0,2)"
        )
    try:
        return [float(x) for x in items]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a comma-separated list of numbers (e.g. -0.11,0.5,0.21)"
        ) from None

r"""J and h as safe arithmetic expressions of named measurements (no ``eval``).

An expression is parsed with :mod:`ast` and compiled into nested closures by a small
interpreter that knows only numbers, the measurement names, ``+ - * / **``, unary
``-``/``+``, parentheses and the functions ``abs, min, max, sqrt, exp, log, log10``;
nothing else (no attributes, no calls of other names, no ``eval``). Every constant is a
float, so ``**`` cannot build a huge integer; a value that is not finite (``log(-1)``,
``1/0``) evaluates to NaN, which the machine path treats as a bad reading.
"""

from __future__ import annotations

import ast
import math
import operator
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ..errors import ConfigError

__all__ = ["FUNCTIONS", "Expression"]

#: Functions an expression may call.
FUNCTIONS: dict[str, Callable[..., float]] = {
    "abs": abs,
    "min": min,
    "max": max,
    "sqrt": math.sqrt,
    "exp": math.exp,
    "log": math.log,
    "log10": math.log10,
}
_BINOPS: dict[type, Callable[[float, float], float]] = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
}
_UNARY: dict[type, Callable[[float], float]] = {ast.USub: operator.neg, ast.UAdd: operator.pos}
#: Longest expression accepted (characters): far beyond any real J or h, short enough that
#: parsing cannot be abused.
_MAX_EXPR = 1000


@dataclass(frozen=True)
class Expression:
    """An arithmetic expression of named measurements, compiled without ``eval``.

    Parameters
    ----------
    source : str
        The text, e.g. ``"10 * (0.5 + I_c)"``.
    allowed : sequence of str
        Names it may use (the measurement names).
    key : str
        Config key, for error messages (e.g. ``"objective.h"``).

    Raises
    ------
    ConfigError
        Bad syntax, a construct other than arithmetic, or an unknown name.
    """

    source: str
    names: tuple[str, ...] = field(default=())
    _fn: Callable[[Mapping[str, float]], float] = field(
        default=lambda v: math.nan, repr=False, compare=False
    )

    @classmethod
    def compile(cls, source: Any, allowed: Sequence[str], key: str) -> Expression:
        if not isinstance(source, str) or not source.strip():
            raise ConfigError(
                f'{key} must be an expression in quotes, e.g. {key.split(".")[-1]} = "I_b"; '
                f"got {source!r}"
            )
        if len(source) > _MAX_EXPR:
            raise ConfigError(f"{key} is longer than {_MAX_EXPR} characters")
        try:
            tree = ast.parse(source.strip(), mode="eval")
        except SyntaxError as exc:
            raise ConfigError(
                f"{key} = {source!r} is not a valid expression ({exc.msg} at column "
                f"{exc.offset}); write arithmetic on the measurement names, e.g. "
                f'"10 * (0.5 + I_c)"'
            ) from exc
        used: list[str] = []
        allowed_set = set(allowed)

        def bad(node: ast.AST, what: str) -> ConfigError:
            return ConfigError(
                f"{key} = {source!r}: {what} is not allowed; expressions may use numbers, the "
                f"measurement names ({', '.join(allowed) or 'none defined'}), + - * / **, "
                f"parentheses and {', '.join(FUNCTIONS)}"
            )

        def build(node: ast.AST) -> Callable[[Mapping[str, float]], float]:
            if isinstance(node, ast.Expression):
                return build(node.body)
            if isinstance(node, ast.Constant):
                v = node.value
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise bad(node, f"the constant {v!r}")
                c = float(v)
                return lambda _v: c
            if isinstance(node, ast.Name):
                name = node.id
                if name not in allowed_set:
                    hint = " (a function needs parentheses)" if name in FUNCTIONS else ""
                    raise ConfigError(
                        f"{key} = {source!r} uses {name!r}{hint}, which is not a measurement; "
                        f"defined measurements: {', '.join(allowed) or 'none'}. Add a "
                        f"[[measurement]] named {name!r} or fix the name"
                    )
                if name not in used:
                    used.append(name)
                return lambda v: v[name]
            if isinstance(node, ast.BinOp):
                op = _BINOPS.get(type(node.op))
                if op is None:
                    raise bad(node, f"the operator {type(node.op).__name__}")
                left, right = build(node.left), build(node.right)
                return lambda v: op(left(v), right(v))
            if isinstance(node, ast.UnaryOp):
                uop = _UNARY.get(type(node.op))
                if uop is None:
                    raise bad(node, f"the operator {type(node.op).__name__}")
                arg = build(node.operand)
                return lambda v: uop(arg(v))
            if isinstance(node, ast.Call):
                if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
                    raise bad(node, f"calling {ast.unparse(node.func)}")
                if node.keywords or not node.args:
                    raise bad(node, f"{node.func.id}() without positional arguments")
                fn = FUNCTIONS[node.func.id]
                two_or_more = node.func.id in ("min", "max")
                if (len(node.args) < 2) if two_or_more else (len(node.args) != 1):
                    need = "at least 2 arguments" if two_or_more else "exactly 1 argument"
                    raise bad(
                        node, f"{node.func.id}() with {len(node.args)} argument(s) (needs {need})"
                    )
                args = [build(a) for a in node.args]
                return lambda v: fn(*(a(v) for a in args))
            raise bad(node, f"{type(node).__name__} ({ast.unparse(node)!r})")

        try:
            fn = build(tree)
        except RecursionError as exc:
            raise ConfigError(f"{key} is nested too deeply") from exc
        return cls(source=source.strip(), names=tuple(used), _fn=fn)

    def __call__(self, values: Mapping[str, float]) -> float:
        """Evaluate; NaN if the arithmetic fails (1/0, log of a negative, overflow)."""
        try:
            out = float(self._fn(values))
        except (ZeroDivisionError, OverflowError, ValueError, TypeError):
            return math.nan
        return out

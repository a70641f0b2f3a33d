"""Expressions of observables for J, h and signals: a small, safe arithmetic language.

An expression is Python arithmetic syntax over names, numbers and a few functions, e.g.
``"(AREABSCR1.mu_x - target_mu_x)**2 + (AREABSCR1.sigma_x - 5e-5)**2"`` or ``"b - 0.80"``.
Names are observables (``POINT.quantity``, ``b``, ...) or constants of the lattice file;
functions: ``sqrt, exp, log, abs, tanh, min, max`` (``min``/``max`` of two arguments).
Nothing else is evaluated (no attribute access beyond ``POINT.quantity``, no calls of other
names, no subscripts), so a lattice file cannot run code.
"""

from __future__ import annotations

import ast
import operator
from collections.abc import Callable
from typing import Any

from ..errors import ParameterError

__all__ = ["FUNCTIONS", "evaluate", "names_in"]


def _functions() -> dict[str, Callable[..., Any]]:
    import casadi as ca

    return {
        "sqrt": ca.sqrt,
        "exp": ca.exp,
        "log": ca.log,
        "abs": ca.fabs,
        "tanh": ca.tanh,
        "min": ca.fmin,
        "max": ca.fmax,
    }


#: Function names an expression may call.
FUNCTIONS = ("sqrt", "exp", "log", "abs", "tanh", "min", "max")

_BINARY = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
}
_UNARY = {ast.USub: operator.neg, ast.UAdd: operator.pos}


def _dotted(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
        return f"{node.value.id}.{node.attr}"
    return None


def _parse(expr: str, what: str) -> ast.Expression:
    if not isinstance(expr, str) or not expr.strip():
        raise ParameterError(f"{what}: expression must be a non-empty string, got {expr!r}")
    try:
        return ast.parse(" ".join(expr.split()), mode="eval")  # multi-line file strings
    except SyntaxError as exc:
        raise ParameterError(f"{what}: cannot parse {expr!r}: {exc.msg}") from exc


def names_in(expr: str, what: str = "expression") -> set[str]:
    """The observable/constant names an expression uses."""
    out: set[str] = set()
    for node in ast.walk(_parse(expr, what)):
        nm = _dotted(node)
        if nm is not None and not (isinstance(node, ast.Name) and node.id in FUNCTIONS):
            out.add(nm)
    # a dotted name also yields its head as a Name node: drop heads of dotted names
    heads = {n.split(".")[0] for n in out if "." in n}
    return {n for n in out if n not in heads or "." in n}


def evaluate(
    expr: str,
    lookup: Callable[[str], Any],
    what: str = "expression",
    *,
    functions: dict[str, Callable[..., Any]] | None = None,
) -> Any:
    """Evaluate ``expr`` with names resolved by ``lookup`` (raises ParameterError if unknown).

    ``functions`` replaces the CasADi implementations of :data:`FUNCTIONS` (e.g. torch's, to
    evaluate the same expression on another code's moments).
    """
    funcs = _functions() if functions is None else functions
    tree = _parse(expr, what)

    def ev(node: ast.AST) -> Any:
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            if isinstance(node.value, bool):
                raise ParameterError(f"{what}: booleans are not numbers ({expr!r})")
            return float(node.value)
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            return _BINARY[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
            return _UNARY[type(node.op)](ev(node.operand))
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            fn = funcs.get(node.func.id)
            if fn is None or node.keywords:
                raise ParameterError(
                    f"{what}: unknown function {node.func.id!r} in {expr!r}; use one of "
                    f"{', '.join(FUNCTIONS)}"
                )
            return fn(*[ev(a) for a in node.args])
        nm = _dotted(node)
        if nm is not None:
            return lookup(nm)
        raise ParameterError(
            f"{what}: {expr!r} uses {ast.dump(node)[:60]}...; expressions may use numbers, "
            f"+ - * / **, names of observables and constants, and {', '.join(FUNCTIONS)}"
        )

    return ev(tree)

r"""The paper's safety law with the M⁺ cap, written once for numpy and for CasADi.

For one safety constraint with estimates G_J, G_h ∈ Rⁿ and η_h (paper eq. sf_term_exact,
with the cap M⁺ of section "Implementation"):

.. math::

    r = G_J^\top G_h - c\,\eta_h, \qquad
    A = \min\{\|G_h\|^{-2},\ M^+\}\,\max\{r,\ 0\} \;\ge 0, \qquad
    v = A\,G_h,

so that the filtered direction is −G_J + v. ``min{‖G_h‖⁻², M⁺}`` is evaluated without
dividing by zero: the M⁺ branch is taken wherever ``M⁺·‖G_h‖² ≤ 1`` (so G_h = 0 gives
v = 0). Where ‖G_h‖² ≥ 1/M⁺, v is exactly the minimizer of ‖v‖² subject to
c·η_h + G_hᵀ(−G_J + v) ≥ 0 (the paper's QP1–QP2); below, the cap keeps v finite.

The same functions build the numpy filter (:class:`~cbf_tune.filters.ClosedFormFilter`),
the CasADi SX expression compiled into the controller's step (:mod:`cbf_tune.core.kernel`)
and the right-hand side of the QP's normalized row (:func:`cbf_tune.filters.problem.pose`):
they take the array operations as an :class:`ArrayOps` (:data:`NUMPY` or
:func:`casadi_ops`) and apply them in the same order. The only freedom left is the order of
the sums inside the two dot products: CasADi adds the n products one after the other (the
compiled step is bit for bit the formula of the tests' hand-written reference loop with a
sequential dot product), numpy's ``einsum`` may pair them, so the numpy filter agrees with
the compiled step to a few units in the last place.

Nothing here depends on G_J being the gradient estimate: a controller that passes another
nominal direction d (say a Newton step Γ̂·G_J, the nominal direction being −d) gets the
minimal correction of −d.
"""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "NUMPY",
    "NUMPY_SEQUENTIAL",
    "PYTHON",
    "ArrayOps",
    "casadi_ops",
    "coefficient",
    "correction",
]


@dataclass(frozen=True)
class ArrayOps:
    """The operations the law, the QP's row and its check need, for one array namespace.

    ``dot(a, b)`` is the inner product over the last axis; ``where(cond, a, b)`` selects
    elementwise; ``maximum(a, b)`` is the elementwise maximum; ``scale(A, g)`` multiplies
    each vector g by its coefficient A; ``sqrt`` and ``abs`` are elementwise; ``sub(a, b)``
    is a − b for vectors; ``absmax(a)`` is ‖a‖∞ over the last axis; ``both(p, q)`` is the
    logical and of two conditions.
    """

    dot: Callable[[Any, Any], Any]
    where: Callable[[Any, Any, Any], Any]
    maximum: Callable[[Any, Any], Any]
    scale: Callable[[Any, Any], Any]
    sqrt: Callable[[Any], Any]
    abs: Callable[[Any], Any]
    sub: Callable[[Any, Any], Any]
    absmax: Callable[[Any], Any]
    both: Callable[[Any, Any], Any]


def _np_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


#: numpy arrays, batched over any leading axes (vectors along the last axis).
NUMPY = ArrayOps(
    dot=_np_dot,
    where=np.where,
    maximum=np.maximum,
    scale=lambda A, g: np.multiply(A, g) if np.ndim(A) == 0 else A[..., None] * g,
    sqrt=np.sqrt,
    abs=np.abs,
    sub=np.subtract,
    absmax=lambda a: np.abs(a).max(axis=-1),
    both=np.logical_and,
)


def _seq_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = a[..., 0] * b[..., 0]
    for i in range(1, a.shape[-1]):
        out = out + a[..., i] * b[..., i]
    return out


#: numpy arrays with the dot products summed left to right (one call per term): bit for
#: bit the arithmetic of :data:`PYTHON` and of CasADi, batched. For the QP's rows, so that
#: posing B episodes at once gives exactly the rows of posing them one by one in floats.
NUMPY_SEQUENTIAL = dataclasses.replace(NUMPY, dot=_seq_dot)


def _py_dot(a: list[float], b: list[float]) -> float:
    return sum(map(operator.mul, a, b))  # left to right from 0, as CasADi sums


#: Python floats and lists of floats (one episode): numpy's per-call overhead (about a
#: microsecond) exceeds the arithmetic of one small episode, so the in-loop QP path poses
#: its row with these.
PYTHON = ArrayOps(
    dot=_py_dot,
    where=lambda c, a, b: a if c else b,
    maximum=max,
    scale=lambda A, g: [A * x for x in g],
    sqrt=math.sqrt,
    abs=abs,
    sub=lambda a, b: list(map(operator.sub, a, b)),
    absmax=lambda a: max(map(abs, a)),
    both=lambda p, q: p and q,
)


def casadi_ops() -> ArrayOps:
    """CasADi SX/MX column vectors (one episode). ``if_else`` evaluates to exactly the
    selected branch (CasADi computes it as ``if_else_zero(c, a) + if_else_zero(!c, b)``)."""
    import casadi as ca

    return ArrayOps(
        dot=ca.dot,
        where=ca.if_else,
        maximum=ca.fmax,
        scale=lambda A, g: A * g,
        sqrt=ca.sqrt,
        abs=ca.fabs,
        sub=lambda a, b: a - b,
        absmax=lambda a: ca.mmax(ca.fabs(a)),
        both=ca.logic_and,
    )


def coefficient(gg: Any, r: Any, m_plus: Any, ops: ArrayOps = NUMPY) -> Any:
    """A = min{1/gg, M⁺}·max{r, 0} for gg = ‖G_h‖² and r = G_JᵀG_h − cη_h (≥ 0, finite)."""
    small = gg * m_plus <= 1.0
    inv = ops.where(small, m_plus, 1.0 / ops.where(small, 1.0, gg))
    return inv * ops.maximum(r, 0.0)


def correction(
    G_J: Any, G_h: Any, eta_h: Any, c: Any, m_plus: Any, ops: ArrayOps = NUMPY
) -> tuple[Any, Any]:
    """The law for one constraint: returns ``(v, A)`` with v = A·G_h (module docstring).

    Shapes: with :data:`NUMPY`, ``G_J, G_h (..., n)`` and ``eta_h (...)``; with
    :func:`casadi_ops`, column vectors of length n and a scalar η_h.
    """
    gg = ops.dot(G_h, G_h)
    r = ops.dot(G_J, G_h) - c * eta_h
    A = coefficient(gg, r, m_plus, ops)
    return ops.scale(A, G_h), A

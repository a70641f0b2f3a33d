"""QP backends of the safety filters, one module each (as qpsolvers organizes its solvers).

==============  ==========================================================  ==============
backend         what it runs                                                ``pip install``
==============  ==========================================================  ==============
``batched``     the exact batched solver: all episodes in one vectorized    (numpy only)
                call (the default of ``QPFilter()``)
``osqp``        persistent OSQP problems updated in place (in-loop)         ``osqp``
``osqp-block``  one block-diagonal OSQP problem for all episodes            ``osqp``
``daqp``        DAQP's dense dual active-set solver, called directly        ``daqp``
``qpsolvers``   any qpsolvers solver, one ``solve_problem`` per episode     ``qpsolvers``
``cvxpy``       the QP modelled in cvxpy (DPP), any cvxpy solver            ``cvxpy``
==============  ==========================================================  ==============

Every backend returns a :class:`~cbf_tune.filters.backends.base.QPSolution`; the filter
verifies it and applies the infeasibility policy (:mod:`cbf_tune.filters.qp`). A new
backend is one more module with a :class:`~cbf_tune.filters.backends.base.Backend`
subclass and one line in ``_REGISTRY``.
"""

from __future__ import annotations

import importlib
from typing import Any

from ...errors import SolverNotFoundError, UnknownNameError
from .base import Backend, QPSolution, SolveStatus, quiet_stdout

__all__ = [
    "Backend",
    "QPSolution",
    "SolveStatus",
    "available_backends",
    "backend_class",
    "make_backend",
    "quiet_stdout",
]

#: name: (module, class, the package it needs, pip install name)
_REGISTRY: dict[str, tuple[str, str, str, str]] = {
    "batched": ("batched", "BatchedBackend", "numpy", "numpy"),
    "osqp": ("osqp", "OsqpBackend", "osqp", "osqp"),
    "osqp-block": ("osqp_block", "OsqpBlockBackend", "osqp", "osqp"),
    "daqp": ("daqp", "DaqpBackend", "daqp", "daqp"),
    "qpsolvers": ("qpsolvers", "QpsolversBackend", "qpsolvers", "qpsolvers"),
    "cvxpy": ("cvxpy", "CvxpyBackend", "cvxpy", "cvxpy"),
}


def backend_class(name: str) -> type[Backend]:
    """The backend class registered as ``name``.

    Raises
    ------
    UnknownNameError
        ``name`` is not a registered backend.
    SolverNotFoundError
        Its package does not import; the message says what to ``pip install``.
    """
    if name not in _REGISTRY:
        raise UnknownNameError(
            f"unknown QP backend {name!r}; registered: {', '.join(sorted(_REGISTRY))}"
        )
    module, cls, package, pip = _REGISTRY[name]
    try:
        mod = importlib.import_module(f"{__name__}.{module}")
    except ImportError as exc:
        raise SolverNotFoundError(
            f"the {name!r} QP backend needs the {package!r} package, which does not import "
            f"({exc}); install it with `pip install {pip}`"
        ) from exc
    return getattr(mod, cls)


def make_backend(name: str, solver: Any = None, **options: Any) -> Backend:
    """An instance of backend ``name``; ``solver`` names the solver inside qpsolvers or
    cvxpy (ignored by the others); ``options`` are its settings."""
    cls = backend_class(name)
    own = solver is None and name not in ("qpsolvers", "cvxpy")  # no inner solver to name
    return cls(name if own else solver, options)


def available_backends() -> list[str]:
    """The registered backends whose package imports here (sorted)."""
    out = []
    for name in sorted(_REGISTRY):
        try:
            backend_class(name)
        except SolverNotFoundError:
            continue
        out.append(name)
    return out

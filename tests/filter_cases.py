"""Every installed QP backend as a filter: shared by the filter tests.

``BACKENDS`` lists (id, factory) for the batched exact solver (QPFilter's default), the
block-diagonal OSQP problem, the in-loop osqp/daqp paths, each installed qpsolvers solver
and cvxpy with Clarabel; a factory takes QPFilter options.
"""

from __future__ import annotations

from collections.abc import Callable

import cvxpy

from cbf_tune.filters import CvxpyFilter, QPFilter, SafetyFilter, available_solvers

SOLVERS = available_solvers()


def _backends() -> list[tuple[str, Callable[..., SafetyFilter]]]:
    out: list[tuple[str, Callable[..., SafetyFilter]]] = [
        ("batched", lambda **kw: QPFilter(**kw)),
        ("osqp-block", lambda **kw: QPFilter("osqp-block", **kw)),
    ]
    out += [
        (f"{s}-fast", lambda s=s, **kw: QPFilter(s, fast=True, **kw))
        for s in ("osqp", "daqp")
        if s in SOLVERS
    ]
    out += [(f"{s}-qpsolvers", lambda s=s, **kw: QPFilter(s, fast=False, **kw)) for s in SOLVERS]
    if "CLARABEL" in cvxpy.installed_solvers():
        out.append(("cvxpy-clarabel", lambda **kw: CvxpyFilter("CLARABEL", **kw)))
    return out


BACKENDS = _backends()
BACKEND_IDS = [b for b, _ in BACKENDS]


def all_filters(**options) -> list[SafetyFilter]:
    """One filter per installed backend, with ``options``."""
    return [make(**options) for _, make in BACKENDS]

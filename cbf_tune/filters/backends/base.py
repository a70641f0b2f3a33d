"""What every QP backend shares: the result type, the per-episode loop, quiet solves.

A backend solves the k episodes of a :class:`~cbf_tune.filters.problem.StackedQP` and
returns one :class:`QPSolution`. It does not judge its own answer: the filter verifies
every x (:func:`cbf_tune.filters.verify.verify`) and applies the infeasibility policy.

To add a backend, write one module with a :class:`Backend` subclass that implements
:meth:`Backend.solve_episode` (one episode at a time) or overrides :meth:`Backend.solve`
(all k episodes at once: a batched solver), and register it in
:mod:`cbf_tune.filters.backends`.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import io
import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from ...errors import CBFTuneError, ParameterError
from ..problem import StackedQP, build_qp_batch, stack

__all__ = ["INF", "Backend", "QPSolution", "SolveStatus", "quiet_stdout"]

log = logging.getLogger(__name__)

INF = 1e30  # OSQP_INFTY / DAQP_INF / qpsolvers' stand-in: "no bound"


class SolveStatus(IntEnum):
    """What the backend reported for one episode (before verification)."""

    SOLVED = 0  #: the solver returned a point it calls optimal
    INFEASIBLE = 1  #: the solver certified the problem infeasible
    FAILED = 2  #: anything else: iteration limit, inaccurate, an exception


@dataclass(frozen=True)
class QPSolution:
    """A backend's answer for k episodes.

    Attributes
    ----------
    x : ndarray (k, nv)
        The solver's point (NaN where it returned none).
    status : ndarray of int8 (k,)
        :class:`SolveStatus` codes.
    iterations : ndarray of int (k,)
        Solver iterations (0 where unknown).
    messages : tuple of str
        Why an episode failed ("" where it did not), for logs and errors.
    """

    x: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    messages: tuple[str, ...]


@functools.cache
def _devnull() -> int:
    return os.open(os.devnull, os.O_WRONLY)


@functools.cache
def _libc() -> Any:
    return ctypes.CDLL(None)


class _Discard(io.TextIOBase):
    """A text stream that drops what is written to it."""

    def write(self, text: str) -> int:
        return len(text)


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Discard what solvers print to stdout inside the block, from C or from Python.

    HiGHS prints its banner from C (once per process) to file descriptor 1; OSQP 1.1
    prints "Polishing not needed" through Python's ``sys.stdout``, whatever ``verbose``
    says. Both are dropped: ``sys.stdout`` is replaced, and fd 1 is pointed at /dev/null
    (the C stdio buffer is flushed before, so nobody else's output is lost, and after, so
    the solver's is dropped). fd 1 and ``sys.stdout`` are process-wide: what other threads
    print during a solve is dropped too.
    """
    libc = _libc()
    libc.fflush(None)
    saved = os.dup(1)
    try:
        os.dup2(_devnull(), 1)
        with contextlib.redirect_stdout(_Discard()):
            yield
    finally:
        libc.fflush(None)
        os.dup2(saved, 1)
        os.close(saved)


class Backend:
    """Base of the QP backends (module docstring).

    Parameters
    ----------
    solver : str
        The solver's name in this backend.
    options : dict
        Solver settings (override the backend's defaults).

    Attributes
    ----------
    name : str
        Label in records and the CLI (``"osqp"``, ``"qpsolvers:clarabel"``, ...).
    prints : bool
        The solver may print from C: every call runs inside :func:`quiet_stdout`.
    rescale : bool
        Hand the solver each episode's QP in y = x/σ (:meth:`StackedQP.scale`), data of
        order 1: solvers with absolute tolerances (interior-point, first-order, HiGHS)
        then reach the same relative accuracy on rows with r̂ = 1e-6 as on r̂ = 1.
    batched : bool
        :meth:`solve` handles all k episodes in vectorized code (no per-episode loop): the
        filter then poses the QPs with numpy for more than a few episodes, and its cost
        must not grow with a Python loop over the batch.
    accuracy : float
        Default ``optimality_tol`` of the filters using this backend: the relative KKT
        residual its solutions reach (measured: ``python tests/filter_floors.py``). 1e-9
        for the exact methods (DAQP, polished OSQP, quadprog: measured 1e-14, so 1e-9
        leaves five decades for harder states while still rejecting any point off the
        optimum by more than ~1e-9 relative, the agreement the tests require).
    """

    name = ""
    prints = False
    rescale = False
    batched = False
    accuracy = 1e-9

    def __init__(self, solver: str, options: dict[str, Any]) -> None:
        self.solver = solver
        self.options = dict(options)

    # ----------------------------------------------------------------- solving
    def solve(self, qp: StackedQP, episodes: Sequence[int]) -> QPSolution:
        """Solve the k episodes of ``qp`` (``episodes`` are their indices in the batch,
        a key for backends that keep a problem per episode)."""
        sigma = qp.scale() if self.rescale else None
        posed = qp if sigma is None else qp.scaled(sigma)
        k = qp.k
        x = np.empty((k, qp.nv))
        status = np.empty(k, dtype=np.int8)
        iters = np.empty(k, dtype=np.int64)
        msgs = [""] * k
        if self.prints:
            with quiet_stdout():
                self._each(posed, episodes, x, status, iters, msgs)
        else:
            self._each(posed, episodes, x, status, iters, msgs)
        if sigma is not None:
            x *= sigma[:, None]
        return QPSolution(x, status, iters, tuple(msgs))

    def _each(self, qp, episodes, x, status, iters, msgs) -> None:
        """The per-episode loop of :meth:`solve`: fills x (NaN where none), status, ..."""
        solved = SolveStatus.SOLVED
        for j, key in enumerate(episodes):
            try:
                xj, st, it = self.solve_episode(qp, j, key)
            except CBFTuneError:
                raise
            except Exception as exc:  # backend errors are reported; the policy applies
                log.debug("%s raised %r", self.name, exc)
                xj, st, it = None, SolveStatus.FAILED, 0
                msgs[j] = f"{type(exc).__name__}: {exc}"
            if xj is None:
                x[j] = np.nan
                if st == solved:
                    st = SolveStatus.FAILED
            else:
                x[j] = xj
            status[j] = st
            iters[j] = it
            if st != solved and not msgs[j]:
                msgs[j] = f"{self.name}: {SolveStatus(st).name.lower()}"

    def solve_episode(
        self, qp: StackedQP, j: int, key: int
    ) -> tuple[np.ndarray | None, SolveStatus, int]:
        """Solve episode j of ``qp``: ``(x or None, status, iterations)``."""
        raise NotImplementedError

    def reset(self) -> None:
        """Forget warm-start data and persistent problems."""

    # ----------------------------------------------------------------- options
    def check_options(self) -> None:
        """Solve a small QP (one row, a box, and its relaxed form) with the options, so that
        a bad option name or value raises here, once, instead of every step."""
        q = build_qp_batch(
            np.array([[0.0, 0.0]]),
            np.array([[[1.0, 1.0]]]),
            np.array([[-1.0]]),
            1.0,
            m_plus=1e4,
            theta_hat=np.zeros((1, 2)),
            gain=1.0,
            upper=np.array([0.25, 1.0]),
        )
        for weight in (None, 1e6):
            qp = stack(q, np.array([0]), slack_weight=weight)
            try:
                with quiet_stdout() if self.prints else contextlib.nullcontext():
                    self.solve_episode(qp, 0, -1)
            except Exception as exc:
                raise ParameterError(
                    f"{self.name} rejected solver_options {self.options!r}: "
                    f"{type(exc).__name__}: {exc}. Check the option names and values in the "
                    f"{self.solver} documentation (or pass no solver_options)"
                ) from exc
        self.reset()

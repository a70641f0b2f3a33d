r"""The safety-filter interface shared by the closed form and the QPs.

A safety filter returns the correction v added to the nominal ES direction
−G_J, so that the parameter update of Safe ES is

.. math::  \dot{\hat\theta} = k\,\omega_f\,(-G_J + v).

With one safety metric the paper's CBF-QP (eqs. QP1–QP2, on the estimates) is

.. math::  v = \arg\min_v \|v\|^2 \quad\text{s.t.}\quad
           c\,\eta_h + G_h^\top(-G_J + v) \ge 0,

whose solution is the paper's closed form (eq. sf_term_exact) ``A·G_h`` with
``A = min{‖G_h‖⁻², M⁺}·max{G_Jᵀ G_h − c η_h, 0}`` once the M⁺ cap is included.

Shapes inside a filter (always batched): ``G_J (B, n)``, ``G_h (B, m, n)``,
``eta_h (B, m)``, ``theta_hat (B, n)``.

The filters only use ``G_J`` as "the nominal direction is −G_J": a controller with
another nominal direction d (e.g. a Newton-type ES passing a preconditioned Γ̂·G_J) passes
d in its place and gets the minimal correction of −d (rows, bounds and rate limits alike).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from ..errors import ShapeError
from ..validation import finite_array, positive

__all__ = ["FilterResult", "FilterStatus", "SafetyFilter", "as_filter_inputs"]


class FilterStatus(IntEnum):
    """Outcome of one filter solve for one episode.

    ========  ==============================================================
    OK        the filter problem was solved; v is its (verified) solution.
    RELAXED   the hard problem was infeasible (or its solver failed); the slack
              problem was solved instead: every hard row (bounds, rate limit)
              holds, the CBF rows are violated by at most ``slack``.
    HELD      no acceptable solution (policy ``"hold"``, or the bounds
              themselves are empty): v = G_J, so θ̂ does not move this step.
    WARMUP    not computed (k = 0 during warm-up, or Classical ES).
    ========  ==============================================================
    """

    OK = 0
    RELAXED = 1
    HELD = 2
    WARMUP = 3


@dataclass(frozen=True)
class FilterResult:
    """What a filter returns for a batch of B episodes.

    Attributes
    ----------
    v : ndarray, shape (B, n)
        Correction added to −G_J.
    active : ndarray of bool, shape (B,)
        Whether the filter changed the nominal step (v ≠ 0).
    status : ndarray of int8, shape (B,)
        :class:`FilterStatus` codes.
    slack : ndarray, shape (B, m) or None
        Violation of each normalized CBF row where the slack problem was used.
    iterations : ndarray of int, shape (B,) or None
        Solver iterations (0 where no solver call was needed).
    solver : str
        Backend that produced v.
    """

    v: np.ndarray
    active: np.ndarray
    status: np.ndarray
    slack: np.ndarray | None = None
    iterations: np.ndarray | None = None
    solver: str = ""


def as_filter_inputs(
    G_J: Any, G_h: Any, eta_h: Any, c: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, tuple[bool, bool]]:
    """Normalize the public shapes to the batched ones.

    Accepted forms: ``G_J (n,)`` with ``G_h (n,)`` and scalar ``eta_h`` (one
    episode, one constraint); ``G_h (m, n)`` with ``eta_h (m,)`` (one episode,
    m constraints); ``G_J (B, n)`` with ``G_h (B, n)``/``eta_h (B,)`` or
    ``G_h (B, m, n)``/``eta_h (B, m)``. Returns the batched arrays, c, and
    ``(batched, squeeze_m)``.
    """
    gj = finite_array("G_J", G_J)
    gh = finite_array("G_h", G_h)
    eh = finite_array("eta_h", eta_h)
    c = positive("c", c)
    if gj.ndim == 1:
        n = gj.shape[0]
        if gh.shape == (n,) and eh.ndim == 0:
            return gj[None], gh[None, None], eh.reshape(1, 1), c, (False, True)
        if gh.ndim == 2 and gh.shape[1] == n and eh.shape == (gh.shape[0],):
            return gj[None], gh[None], eh[None], c, (False, False)
    elif gj.ndim == 2:
        B, n = gj.shape
        if gh.shape == (B, n) and eh.shape == (B,):
            return gj, gh[:, None, :], eh[:, None], c, (True, True)
        if gh.ndim == 3 and gh.shape[0] == B and gh.shape[2] == n and eh.shape == gh.shape[:2]:
            return gj, gh, eh, c, (True, False)
    raise ShapeError(
        f"inconsistent filter inputs: G_J {gj.shape}, G_h {gh.shape}, eta_h {eh.shape}. "
        f"Expected G_J (n,), G_h (n,) or (m, n), eta_h () or (m,) for one episode, or "
        f"G_J (B, n), G_h (B, n) or (B, m, n), eta_h (B,) or (B, m) for B episodes"
    )


class SafetyFilter(ABC):
    """Base of the safety filters.

    Parameters
    ----------
    m_plus : float, optional
        M⁺, the cap on ‖G_h‖⁻². ``None`` (default) takes the controller's
        ``ESParams.m_plus``; a standalone :meth:`correction` call then uses the
        paper's 1e4.
    """

    #: Short name used in records and the CLI.
    name: str = ""
    #: Whether the filter handles m > 1 safety constraints.
    supports_multiple_constraints: bool = False
    #: Whether the filter uses parameter bounds / rate limits (needs θ̂ and the step gain).
    uses_theta: bool = False

    def __init__(self, *, m_plus: float | None = None) -> None:
        self.m_plus = None if m_plus is None else positive("m_plus", m_plus)

    def effective_m_plus(self, default: float = 1e4) -> float:
        return self.m_plus if self.m_plus is not None else default

    @property
    def kernel_law(self) -> str | None:
        """A law the controller may evaluate inside its compiled step instead of calling
        :meth:`solve` (``"closed-form"``: :func:`cbf_tune.filters.law.correction`), or None
        (the default): :meth:`solve` is called every adapting step."""
        return None

    @abstractmethod
    def solve(
        self,
        G_J: np.ndarray,
        G_h: np.ndarray,
        eta_h: np.ndarray,
        c: float,
        *,
        m_plus: float,
        theta_hat: np.ndarray | None = None,
        gain: float | None = None,
    ) -> FilterResult:
        """Filter a batch (shapes in the module docstring); ``gain`` = dt·k·ω_f."""

    def correction(
        self,
        G_J: Any,
        G_h: Any,
        eta_h: Any,
        c: float,
        *,
        theta_hat: Any = None,
        gain: float | None = None,
    ) -> np.ndarray:
        """The correction v for one episode or a batch, in the shape of ``G_J``.

        Parameters
        ----------
        G_J : array_like, shape (n,) or (B, n)
            Estimate of ∇J.
        G_h : array_like, shape (n,), (m, n), (B, n) or (B, m, n)
            Estimate(s) of ∇h.
        eta_h : array_like, shape (), (m,), (B,) or (B, m)
            Estimate(s) of h.
        c : float
            CBF rate c > 0.
        theta_hat : array_like, shape like G_J, optional
            Current θ̂, needed by filters with bounds or rate limits.
        gain : float, optional
            dt·k·ω_f (Δθ̂ = gain·(−G_J + v)), needed with bounds or rate limits.
        """
        gj, gh, eh, c, (batched, _) = as_filter_inputs(G_J, G_h, eta_h, c)
        th = None
        if theta_hat is not None:
            th = finite_array("theta_hat", theta_hat).reshape(gj.shape)
        res = self.solve(gj, gh, eh, c, m_plus=self.effective_m_plus(), theta_hat=th, gain=gain)
        return res.v if batched else res.v[0]

    def reset(self) -> None:  # noqa: B027 - optional hook, nothing to forget by default
        """Forget warm-start data (called when a controller starts a run)."""

    def describe(self) -> dict[str, Any]:
        """Settings for run records."""
        return {"name": self.name, "m_plus": self.m_plus}

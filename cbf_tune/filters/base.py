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
With ``metric`` P (:meth:`SafetyFilter.solve`) the correction is the smallest in vᵀP⁻¹v
instead (Newton Safe ES's filter, whose fixed point on an active constraint is ∇J ∥ ∇h).

:meth:`SafetyFilter.solve` is the one public entry (checks, the metric); each filter
implements the hook ``_solve`` (its problem in ‖·‖₂) and, if it has bounds or rate limits,
``_solve_metric`` (the QP filters: hard rows in z).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, replace
from enum import IntEnum
from typing import Any

import numpy as np

from ..errors import ParameterError, ShapeError
from ..validation import finite_array, positive

__all__ = ["FilterResult", "FilterStatus", "SafetyFilter", "as_filter_inputs", "metric_cholesky"]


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


def metric_cholesky(
    metric: np.ndarray | None, factor: np.ndarray | None, shape: tuple[int, ...]
) -> np.ndarray:
    """The lower Cholesky factor L (B, n, n) of the metric P = LLᵀ of a batch of ``shape``
    (B, n): ``factor`` as given, or ``cholesky(½(P + Pᵀ))``.

    Raises
    ------
    ParameterError
        Both given, or P not positive definite.
    ShapeError
        Not (B, n, n).
    """
    if metric is not None and factor is not None:
        raise ParameterError("give the metric P or its Cholesky factor L (metric_factor), not both")
    M = metric if factor is None else factor
    B, n = shape
    if np.shape(M) != (B, n, n):
        raise ShapeError(
            f"the filter's metric has shape {np.shape(M)}, expected ({B}, {n}, {n}) (one "
            f"n × n matrix per episode)"
        )
    if factor is not None:
        return factor
    try:
        return np.linalg.cholesky(0.5 * (metric + np.swapaxes(metric, 1, 2)))
    except np.linalg.LinAlgError as exc:
        raise ParameterError(
            f"the filter's metric P is not positive definite ({exc}); pass a symmetric "
            f"positive definite P (B, n, n)"
        ) from exc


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
        metric: np.ndarray | None = None,
        metric_factor: np.ndarray | None = None,
    ) -> FilterResult:
        r"""Filter a batch (batched shapes, module docstring).

        The correction v is the smallest in ‖v‖₂, or with ``metric`` P the smallest in
        vᵀP⁻¹v, subject to the CBF rows c·η_h,j + G_h,jᵀ(−G_J + v) ≥ 0 and this filter's
        bounds and rate limits (a box on v, :mod:`cbf_tune.filters.problem`).

        Parameters
        ----------
        G_J, G_h, eta_h, c
            Nominal direction (B, n) (the step is −G_J + v), CBF gradients (B, m, n) and
            values (B, m), CBF rate c > 0.
        m_plus : float
            M⁺, the cap on ‖G_h,j‖⁻² (in the metric: on (G_h,jᵀPG_h,j)⁻¹).
        theta_hat : ndarray (B, n), optional
            θ̂, needed by a filter with bounds or rate limits (:attr:`uses_theta`).
        gain : float, optional
            dt·k·ω_f (Δθ̂ = gain·(−G_J + v)), needed with bounds or rate limits.
        metric : ndarray (B, n, n), optional
            P, symmetric positive definite (its symmetric part is used).
        metric_factor : ndarray (B, n, n), optional
            Its lower Cholesky factor L (P = LLᵀ) instead of P.

        Notes
        -----
        The metric is a change of variables v = L·z (vᵀP⁻¹v = ‖z‖²): the rows become
        (G_h,j·L)ᵀz ≥ G_h,jᵀG_J − c·η_h,j, so a filter without bounds or rate limits solves
        its own problem for L⁻¹G_J and G_h·L, and v = L·z (``slack`` stays that problem's).
        The box on v is the general linear rows ℓ ≤ L·z ≤ u in z, hard rows the QP filters
        carry (:meth:`_solve_metric`). An episode HELD gets v = G_J exactly (θ̂ stays).
        """
        if self.uses_theta and (theta_hat is None or gain is None or not gain > 0):
            raise ParameterError(
                f"{self.name or type(self).__name__} has bounds or a rate limit: solve() needs "
                f"theta_hat (B, n) and gain = dt·k·ω_f > 0, got theta_hat="
                f"{None if theta_hat is None else np.shape(theta_hat)}, gain={gain!r}"
            )
        if metric is None and metric_factor is None:
            return self._solve(G_J, G_h, eta_h, c, m_plus, theta_hat, gain)
        L = metric_cholesky(metric, metric_factor, G_J.shape)
        if self.uses_theta:
            res = self._solve_metric(G_J, G_h, eta_h, c, m_plus, theta_hat, gain, L)
        else:
            dz = np.linalg.solve(L, G_J[:, :, None])[:, :, 0]
            res = self._solve(dz, G_h @ L, eta_h, c, m_plus, None, gain)
        v = np.einsum("bij,bj->bi", L, res.v)
        held = res.status == FilterStatus.HELD
        if held.any():
            v[held] = G_J[held]  # L·(L⁻¹G_J) to rounding: exactly G_J, so θ̂ stays
        return replace(res, v=v)

    @abstractmethod
    def _solve(self, G_J, G_h, eta_h, c, m_plus, theta_hat, gain) -> FilterResult:
        """The filter's own problem in ‖v‖₂ (the arguments of :meth:`solve`, checked)."""

    def _solve_metric(self, G_J, G_h, eta_h, c, m_plus, theta_hat, gain, L) -> FilterResult:
        """:meth:`solve` in the metric P = LLᵀ for a filter with bounds or rate limits: the
        result in z (v = L·z is formed by :meth:`solve`). Filters that cannot carry a box
        in a metric keep this refusal."""
        raise ParameterError(
            f"{type(self).__name__} has bounds or a rate limit and cannot solve its problem "
            f"in a metric (min vᵀP⁻¹v); use QPFilter or CvxpyFilter, whose box becomes hard "
            f"rows ℓ ≤ L·z ≤ u, or a filter without bounds"
        )

    def correction(
        self,
        G_J: Any,
        G_h: Any,
        eta_h: Any,
        c: float,
        *,
        theta_hat: Any = None,
        gain: float | None = None,
        metric: Any = None,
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
        metric : array_like, shape (n, n) or (B, n, n), optional
            P: the correction is then the smallest in vᵀP⁻¹v (:meth:`solve`).
        """
        gj, gh, eh, c, (batched, _) = as_filter_inputs(G_J, G_h, eta_h, c)
        th = None
        if theta_hat is not None:
            th = finite_array("theta_hat", theta_hat).reshape(gj.shape)
        P = None
        if metric is not None:
            P = finite_array("metric", metric)
            if P.ndim == 2:
                P = np.broadcast_to(P, (gj.shape[0], *P.shape))
        res = self.solve(
            gj, gh, eh, c, m_plus=self.effective_m_plus(), theta_hat=th, gain=gain, metric=P
        )
        return res.v if batched else res.v[0]

    def reset(self) -> None:  # noqa: B027 - optional hook, nothing to forget by default
        """Forget warm-start data (called when a controller starts a run)."""

    def describe(self) -> dict[str, Any]:
        """Settings for run records."""
        return {"name": self.name, "m_plus": self.m_plus}

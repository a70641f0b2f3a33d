r"""The paper's closed-form safety filter (eqs. th_dyn and sf_term_exact).

.. math::

    v = A\,G_h,\qquad
    A = \min\{\|G_h\|^{-2}, M^+\}\,\max\{G_J^\top G_h - c\,\eta_h,\ 0\} \;\ge 0,

the law of :mod:`cbf_tune.filters.law` (written there once, for numpy and for the
controller's compiled step). With ‖G_h‖ = 0 read as the M⁺ branch (then v = 0). Where
‖G_h‖² ≥ 1/M⁺ this is exactly the minimizer of ‖v‖² subject to
c·η_h + G_hᵀ(−G_J + v) ≥ 0; below, the cap keeps v finite (its norm is at most
M⁺·|r|·‖G_h‖ with r = G_JᵀG_h − cη_h). Vectorized over B episodes; one safety
constraint only (m = 1).
"""

from __future__ import annotations

import numpy as np

from ..errors import ParameterError
from . import law
from .base import FilterResult, FilterStatus, SafetyFilter

__all__ = ["ClosedFormFilter"]


class ClosedFormFilter(SafetyFilter):
    """The paper's closed-form law ``A·G_h``, for one safety constraint.

    Parameters
    ----------
    m_plus : float, optional
        M⁺ (default: the controller's ``ESParams.m_plus``; 1e4 standalone).

    Raises
    ------
    ParameterError
        For m > 1 constraints: the closed form has no multi-constraint
        version; use :class:`~cbf_tune.filters.QPFilter`.
    """

    name = "closed-form"
    supports_multiple_constraints = False

    def __init__(self, *, m_plus: float | None = None) -> None:
        super().__init__(m_plus=m_plus)
        self._ok: dict[int, np.ndarray] = {}

    def _ok_status(self, B: int) -> np.ndarray:
        ok = self._ok.get(B)
        if ok is None:
            ok = self._ok[B] = np.full(B, FilterStatus.OK, dtype=np.int8)
            ok.flags.writeable = False
        return ok

    def _solve(self, G_J, G_h, eta_h, c, m_plus, theta_hat, gain) -> FilterResult:
        if G_h.shape[1] != 1:
            raise ParameterError(
                f"ClosedFormFilter handles one safety constraint, got m = {G_h.shape[1]}; "
                f"use QPFilter (several constraints are QP rows)"
            )
        v, A = law.correction(G_J, G_h[:, 0, :], eta_h[:, 0], c, m_plus)
        return FilterResult(
            v=v, active=A > 0, status=self._ok_status(G_J.shape[0]), solver=self.name
        )

    @property
    def kernel_law(self) -> str | None:
        """``"closed-form"``: the controller evaluates this law inside its compiled step.

        Only for this class's own law: a subclass that overrides ``solve`` or ``_solve`` (or
        ``kernel_law``) is called through ``solve`` like any other filter.
        """
        cls = type(self)
        own = cls.solve is SafetyFilter.solve and cls._solve is ClosedFormFilter._solve
        return "closed-form" if own else None

r"""The small KKT linear algebra shared by the batched solver and the verification.

For k episodes with diagonal weights W, rows A (k, m, nv), a set S of active rows and a
set of fixed variables (at a bound), the multipliers λ of the active rows solve the
m × m system on the free variables R

.. math::  G\lambda = b, \qquad G = A_{S,R} W_R^{-1} A_{S,R}^\top

(``hf`` below is W⁻¹ on the free variables and 0 on the fixed ones). The inactive rows
get the identity in G, so one batched solve serves episodes with different active sets.
"""

from __future__ import annotations

import numpy as np

__all__ = ["row_gram", "solve_small"]


def row_gram(A: np.ndarray, hf: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(G, A·hf)``: G = A_S diag(hf) A_Sᵀ on the active rows S (k, m), the identity
    elsewhere (k, m, m), and the rows scaled by hf (k, m, nv)."""
    Ah = A * hf[:, None, :]
    G = Ah @ A.swapaxes(1, 2)
    return np.where(S[:, :, None] & S[:, None, :], G, np.eye(A.shape[1])), Ah


def solve_small(G: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve G y = b for a stack of small systems (k, m, m), (k, m); if one is singular,
    all get the least-squares (minimum-norm) solution instead of an error."""
    try:
        return np.linalg.solve(G, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return np.einsum("kij,kj->ki", np.linalg.pinv(G), b)

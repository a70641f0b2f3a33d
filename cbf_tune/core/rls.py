r"""Recursive least squares of a local model about θ̂: an ES estimator without cross-talk.

The paper's estimator demodulates J − η with each M_i separately; the other knobs'
dither responses then reach G_i as a ripple at the beats |ω_i − ω_j|, attenuated only by
the first-order filter (by about ω_f/|ω_i − ω_j|). Where ∇J is stiff in one direction and
soft in another, that ripple swamps the soft component (steering valley: the stiff
component 3.9 mA per unit leaks ±1–2 into a soft one of 1.1). A least-squares fit of all
knobs' responses together separates them exactly instead.

Model and regressors
--------------------
With S_i = θ_i − θ̂_i = a⊙sin(ω t_i) (the dither of step i, around the current reference
θ̂_i), every measured signal q ∈ {J, h_1, …, h_m} is fitted by

.. math::  q_i \approx c_q + g_q^\top S_i \;\big[+\ \tfrac12 S_i^\top H_q S_i\big]
           = \varphi_i^\top x_q,

φ_i = (1, S_i) (linear model, p = 1 + n) or (1, S_i, ½S_{i,1}², …, S_{i,j}S_{i,k} (j < k),
…) (quadratic model, p = 1 + n + n(n+1)/2). All signals share φ, hence one gain matrix R
per episode; X = (x_J, x_h1, …) is p × (1 + m).

Recursion (exponential forgetting λ = 1 − dt·ω, ω the estimator's rate), with
measurement y_i = (J_i, h_i):

.. math::

    K = R\varphi_i / (\lambda + \varphi_i^\top R \varphi_i), \quad
    X \leftarrow X + K (y_i - X^\top\varphi_i)^\top, \quad
    R \leftarrow (R - K\varphi_i^\top R)/\lambda \ \text{(then symmetrized)}.

Moving the reference: when θ̂ moves by D, the same model about θ̂ + D has
c' = c + gᵀD + ½DᵀHD, g' = g + HD, H' = H — a linear map T(D) of the parameters, so
X ← T X and R ← T R Tᵀ exactly (for the linear model T only adds gᵀD to c).

Start: x_q = (q_0, 0, …), R_0 = diag(1/(ε·I_l)), I_l = E[φ_l²]/(dt·ω) the information one
time constant of dither gives regressor l (1, a_j²/2, 3a_j⁴/32, a_j²a_k²/4), with
ε = :data:`PRIOR` (a prior worth a thousandth of it: it decays as λ^i and is gone after a
few time constants).

At a frozen θ̂ on a quadratic signal the fit is exact once the regressors are linearly
independent over the window (distinct frequencies, no first-order collision; the
quadratic model also needs the Hessian's second-order conditions of
:func:`cbf_tune.core.demod.check_frequencies`), so the estimate has no ripple and no
demodulation gain: g_q → ∇q, c_q → q(θ̂) (the linear model's c also absorbs the dither's
DC term ¼Σa_j²∂_jjq).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PRIOR", "LocalModelRLS"]

#: Prior information as a fraction of what one time constant of dither gives (see above).
PRIOR = 1e-3


class LocalModelRLS:
    """Batched recursive least squares of local models about θ̂ (module docstring).

    Parameters
    ----------
    B, n : int
        Episodes and knobs.
    a : (n,)
        Dither amplitudes.
    rate_dt : float
        dt·ω of the forgetting, λ = 1 − rate_dt (0 < rate_dt < 1).
    quadratic : bool
        Fit ½SᵀHS as well (the Hessians).
    y0 : (B, Q)
        First measurement of each of the Q signals: the models start at c = y0, g = 0, H = 0.
    """

    def __init__(
        self, B: int, n: int, a: np.ndarray, rate_dt: float, *, quadratic: bool, y0: np.ndarray
    ) -> None:
        self.B, self.n = B, n
        self.quadratic = quadratic
        self.lam = 1.0 - rate_dt
        self.pairs = [(j, k) for j in range(n) for k in range(j, n)] if quadratic else []
        self.p = 1 + n + len(self.pairs)
        a = np.asarray(a, dtype=float)
        info = [1.0, *(a**2 / 2)]
        for j, k in self.pairs:
            info.append(3 * a[j] ** 4 / 32 if j == k else a[j] ** 2 * a[k] ** 2 / 4)
        r0 = rate_dt / (PRIOR * np.asarray(info))
        self.R = np.broadcast_to(np.diag(r0), (B, self.p, self.p)).copy()
        y0 = np.asarray(y0, dtype=float).reshape(B, -1)
        self.X = np.zeros((B, self.p, y0.shape[1]))
        self.X[:, 0, :] = y0

    # ------------------------------------------------------------------ regressors
    def regressor(self, S: np.ndarray) -> np.ndarray:
        """φ (B, p) for the dither offsets S (B, n)."""
        cols = [np.ones((S.shape[0], 1)), S]
        if self.quadratic:
            cols.append(
                np.stack(
                    [0.5 * S[:, j] ** 2 if j == k else S[:, j] * S[:, k] for j, k in self.pairs],
                    axis=1,
                )
            )
        return np.concatenate(cols, axis=1)

    def update(self, S: np.ndarray, y: np.ndarray) -> None:
        """One RLS step with the measurements y (B, Q) taken at θ̂ + S."""
        phi = self.regressor(S)
        Rphi = np.einsum("bij,bj->bi", self.R, phi)
        den = self.lam + np.einsum("bi,bi->b", phi, Rphi)
        K = Rphi / den[:, None]
        err = y - np.einsum("bpq,bp->bq", self.X, phi)
        self.X = self.X + K[:, :, None] * err[:, None, :]
        R = (self.R - K[:, :, None] * Rphi[:, None, :]) / self.lam
        self.R = 0.5 * (R + np.swapaxes(R, 1, 2))

    def shift(self, D: np.ndarray) -> None:
        """Move the reference of every model by D (B, n): X ← T X, R ← T R Tᵀ."""
        if not np.any(D):
            return
        T = self.transform(D)
        self.X = T @ self.X
        self.R = T @ self.R @ np.swapaxes(T, 1, 2)

    def transform(self, D: np.ndarray) -> np.ndarray:
        """T(D) (B, p, p): the parameters about θ̂ + D from those about θ̂."""
        B, n = D.shape
        T = np.broadcast_to(np.eye(self.p), (B, self.p, self.p)).copy()
        T[:, 0, 1 : 1 + n] = D
        for col, (j, k) in enumerate(self.pairs, start=1 + n):
            if j == k:
                T[:, 0, col] = 0.5 * D[:, j] ** 2
                T[:, 1 + j, col] = D[:, j]
            else:
                T[:, 0, col] = D[:, j] * D[:, k]
                T[:, 1 + j, col] = D[:, k]
                T[:, 1 + k, col] = D[:, j]
        return T

    # ------------------------------------------------------------------ estimates
    @property
    def c(self) -> np.ndarray:
        """Values at θ̂ (B, Q)."""
        return self.X[:, 0, :]

    @property
    def g(self) -> np.ndarray:
        """Gradients (B, Q, n)."""
        return np.swapaxes(self.X[:, 1 : 1 + self.n, :], 1, 2)

    def hessian(self, q: int = 0) -> np.ndarray:
        """Hessian of signal q (B, n, n) (zeros for the linear model)."""
        H = np.zeros((self.B, self.n, self.n))
        for col, (j, k) in enumerate(self.pairs, start=1 + self.n):
            H[:, j, k] = H[:, k, j] = self.X[:, col, q]
        return H

"""A dense reference for the safety filter in a metric: min vᵀP⁻¹v with the CBF rows, the
bounds and the rate limit, solved in v (not in z = L⁻¹v as the filters do) by enumerating
active sets.

The problem of one episode, from its definition (:mod:`cbf_tune.filters.problem`,
:meth:`cbf_tune.filters.SafetyFilter.solve`): with r_j = G_h,jᵀd − c·η_h,j and
gg_j = G_h,jᵀPG_h,j, the row is G_h,jᵀv ≥ r_j, its right-hand side capped to
min{1/gg_j, M⁺}·r_j·gg_j where r_j > 0 (the M⁺ cap of the normalized row ĝ_z = LᵀG_h/‖·‖);
the box ℓ ≤ v ≤ u is the bounds and the rate limit on θ̂ after the step Δθ̂ = κ(−d + v).
The relaxed problem adds ρ·s_j² with the slack s_j ≥ 0 on the normalized row
G_h,jᵀv/‖LᵀG_h,j‖ + s_j ≥ r̂_j.

Every KKT point of a strictly convex QP is its minimizer: for each set S of at most nv
constraints held with equality, the linear KKT system is solved directly
(``numpy.linalg.solve``; sets of linearly dependent constraints are skipped: another set
holds the same point) and the point whose multipliers are ≥ 0 and which meets every
constraint is returned — exact to rounding, a method independent of every backend.
"""

from __future__ import annotations

import itertools

import numpy as np

_TOL = 1e-10  # feasibility and sign of a multiplier at a KKT point (relative)


def kkt_enumerate(Q: np.ndarray, C: np.ndarray, e: np.ndarray) -> np.ndarray | None:
    """min xᵀQx s.t. C x ≥ e (rows with e = −∞ absent); None if infeasible."""
    keep = np.isfinite(e)
    C, e = C[keep], e[keep]
    nv = Q.shape[0]
    scale = 1.0 + np.abs(e)
    for size in range(nv + 1):
        for S in itertools.combinations(range(C.shape[0]), size):
            S = list(S)
            K = np.zeros((nv + size, nv + size))
            K[:nv, :nv] = 2.0 * Q
            K[:nv, nv:] = -C[S].T
            K[nv:, :nv] = C[S]
            if size and np.linalg.cond(C[S] @ C[S].T) > 1e12:
                continue  # dependent constraints: another set holds the same point
            sol = np.linalg.solve(K, np.concatenate([np.zeros(nv), e[S]]))
            x, lam = sol[:nv], sol[nv:]
            if np.all(lam >= -_TOL * (1.0 + np.abs(lam).max(initial=0.0))) and np.all(
                C @ x - e >= -_TOL * scale
            ):
                return x
    return None


def box(d, theta_hat, gain, lower, upper, max_step):
    """ℓ, u of the box on v (bounds on θ̂ + κ(−d + v) and |κ(−d + v)| ≤ max_step)."""
    lb = np.maximum((lower - theta_hat) / gain + d, d - max_step / gain)
    ub = np.minimum((upper - theta_hat) / gain + d, d + max_step / gain)
    return lb, ub


def reference(P, d, G_h, eta, c, m_plus, theta_hat, gain, lower, upper, max_step, rho=None):
    """v of one episode (P (n, n), d (n,), G_h (m, n), eta (m,)); None if infeasible (or
    the box empty). ``rho``: the relaxed problem."""
    n = d.size
    lb, ub = box(d, theta_hat, gain, lower, upper, max_step)
    if np.any(lb > ub):
        return None
    r = G_h @ d - c * eta
    gg = np.einsum("ji,ik,jk->j", G_h, P, G_h)
    rhs = np.where(r > 0, np.minimum(1.0 / gg, m_plus) * r * gg, r)
    eye = np.eye(n)
    Pinv = np.linalg.inv(P)
    if rho is None:
        C = np.vstack([G_h, eye, -eye])
        return kkt_enumerate(Pinv, C, np.concatenate([rhs, lb, -ub]))
    m = r.size
    norm = np.sqrt(gg)
    Q = np.zeros((n + m, n + m))  # vᵀP⁻¹v/ρ + ‖s‖²: the same minimizer, terms of order 1
    Q[:n, :n] = Pinv / rho
    Q[n:, n:] = np.eye(m)
    C = np.block(
        [
            [G_h / norm[:, None], np.eye(m)],
            [eye, np.zeros((n, m))],
            [-eye, np.zeros((n, m))],
            [np.zeros((m, n)), np.eye(m)],
        ]
    )
    x = kkt_enumerate(Q, C, np.concatenate([rhs / norm, lb, -ub, np.zeros(m)]))
    return None if x is None else x[:n]

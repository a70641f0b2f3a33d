"""Newton Safe ES's pieces: the least-squares local model (core/rls.py), the Newton-metric
filter and the trust region (core/newton.py), and the fixed point they give."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_tune.core.demod import demod_gain
from cbf_tune.core.fast_es import NewtonParams, NewtonSafeES
from cbf_tune.core.newton import metric_filter, trust_scale
from cbf_tune.core.rls import LocalModelRLS
from cbf_tune.filters import ClosedFormFilter

A = np.array([0.05, 0.04, 0.03])
W = np.array([8.0, 10.0, 14.0])
DT = 0.01
G = np.array([3.9, -1.1, 0.4])
HQ = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.5], [0.0, 0.5, 1.0]])


def q(S):
    """A quadratic signal about the reference: 1 + gᵀS + ½SᵀHS (rows of S)."""
    return 1.0 + S @ G + 0.5 * np.einsum("bi,ij,bj->b", S, HQ, S)


def _frozen_fit(quadratic: bool, steps: int = 3000) -> LocalModelRLS:
    rls = LocalModelRLS(
        1, 3, A, DT * 1.0, quadratic=quadratic, y0=np.array([[q(np.zeros((1, 3)))[0]]])
    )
    for i in range(steps):
        S = (A * np.sin(W * i * DT))[None]
        rls.update(S, q(S)[:, None])
    return rls


def test_quadratic_model_is_exact_at_a_frozen_reference():
    """The quadratic model of a quadratic signal fits it exactly: g = ∇q, H = ∇²q, c = q(θ̂).

    Tolerances: after 30 time constants the prior (1e-3 of one time constant's information)
    has decayed by e^-30; what is left is rounding of a well-conditioned 10 × 10 recursion."""
    rls = _frozen_fit(quadratic=True)
    np.testing.assert_allclose(rls.g[0, 0], G, atol=1e-7)
    np.testing.assert_allclose(rls.hessian(0)[0], HQ, atol=1e-5)
    np.testing.assert_allclose(rls.c[0, 0], 1.0, atol=1e-9)


def test_linear_model_has_no_cross_talk_unlike_demodulation():
    """The defect the least-squares estimator fixes: demodulating J − η with each M_i alone
    lets the stiff knob's response (3.9) leak into the others' estimates as a ripple at the
    beat frequencies. On a linear signal (no curvature, so only the cross-talk is left) the
    least-squares fit separates the knobs exactly."""
    rls = LocalModelRLS(1, 3, A, DT * 1.0, quadratic=False, y0=np.array([[1.0]]))
    gam = demod_gain(W, 1.0, DT)
    G_d, eta = np.zeros(3), 1.0
    err_rls, err_demod = [], []
    beta = DT * 1.0
    for i in range(4000):
        s = np.sin(W * i * DT)
        S = (A * s)[None]
        J = 1.0 + float(S[0] @ G)
        M = 2.0 / A * s
        G_d = G_d + beta * ((J - eta) * M - G_d)
        eta = eta + beta * (J - eta)
        rls.update(S, np.array([[J]]))
        if i >= 3000:  # after 30 time constants
            err_rls.append(np.abs(rls.g[0, 0] - G).max())
            err_demod.append(np.abs(G_d / gam - G).max())
    # measured: least squares 6e-15 (rounding), Γ-compensated demodulation 2.47 (the stiff
    # knob's 3.9 leaking into the others at the beats |ω_i − ω_j| ≥ 2 rad/s, ω_f = 1)
    assert max(err_rls) < 1e-9
    assert max(err_demod) > 1.0


def test_shift_moves_the_reference_exactly():
    """T(D) maps the quadratic model about θ̂ to the same model about θ̂ + D (exact algebra):
    c' = q(D), g' = g + HD, H' = H."""
    rls = _frozen_fit(quadratic=True, steps=2000)
    D = np.array([[0.3, -0.2, 0.1]])
    rls.shift(D)
    np.testing.assert_allclose(rls.c[0, 0], q(D)[0], atol=1e-6)
    np.testing.assert_allclose(rls.g[0, 0], G + HQ @ D[0], atol=1e-5)
    np.testing.assert_allclose(rls.hessian(0)[0], HQ, atol=1e-5)


def test_metric_filter_is_the_smallest_correction_in_the_newton_metric():
    """min vᵀP⁻¹v s.t. c·η + ∇hᵀ(−d + v) ≥ 0 has the solution v = λP∇h,
    λ = max(0, −(c·η − ∇hᵀd))/(∇hᵀP∇h) (one row, no M⁺ cap)."""
    rng = np.random.default_rng(3)
    B, n = 5, 3
    L = rng.normal(size=(B, n, n))
    P = L @ np.swapaxes(L, 1, 2) + 0.5 * np.eye(n)
    d = rng.normal(size=(B, n))
    gh = rng.normal(size=(B, 1, n))
    eta = rng.uniform(-0.5, 0.2, size=(B, 1))
    res = metric_filter(ClosedFormFilter(), P, d, gh, eta, 1.0, m_plus=1e12, gain=0.01)
    ghv = gh[:, 0]
    viol = -(eta[:, 0] - np.einsum("bi,bi->b", ghv, d))
    lam = np.maximum(viol, 0.0) / np.einsum("bi,bij,bj->b", ghv, P, ghv)
    # closed form against closed form through a Cholesky change of variables: rounding only
    np.testing.assert_allclose(res.v, lam[:, None] * np.einsum("bij,bj->bi", P, ghv), atol=1e-10)


def test_trust_scale_caps_the_step():
    d = np.array([[3.0, 4.0], [0.01, 0.0]])
    a = np.array([1.0, 1.0])
    s = trust_scale(d, a, 1.0)
    np.testing.assert_allclose(s, [0.2, 1.0])
    assert (trust_scale(d, a, np.inf) == 1.0).all()


H2 = np.diag([10.0, 1.0])
GOAL2 = np.array([2.0, 2.0])
#: min ½(θ−g)ᵀH(θ−g) s.t. θ₁ + θ₂ ≤ 1: H(θ−g) = −λ(1, 1), λ = 3/1.1.
THETA_STAR = GOAL2 - (3 / 1.1) * np.array([0.1, 1.0])


def _J2(th):
    return 0.5 * (th - GOAL2) @ H2 @ (th - GOAL2)


@pytest.mark.parametrize("metric", ["newton", "euclidean"])
def test_newton_metric_reaches_the_constrained_optimum(metric):
    """The defect of phase A's Newton step: filtered in ‖·‖₂, the Newton direction's fixed
    point on an active constraint is P∇J ∥ ∇h (here θ = (0.5, 0.5), J = 12.4), not the
    constrained optimum (J* = 4.09). In the metric of P⁻¹ the fixed point is ∇J ∥ ∇h.

    Fixed P = H⁻¹ (omega_r = 0), least-squares estimator, noise-free, 6,000 steps.
    Tolerances: 1 % of J* covers the O(a²) dither bias and the slow last approach along the
    boundary (measured 0.35 %); the Euclidean run ends 3× above J* (measured J = 12.42)."""
    par = NewtonParams(
        dt=0.01, a=0.02, k=0.5, omega_f=1.0, omegas=(8.0, 10.0), c=1.0, m_plus=1e4,
        warmup_steps=200, omega_r=0.0, hessian0=H2.tolist(), filter_metric=metric,
    )  # fmt: skip
    es = NewtonSafeES(par, [-1.0, -1.0])
    for _ in range(6000):
        th = es.ask()
        es.tell(_J2(th), 1.0 - th[0] - th[1])
    t = es.get_state().theta_hat[0]
    J_star = _J2(THETA_STAR)
    assert 1.0 - t.sum() >= -1e-3  # ends safe (O(a²) below the barrier at most)
    if metric == "newton":
        assert _J2(t) <= 1.01 * J_star
    else:
        assert _J2(t) >= 3 * J_star

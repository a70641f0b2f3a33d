"""A hand-written reference of the paper's discretized Safe ES / Classical ES.

Deliberately plain numpy, one episode, written straight from the equations
(paper eqs. th_dyn–etah_dyn, explicit Euler, k = 0 warm-up), independent of
cbf_tune's implementation; the tests require the library to agree with it.
"""

import numpy as np


def reference_run(
    J,
    h,
    theta0,
    *,
    dt,
    a,
    k,
    omega_f,
    omegas,
    c=1.0,
    m_plus=1e4,
    warmup=0,
    steps=100,
    safe=True,
    penalty=0.0,
    trust_radius=np.inf,
    dither_margin=0.0,
    dip_allowance=0.0,
    margin_weights=None,
):
    """``trust_radius`` ρ: the step θ̂_{i+1} − θ̂_i is shortened to length ρ when longer;
    ``dither_margin`` κ, ``dip_allowance`` δ: the law sees η_h − max(κ·Σ a|G_h| − δ, 0)
    (both off by default: the paper); ``margin_weights`` replaces a in that sum."""
    theta_hat = np.array(theta0, dtype=float)
    n = theta_hat.size
    a = np.broadcast_to(np.asarray(a, dtype=float), (n,))
    w = np.asarray(omegas, dtype=float)
    G_J, G_h = np.zeros(n), np.zeros(n)
    eta_J = eta_h = None
    out = []
    for i in range(steps):
        t = i * dt
        theta = theta_hat + a * np.sin(w * t)
        Ji, hi = J(theta), h(theta)
        if not safe and penalty:
            Ji = Ji - penalty * hi
        if eta_J is None:
            eta_J, eta_h = Ji, hi
        M = (2.0 / a) * np.sin(w * t)
        kk = 0.0 if i < warmup else k
        if safe:
            gg = G_h @ G_h
            inv = m_plus if gg * m_plus <= 1.0 else 1.0 / gg
            mw = a if margin_weights is None else np.asarray(margin_weights, dtype=float)
            margin = dither_margin * float(np.sum(mw * np.abs(G_h))) - dip_allowance
            barrier = eta_h - (margin if dither_margin and margin > 0 else 0.0)
            A = inv * max(G_J @ G_h - c * barrier, 0.0)
            dtheta = kk * omega_f * (-G_J + A * G_h)
        else:
            dtheta = -kk * omega_f * G_J
        dG_J = -omega_f * (G_J - (Ji - eta_J) * M)
        deta_J = -omega_f * (eta_J - Ji)
        dG_h = -omega_f * (G_h - (hi - eta_h) * M)
        deta_h = -omega_f * (eta_h - hi)
        out.append((theta.copy(), theta_hat.copy(), G_J.copy(), eta_J, G_h.copy(), eta_h, Ji, hi))
        step = dt * dtheta
        length = float(np.sqrt(step @ step))
        if length > trust_radius:
            step = step * (trust_radius / length)
        theta_hat = theta_hat + step
        G_J, eta_J = G_J + dt * dG_J, eta_J + dt * deta_J
        G_h, eta_h = G_h + dt * dG_h, eta_h + dt * deta_h
    return out, (theta_hat, G_J, eta_J, G_h, eta_h)

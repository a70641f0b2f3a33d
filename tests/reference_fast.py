"""Hand-written references of the Γ-compensated and Newton-based Safe ES (one episode).

Plain numpy straight from the equations in cbf_tune/core/fast_es.py's docstring (explicit
Euler, every right-hand side at step i, k = 0 warm-up), independent of the library's code:
the demodulation gains are written out here from 1 − H(e^{jν dt}) with
H(z) = dt·ω_f/(z − 1 + dt·ω_f), the closed-form filter is the paper's, the Hessian
regularization and the Riccati step are loops over eigenpairs.
"""

import numpy as np


def _g(nu, omega_f, dt):
    z = np.exp(1j * nu * dt)
    return (1.0 - dt * omega_f / (z - 1.0 + dt * omega_f)).real


def _closed_form(d, gh, eta_h, c, m_plus):
    gg = gh @ gh
    inv = m_plus if gg * m_plus <= 1.0 else 1.0 / gg
    return inv * max(d @ gh - c * eta_h, 0.0) * gh


def _reg(H, floor, kappa, cap):
    lam, V = np.linalg.eigh(0.5 * (H + H.T))
    mag = np.abs(lam)
    lo = max(floor, mag.max() / kappa, 1e-300)
    out = np.zeros_like(H)
    for j in range(lam.size):
        out += min(max(mag[j], lo), cap) * np.outer(V[:, j], V[:, j])
    return out, lo


def reference_fast(
    J, h, theta0, *, dt, a, k, omega_f, omegas, c=1.0, m_plus=1e4, warmup=0, steps=100,
    newton=False, omega_h=None, omega_r=None, floor=0.0, kappa=1e3, cap=np.inf, hessian0=None,
):  # fmt: skip
    th_hat = np.array(theta0, dtype=float)
    n = th_hat.size
    a = np.broadcast_to(np.asarray(a, dtype=float), (n,))
    w = np.asarray(omegas, dtype=float)
    gam = np.array([_g(x, omega_f, dt) for x in w])
    gam_h = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            gam_h[i, j] = (
                _g(2 * w[i], omega_f, dt)
                if i == j
                else 0.5 * (_g(abs(w[i] - w[j]), omega_f, dt) + _g(w[i] + w[j], omega_f, dt))
            )
    wh = omega_f if omega_h is None else omega_h
    wr = wh if omega_r is None else omega_r
    G_J, G_h = np.zeros(n), np.zeros(n)
    H_hat = np.zeros((n, n)) if hessian0 is None else gam_h * np.asarray(hessian0, dtype=float)
    P = None
    eta_J = eta_h = None
    out = []
    for i in range(steps):
        t = i * dt
        s = np.sin(w * t)
        theta = th_hat + a * s
        Ji, hi = J(theta), h(theta)
        if eta_J is None:
            eta_J, eta_h = Ji, hi
        M = 2.0 / a * s
        N = np.empty((n, n))
        for p in range(n):
            for q in range(n):
                N[p, q] = (
                    16 / a[p] ** 2 * (s[p] ** 2 - 0.5)
                    if p == q
                    else 4 / (a[p] * a[q]) * s[p] * s[q]
                )
        kk = 0.0 if i < warmup else k
        dtheta = np.zeros(n)
        P_new = P
        if kk > 0:
            gj, ghc = G_J / gam, G_h / gam
            if newton:
                if P is None:
                    H0 = H_hat / gam_h if hessian0 is None else np.asarray(hessian0, dtype=float)
                    P = np.linalg.inv(_reg(H0, floor, kappa, cap)[0])
                d = P @ gj
            else:
                d = gj
            v = _closed_form(d, ghc, eta_h, c, m_plus)
            dtheta = kk * omega_f * (-d + v)
            if newton and wr > 0:
                Hr, lo = _reg(H_hat / gam_h, floor, kappa, cap)
                Pn = P + dt * wr * (P - P @ Hr @ P)
                lam, V = np.linalg.eigh(0.5 * (Pn + Pn.T))
                lam = np.clip(lam, 1.0 / cap, 1.0 / lo)
                P_new = (V * lam) @ V.T
            else:
                P_new = P
        out.append((theta.copy(), th_hat.copy(), G_J.copy(), eta_J, G_h.copy(), eta_h, Ji, hi))
        if newton and not (wr == 0 and hessian0 is not None):
            H_hat = H_hat + dt * wh * ((Ji - eta_J) * N - H_hat)
        th_hat = th_hat + dt * dtheta
        G_J = G_J + dt * omega_f * ((Ji - eta_J) * M - G_J)
        eta_J = eta_J + dt * omega_f * (Ji - eta_J)
        G_h = G_h + dt * omega_f * ((hi - eta_h) * M - G_h)
        eta_h = eta_h + dt * omega_f * (hi - eta_h)
        P = P_new
    return out, (th_hat, G_J, eta_J, G_h, eta_h, H_hat, P)

"""Hand-written references of the Γ-compensated and Newton-based Safe ES (one episode).

Plain numpy straight from the equations in cbf_tune/core/fast_es.py's docstring (explicit
Euler, every right-hand side at step i, k = 0 warm-up), independent of the library's code:
the demodulation gains are written out here from 1 − H(e^{jν dt}) with
H(z) = dt·ω_f/(z − 1 + dt·ω_f), the closed-form filter is the paper's (and, in the Newton
metric, its P-weighted form written out), the Hessian regularization and the Riccati step
are loops over eigenpairs. The least-squares estimator is not recursive here: at every
step it solves the weighted normal equations over all past samples, with the regressors
taken about the current θ̂ and the prior moved there (the batch problem whose solution
the library's recursion must reproduce).
"""

import numpy as np

#: The least-squares prior as a fraction of one time constant's information
#: (cbf_tune.core.rls.PRIOR, restated).
PRIOR = 1e-3


def _g(nu, omega_f, dt):
    z = np.exp(1j * nu * dt)
    return (1.0 - dt * omega_f / (z - 1.0 + dt * omega_f)).real


def _closed_form(d, gh, eta_h, c, m_plus, P=None):
    """The paper's closed form; with P, the correction minimal in vᵀP⁻¹v: v ∝ P·gh."""
    Pg = gh if P is None else P @ gh
    gg = gh @ Pg
    inv = m_plus if gg * m_plus <= 1.0 else 1.0 / gg
    return inv * max(d @ gh - c * eta_h, 0.0) * Pg


def _reg(H, floor, kappa, cap):
    lam, V = np.linalg.eigh(0.5 * (H + H.T))
    mag = np.abs(lam)
    lo = max(floor, mag.max() / kappa, 1e-300)
    out = np.zeros_like(H)
    for j in range(lam.size):
        out += min(max(mag[j], lo), cap) * np.outer(V[:, j], V[:, j])
    return out, lo


def _features(X, quadratic):
    """Regressors of offsets X (N, n) from the reference: 1, x, then ½x_j², x_j·x_k (j < k)."""
    cols = [np.ones(X.shape[0]), *X.T]
    if quadratic:
        n = X.shape[1]
        for j in range(n):
            for k in range(j, n):
                cols.append(0.5 * X[:, j] ** 2 if j == k else X[:, j] * X[:, k])
    return np.stack(cols, axis=1)


def _prior_info(a, quadratic):
    info = [1.0, *(a**2 / 2)]
    if quadratic:
        n = a.size
        for j in range(n):
            for k in range(j, n):
                info.append(3 * a[j] ** 4 / 32 if j == k else a[j] ** 2 * a[k] ** 2 / 4)
    return PRIOR * np.array(info)


def _lsq(thetas, ys, ref, ref0, y0, a, lam, rate_dt, quadratic, H0=None):
    """Weighted least squares of y ≈ model about ``ref`` over the samples so far.

    Sample l has weight λ^(N−1−l); the prior (mean y0, gradient 0, Hessian H0 about ref0,
    information PRIOR·E[φ²]/rate_dt) weighs λ^N, moved to ``ref`` by writing its mean and
    information as functions of the parameters about ref.
    """
    N = len(thetas)
    n = a.size
    p = 1 + n + (n * (n + 1) // 2 if quadratic else 0)
    # the prior's parameters about ref0, as the affine model they describe
    H0 = np.zeros((n, n)) if H0 is None else np.asarray(H0, dtype=float)
    Q = np.asarray(y0, dtype=float).reshape(-1).size
    # the map from parameters about ref to those about ref0 (a translation by ref0 − ref):
    # evaluate the features of the prior's points through a least-squares change of basis
    D = ref0 - ref
    T = np.zeros((p, p))  # x_ref0 = T x_ref, column by column
    for col in range(p):
        e = np.zeros(p)
        e[col] = 1.0
        c, g = e[0], e[1 : 1 + n]
        Hm = np.zeros((n, n))
        idx = 1 + n
        if quadratic:
            for j in range(n):
                for k in range(j, n):
                    Hm[j, k] = Hm[k, j] = e[idx]
                    idx += 1
        c2 = c + g @ D + 0.5 * D @ Hm @ D
        g2 = g + Hm @ D
        out = [c2, *g2]
        if quadratic:
            for j in range(n):
                for k in range(j, n):
                    out.append(Hm[j, k])
        T[:, col] = out
    x0 = np.zeros((p, Q))
    x0[0] = y0
    if quadratic:
        idx = 1 + n
        for j in range(n):
            for k in range(j, n):
                x0[idx] = H0[j, k]
                idx += 1
    info0 = np.diag(_prior_info(a, quadratic) / rate_dt)
    A = lam**N * T.T @ info0 @ T
    b = lam**N * T.T @ info0 @ x0
    if N:
        F = _features(np.array(thetas) - ref, quadratic)
        wts = lam ** (N - 1 - np.arange(N))
        A += (F * wts[:, None]).T @ F
        b += (F * wts[:, None]).T @ np.array(ys)
    return np.linalg.solve(A, b)


def reference_fast(
    J, h, theta0, *, dt, a, k, omega_f, omegas, c=1.0, m_plus=1e4, warmup=0, steps=100,
    newton=False, omega_h=None, omega_r=None, floor=0.0, kappa=1e3, cap=np.inf, hessian0=None,
    estimator="demod", metric="euclidean", max_speed=np.inf,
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
    rls = estimator == "rls"
    tracking = newton and wr > 0
    G_J, G_h = np.zeros(n), np.zeros(n)
    H_hat = np.zeros((n, n)) if hessian0 is None else gam_h * np.asarray(hessian0, dtype=float)
    P = None
    eta_J = eta_h = None
    thetas, ys = [], []
    start = th_hat.copy()
    out = []
    for i in range(steps):
        t = i * dt
        s = np.sin(w * t)
        theta = th_hat + a * s
        Ji, hi = J(theta), h(theta)
        if eta_J is None:
            eta_J, eta_h = Ji, hi
            y0 = np.array([Ji, hi])
        if rls:  # the estimates of the old state: samples 0 … i − 1 about θ̂_i
            x = _lsq(thetas, ys, th_hat, start, y0, a, 1 - dt * omega_f, dt * omega_f, False)
            G_J, eta_J, G_h, eta_h = x[1:, 0], x[0, 0], x[1:, 1], x[0, 1]
            if tracking:
                xq = _lsq(thetas, [y[:1] for y in ys], th_hat, start, y0[:1], a, 1 - dt * wh,
                          dt * wh, True, hessian0)  # fmt: skip
                Hm = np.zeros((n, n))
                idx = 1 + n
                for p_ in range(n):
                    for q_ in range(p_, n):
                        Hm[p_, q_] = Hm[q_, p_] = xq[idx, 0]
                        idx += 1
                H_c = Hm
        M = 2.0 / a * s
        N = np.empty((n, n))
        for p in range(n):
            for q in range(n):
                N[p, q] = (
                    16 / a[p] ** 2 * (s[p] ** 2 - 0.5)
                    if p == q
                    else 4 / (a[p] * a[q]) * s[p] * s[q]
                )
        if not rls:
            H_c = H_hat / gam_h
        kk = 0.0 if i < warmup else k
        dtheta = np.zeros(n)
        P_new = P
        if kk > 0:
            gj, ghc = (G_J, G_h) if rls else (G_J / gam, G_h / gam)
            if newton:
                if P is None:
                    H0 = H_c if hessian0 is None else np.asarray(hessian0, dtype=float)
                    P = np.linalg.inv(_reg(H0, floor, kappa, cap)[0])
                d = P @ gj
                speed = np.linalg.norm(d / a) * kk * omega_f / w.min()
                if speed > max_speed:
                    d = d * (max_speed / speed)
            else:
                d = gj
            v = _closed_form(d, ghc, eta_h, c, m_plus, P if metric == "newton" else None)
            dtheta = kk * omega_f * (-d + v)
            if newton and wr > 0:
                Hr, lo = _reg(H_c, floor, kappa, cap)
                Pn = P + dt * wr * (P - P @ Hr @ P)
                lam, V = np.linalg.eigh(0.5 * (Pn + Pn.T))
                lam = np.clip(lam, 1.0 / cap, 1.0 / lo)
                P_new = (V * lam) @ V.T
            else:
                P_new = P
        out.append((theta.copy(), th_hat.copy(), G_J.copy(), eta_J, G_h.copy(), eta_h, Ji, hi))
        thetas.append(theta.copy())
        ys.append(np.array([Ji, hi]))
        if not rls:
            if newton and not (wr == 0 and hessian0 is not None):
                H_hat = H_hat + dt * wh * ((Ji - eta_J) * N - H_hat)
            G_J = G_J + dt * omega_f * ((Ji - eta_J) * M - G_J)
            eta_J = eta_J + dt * omega_f * (Ji - eta_J)
            G_h = G_h + dt * omega_f * ((hi - eta_h) * M - G_h)
            eta_h = eta_h + dt * omega_f * (hi - eta_h)
        th_hat = th_hat + dt * dtheta
        P = P_new
    return out, (th_hat, G_J, eta_J, G_h, eta_h, H_hat, P)

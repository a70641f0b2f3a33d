r"""The update equations of Safe ES and Classical ES, and the step that runs them.

This is the one place the equations are written; :func:`_step_function` below is
their code, line for line.

**Continuous time** (paper, section ALGORITHM, eqs. th_dyn–etah_dyn), with the dither
S(t) = a⊙sin(ωt), the demodulation signal M(t) = (2/a)⊙sin(ωt) and θ = θ̂ + S(t):

.. math::

    \dot{\hat\theta} &= k\omega_f\,(-G_J + v), \qquad
    v = \min\{\|G_h\|^{-2}, M^+\}\,\max\{G_J^\top G_h - c\,\eta_h,\ 0\}\,G_h \\
    \dot G_J &= -\omega_f\big(G_J - (J(\theta) - \eta_J)\,M(t)\big), \qquad
    \dot\eta_J = -\omega_f\,(\eta_J - J(\theta)) \\
    \dot G_h &= -\omega_f\big(G_h - (h(\theta) - \eta_h)\,M(t)\big), \qquad
    \dot\eta_h = -\omega_f\,(\eta_h - h(\theta))

where v is the safety term (eq. sf_term_exact with the cap M⁺ of "Implementation"; the
law is written once in :mod:`cbf_tune.filters.law`). A QP filter
(:class:`~cbf_tune.filters.QPFilter`) replaces v by the solution of the CBF-QP (QP1–QP2,
several rows, bounds, rate limits), computed outside this step and passed in. Classical
ES (eqs. th_dyn_classical–etaj_dyn_classical) has v = 0 and no h estimators.

**Discretization** (explicit Euler; step i, t_i = i·dt; every right-hand side at step i):

.. math::

    \hat\theta_{i+1} &= \hat\theta_i + dt\cdot k\,\omega_f\,(-G_{J,i} + v_i) \\
    G_{J,i+1} &= G_{J,i} + dt\cdot\big(-\omega_f\,(G_{J,i} - (J_i - \eta_{J,i})\,M(t_i))\big),
    \qquad \eta_{J,i+1} = \eta_{J,i} + dt\cdot\big(-\omega_f\,(\eta_{J,i} - J_i)\big) \\
    G_{h,i+1} &= G_{h,i} + dt\cdot\big(-\omega_f\,(G_{h,i} - (h_i - \eta_{h,i})\,M(t_i))\big),
    \qquad \eta_{h,i+1} = \eta_{h,i} + dt\cdot\big(-\omega_f\,(\eta_{h,i} - h_i)\big) \\
    \theta_{i+1} &= \hat\theta_{i+1} + S(t_{i+1})

with J_i = J(θ_i), h_i = h(θ_i) measured at θ_i, and v_i the law evaluated on the
step-i estimates (G_J,i, G_h,i, η_h,i).

Beyond the paper (:mod:`cbf_tune.core.trust`, both off by default so the above is exact):
the law sees η_h,i − max{κ·Σⱼ wⱼ|G_h,i,j| − δ, 0} (the dither margin, w = a ⊘ Γ), and the
step θ̂_{i+1} − θ̂_i is multiplied by σ_i = min{1, ρ/‖θ̂_{i+1} − θ̂_i‖₂} (the trust radius
ρ; the output ``capped`` marks σ_i < 1). With m safety metrics each row of G_h and entry of
η_h has its own estimator. The controllers (:mod:`cbf_tune.core.es`) set k = 0 during
warm-up, η_J ← J_0 and η_h ← h_0 on the first measurement, and G_J = G_h = 0 at the
start; Classical ES with a penalty w feeds J − w·Σⱼhⱼ in place of J.

**Implementation.** A Safe ES step on a 4-parameter problem is some 30 small vector
operations; as numpy calls each costs about a microsecond of Python overhead, far more
than the arithmetic. Here the whole step (estimators, the closed-form filter, θ̂ and the
next dithered θ) is one CasADi SX function, mapped over B episodes, compiled to C once
(:mod:`cbf_tune.core.codegen`, cached on disk) and evaluated through zero-copy buffers
(``Function.buffer()``), so a step costs one call. If no C compiler works (or
``CBF_TUNE_JIT=0``), the same function runs in CasADi's SX virtual machine (slower,
identical results up to rounding). Tests compare both paths with a hand-written numpy
loop (``tests/reference.py``).

Per episode the state is x = (θ̂ (n), G_J (n), η_J (1), G_h (m·n, row-major),
η_h (m)); inputs (x, J, h (m), v (n), t_i, t_{i+1}, k, a (n), ω (n), ω_f, dt,
c, M⁺) and outputs (x_{i+1}, θ_{i+1} = θ̂_{i+1} + a⊙sin(ω t_{i+1}), v_used (n),
active). M(t_i) and S(t_{i+1}) are computed once per step for all episodes.
The design constants are inputs, so one compiled function serves every
parameter set of a given (n, m, mode, B).

Modes:

``closed``    v from the paper's closed form inside the step (m = 1);
``external``  v given (from a QP filter solved outside);
``classical`` no safety term and no h estimators (m = 0).
"""

from __future__ import annotations

import logging
from functools import lru_cache
from typing import Any

import numpy as np

from ..filters import law
from .codegen import compile_function, jit_enabled
from .trust import cap_step_casadi, dither_margin_casadi

log = logging.getLogger(__name__)

__all__ = ["StepKernel", "state_size"]


def state_size(n: int, m: int) -> int:
    return 2 * n + 1 + m * n + m


@lru_cache(maxsize=16)
def _step_function(n: int, m: int, mode: str) -> Any:
    """The SX step function of one episode (design constants are inputs): the
    discretized equations of the module docstring."""
    import casadi as ca

    nx = state_size(n, m)
    x = ca.SX.sym("x", nx)
    J = ca.SX.sym("J")
    h = ca.SX.sym("h", m)
    v_in = ca.SX.sym("v", n)
    M = ca.SX.sym("M", n)
    S_next = ca.SX.sym("S_next", n)
    k = ca.SX.sym("k")
    omega_f = ca.SX.sym("omega_f")
    dt = ca.SX.sym("dt")
    c = ca.SX.sym("c")
    m_plus = ca.SX.sym("m_plus")
    a = ca.SX.sym("mw", n)  # the dither margin's weights (a, or a ⊘ Γ)
    radius = ca.SX.sym("radius")
    kappa = ca.SX.sym("kappa")
    allowance = ca.SX.sym("allowance")
    th = x[0:n]
    GJ = x[n : 2 * n]
    eJ = x[2 * n]
    o = 2 * n + 1
    Gh = [x[o + j * n : o + (j + 1) * n] for j in range(m)]
    eh = [x[o + m * n + j] for j in range(m)]
    if mode == "closed":
        if m != 1:
            raise ValueError("the closed-form step handles one constraint")
        eta = eh[0] - dither_margin_casadi(Gh[0], a, kappa, allowance)  # κ = 0: η_h exactly
        v, Acoef = law.correction(GJ, Gh[0], eta, c, m_plus, law.casadi_ops())
        active = Acoef > 0
    elif mode == "external":
        v = v_in
        active = ca.mmax(ca.fabs(v)) > 0
    elif mode == "classical":
        v = ca.SX.zeros(n)
        active = ca.SX(0)
    else:
        raise ValueError(mode)
    # explicit Euler, all right-hand sides at step i; the step capped (ρ = inf: σ = 1)
    step, capped = cap_step_casadi(dt * (k * omega_f * (-GJ + v)), radius)
    th_n = th + step
    GJ_n = GJ + dt * (-omega_f * (GJ - (J - eJ) * M))
    eJ_n = eJ + dt * (-omega_f * (eJ - J))
    parts = [th_n, GJ_n, eJ_n]
    for j in range(m):
        parts.append(Gh[j] + dt * (-omega_f * (Gh[j] - (h[j] - eh[j]) * M)))
    for j in range(m):
        parts.append(eh[j] + dt * (-omega_f * (eh[j] - h[j])))
    x_n = ca.vertcat(*parts)
    theta_next = th_n + S_next
    return ca.Function(
        f"es_step_{mode}_{n}_{m}",
        [x, J, h, v_in, M, S_next, k, omega_f, dt, c, m_plus, a, radius, kappa, allowance],
        [x_n, theta_next, v, active, capped],
        [
            "x",
            "J",
            "h",
            "v",
            "M",
            "S_next",
            "k",
            "omega_f",
            "dt",
            "c",
            "m_plus",
            "mw",
            "radius",
            "kappa",
            "allowance",
        ],
        ["x_next", "theta_next", "v_used", "active", "capped"],
    )


_N_MAPPED = 4  # x, J, h, v are per episode; the rest is shared


@lru_cache(maxsize=32)
def _batched_function(n: int, m: int, mode: str, B: int, jit: bool) -> tuple[Any, bool]:
    """The step mapped over B episodes, JIT-compiled if possible; returns (f, compiled)."""
    import casadi as ca

    inner = _step_function(n, m, mode)
    if B > 1:
        inner = inner.map(
            B, [False] * _N_MAPPED + [True] * (inner.n_in() - _N_MAPPED), [False] * 5, {}
        )
    # the dither is shared by all episodes: S, M computed once per step, outside the map
    x = ca.MX.sym("x", inner.size_in(0))
    J = ca.MX.sym("J", inner.size_in(1))
    h = ca.MX.sym("h", inner.size_in(2))
    v = ca.MX.sym("v", inner.size_in(3))
    t, t_next, k = ca.MX.sym("t"), ca.MX.sym("t_next"), ca.MX.sym("k")
    a, w, mw = ca.MX.sym("a", n), ca.MX.sym("w", n), ca.MX.sym("mw", n)
    consts = [
        ca.MX.sym(nm) for nm in ("omega_f", "dt", "c", "m_plus", "radius", "kappa", "allowance")
    ]
    M = (2.0 / a) * ca.sin(w * t)
    S_next = a * ca.sin(w * t_next)
    outs = inner(x, J, h, v, M, S_next, k, *consts[:4], mw, *consts[4:])
    f = ca.Function(
        f"es_step_{mode}_{n}_{m}_B{B}",
        [x, J, h, v, t, t_next, k, a, w, mw, *consts],
        outs,
        [
            "x",
            "J",
            "h",
            "v",
            "t",
            "t_next",
            "k",
            "a",
            "w",
            "mw",
            "omega_f",
            "dt",
            "c",
            "m_plus",
            "radius",
            "kappa",
            "allowance",
        ],
        ["x_next", "theta_next", "v_used", "active", "capped"],
    )
    if not jit:
        return f, False
    fc = compile_function(f)
    return (f, False) if fc is None else (fc, True)


class StepKernel:
    """Buffers and the (mapped) step function for B episodes.

    Attributes (numpy views into the buffers the function reads and writes):
    ``x (B, nx)``, ``J (B,)``, ``h (B, m)``, ``v (B, n)``, ``theta (B, n)``
    (θ to measure next), ``v_used (B, n)``, ``active (B,)``, ``capped (B,)`` (1.0 where
    the step hit the trust radius, :mod:`cbf_tune.core.trust`).
    """

    def __init__(
        self,
        B: int,
        n: int,
        m: int,
        *,
        a: np.ndarray,
        w: np.ndarray,
        omega_f: float,
        dt: float,
        c: float,
        m_plus: float,
        mode: str,
        radius: float = float("inf"),
        kappa: float = 0.0,
        allowance: float = 0.0,
        margin_weights: np.ndarray | None = None,
        jit: bool | None = None,
    ) -> None:
        f, self.compiled = _batched_function(n, m, mode, B, jit_enabled() if jit is None else jit)
        self.B, self.n, self.m = B, n, m
        self.nx = state_size(n, m)
        self._x = np.zeros(B * self.nx)
        self._x_out = np.zeros(B * self.nx)
        self._J = np.zeros(B)
        self._h = np.zeros(max(B * m, 1))
        self._v = np.zeros(B * n)
        self._t = np.zeros(1)
        self._t_next = np.zeros(1)
        self._k = np.zeros(1)
        mw = a if margin_weights is None else margin_weights
        consts = [np.array(a, dtype=float), np.array(w, dtype=float), np.array(mw, dtype=float)]
        consts += [np.array([float(v)]) for v in (omega_f, dt, c, m_plus, radius, kappa, allowance)]
        self._consts = consts
        self._theta = np.zeros(B * n)
        self._v_used = np.zeros(B * n)
        self._active = np.zeros(B)
        self._capped = np.zeros(B)
        buf, self._ev = f.buffer()
        ins = (self._x, self._J, self._h, self._v, self._t, self._t_next, self._k, *consts)
        for i, arr in enumerate(ins):
            buf.set_arg(i, memoryview(arr))
        outs = (self._x_out, self._theta, self._v_used, self._active, self._capped)
        for i, arr in enumerate(outs):
            buf.set_res(i, memoryview(arr))
        self._buf = buf  # keep alive with the arrays it points to
        self.x = self._x.reshape(B, self.nx)
        self.J = self._J
        self.h = self._h[: B * m].reshape(B, m)
        self.v = self._v.reshape(B, n)
        self.theta = self._theta.reshape(B, n)
        self.v_used = self._v_used.reshape(B, n)
        self.active = self._active
        self.capped = self._capped

    # state views
    @property
    def theta_hat(self) -> np.ndarray:
        return self.x[:, 0 : self.n]

    @property
    def G_J(self) -> np.ndarray:
        return self.x[:, self.n : 2 * self.n]

    @property
    def eta_J(self) -> np.ndarray:
        return self.x[:, 2 * self.n]

    @property
    def G_h(self) -> np.ndarray:
        o = 2 * self.n + 1
        return self.x[:, o : o + self.m * self.n].reshape(self.B, self.m, self.n)

    @property
    def eta_h(self) -> np.ndarray:
        o = 2 * self.n + 1 + self.m * self.n
        return self.x[:, o : o + self.m]

    def set_measurement(self, J: np.ndarray | float, h: np.ndarray | float | None) -> None:
        """Write J (B,) and h (B, m) (or Python floats for B = 1, m = 1) into the input buffers."""
        if isinstance(J, float):
            self._J[0] = J
        else:
            self._J[:] = J
        if h is not None and self.m:
            if isinstance(h, float):
                self._h[0] = h
            else:
                self.h[:] = h

    def step(self, t: float, t_next: float, k: float) -> None:
        """Evaluate one step and make x_{i+1} the current state."""
        self._t[0] = t
        self._t_next[0] = t_next
        self._k[0] = k
        self._ev()
        self._x[:] = self._x_out

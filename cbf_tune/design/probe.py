r"""Gains from probe data, without a model.

A *probe* dithers the machine around its current setting θ₀ with k = 0 (Safe ES's own
dither and estimators, nothing adapts), for N steps. From the recorded θ_i = θ₀ + S_i and
the measured J_i, h_i this module estimates, by demodulation over the window (Hann
weights w_i, Σw = 1, which suppress the leakage of the other frequencies):

.. math::

    \bar J = \sum_i w_i J_i, \qquad
    \hat g_k = \sum_i w_i (J_i - \bar J)\,M_k(t_i), \qquad
    \hat H_{kl} = \sum_i w_i (J_i - \bar J)\,N_{kl}(t_i),

with M and N the first- and second-harmonic demodulation signals of Newton-based ES
(:func:`cbf_tune.core.demod.hessian_signal`; N_kk demodulates the second harmonic 2ω_k,
giving the per-knob curvature), the same for h, and the noise from the residual of the
local quadratic model, σ̂_J² = Σ r_i²/(N − p), r_i = J_i − (J̄₀ + ĝᵀS_i + ½S_iᵀĤS_i),
p = 1 + n + n(n+1)/2 (J̄₀ = J̄ − ¼Σ_k a_k²Ĥ_kk, the quadratic's value at θ₀). The standard
error of each estimate is σ̂·√(Σ_i w_i²X_i²) with X the demodulation signal (white noise).

The same rules as the model design then run on the local quadratic model
(:class:`ProbeModel`, a CasADi plant, so its Hessians and its optimum come for free),
restricted to a trust region around θ₀, with the curvature enlarged by
``curvature_margin`` (the probe sees the curvature at θ₀ only; along the path it grows —
steering: 129 at the detuned start, 480 at the optimum).

:func:`simulate_probe` runs such a probe on a simulated plant (``SafeES`` with k = 0);
the machine orchestration (bounds, step limits, h floor, hold/stop/rollback, journal) is
the EPICS layer's job.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np

from ..core.demod import hessian_signal
from ..core.es import SafeES
from ..core.params import ESParams
from ..core.scaling import Scaling
from ..errors import ParameterError, ShapeError
from ..plant_api.base import CasadiPlant, Knob, Plant, SignalInfo
from ..validation import finite_array, integer
from .designer import GainDesign, design_from_model
from .report import step_interval
from .rules import DesignLimits, Margin

__all__ = [
    "ProbeEstimate",
    "ProbeModel",
    "design_from_probe",
    "estimate_from_record",
    "estimate_probe",
    "probe_amplitude",
    "simulate_probe",
]


@dataclass(frozen=True)
class ProbeEstimate:
    """What a probe measured (raw units of the machine).

    Attributes
    ----------
    theta : (n,)
        The probed setting θ₀.
    J, h : float, (m,)
        J and h at θ₀ (the quadratic model's value there).
    grad_J, grad_h : (n,), (m, n)
    hessian_J, hessian_h : (n, n), (m, n, n)
        Full Hessians by second-harmonic and cross demodulation; ``curvature`` is the
        diagonal of ``hessian_J``.
    se_grad_J, se_hessian_J, se_hessian_h : (n,), (n, n), (m, n, n)
        Standard errors (white measurement noise).
    noise_J, noise_h : float, (m,)
        σ of one measurement (residual of the quadratic model).
    a, omegas : (n,), (n,)
        Probe dither amplitude [raw units] and frequencies [rad/s].
    dt : float
    samples : int
    se_grad_h : (m, n) or None
        Standard errors of ``grad_h``.
    delay : float
        How many steps the measured J lags the written setting (≥ 0): from the phase of
        J's response at each dither frequency, φ_k = atan2(−Ĉ_k, Ŝ_k) with Ŝ, Ĉ the in-phase
        and quadrature demodulations, τ = Σ_k w_k φ_k/ω_k / dt (weights |ĝ_k|/se_k, the
        knobs whose gradient is resolved); a machine that averages its readings over a
        scan window measures with such a lag.
    """

    theta: np.ndarray
    J: float
    h: np.ndarray
    grad_J: np.ndarray
    grad_h: np.ndarray
    hessian_J: np.ndarray
    hessian_h: np.ndarray
    se_grad_J: np.ndarray
    se_hessian_J: np.ndarray
    se_hessian_h: np.ndarray
    noise_J: float
    noise_h: np.ndarray
    a: np.ndarray
    omegas: np.ndarray
    dt: float
    samples: int
    delay: float = 0.0
    se_grad_h: np.ndarray | None = None

    @property
    def curvature(self) -> np.ndarray:
        """Per-knob curvature ∂²J/∂θ_k² (the second-harmonic estimate), shape (n,)."""
        return np.diag(self.hessian_J).copy()

    def summary(self) -> str:
        """A few lines: gradients, curvature with standard errors, noise."""
        lines = [
            f"probe at θ₀ = {np.round(self.theta, 6).tolist()} ({self.samples} samples)",
            f"  J = {self.J:.6g}, h = {np.round(self.h, 6).tolist()}",
            f"  ∇J = {np.round(self.grad_J, 6).tolist()} ± {np.round(self.se_grad_J, 6).tolist()}",
            f"  curvature = {np.round(self.curvature, 4).tolist()} ± "
            f"{np.round(np.diag(self.se_hessian_J), 4).tolist()}",
            f"  eig ∇²J = {np.round(np.linalg.eigvalsh(self.hessian_J), 4).tolist()}",
            f"  σ_J = {self.noise_J:.4g}, σ_h = {np.round(self.noise_h, 6).tolist()}",
        ]
        return "\n".join(lines)


def _demodulate(y: np.ndarray, w: np.ndarray, S: np.ndarray, t: np.ndarray, a, om):
    """(ȳ₀, ĝ, Ĥ, residual, se_g, se_H) of one measured series y (N,)."""
    N, n = S.shape
    ybar = float(w @ y)
    dev = y - ybar
    M = 2.0 * S / a**2  # (2/a) sin = 2 S / a²
    g = w @ (dev[:, None] * M)
    Ns = np.stack([hessian_signal(ti, a, om) for ti in t])  # (N, n, n)
    H = np.einsum("i,i,ikl->kl", w, dev, Ns)
    H = 0.5 * (H + H.T)
    y0 = ybar - 0.25 * float(np.sum(a**2 * np.diag(H)))
    model = y0 + S @ g + 0.5 * np.einsum("ik,kl,il->i", S, H, S)
    r = y - model
    p = 1 + n + n * (n + 1) // 2
    sig = float(np.sqrt(np.sum(r**2) / max(N - p, 1)))
    se_g = sig * np.sqrt(w**2 @ M**2)
    se_H = sig * np.sqrt(np.einsum("i,ikl->kl", w**2, Ns**2))
    return y0, g, H, sig, se_g, se_H


def estimate_probe(
    theta: Any,
    theta_hat: Any,
    J: Any,
    h: Any,
    *,
    a: Any,
    omegas: Any,
    t: Any,
    dt: float,
) -> ProbeEstimate:
    """Estimates from one probe episode (module docstring).

    Parameters
    ----------
    theta : (N, n)
        Measured settings θ_i = θ₀ + S(t_i).
    theta_hat : (n,) or (N, n)
        θ₀ (constant during a probe).
    J : (N,)
    h : (N,) or (N, m)
    a : float or (n,)
        Dither amplitude [raw units].
    omegas : (n,)
        Dither frequencies [rad/s].
    t : (N,)
        Times t_i [s].
    dt : float

    Raises
    ------
    ShapeError
        Inconsistent shapes.
    ParameterError
        θ̂ moved (not a probe), or too few samples for the quadratic model.
    """
    th = finite_array("theta", theta)
    if th.ndim != 2:
        raise ShapeError(f"theta must be (N, n), got {th.shape}")
    N, n = th.shape
    th0 = finite_array("theta_hat", theta_hat)
    if th0.ndim == 2:
        if np.ptp(th0, axis=0).max() > 1e-12 * max(1.0, np.abs(th0).max()):
            raise ParameterError("theta_hat moved during the probe (k must be 0 for a probe)")
        th0 = th0[0]
    Jv = finite_array("J", J).reshape(N)
    hv = finite_array("h", h).reshape(N, -1)
    tv = finite_array("t", t).reshape(N)
    om = finite_array("omegas", omegas).reshape(n)
    av = np.broadcast_to(finite_array("a", a), (n,)).astype(float)
    p = 1 + n + n * (n + 1) // 2
    if np.less(N, 4 * p):
        raise ParameterError(
            f"a probe of {N} samples is too short for {p} model terms; use ≥ {4 * p}"
        )
    S = th - th0
    w = np.hanning(N + 2)[1:-1]
    w /= w.sum()
    J0, g, H, sJ, se_g, se_H = _demodulate(Jv, w, S, tv, av, om)
    delay = _delay(Jv, w, S, tv, av, om, se_g, float(dt))
    hs = [_demodulate(hv[:, j], w, S, tv, av, om) for j in range(hv.shape[1])]
    return ProbeEstimate(
        theta=th0.copy(),
        J=J0,
        h=np.array([x[0] for x in hs]),
        grad_J=g,
        grad_h=np.array([x[1] for x in hs]),
        hessian_J=H,
        hessian_h=np.array([x[2] for x in hs]),
        se_grad_J=se_g,
        se_hessian_J=se_H,
        se_hessian_h=np.array([x[5] for x in hs]),
        noise_J=sJ,
        noise_h=np.array([x[3] for x in hs]),
        a=av,
        omegas=om,
        dt=float(dt),
        samples=N,
        delay=delay,
        se_grad_h=np.array([x[4] for x in hs]),
    )


def _delay(y, w, S, t, a, om, se_g, dt) -> float:
    """The lag of y behind the dither, in steps (:class:`ProbeEstimate` ``delay``)."""
    dev = y - float(w @ y)
    s_in = w @ (dev[:, None] * (2.0 * S / a**2))  # (2/a)·sin: the gradient's in-phase part
    c_q = w @ (dev[:, None] * (2.0 / a) * np.cos(np.outer(t, om)))
    mag = np.hypot(s_in, c_q)
    ok = mag > CI_Z * se_g
    if not ok.any():
        return 0.0
    sgn = np.where(s_in >= 0, 1.0, -1.0)
    phi = np.arctan2(-c_q * sgn, np.abs(s_in))  # ω_k τ, in (−π/2, π/2)
    wt = np.where(ok, mag / np.maximum(se_g, 1e-300), 0.0)
    return max(0.0, float(np.sum(wt * phi / om) / np.sum(wt)) / dt)


def estimate_from_record(record: Any, *, episode: int = 0, skip: int = 0) -> ProbeEstimate:
    """:func:`estimate_probe` on a run record (``RunResult``) of a probe (k = 0).

    a and ω are taken from the record's ``meta["es_params"]``; ``skip`` drops the first
    samples.
    """
    par = record.meta.get("es_params", {})
    if float(par.get("k", 0.0)) != 0.0 and int(par.get("warmup_steps", 0)) < record.t.size:
        raise ParameterError("this record adapted θ̂ (k > 0 after its warm-up); it is not a probe")
    sl = slice(skip, None)
    dt = float(par["dt"])
    return estimate_probe(
        record.theta[sl, episode],
        record.theta_hat[sl, episode],
        record.J[sl, episode],
        record.h[sl, episode],
        a=par["a"],
        omegas=par["omegas"],
        t=record.t[sl],
        dt=dt,
    )


def probe_amplitude(
    est: ProbeEstimate, *, h_floor: float, share: float = 0.5, scale: Any = None
) -> float:
    """The dither amplitude of a second probe that keeps measured h above the floor.

    From a first, small probe: a = share·(h₀ − h_floor − 4σ_h)/Σ_k|∂_k h|·s_k (the metric with
    the least room), so the first-order dither dip uses at most ``share`` of the room left
    above the floor after four noise standard deviations. ``scale`` (s, one per knob, PV
    units per scaled unit) gives a in scaled units, the same for every knob (a_k = s_k·a in
    PV units); without it s = 1 and a is in the knobs' raw units.

    Raises
    ------
    ParameterError
        If h₀ is already within 4σ_h of the floor.
    """
    room = est.h - h_floor - 4.0 * est.noise_h
    s = np.ones(est.theta.size) if scale is None else np.asarray(scale, dtype=float)
    s1 = (np.abs(est.grad_h) * s).sum(axis=1)
    if not (room > 0).all():
        raise ParameterError(
            f"h = {np.round(est.h, 4).tolist()} is within 4σ_h of the floor {h_floor:g}: no probe "
            f"amplitude is safe here"
        )
    return float(share * np.min(room / np.maximum(s1, 1e-300)))


def simulate_probe(
    plant: Plant,
    theta0: Any,
    *,
    a: Any,
    omegas: Any,
    dt: float,
    steps: int,
) -> Any:
    """A probe on a simulated plant: ``SafeES`` with k = 0 for ``steps`` steps (a RunResult).

    a is in raw units. The plant's own noise and seed apply.
    """
    from ..runs.runner import tune

    steps = integer("steps", steps, minimum=1)
    par = ESParams(dt=dt, a=tuple(np.broadcast_to(np.asarray(a, float), (plant.n,))), k=0.0,
                   omega_f=1.0 / dt, omegas=tuple(omegas))  # fmt: skip
    return tune(plant, SafeES(par, np.asarray(theta0, dtype=float)), steps, progress=False,
                record_exact=False)  # fmt: skip


def significant(H: np.ndarray, se: np.ndarray, z: float = 2.0) -> np.ndarray:
    """H with the entries below z standard errors set to 0."""
    return np.where(np.abs(H) >= z * se, H, 0.0)


def curvature_bound(est: ProbeEstimate, scaling: Scaling, margin: float) -> float:
    """An upper bound on the loop curvature for the k rules [scaled units]:
    margin·(max|λ(Ĥ_J)| + 2·‖se(Ĥ_J)‖₂) in the scaled coordinates."""
    H = scaling.hessian_to_scaled(est.hessian_J)
    se = scaling.hessian_to_scaled(est.se_hessian_J)
    return float(margin * (np.abs(np.linalg.eigvalsh(H)).max() + 2.0 * np.linalg.norm(se, 2)))


class ProbeModel(CasadiPlant):
    """The local quadratic model of a probe as a plant (noise-free), inside a trust region.

    J(θ) = J₀ + ĝᵀΔ + ½ΔᵀĤΔ and h_j(θ) = h₀ⱼ + ĝ_{h,j}ᵀΔ + ½ΔᵀĤ_{h,j}Δ, Δ = θ − θ₀, with
    the Hessian of J multiplied by ``curvature_margin``; Hessian entries smaller than twice
    their standard error are set to 0 (not distinguishable from the noise); knob bounds
    are the given bounds intersected with θ₀ ± ``trust``. ``use_curvature=False``: the
    Hessian of J is 0 (a linear model; :func:`check_curvature` found a curvature it cannot
    trust); ``hessian`` [raw units]: the Hessian of J in place of the probe's (Newton's
    positive-definite one), times ``curvature_margin``.
    """

    name: ClassVar[str] = "probe_model"
    title: ClassVar[str] = "local quadratic model of a probe"

    def __init__(
        self,
        est: ProbeEstimate,
        lower: Any,
        upper: Any,
        *,
        trust: Any,
        curvature_margin: float = 2.0,
        names: Any = None,
        use_curvature: bool = True,
        hessian: Any = None,
    ) -> None:
        self.est = est
        self.margin = float(curvature_margin)
        self.use_curvature = bool(use_curvature)
        self.hessian = None if hessian is None else finite_array("hessian", hessian)
        lo = np.maximum(finite_array("lower", lower), est.theta - trust)
        hi = np.minimum(finite_array("upper", upper), est.theta + trust)
        nm = list(names) if names is not None else [f"k{i}" for i in range(est.theta.size)]
        self.knobs = tuple(
            Knob(nm[i], "1", float(est.theta[i]), float(lo[i]), float(hi[i]))
            for i in range(est.theta.size)
        )
        self.cost = SignalInfo("J", "", "quadratic model of the probed J")
        self.safety = tuple(SignalInfo(f"h{j}", "", "quadratic model") for j in range(est.h.size))
        super().__init__()

    def _model_key(self) -> tuple[Any, ...]:
        return ("probe_model", id(self))

    def _build_model(self) -> Any:
        import casadi as ca

        e = self.est
        n = e.theta.size
        th = ca.SX.sym("theta", n)
        p = ca.SX.sym("p", 0)
        d = th - ca.DM(e.theta)
        HJ = self.margin * significant(e.hessian_J, e.se_hessian_J)
        if self.hessian is not None:  # Newton's positive-definite Hessian (check_curvature)
            HJ = self.margin * self.hessian
        elif not self.use_curvature:  # the first-order fallback: a linear model of J
            HJ = np.zeros_like(HJ)
        J = e.J + ca.dot(ca.DM(e.grad_J), d) + 0.5 * ca.bilin(ca.DM(HJ), d, d)
        hs = []
        for j in range(e.h.size):
            Hh = significant(e.hessian_h[j], e.se_hessian_h[j])
            hs.append(e.h[j] + ca.dot(ca.DM(e.grad_h[j]), d) + 0.5 * ca.bilin(ca.DM(Hh), d, d))
        return ca.Function("probe_model", [th, p], [J, ca.vertcat(*hs), ca.SX(0, 1)])


#: Standard errors either side of an estimate: its confidence interval (≈ 95 % for a
#: Gaussian estimate).
CI_Z = 2.0


#: Newton is refused when more than this share of ‖∇J‖² lies along eigendirections of Ĥ
#: whose curvature the probe does not resolve (:func:`check_curvature`): Newton's gain over
#: first-order Safe ES is P along the low-curvature directions the gradient points down.
NEWTON_UNRESOLVED_SHARE = 0.1


class DesignRefused(ParameterError):
    """The probe does not support the requested design (e.g. Newton without a positive
    definite Hessian); nothing is designed."""


@dataclass(frozen=True)
class CurvatureCheck:
    """Which of the probe's curvature estimates the design may use (:func:`check_curvature`).

    Attributes
    ----------
    use : bool
        Every per-knob curvature ∂²J/∂θ_k² is positive with its confidence interval
        Ĥ_kk ± z·se_kk excluding zero: the local quadratic model of J keeps its Hessian.
        Otherwise the model of J is linear and the design falls back to the first-order
        rules (k from the speed, noise and barrier rules, with the Euler and separation
        limits taken at the upper end of the curvature's interval).
    reasons : tuple of str
        Why the per-knob curvature is not used (one per knob).
    newton_hessian : ndarray (n, n) or None
        The positive-definite Hessian Newton's P may be built from [raw units], or None
        (Newton refused, ``newton_reason`` says why). In the eigenbasis of Ĥ (scaled
        units) with b = z·‖se(Ĥ)‖₂ — every Hessian within z standard errors of Ĥ entrywise
        has its eigenvalues within ±b of Ĥ's (Weyl's inequality, ‖E‖₂ ≤ ‖|E|‖₂ ≤ b) — a
        resolved eigenvalue (λ > b) is kept, an unresolved one (|λ| ≤ b) is taken at its
        interval's upper end λ + b (never a larger step than the data allow); the result
        is refused when some λ < −b (J is not convex there: P would point away from the
        minimum), when no eigenvalue is resolved, or when more than
        :data:`NEWTON_UNRESOLVED_SHARE` of ‖∇J‖² lies along unresolved eigendirections.
    newton_reason : str
    eigenvalues, bound : ndarray, float
        λ(Ĥ) and b in scaled units.
    """

    use: bool
    reasons: tuple[str, ...]
    newton_hessian: np.ndarray | None
    newton_reason: str
    eigenvalues: np.ndarray
    bound: float


def check_curvature(
    est: ProbeEstimate, scaling: Scaling, *, z: float = CI_Z, names: Any = None
) -> CurvatureCheck:
    """Test the probe's curvature estimates against their confidence intervals (± z·se)."""
    H = scaling.hessian_to_scaled(est.hessian_J)
    se = scaling.hessian_to_scaled(est.se_hessian_J)
    n = est.theta.size
    nm = list(names) if names is not None else [f"knob {i}" for i in range(n)]
    reasons = []
    for k in range(n):
        c, e = float(est.hessian_J[k, k]), float(est.se_hessian_J[k, k])
        if abs(c) < z * e:
            reasons.append(f"{nm[k]}: curvature {c:.4g} ± {e:.3g}, its interval contains 0")
        elif c < 0:
            reasons.append(f"{nm[k]}: curvature {c:.4g} ± {e:.3g} < 0 (not a minimum)")
    lam, V = np.linalg.eigh(0.5 * (H + H.T))
    b = float(z * np.linalg.norm(se, 2))
    eig = f"eigenvalues of ∇²J {np.round(lam, 4).tolist()} ± {b:.4g} (scaled units, {z:g} σ)"
    newton_H, why = None, ""
    if (lam < -b).any():
        why = f"{eig}: one is negative beyond its interval, so J is not convex at the probe"
    elif not (lam > b).any():
        why = f"{eig}: none is resolved from 0"
    else:
        g = scaling.grad_J_to_scaled(est.grad_J)
        proj = (V.T @ g) ** 2 / max(float(g @ g), 1e-300)
        share = float(proj[lam <= b].sum())
        if share > NEWTON_UNRESOLVED_SHARE:
            why = (
                f"{eig}: {share:.0%} of ∇J lies along eigendirections whose curvature is not "
                f"resolved, where P would be a guess (at the interval's upper end it moves no "
                f"faster than first-order Safe ES)"
            )
        else:
            lam_p = np.where(lam > b, lam, lam + b)
            newton_H = scaling.hessian_to_raw(np.einsum("ij,j,kj->ik", V, lam_p, V))
            if not (lam > b).all():
                why = f"{eig}: the unresolved ones taken at their interval's upper end"
    return CurvatureCheck(not reasons, tuple(reasons), newton_H, why, lam, b)


def design_from_probe(
    est: ProbeEstimate,
    *,
    lower: Any,
    upper: Any,
    algo: str = "compensated",
    scaling: Scaling | None = None,
    limits: DesignLimits | None = None,
    trust: float = 0.5,
    curvature_margin: float = 2.0,
    horizon: int = 1000,
    J_goal: float | None = None,
    omegas: Any = None,
    names: Any = None,
    interval_samples: int = 64,
    seed: int = 0,
) -> GainDesign:
    """Gains from a probe: the model design on :class:`ProbeModel` (module docstring).

    The curvature is checked first (:func:`check_curvature`): a per-knob curvature whose
    confidence interval contains zero (or that is negative) is not used: the model of J
    is linear and the design falls back to the first-order rules, saying so in its
    notes. Newton needs every Hessian within the interval to be positive definite, or it
    is refused (:class:`DesignRefused`, with why). The predicted steps carry an interval
    (:func:`predict_steps`, in ``notes`` and ``GainDesign.step_interval``).

    Parameters
    ----------
    est : ProbeEstimate
    lower, upper : (n,)
        The machine's knob bounds [raw units].
    algo : {"safe", "compensated", "newton"}
    scaling : Scaling, optional
        Default half the bound range (of ``lower``, ``upper``).
    limits : DesignLimits, optional
    trust : float
        Half-width of the trust region in scaled units (× the scale of each knob).
    curvature_margin : float
        Factor on the probed curvature of J (≥ 1).
    horizon : int
        Prediction horizon [steps].
    J_goal : float, optional
        Raw J to count steps to (default: 5 % of the way from J₀ to the model's optimum).
    omegas : array_like, optional
        Frequency ratios to keep (default: the probe's).
    names : sequence of str, optional
        Knob names.
    interval_samples, seed : int
        Monte Carlo runs of the step interval, and their seed.

    Raises
    ------
    DesignRefused
        ``algo="newton"`` and the probed Hessian is not positive definite within its
        interval.
    """
    if not curvature_margin >= 1.0:
        raise ParameterError(f"curvature_margin must be >= 1, got {curvature_margin}")
    sc = scaling or Scaling.from_bounds(lower, upper)
    cc = check_curvature(est, sc, names=names)
    newton = algo == "newton"
    if newton and cc.newton_hessian is None:
        raise DesignRefused(
            f"Newton refused: its P = (∇²J)⁻¹ needs a positive-definite Hessian, and this "
            f"probe cannot show one ({cc.newton_reason}); design first-order Safe ES instead "
            f"(--algo compensated), or probe longer or with a larger --probe-amplitude"
        )
    model = ProbeModel(
        est, lower, upper, trust=trust * sc.s, curvature_margin=curvature_margin, names=names,
        use_curvature=cc.use or newton, hessian=cc.newton_hessian if newton else None,
    )  # fmt: skip
    model.es_defaults = {"dt": est.dt, "omegas": tuple(est.omegas), "steps": horizon}
    d = design_from_model(
        model,
        est.theta,
        algo=algo,
        dt=est.dt,
        scaling=sc,
        limits=limits,
        omegas=est.omegas if omegas is None else omegas,
        horizon=horizon,
        J_goal=J_goal,
        noise_J=est.noise_J,
        noise_h=est.noise_h,
        mu_floor=curvature_bound(est, sc, curvature_margin),
    )
    notes = [
        *d.notes,
        f"from a probe of {est.samples} samples; curvature × {curvature_margin:g}, trust region "
        f"± {trust:g} scaled units",
    ]
    if newton:
        notes.append(
            "Newton's P from the probe's Hessian, positive definite: "
            + (cc.newton_reason or "every eigenvalue resolved from 0")
        )
    elif not cc.use:
        notes.append(
            "curvature not used (" + "; ".join(cc.reasons) + "): J's model is linear and the "
            "design falls back to the first-order rules (speed, noise, barrier; the Euler and "
            "separation limits at the upper end of the curvature's interval)"
        )
    goal = float(d.goal[0]) if J_goal is None else float(J_goal)
    iv, unsafe = predict_steps(
        est, d, lower=lower, upper=upper, goal=goal, horizon=horizon,
        use_curvature=cc.use or newton,
        curvature_margin=curvature_margin, samples=interval_samples, seed=seed,
        h_tolerance=end_tolerance(limits, sc),
    )  # fmt: skip
    notes.append(
        f"predicted steps to J ≤ {goal:g} ({MEASURED_WINDOW}-step mean of the measured J, "
        f"held {MEASURED_HOLD} steps): "
        f"{_iv(iv)} (5th–95th percentile of {interval_samples} noisy runs on models drawn "
        f"from the probe's intervals, curvature × {1 / curvature_margin:g}–{curvature_margin:g}, "
        f"± {STEP_SLACK} steps)"
    )
    margins = (
        *d.margins,
        Margin.at_most(
            f"predicted runs ending with h(θ̂) < {-end_tolerance(limits, sc):g} (share)",
            unsafe, MAX_UNSAFE_END,
            note=f"{interval_samples} noisy runs on models from the probe",
        ),
    )  # fmt: skip
    return replace(d, source="probe", notes=tuple(notes), step_interval=iv, margins=margins)


def end_tolerance(limits: DesignLimits | None, scaling: Scaling) -> float:
    """How far below 0 h(θ̂) may end and still count as safe [raw units of h]: the
    validation's tolerance, max(0.02, the design's dip) (:mod:`cbf_tune.design.validate`)."""
    from .validate import DIP_TOLERANCE

    dip = (limits or DesignLimits()).dip * float(np.max(np.atleast_1d(scaling.h_scale)))
    return max(DIP_TOLERANCE, dip)


#: Largest share of the predicted runs (:func:`predict_steps`) that may end with h(θ̂) < 0.
MAX_UNSAFE_END = 0.05


#: Steps of the running mean of the measured J that the predicted and measured steps count.
MEASURED_WINDOW = 10
#: Steps the running mean must then stay at the goal (:func:`measured_steps`).
MEASURED_HOLD = 20


def _iv(iv: tuple[float, float]) -> str:
    lo, hi = iv
    if not np.isfinite(lo):
        return "not within the horizon in most runs"
    return f"{lo:.0f}–{hi:.0f}" if np.isfinite(hi) else f"{lo:.0f}–(beyond the horizon)"


def measured_steps(
    J: Any, goal: float, window: int = MEASURED_WINDOW, hold: int = MEASURED_HOLD
) -> np.ndarray:
    """Steps until the ``window``-step mean of the measured J reaches ``goal`` and holds.

    ``J`` (T,) or (T, B): measured J per step; returns (B,) step counts (1-based, the last
    step of the first window whose mean is ≤ goal and stays ≤ goal for the next ``hold``
    windows, or to the end of the run if it ends sooner), −1 where it never does. A
    transient crossing (J passing the goal while the barrier is still recovering, then
    rising again) does not count. The same count on the machine's journal and in
    :func:`predict_steps`.
    """
    Jv = np.asarray(J, dtype=float)
    Jv = Jv[:, None] if Jv.ndim == 1 else Jv
    c = np.cumsum(np.vstack([np.zeros((1, Jv.shape[1])), Jv]), axis=0)
    m = (c[window:] - c[:-window]) / window  # (T − window + 1, B)
    ok = m <= goal
    M = ok.shape[0]
    out = np.full(ok.shape[1], -1)
    for b in range(ok.shape[1]):
        for i in np.flatnonzero(ok[:, b]):
            if ok[i : min(i + hold + 1, M), b].all():
                out[b] = i + window
                break
    return out


def _draw_models(est, sc, use_curvature, margin, B, rng):
    """B quadratic models of J (g, H) in raw units drawn from the probe's intervals."""
    n = est.theta.size
    H = significant(est.hessian_J, est.se_hessian_J)
    z = rng.standard_normal((B, n, n))
    z = np.triu(z) + np.swapaxes(np.triu(z, 1), 1, 2)
    Hb = H[None] + est.se_hessian_J[None] * z
    if not use_curvature:  # anything the interval allows, made convex
        lam, V = np.linalg.eigh(est.hessian_J[None] + est.se_hessian_J[None] * z)
        Hb = np.einsum("bij,bj,bkj->bik", V, np.maximum(lam, 0.0), V)
    f = np.exp(rng.uniform(-np.log(margin), np.log(margin), B))  # it differs along the path
    gb = est.grad_J[None] + est.se_grad_J[None] * rng.standard_normal((B, n))
    return gb, Hb * f[:, None, None]


def predict_steps(
    est: ProbeEstimate,
    design: GainDesign,
    *,
    lower: Any,
    upper: Any,
    goal: float,
    horizon: int,
    use_curvature: bool = True,
    curvature_margin: float = 2.0,
    samples: int = 64,
    seed: int = 0,
    h_tolerance: float = 0.0,
) -> tuple[tuple[float, float], float]:
    r"""An interval of the steps to the goal (5th–95th percentile of noisy model runs), and
    the share of those runs whose h(θ̂) (the probe's model of h) is < −``h_tolerance`` at
    the end (raw units; practical safety where the optimum lies on the barrier).

    Each of ``samples`` runs is the designed controller (its class, gains, filter and
    scaling) on a quadratic model drawn from the probe's estimates: ∇J ~ N(ĝ, se²),
    ∇²J = f·(Ĥ_sig + se⊙Z) with Z symmetric standard normal and f log-uniform in
    [1/``curvature_margin``, ``curvature_margin``] (the curvature along the path may
    differ from the one the probe saw, either way); without usable curvature, the
    positive part of Ĥ + se⊙Z. h: the probe's quadratic model with ∇h ~ N(∇̂h, se²).
    Each measured J and h carries the probe's noise (σ̂_J, σ̂_h) and is of the setting
    ``round(est.delay)`` steps back (the lag the probe measured); the steps are counted
    as on the machine (:func:`measured_steps`). The upper end is inf when more than 5 %
    of the runs do not reach the goal within ``horizon``, both ends when fewer than half
    do; each end is widened by :data:`STEP_SLACK`.
    """
    from ..core.es import SafeES
    from ..core.fast_es import CompensatedSafeES, NewtonSafeES

    rng = np.random.default_rng(seed)
    sc, B = design.scaling, int(samples)
    gb, Hb = _draw_models(est, sc, use_curvature, curvature_margin, B, rng)
    se_gh = np.zeros_like(est.grad_h) if est.se_grad_h is None else est.se_grad_h
    ghb = est.grad_h[None] + se_gh[None] * rng.standard_normal((B, *est.grad_h.shape))
    u0 = np.repeat(sc.to_scaled(est.theta)[None], B, axis=0)
    par = design.params
    if design.algo == "safe":
        ctrl: Any = SafeES(par, u0)
    elif design.algo == "compensated":
        ctrl = CompensatedSafeES(par, u0)
    else:
        ctrl = NewtonSafeES(par, u0, initial_hessian=design.initial_hessian)
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    Hh = np.stack([significant(est.hessian_h[j], est.se_hessian_h[j]) for j in range(est.h.size)])
    Js = np.empty((horizon, B))
    lag = round(est.delay)  # the machine measures the setting `lag` steps back
    past = [np.clip(sc.to_raw(u0), lo, hi) - est.theta] * lag
    with np.errstate(all="ignore"):
        for i in range(horizon):
            past.append(np.clip(sc.to_raw(ctrl.ask()), lo, hi) - est.theta)
            d = past.pop(0)
            J = est.J + np.einsum("bi,bi->b", gb, d)
            J = J + 0.5 * np.einsum("bi,bij,bj->b", d, Hb, d)
            h = est.h[None] + np.einsum("bji,bi->bj", ghb, d)
            h = h + 0.5 * np.einsum("bi,jik,bk->bj", d, Hh, d)
            J = J + est.noise_J * rng.standard_normal(B)
            h = h + est.noise_h[None] * rng.standard_normal(h.shape)
            if not (np.isfinite(J).all() and np.isfinite(h).all()):
                Js[i:] = np.inf
                break
            Js[i] = J
            ctrl.tell(sc.J_to_scaled(J), sc.h_to_scaled(h))
    d = np.clip(sc.to_raw(ctrl.theta_hat), lo, hi) - est.theta
    h_end = est.h[None] + np.einsum("bji,bi->bj", ghb, d)
    h_end = h_end + 0.5 * np.einsum("bi,jik,bk->bj", d, Hh, d)
    unsafe = float(np.mean(~(np.nan_to_num(h_end, nan=-np.inf).min(axis=1) >= -h_tolerance)))
    lo_s, hi_s = step_interval(measured_steps(Js, goal))
    return (max(lo_s - STEP_SLACK, 1.0), hi_s + STEP_SLACK), unsafe


#: Steps added to each end of the predicted interval: the machine's reading pipeline
#: (settle, readings averaged over scans) shifts when the running mean crosses the goal by
#: a step or two that the model's runs do not have. Measured on the steering soft IOC from
#: the unsafe start: 5 re-runs of one design took 55-56 steps where its model runs took
#: 53-55.
STEP_SLACK = 2

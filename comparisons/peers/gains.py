r"""How each peer's gains are matched to the paper's descent speed (derived, then checked).

The paper's Safe ES (pRad parameters: dt, a, k, ω_f, ωᵢ) moves θ̂ on average, once the
estimators have settled, by

.. math::  \Delta\hat\theta_i = -\,dt\,k\,\omega_f\,\Gamma_i\,\partial_i J  \quad\text{per step},

where Γᵢ = Re[1 − H(e^{jωᵢdt})] is the demodulation gain of the discrete estimator
(:func:`cbf_tune.core.demod.demod_gain`; pRad 0.19 to 0.64): G_J → Γ⊙∇J,
not ∇J. This is the speed matched here ("the paper's descent speed" as its discretization
realizes it; the ideal averaged law, Γ = 1, would be 1/mean(Γ) ≈ 2.3 times faster).

cernml-extremum-seeking and Xopt's ``ExtremumSeekingGenerator`` implement the bounded-update
ES of Scheinker et al., discretized with a step Δt and one evaluation per step:

.. math::  x_{j,n+1} = x_{j,n} + \Delta t\,\omega_j s_j \cos(\omega_j t_n + g\,C(x_n))

(cernml: ``oscillation_size`` s, ``gain`` g, Δt = 2π/(10·1.75), ω = linspace(1, 1.75, n);
Xopt: ``oscillation_size`` s, ``k`` g, the same Δt, ω = linspace(1, 1.75, ⌈n/2⌉) shared by
pairs of variables with cos/sin, in normalized coordinates). This is ẋ = √(αω)cos(ωt + gC)
with α_j = ω_j s_j², whose Lie-bracket average is ẋ̄ = −(g α/2)∇C, so per step

.. math::  \Delta x_j = -\,\Delta t\,g\,\omega_j s_j^2/2\;\partial_j C,

and with C held fixed the oscillation has amplitude s_j. Matching, in the pRad knob units:

* **amplitude**: s_j = a in knob units (cernml runs in knob units, per-variable s; Xopt runs
  on the box [−3, 3]⁴, whose normalized unit is 3 knob units, so s = a/3);
* **speed**: one scalar gain cannot reproduce the paper's per-knob profile Γᵢ (the peers'
  profile is ∝ ω_j), so g makes the *mean* per-step rate over the knobs equal:
  g = 2·mean(dt·k·ω_f·Γ) / (Δt·a²·mean(ω)).

Discrete time (derived, and checked to 1e-3 against both packages in
``tests/test_xopt_peers.py``): with one evaluation per step the dither's orbit lags the
continuous one by ψ_j = ω_jΔt/2 and is ψ_j/sin ψ_j larger, so the exact averaged step is

* one variable per frequency (cernml): Δx_j = −Δt·g·ω_j s_j²/2 · (ψ_j/tan ψ_j) ∂_jC;
* a cos/sin pair on one frequency (Xopt): Δx_pair = −Δt·g·ω s²/2 · (ψ/sin ψ) R(ψ) ∇_pair C,
  R the rotation by ψ: each pair also moves ∝ sin ψ along its partner's gradient.

ψ = 0.18 and 0.31 rad here, so the matched speed (first order) is 1 to 3 % above the exact
discrete one (:func:`discrete_drift` gives it); Xopt's pairs in addition turn the descent
by 10° and 18°. The gains are the first-order ones above.

Warm-up: the peers have none; they descend from the first evaluation, so over the same
budget they travel for ``budget`` steps where Safe ES travels for ``budget − warmup``.

The formula is checked against the packages themselves on a linear cost
(``tests/test_peers.py``), and ``SafeESGenerator`` uses the exactly equivalent parameters
on the [−3, 3]⁴ box: a/3, k/9, c·9, M⁺/9 (a knob unit s times larger scales a by 1/s, k by
1/s², c by s², M⁺ by 1/s²; every rate in time stays the same).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cbf_tune import ESParams
from cbf_tune.core.demod import demod_gain

__all__ = [
    "BOX_HALF",
    "PeerGains",
    "bounded_es_rates",
    "discrete_drift",
    "match_gains",
    "paper_rates",
    "scaled_params",
]

#: Half-range of the VOCS box [−3, 3]⁴ used by both Xopt runs (the pRad bound of AQM1/AQM2;
#: XQM3/XQM4 allow ±4, never approached from ±20 % starts around θ = 1).
BOX_HALF = 3.0
#: Δt of both bounded-ES packages: 2π/(10 samples per period · ω_max = 1.75 rad/s).
BOUNDED_DT = 2.0 * math.pi / (10 * 1.75)


def paper_rates(p: ESParams, n: int) -> np.ndarray:
    """Per-step averaged descent rate dt·k·ω_f·Γᵢ of Safe ES, per knob [knob units per J-unit]."""
    return p.dt * p.k * p.omega_f * demod_gain(p.frequencies(n), p.omega_f, p.dt)


def cernml_omegas(n: int) -> np.ndarray:
    """cernml's dither frequencies for n parameters [rad per unit time]."""
    return np.linspace(1.0, 1.75, n)


def xopt_omegas(n: int) -> np.ndarray:
    """Xopt's ES frequency of each variable (pairs share one) [rad per unit time]."""
    w = np.linspace(1.0, 1.75, int(np.ceil(n / 2)))
    return np.array([w[j // 2] for j in range(n)])


def bounded_es_rates(gain: float, amplitude: np.ndarray, omegas: np.ndarray) -> np.ndarray:
    """Per-step averaged rate Δt·g·ω_j·s_j²/2 of the bounded ES (s_j in knob units)."""
    return BOUNDED_DT * gain * omegas * np.asarray(amplitude, dtype=float) ** 2 / 2.0


def discrete_drift(gain: float, amplitude: np.ndarray, omegas: np.ndarray, grad: np.ndarray,
                   *, pairs: bool) -> np.ndarray:  # fmt: skip
    """Exact averaged per-step drift of the bounded ES on a linear cost with gradient ``grad``
    (module docstring, "Discrete time"); ``pairs``: Xopt's cos/sin pairs on one frequency."""
    omegas = np.asarray(omegas, dtype=float)
    grad = np.asarray(grad, dtype=float)
    rate = bounded_es_rates(gain, amplitude, omegas)
    psi = omegas * BOUNDED_DT / 2.0
    if not pairs:
        return -rate * psi / np.tan(psi) * grad
    out = np.empty_like(grad)
    for j in range(0, grad.size - 1, 2):
        c, s = math.cos(psi[j]), math.sin(psi[j])
        rot = np.array([[c, -s], [s, c]])
        out[j : j + 2] = -rate[j] * psi[j] / s * (rot @ grad[j : j + 2])
    if grad.size % 2:  # a last variable alone on its frequency (cos only)
        j = grad.size - 1
        out[j] = -rate[j] * psi[j] / math.tan(psi[j]) * grad[j]
    return out


@dataclass(frozen=True)
class PeerGains:
    """The matched settings of every ES peer, and the rates they give.

    Attributes
    ----------
    paper_rate : ndarray (n,)
        dt·k·ω_f·Γᵢ of the paper's Safe ES.
    cernml_gain, cernml_amplitude
        ``ExtremumSeeker(gain=..., oscillation_size=...)`` in knob units.
    xopt_k, xopt_oscillation_size
        ``ExtremumSeekingGenerator(k=..., oscillation_size=...)`` on the [−3, 3]⁴ box.
    cernml_rate, xopt_rate : ndarray (n,)
        Their per-step rates (mean equal to mean(paper_rate)).
    safe_params : ESParams
        SafeESGenerator's parameters on the [−3, 3]⁴ box (exactly equivalent).
    """

    paper_rate: np.ndarray
    cernml_gain: float
    cernml_amplitude: np.ndarray
    cernml_rate: np.ndarray
    xopt_k: float
    xopt_oscillation_size: float
    xopt_rate: np.ndarray
    safe_params: ESParams

    def describe(self) -> dict[str, Any]:
        return {
            "paper_rate": self.paper_rate.tolist(),
            "cernml_gain": self.cernml_gain,
            "cernml_amplitude": self.cernml_amplitude.tolist(),
            "cernml_rate": self.cernml_rate.tolist(),
            "xopt_k": self.xopt_k,
            "xopt_oscillation_size": self.xopt_oscillation_size,
            "xopt_rate": self.xopt_rate.tolist(),
            "safe_params_box": self.safe_params.to_dict(),
        }


def scaled_params(p: ESParams, s: float) -> ESParams:
    """The same algorithm in a knob unit s times larger: a/s, k/s², c·s², M⁺/s²."""
    a = tuple(x / s for x in p.a) if isinstance(p.a, tuple) else p.a / s
    return p.replace(a=a, k=p.k / s**2, c=p.c * s**2, m_plus=p.m_plus / s**2)


def match_gains(p: ESParams, n: int) -> PeerGains:
    """Match cernml's and Xopt's ES to the paper's amplitude and mean descent speed."""
    rate = paper_rates(p, n)
    a = p.amplitudes(n)
    wc, wx = cernml_omegas(n), xopt_omegas(n)
    target = float(rate.mean())
    g_c = target / float(bounded_es_rates(1.0, a, wc).mean())
    g_x = target / float(bounded_es_rates(1.0, a, wx).mean())
    return PeerGains(
        paper_rate=rate,
        cernml_gain=g_c,
        cernml_amplitude=a,
        cernml_rate=bounded_es_rates(g_c, a, wc),
        xopt_k=g_x,
        xopt_oscillation_size=float(a.mean()) / BOX_HALF,
        xopt_rate=bounded_es_rates(g_x, a, wx),
        safe_params=scaled_params(p, BOX_HALF),
    )

r"""Dither, demodulation signals and the exact gains of the discrete ES estimators.

Shared by the controllers of :mod:`cbf_tune.core.fast_es` and the gain designer
(:mod:`cbf_tune.design`). Everything here is a closed formula of the design
constants; nothing is measured.

Signals (paper eq. M_def, and Ghaffari, Krstić & Nešić 2012 for N), with s_i = sin(ω_i t):

.. math::

    S_i = a_i s_i, \qquad M_i = \frac{2}{a_i} s_i, \qquad
    N_{ii} = \frac{16}{a_i^2}\Big(s_i^2 - \frac12\Big), \qquad
    N_{ij} = \frac{4}{a_i a_j} s_i s_j \ (i \ne j).

Demodulation gains of the discrete estimator
--------------------------------------------
The paper's estimator, discretized by explicit Euler, subtracts η (a first-order
low-pass of the measurement, η_{i+1} = η_i + β(y_i − η_i), β = dt·ω_f) before
demodulating, so a component of y at frequency ν reaches the product (y − η)
with the complex gain

.. math::  G(\nu) = 1 - H(e^{j\nu\,dt}), \qquad H(z) = \frac{\beta}{z - 1 + \beta},

and the low-pass that forms the estimate passes the mean with gain 1. Hence, at a
frozen θ̂ and averaged over the dither (no frequency collisions, see
:func:`check_frequencies`):

* gradient: :math:`\bar G_i = \Gamma_i\,\partial_i J`,
  :math:`\Gamma_i = \operatorname{Re} G(\omega_i)` (continuous-time limit ω_i²/(ω_i² + ω_f²));
* Hessian: :math:`\bar H_{ii} = \Gamma_{ii}\,\partial_{ii}J` with :math:`\Gamma_{ii} =
  \operatorname{Re} G(2\omega_i)`, and :math:`\bar H_{ij} = \Gamma_{ij}\,\partial_{ij}J` with
  :math:`\Gamma_{ij} = \tfrac12[\operatorname{Re} G(|\omega_i - \omega_j|) +
  \operatorname{Re} G(\omega_i + \omega_j)]`: the second-order term
  :math:`\partial_{ij}J\,a_i a_j s_i s_j` has half its power at the difference and half at
  the sum frequency.

The η filter of the Hessian estimate is the paper's η_J (rate ω_f), so G uses β = dt·ω_f
for both.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ParameterError

__all__ = [
    "FrequencyCheck",
    "check_frequencies",
    "demod_gain",
    "estimator_step",
    "hessian_gain",
    "hessian_signal",
    "hp_gain",
    "lowpass",
    "non_resonant_ratios",
]


def lowpass(x: Any, target: Any, dt: Any, rate: Any) -> Any:
    r"""One explicit-Euler step of :math:`\dot x = -r\,(x - \text{target})`:
    ``x + dt·(−rate·(x − target))`` (numpy arrays or CasADi SX, the same expression)."""
    return x + dt * (-rate * (x - target))


def estimator_step(G: Any, eta: Any, y: Any, M: Any, dt: Any, omega_f: Any) -> tuple[Any, Any]:
    r"""The paper's estimator (eqs. gj_dyn–etah_dyn), one explicit-Euler step.

    .. math::

        G \leftarrow G + dt\,(-\omega_f\,(G - (y - \eta)\,M)), \qquad
        \eta \leftarrow \eta + dt\,(-\omega_f\,(\eta - y)),

    i.e. G ← G + β((y − η)M − G), η ← η + β(y − η) with β = dt·ω_f, every right-hand side
    at the old state. The one place this update is written: the compiled step
    (:mod:`cbf_tune.core.kernel`, CasADi SX, scalar y and η per row), the numpy
    controllers (:mod:`cbf_tune.core.numpy_es`), Γ's exact response
    (:mod:`cbf_tune.core.decoding`) and the studies call it.

    Parameters
    ----------
    G : (..., n)
    eta, y : (...)
        The estimate of y and the measurement (one per row of G).
    M : (n,)
        The demodulation signal M(t_i) = (2/a)⊙sin(ω t_i).
    """
    dev = y - eta
    prod = dev[..., None] * M if isinstance(dev, np.ndarray) else dev * M
    return lowpass(G, prod, dt, omega_f), lowpass(eta, y, dt, omega_f)


def hp_gain(nu: Any, omega_f: float, dt: float) -> np.ndarray:
    """Re[1 − H(e^{jν dt})]: the gain of y − η for a component of y at frequency ν [rad/s].

    H(z) = β/(z − 1 + β), β = dt·ω_f, is η's explicit-Euler low-pass. 0 at ν = 0.
    """
    z = np.exp(1j * np.asarray(nu, dtype=float) * dt)
    beta = dt * omega_f
    return np.real(1.0 - beta / (z - 1.0 + beta))


def demod_gain(omegas: Any, omega_f: float, dt: float) -> np.ndarray:
    """Γ_i = Re[1 − H(e^{jω_i dt})], the gain of the demodulated gradient (shape (n,))."""
    return hp_gain(omegas, omega_f, dt)


def hessian_gain(omegas: Any, omega_f: float, dt: float) -> np.ndarray:
    """Γ_H (n, n): Γ_ii = Re G(2ω_i), Γ_ij = ½[Re G(|ω_i − ω_j|) + Re G(ω_i + ω_j)]."""
    w = np.asarray(omegas, dtype=float)
    diff = np.abs(w[:, None] - w[None, :])
    summ = w[:, None] + w[None, :]
    gam = 0.5 * (hp_gain(diff, omega_f, dt) + hp_gain(summ, omega_f, dt))
    np.fill_diagonal(gam, hp_gain(2.0 * w, omega_f, dt))
    return gam


def hessian_signal(t: float, a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """N(t) (n, n): N_ii = (16/a_i²)(sin²ω_i t − ½), N_ij = (4/(a_i a_j)) sin ω_i t sin ω_j t."""
    s = np.sin(w * t)
    N = 4.0 * np.outer(s / a, s / a)
    np.fill_diagonal(N, 16.0 / a**2 * (s**2 - 0.5))
    return N


@dataclass(frozen=True)
class FrequencyCheck:
    """Collisions of dither frequencies and their second-order combinations.

    Attributes
    ----------
    first_order : list of str
        Collisions that bias the gradient estimate at O(a): ω_k equal to 2ω_i, ω_i + ω_j
        or |ω_i − ω_j| (after folding by the sampling).
    second_order : list of str
        Collisions among the Hessian's demodulation frequencies {2ω_i, ω_i + ω_j,
        |ω_i − ω_j|} (they mix Hessian entries); only matter for Newton-based ES.
    aliased : list of str
        Frequencies at or beyond the Nyquist rate π/dt (including 2ω_i, ω_i + ω_j).
    min_gap : float
        Smallest distance [rad/s] between two different frequencies of the set
        {ω_i} ∪ {2ω_i, ω_i ± ω_j} (folded): the slowest beat the estimator's low-pass
        must reject.
    min_gap_first : float
        The same among {ω_i} and between {ω_i} and the second-order set (what the
        gradient estimate alone needs).
    """

    first_order: list[str] = field(default_factory=list)
    second_order: list[str] = field(default_factory=list)
    aliased: list[str] = field(default_factory=list)
    min_gap: float = math.inf
    min_gap_first: float = math.inf

    def ok(self, *, hessian: bool = False) -> bool:
        """No collision that matters for the gradient (and the Hessian if ``hessian``)."""
        bad = self.first_order or self.aliased or (hessian and self.second_order)
        return not bad


def _fold(nu: float, dt: float) -> float:
    """The frequency in [0, π/dt] that a sampled cosine of frequency ν looks like."""
    x = (nu * dt) % (2 * math.pi)
    return min(x, 2 * math.pi - x) / dt


def check_frequencies(omegas: Any, dt: float, *, rel_tol: float = 1e-9) -> FrequencyCheck:
    """Check the dither frequencies for collisions (Ghaffari et al. 2012, frequency conditions).

    Two frequencies collide when they are equal to ``rel_tol``·max(ω) after folding by
    the sampling step dt. First-order conditions (every ES): no ω_k ∈ {2ω_i, ω_i + ω_j,
    |ω_i − ω_j|}. Second-order (Newton-based ES, Hessian by demodulation): the set
    {2ω_i} ∪ {ω_i + ω_j} ∪ {|ω_i − ω_j|} (i < j) has no repeated value and no zero.
    """
    w = [float(x) for x in np.asarray(omegas, dtype=float).ravel()]
    n = len(w)
    tol = rel_tol * max(w)
    first = [(f"ω{i + 1}", wi) for i, wi in enumerate(w)]
    second: list[tuple[str, float]] = [(f"2ω{i + 1}", 2 * wi) for i, wi in enumerate(w)]
    for i, j in itertools.combinations(range(n), 2):
        second.append((f"ω{i + 1}+ω{j + 1}", w[i] + w[j]))
        second.append((f"|ω{i + 1}−ω{j + 1}|", abs(w[i] - w[j])))
    nyq = math.pi / dt
    aliased = [f"{nm} = {f:g} rad/s ≥ π/dt = {nyq:.4g}" for nm, f in first + second if f >= nyq]
    f1 = [(nm, _fold(f, dt)) for nm, f in first]
    f2 = [(nm, _fold(f, dt)) for nm, f in second]
    c1 = [
        f"{a} = {b} ({fa:g} rad/s)"
        for (a, fa), (b, fb) in itertools.product(f1, f2)
        if abs(fa - fb) <= tol
    ]
    c2 = [
        f"{a} = {b} ({fa:g} rad/s)"
        for (a, fa), (b, fb) in itertools.combinations(f2, 2)
        if abs(fa - fb) <= tol
    ]
    c2 += [f"{a} = 0" for a, fa in f2 if fa <= tol]
    gaps_all = [abs(fa - fb) for (_, fa), (_, fb) in itertools.combinations(f1 + f2, 2)]
    gaps_first = [abs(fa - fb) for (_, fa), (_, fb) in itertools.combinations(f1, 2)]
    gaps_first += [abs(fa - fb) for (_, fa), (_, fb) in itertools.product(f1, f2)]
    return FrequencyCheck(
        first_order=c1,
        second_order=c2,
        aliased=aliased,
        min_gap=min(gaps_all) if gaps_all else math.inf,
        min_gap_first=min(gaps_first) if gaps_first else math.inf,
    )


def non_resonant_ratios(n: int, *, hessian: bool = True, limit: int = 200) -> tuple[int, ...]:
    """The integer ratios r_1 < … < r_n with the smallest r_n whose frequency set is collision-free.

    With ``hessian`` every value of {r_i} ∪ {2r_i, r_i + r_j, |r_i − r_j|} is distinct and
    non-zero (so ω_i = ω₀·r_i has all gaps ≥ ω₀); without, only the first-order conditions
    (no r_k in the second-order set, distinct r_i). Found by exhaustive search in
    increasing r_n (n = 3: (4, 5, 7); n = 4: (5, 9, 11, 12); n = 6: (4, 10, 17, 26, 28, 29)).

    Raises
    ------
    ParameterError
        If no set with r_n ≤ ``limit`` exists (or n < 1).
    """
    if n < 1:
        raise ParameterError(f"n must be >= 1, got {n}")
    if n == 1:
        return (1,)

    def ok(r: tuple[int, ...]) -> bool:
        s2 = [2 * x for x in r]
        s2 += [x + y for x, y in itertools.combinations(r, 2)]
        s2 += [abs(x - y) for x, y in itertools.combinations(r, 2)]
        if set(r) & set(s2):
            return False
        return not hessian or (len(set(s2)) == len(s2) and 0 not in s2)

    for top in range(n, limit + 1):
        for comb in itertools.combinations(range(1, top), n - 1):
            r = (*comb, top)
            if ok(r):
                return r
    raise ParameterError(f"no collision-free set of {n} integer ratios up to {limit}")

"""pRad Line C at LANSCE: an 800 MeV proton beam-envelope surrogate with the paper's loss model.

Four quadrupoles (AQM1, AQM2, XQM3, XQM4, the paper's channels) are tuned so that the rms spot
at the end of the line, just before the pRad dome, is a 2.5 cm circle, while the beam remaining
b stays above 80 %. The paper models the line with TRANSPORT plus an ad-hoc loss model; the real
Line C geometry is not public, so the lattice here is the *surrogate* of the data sheet
(``shared/plants-datasheet.md``, "pRad, Line C") that keeps the paper's structure. The loss model
is the paper's exactly (section "Simulated pRad Tuning"); the paper itself says it is not based on
data. What is physics here is the linear beam-matrix transport of that surrogate lattice.

Physics
-------
*Beam.* 800 MeV protons, mc² = 938.272 MeV (data sheet, "Constants"):
p = sqrt(T² + 2 T mc²) = 1463.30 MeV/c, Bρ [T·m] = p [MeV/c] / 299.792458 = 4.8810 T·m
(:data:`BRHO`, computed by :func:`rigidity`). Space charge is negligible at 800 MeV
(generalized perveance ~1e-10, data sheet), so the transport is linear.

*Lattice* (data sheet): drift 3.0 m · AQM1 · drift 2.0 m · AQM2 · drift 10.0 m · XQM3 ·
drift 2.0 m · XQM4 · drift 8.0 m, each quad 0.6 m long; total 27.4 m. Quad strength
k = G/Bρ [1/m²], +k in x and −k in y (G > 0 focuses x and defocuses y).

*Transport.* Beam matrix per plane, x and y uncorrelated: Σ = [[σ², σ₁₂], [σ₁₂, σ'²]],
Σ₁ = R Σ₀ Rᵀ, with Σ₀ = diag((1 mm)², (2 mrad)²) in both planes (data sheet). Thick-quad matrix
of a slice of length ℓ, exact and smooth through k = 0 (data sheet):

    u = k ℓ²,  C = Σₙ (−u)ⁿ/(2n)!,  S = ℓ Σₙ (−u)ⁿ/(2n+1)!,  R = [[C, S], [−k S, C]].

This is cos(√k ℓ), sin(√k ℓ)/√k for k > 0, cosh/sinh for k < 0 and a drift for k = 0, without a
branch, so the CasADi graph and its derivatives are smooth in θ everywhere. The series is summed
by Horner's rule with the number of terms that :func:`series_terms` chooses so that the first
omitted term (for |u| < 1 a bound on the truncation error of these alternating series) is below
1e-17 (a tenth of an ulp of C ≈ 1) for |k| ≤ 2·12 T/m / Bρ = 4.92 m⁻²: twice the strongest
allowed gradient, leaving room for a gradient drift of up to +100 %. For 10 cm slices
|u| ≤ 0.049 and **7 terms** (n = 0..6) are used: 6 terms would leave the n = 6 term,
2.9e-17; with 7 the first omitted term is 7.9e-21. For 1 cm slices 4 terms. Checked against
cos/cosh: |ΔC| ≤ 2.2e-16, |ΔS/S| ≤ 4.4e-16 over |k| ≤ 4.92 m⁻² including k = 0 and ±1e-12.
Drifts use the exact σ²(l) = σ₀² + 2σ₀₁ l + σ₁₁ l² (σ₀₁ = Σ₁₂, σ₁₁ = Σ₂₂ at the drift entrance)
at every sample point.

*Sampling.* Every element is cut into slices of ``slice_length`` (default 10 cm; every element
length must be an even multiple of it), giving X(s) = σx(s), Y(s) = σy(s) at N = 275 points.
The transport is exact at every point; only the loss integrals are approximated.

*Loss model* (paper, eq. for b; k₁ = 0.02, k₂ = 100, r_p = 0.05 m, SI units as the data
sheet says)::

    b = 1 − k₁ ∫ (X + Y) ds − k₂ ∫ [((X − r_p)⁺)² + ((Y − r_p)⁺)²] ds,    x⁺ = max(x, 0),

integrated by composite Simpson's rule over the uniform grid (each element has an even number of
slices, so this is Simpson element by element and the jumps of σ″ at quad edges sit on panel
boundaries). ((·)⁺)² is C¹ but not C²: b and its gradient are continuous; second derivatives
jump only where a sample point has X = r_p exactly, which is harmless for gradients and for
IPOPT (exact Hessian from CasADi, discontinuous on that measure-zero set only). Accuracy, 10 cm
against 1 cm slices (tested): |Δh| = 1.2e-6 at the default, 2.0e-6 at the unsafe exact-spot
solution below; over 2000 ±20 % starts median 2.4e-7, 99 % below 3.5e-6, max 6.9e-6. The error
falls as about ℓ³ (the contact kink) and is dominated by the contact term.

*Range of b.* Both integrals are non-negative (Simpson's weights are positive), so b ≤ 1 always.
If the envelope stays inside the pipe (max X, Y ≤ r_p) the contact term vanishes and
b ≥ 1 − 2 k₁ r_p L = 1 − 2·0.02·0.05·27.4 = 0.9452. b < 0 (not a fraction any more: the
loss model then only says "catastrophic loss") happens only when the envelope exceeds r_p; it
does at the unsafe exact-spot solution below (b ≈ −3.2), and h reaches −2.5e5 at extreme
settings inside the bounds.

Knobs, cost, safety
-------------------
θᵢ = Gᵢ/G₀ᵢ, the gradient as a fraction of its default G₀ = [4, −4, 3, −3] T/m (data sheet), so
the default is θ = [1, 1, 1, 1] and ``Knob.scale = G₀ᵢ`` (physical gradient G = θ·scale in T/m).
Bounds from |G| ≤ 12 T/m: θ ∈ [−3, 3] for AQM1/AQM2 and [−4, 4] for XQM3/XQM4.

J = (σx − 0.025)² + (σy − 0.025)² at the end of the line [m²] (paper); h = b − 0.80 (paper,
no scaling). Diagnostics (``signals``): b, σx and σy at the end [m], and the two loss terms.

Gradient scale in these units (``exact`` at 2000 uniform ±20 % starts, seed 0; data sheet:
|∇J| ≈ 3e-3 to 3e-2, |∇h| ≈ 3e-2 to 4): |∇J| 10 %/50 %/90 % quantiles 2.4e-3 / 5.4e-3 /
1.3e-2 (range 1.0e-4 to 3.4e-2); |∇h| 3.0e-2 / 0.45 / 5.0 (range 1.2e-2 to 17; ≤ 9.4 at the
starts the paper keeps). So the data sheet's orders hold. With the paper's gains
(k ω_f = 0.4 /s, 2500 steps of 0.012 s = 30 s) the averaged descent speed k ω_f |∇J| moves θ by
about 0.4·5e-3·30 ≈ 0.06 (6 % of the default) in an episode at the median gradient, and tens of
percent at the largest.

Drift parameters (input ``p``; see :class:`cbf_tune.plant_api.LinearDrift` and ``SineDrift``)
----------------------------------------------------------------------------------------------
``dG_AQM1`` … ``dG_XQM4`` [1]: relative gradient error of each quad, applied gradient
G = θ G₀ (1 + dG) (nominal 0; e.g. a power-supply calibration drift). ``beam_scale`` [1]: factor
on the initial σ and σ' (emittance × beam_scale², nominal 1; e.g. a change at the diffuser).
Either moves the optimum in θ.

The paper's story, checked (asserted in ``tests/test_plant_prad.py``)
---------------------------------------------------------------------
The zero set of J is 2-dimensional (4 knobs, 2 targets) and runs through safe and unsafe
regions near the default, so *which* exact spot a descent finds depends on the method.

* Default θ = 1: spot σx × σy = 18.22 × 3.83 mm, b = 0.9784 (data sheet: 18.2 × 3.8 mm, 0.978),
  J = 4.94e-4 m², h = 0.178.
* The data sheet's unsafe point G = [4.87, −5.48, 3.72, −2.84] T/m has J = 3.5e-7 m² and
  b = −3.23; a minimum-norm Gauss–Newton polish moves it by ≤ 0.004 T/m to an exact spot
  (J < 1e-25) with b = −3.21. Its safe far-away point G = [−4.40, 2.91, −4.10, 7.02] T/m polishes
  the same way to an exact spot with b = 0.9906 (data sheet 0.991); constrained IPOPT from it
  also ends at an exact spot, G = [−4.006, 2.832, −3.686, 6.301] T/m, b = 0.9903.
* **Not reproduced: "plain descent from the default heads for that unsafe solution".**
  Unconstrained IPOPT from the default (``optimum(constrained=False)``) ends at an exact spot
  (J = 6e-13) that *is* unsafe, but elsewhere: G = [3.864, −4.950, 3.011, −3.114] T/m,
  b = 0.204. Plain gradient descent on the exact gradient (θ ← θ − ∇J, the flow classical ES
  averages to) reaches J < 1e-14 in 257 steps at G = [3.841, −4.197, 3.110, −3.300] T/m with
  b = 0.932: *safe*. (Other descents — scipy least-squares, BFGS, IPOPT in G or k units — end
  anywhere from b = −20 to 0.97.)
* Constrained IPOPT from the default reaches an exact spot with the constraint inactive:
  θ = [0.8796, 0.9845, 1.0043, 1.1322] (G = [3.519, −3.938, 3.013, −3.397] T/m), J = 9e-22,
  b = 0.983. From the first 100 kept ±20 % starts (seed 0) it does so every time (J < 1e-18,
  h ≥ 0.15 in all 100): in this surrogate the safe optimum is a perfect spot and the constraint
  only matters along the way.
* ±20 % uniform random starts (seed 0, 2000 draws): 1979 (99 %) have b ≥ 0.2 (the paper keeps
  only those), 1528 (76 %) are safe (b ≥ 0.8). From the first 100 kept starts, unconstrained
  IPOPT ends unsafe in 15 (b < 0 in 2), gradient descent in 23 (5 of the 78 safe starts end
  unsafe).
* The paper's experiment itself (``cbf_tune.SafeES`` / ``ClassicalES`` with
  ``es_defaults``, 2500 steps, noise-free, the default plus the first 100 kept starts of
  seed 0): 22 starts begin unsafe. Safe ES ends with none unsafe (the 22 recover to
  h ≈ 0.01, b ≈ 0.81); Classical ES ends with 19 unsafe (12 with b < 0.7) but lower cost,
  median J 2.65e-4 against 3.04e-4 m² (4.60e-4 at the start). The knobs move by a median
  |Δθ| = 0.027 in an episode. From the default the two coincide (J 4.94e-4 → 2.44e-4 m²,
  b = 0.976: the filter never acts there). So the paper's contrast — Safe ES safe, Classical
  ES better J but unsafe — holds over the random starts, not from the default.

Safe ES parameters (paper, "Simulated pRad Tuning"; M⁺ from "Implementation")
-----------------------------------------------------------------------------
dt = 0.012 s, a = 0.005, k = 0.04, ω_f = 10, ω = 5, 7, 11, 13 rad/s, c = 1, M⁺ = 1e4, 2500
steps. ``warmup_steps = 300``: the paper warms up with k = 0 for 1–3 periods of the dither; the
slowest period is 2π/5 s = 105 steps, so 300 steps (3.6 s) are 2.9 periods and 36 filter time
constants 1/ω_f, enough for G_J, η_J, G_h, η_h to settle.

Cost (2-core machine, median of repeats): the CasADi SX call itself takes about 30 µs for
J, h (5463 instructions) and 74 µs with the exact Jacobian (15383), per setting single or
batched; :meth:`values` and :meth:`exact` through the base class take about 67 and 125 µs
single. Graph build (model, Jacobian, envelope) about 0.2 s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar, Literal

import numpy as np

from cbf_tune.errors import ParameterError
from cbf_tune.plant_api import CasadiPlant, DriftFn, Knob, SignalInfo

__all__ = [
    "BRHO",
    "ELEMENTS",
    "G0",
    "PRadPlant",
    "quad_cs",
    "rigidity",
    "series_terms",
]

#: Proton rest energy [MeV] (data sheet, "Constants").
PROTON_MC2 = 938.272
#: Kinetic energy of the pRad beam [MeV].
KINETIC_ENERGY = 800.0
#: c in the units of Bρ [T·m] = p [MeV/c] / (c / 1e6): 299.792458.
MEV_PER_TM = 299.792458


def rigidity(kinetic_mev: float, rest_mev: float) -> float:
    """Magnetic rigidity Bρ [T·m] = p / 299.792458 with p = sqrt(T² + 2 T mc²) [MeV/c].

    Parameters
    ----------
    kinetic_mev : float
        Kinetic energy T [MeV].
    rest_mev : float
        Rest energy mc² [MeV].
    """
    return math.sqrt(kinetic_mev**2 + 2.0 * kinetic_mev * rest_mev) / MEV_PER_TM


#: Bρ of 800 MeV protons [T·m] (= 4.8810).
BRHO = rigidity(KINETIC_ENERGY, PROTON_MC2)

#: Default gradients [T/m] of AQM1, AQM2, XQM3, XQM4 (data sheet).
G0 = (4.0, -4.0, 3.0, -3.0)
#: Largest |G| of the power supplies [T/m] (data sheet).
G_MAX = 12.0
#: Lattice: (name, length [m], knob index of a quad or None for a drift) (data sheet).
ELEMENTS: tuple[tuple[str, float, int | None], ...] = (
    ("D1", 3.0, None),
    ("AQM1", 0.6, 0),
    ("D2", 2.0, None),
    ("AQM2", 0.6, 1),
    ("D3", 10.0, None),
    ("XQM3", 0.6, 2),
    ("D4", 2.0, None),
    ("XQM4", 0.6, 3),
    ("D5", 8.0, None),
)
LINE_LENGTH = sum(length for _, length, _ in ELEMENTS)

SIGMA0 = 1.0e-3  #: initial rms size [m], both planes (data sheet)
SIGMAP0 = 2.0e-3  #: initial rms divergence [rad], both planes, uncorrelated (data sheet)
K1 = 0.02  #: linear (halo) loss coefficient [1/m²] (paper)
K2 = 100.0  #: pipe-contact loss coefficient [1/m³] (paper)
R_PIPE = 0.05  #: beam pipe radius r_p [m] (data sheet)
TARGET = 0.025  #: target rms spot size [m] at the end (paper)
B_MIN = 0.80  #: safe where b ≥ B_MIN (paper: h = b − 0.80)

#: Truncation target of the quad series, relative to C ≈ 1 (under a tenth of ulp(1.0) = 2.2e-16).
SERIES_TOL = 1e-17
#: Largest |k| [1/m²] for which the series is guaranteed to ``SERIES_TOL``: twice the strength
#: of the strongest allowed gradient (room for a gradient drift of up to +100 %).
K_SERIES_MAX = 2.0 * G_MAX / BRHO


def series_terms(u_max: float, tol: float = SERIES_TOL) -> int:
    """Number of terms N (n = 0..N−1) of C = Σ(−u)ⁿ/(2n)! so the first omitted term is ≤ tol.

    For |u| < 1 the terms of both series decrease monotonically, so the alternating series'
    truncation error is bounded by the first omitted term |u|ᴺ/(2N)! (and |u|ᴺ/(2N+1)! for S/ℓ,
    smaller still).

    Parameters
    ----------
    u_max : float
        Largest |u| = |k| ℓ² the series is used for (must be < 1 for the bound above).
    tol : float
        Bound on the first omitted term.
    """
    if not 0.0 <= u_max < 1.0:
        raise ParameterError(f"series bound assumes |u| < 1, got u_max = {u_max!r}")
    n = 1
    while u_max**n / math.factorial(2 * n) > tol:
        n += 1
    return n


def quad_cs(k: Any, length: float, n_terms: int) -> tuple[Any, Any]:
    """C and S of a thick quad slice by the data sheet's series (Horner), smooth through k = 0.

    Works on floats, numpy arrays and CasADi symbols alike.

    Parameters
    ----------
    k : float or array or casadi.SX
        Strength [1/m²] (> 0 focusing in the plane, < 0 defocusing).
    length : float
        Slice length ℓ [m].
    n_terms : int
        Number of series terms (see :func:`series_terms`).

    Returns
    -------
    C : like k
        C = Σₙ (−u)ⁿ/(2n)!, u = k ℓ² (dimensionless).
    S : like k
        S = ℓ Σₙ (−u)ⁿ/(2n+1)! [m].
    """
    x = -k * length**2
    c = 1.0 / math.factorial(2 * (n_terms - 1))
    s = 1.0 / math.factorial(2 * (n_terms - 1) + 1)
    for n in range(n_terms - 2, -1, -1):
        c = c * x + 1.0 / math.factorial(2 * n)
        s = s * x + 1.0 / math.factorial(2 * n + 1)
    return c, s * length


def _slices(slice_length: float) -> list[int]:
    """Slices per element; each element length must be an even multiple of ``slice_length``."""
    counts = []
    for name, length, _ in ELEMENTS:
        n = round(length / slice_length)
        if n < 2 or n % 2 or abs(n * slice_length - length) > 1e-9 * length:
            raise ParameterError(
                f"slice_length = {slice_length!r} m must divide every element into an even "
                f"number of slices for Simpson's rule ({name} is {length} m); use e.g. 0.1, "
                f"0.05, 0.02 or 0.01"
            )
        counts.append(n)
    return counts


def _line(theta: Any, p: Any, slice_length: float) -> dict[str, Any]:
    """CasADi expressions of the envelope, the loss integrals and the end sizes.

    Built with vector operations (``cumsum``, element-wise ``sqrt``/``fmax``) so that the
    graph is assembled in C++ rather than one Python call per sample point.

    Parameters
    ----------
    theta : casadi.SX, shape (4,)
        Gradients as fractions of G₀.
    p : casadi.SX, shape (5,)
        Drift parameters (dG₁..dG₄ relative gradient errors, beam_scale).
    slice_length : float
        Sample spacing ℓ [m].

    Returns
    -------
    dict
        ``X``, ``Y``: σx, σy [m] at the N sample points (SX column vectors); ``halo`` =
        k₁∫(X+Y)ds and ``contact`` = k₂∫[((X−r_p)⁺)² + ((Y−r_p)⁺)²]ds (dimensionless);
        ``sigma_x``, ``sigma_y``: sizes at the end [m].
    """
    import casadi as ca

    counts = _slices(slice_length)
    n_terms = series_terms(K_SERIES_MAX * slice_length**2)
    k = theta * ca.DM(G0) * (1.0 + p[0:4]) / BRHO  # x-plane strengths [1/m²]
    a0 = (p[4] * SIGMA0) ** 2
    c0 = (p[4] * SIGMAP0) ** 2
    sizes = []
    for sign in (1.0, -1.0):
        a, b, c = a0, ca.SX(0.0), c0  # Σ11 [m²], Σ12 [m·rad], Σ22 [rad²]
        s11 = [a]  # Σ11 at every sample point
        for (_, length, iq), n in zip(ELEMENTS, counts):
            ell = length / n
            if iq is None:
                # Exact drift: Σ11(l) = Σ11 + 2 Σ12 l + Σ22 l². The interior samples l = jℓ by
                # forward differences, two cumulative sums (2 additions per sample instead of
                # 2 multiply-adds; the rounding error grows to at most ~n·eps·max Σ11, under
                # 1e-13·max Σ11 for n ≤ 1000); the element end in closed form, so nothing
                # accumulates into the next element.
                d0 = 2.0 * ell * b + ell * ell * c
                dd = 2.0 * ell * ell * c
                diffs = ca.cumsum(ca.vertcat(d0, ca.repmat(dd, n - 2, 1)))
                s11.append(ca.cumsum(ca.vertcat(a, diffs))[1:])
                a, b = a + length * (2.0 * b + length * c), b + length * c
                s11.append(a)
            else:
                kk = sign * k[iq]
                C, S = quad_cs(kk, ell, n_terms)
                # Σ' = R Σ Rᵀ with R = [[C, S], [−k S, C]]; coefficients once per quad
                cc, ss, cs = C * C, S * S, C * S
                ks = kk * S
                m11, m12, m13 = cc, 2.0 * cs, ss
                m21, m22, m23 = -ks * C, cc - ks * S, cs
                m31, m32, m33 = ks * ks, -2.0 * ks * C, cc
                for _ in range(n):
                    a, b, c = (
                        m11 * a + m12 * b + m13 * c,
                        m21 * a + m22 * b + m23 * c,
                        m31 * a + m32 * b + m33 * c,
                    )
                    s11.append(a)
        sizes.append(ca.sqrt(ca.vertcat(*s11)))
    X, Y = sizes
    halo = X + Y
    contact = ca.fmax(X - R_PIPE, 0.0) ** 2 + ca.fmax(Y - R_PIPE, 0.0) ** 2

    def simpson(f: Any) -> Any:
        # composite Simpson on the uniform grid: ℓ/3 [f₀ + 4 Σ f_odd + 2 Σ f_even,inner + f_N]
        odd = ca.sum1(f[1:-1:2])
        even = ca.sum1(f[2:-1:2])
        return slice_length / 3.0 * (f[0] + f[-1] + 4.0 * odd + 2.0 * even)

    return {
        "X": X,
        "Y": Y,
        "halo": K1 * simpson(halo),
        "contact": K2 * simpson(contact),
        "sigma_x": X[-1],
        "sigma_y": Y[-1],
    }


_SIGNALS = (
    SignalInfo("b", "1", "fraction of beam remaining (paper's loss model)"),
    SignalInfo("sigma_x", "m", "rms horizontal size at the end"),
    SignalInfo("sigma_y", "m", "rms vertical size at the end"),
    SignalInfo("loss_halo", "1", "k₁ ∫ (X + Y) ds"),
    SignalInfo("loss_contact", "1", "k₂ ∫ [((X − r_p)⁺)² + ((Y − r_p)⁺)²] ds"),
)
#: Nominal drift parameters: no gradient errors, nominal beam size.
_DRIFT_NOMINAL = np.array([0.0, 0.0, 0.0, 0.0, 1.0])
_DRIFT_NOMINAL.flags.writeable = False


class PRadPlant(CasadiPlant):
    """pRad Line C surrogate: 4 quads (θᵢ = Gᵢ/G₀ᵢ), J = spot error [m²], h = b − 0.80.

    Parameters
    ----------
    slice_length : float
        Sample spacing [m] of the envelope and the Simpson integrals (default 0.1; every element
        length must be an even multiple of it). Smaller is more accurate and slower.
    drift, noise_J, noise_h, n_average, out_of_bounds, seed
        See :class:`cbf_tune.plant_api.CasadiPlant`. Drift parameters: :attr:`drift_info`.
    """

    name: ClassVar[str] = "prad"
    #: Model version (see :attr:`cbf_tune.Plant.version`): change it when the model changes.
    version: ClassVar[str] = "1"
    title: ClassVar[str] = "pRad Line C (800 MeV p): 4 quads, 2.5 cm spot, beam remaining ≥ 80 %"
    es_defaults: ClassVar[dict[str, Any]] = {
        "dt": 0.012,
        "a": 0.005,
        "k": 0.04,
        "omega_f": 10.0,
        "omegas": (5.0, 7.0, 11.0, 13.0),
        "c": 1.0,
        "m_plus": 1e4,
        "warmup_steps": 300,
        "steps": 2500,
    }

    knobs = tuple(
        Knob(
            name,
            "1",
            1.0,
            -G_MAX / abs(g),
            G_MAX / abs(g),
            f"{name} gradient as a fraction of its default {g:g} T/m "
            f"({'focusing' if g > 0 else 'defocusing'} in x)",
            scale=g,
            physical_unit="T/m",
        )
        for name, g in zip(("AQM1", "AQM2", "XQM3", "XQM4"), G0)
    )
    cost = SignalInfo("J", "m^2", "(σx − 25 mm)² + (σy − 25 mm)² at the end of Line C")
    safety = (SignalInfo("h", "1", "beam remaining b − 0.80 (safe where b ≥ 80 %)"),)
    drift_info = (
        *(
            SignalInfo(f"dG_{nm}", "1", f"relative gradient error of {nm}: G = θ G₀ (1 + dG)")
            for nm in ("AQM1", "AQM2", "XQM3", "XQM4")
        ),
        SignalInfo("beam_scale", "1", "factor on the initial σ and σ' (emittance × scale²)"),
    )

    def __init__(
        self,
        *,
        slice_length: float = 0.1,
        drift: DriftFn | str | None = None,
        noise_J: float = 0.0,
        noise_h: float | Sequence[float] = 0.0,
        n_average: int = 1,
        out_of_bounds: Literal["raise", "clip"] = "raise",
        seed: int | np.random.Generator | None = None,
    ) -> None:
        try:
            ell = float(slice_length)
        except (TypeError, ValueError) as exc:
            raise ParameterError(
                f"slice_length must be a number [m], got {slice_length!r}"
            ) from exc
        if not math.isfinite(ell) or ell <= 0:
            raise ParameterError(f"slice_length must be a finite length > 0 [m], got {ell!r}")
        _slices(ell)
        self.slice_length = ell
        super().__init__(
            drift=drift,
            noise_J=noise_J,
            noise_h=noise_h,
            n_average=n_average,
            out_of_bounds=out_of_bounds,
            seed=seed,
        )

    @property
    def signal_info(self) -> tuple[SignalInfo, ...]:
        return _SIGNALS  # one constant tuple, not rebuilt on every call

    @property
    def drift_nominal(self) -> np.ndarray:
        return _DRIFT_NOMINAL.copy()

    @property
    def s(self) -> np.ndarray:
        """Sample positions [m] along the line, shape (N,)."""
        return np.linspace(0.0, LINE_LENGTH, sum(_slices(self.slice_length)) + 1)

    def _model_key(self) -> tuple[Any, ...]:
        return (type(self).__qualname__, self.slice_length)

    def _symbols(self) -> tuple[Any, Any]:
        import casadi as ca

        return ca.SX.sym("theta", 4), ca.SX.sym("p", 5)

    def _build_model(self) -> Any:
        import casadi as ca

        th, p = self._symbols()
        ln = _line(th, p, self.slice_length)
        b = 1.0 - ln["halo"] - ln["contact"]
        sx, sy = ln["sigma_x"], ln["sigma_y"]
        J = (sx - TARGET) ** 2 + (sy - TARGET) ** 2
        h = b - B_MIN
        sig = ca.vertcat(b, sx, sy, ln["halo"], ln["contact"])
        return ca.Function("prad", [th, p], [J, h, sig], ["theta", "p"], ["J", "h", "signals"])

    def _build_envelope(self) -> tuple[Any, np.ndarray, np.ndarray]:
        import casadi as ca

        th, p = self._symbols()
        ln = _line(th, p, self.slice_length)
        f = ca.Function(
            "prad_envelope",
            [th, p],
            [ln["X"], ln["Y"]],
            ["theta", "p"],
            ["sigma_x", "sigma_y"],
        )
        s = self.s
        return f, s, np.full(s.shape, R_PIPE)

    def random_starts(
        self,
        count: int,
        *,
        rng: int | np.random.Generator | None = None,
        spread: float = 0.2,
        min_beam: float = 0.2,
    ) -> np.ndarray:
        """The paper's episode starts: default·(1 ± spread) uniformly, kept where b ≥ ``min_beam``.

        Each knob is drawn uniformly in θᵢ ∈ [1 − spread, 1 + spread] (default 1, so ±20 % of the
        gradient); draws with beam remaining below ``min_beam`` (paper: 20 %, "so that we do not
        assume we start the simulation in an unrealistic initial condition") are rejected and
        redrawn. About 99 % of ±20 % draws are kept, so this costs one batched evaluation.

        Parameters
        ----------
        count : int
            Number of starts.
        rng : int or numpy.random.Generator, optional
            Seed or generator of the draws (reproducible for a given seed).
        spread : float
            Relative half-width of the box around the default, in [0, 1] (0: the default).
        min_beam : float
            Smallest accepted beam remaining b (dimensionless).

        Returns
        -------
        ndarray, shape (count, 4)
            Settings in knob units, inside the knob bounds.
        """
        if int(count) != count or count < 1:
            raise ParameterError(f"count must be an integer >= 1, got {count!r}")
        if not 0.0 <= float(spread) <= 1.0:
            raise ParameterError(f"spread must be in [0, 1], got {spread!r}")
        if not float(min_beam) < 1.0:
            raise ParameterError(f"min_beam must be below 1 (b ≤ 1 always), got {min_beam!r}")
        g = np.random.default_rng(rng)
        d = self.default
        out: list[np.ndarray] = []
        have = 0
        for _ in range(100):
            draw = d * (1.0 + spread * g.uniform(-1.0, 1.0, (max(2 * int(count), 16), self.n)))
            draw = np.clip(draw, self.lower, self.upper)
            b = self.values(draw)[2]["b"]
            ok = draw[b >= min_beam]
            out.append(ok)
            have += ok.shape[0]
            if have >= count:
                return np.concatenate(out)[: int(count)]
        raise ParameterError(
            f"fewer than {count} starts with b >= {min_beam} in 100 batches of draws at "
            f"spread {spread}; lower min_beam or spread"
        )

    def _envelope_elements(self) -> list[tuple[str, float, float, str]]:
        out = []
        pos = 0.0
        for name, length, iq in ELEMENTS:
            if iq is not None:
                out.append((name, pos, pos + length, "quad"))
            pos += length
        return out

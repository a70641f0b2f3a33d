"""LANSCE 750 keV H⁻ LEBT with space charge: 6 quadrupoles, rms envelope surrogate.

A **surrogate** of the paper's HPSim simulation ("Simulated LEBT Tuning"): the rms
envelope of a 15 mA, 750 keV H⁻ beam with linear space charge, from the buncher TBDB02 to the
entrance of the drift-tube linac (DTL), 6.6905 m, through the LANSCE Line-B/TD lattice of
HPSim's public beamline database. Six quadrupoles are the knobs (the paper's channels
TBQL005V01 … V04, TBQL006V03, TBQL006V04). A simple envelope model describes this LEBT only
roughly (space charge, bunching, halo): the numbers below are those of the surrogate.

Sources
-------
=====  ========================================================================================
[DS]   /work/shared/plants-datasheet.md, "Constants" and "LEBT with space charge".
[DB]   HPSim's LANSCE database, github.com/apphys/hpsim ``db/sql/tbtd.sql`` (tables ``drift``,
       ``quad``, ``quad_family``, ``dipole``, ``caperture``, ``diagnostics``, ``steerer``,
       ``spch_comp``; elements in ``view_index`` order 51 … 107).
[HP]   HPSim ``src/simulation/inc/simulation_kernel.cu`` (quad kick uses ``gradient·charge``)
       and the example ``pytest/sim-lbeg.py`` (H⁻ beam at TBDB02: mass 939.294 MeV,
       charge −1, 15 mA, Twiss of [DS]).
[P]    the paper: J, h, w_J, w_h and the Safe ES parameters.
=====  ========================================================================================

Beam
----
750 keV H⁻, mc² = 939.294 MeV [DS, HP]: p = √(T² + 2T mc²) = 37.5434 MeV/c, βγ = 0.039970,
Bρ = p/299.792458 = 0.125231 T·m (computed; [DS] 0.12523). I₀ = 4π ε₀ c·mc²/e = 3.1331e7 A,
generalized perveance K = 2I/(I₀ (βγ)³) = 1.4995e-5 at 15 mA [DS ≈ 1.50e-5]. At TBDB02 [DS]:
αx = 0.095, βx = 0.47 m, εx = 5.45 mm·mrad; αy = −0.102, βy = 0.60 m, εy = 4.19 mm·mrad (rms,
geometric), so σ₀ = √(βε) = (1.6004, 1.5856) mm, σ₀' = −α√(ε/β) = (−0.3235, +0.2695) mrad.
Space charge left after neutralization [DB ``spch_comp``, DS]: f = 0.26 from TBDB02 (the
0.26 region starts after TBEM03, upstream of TBDB02) to TBEM04 (s = 2.9135 m), 0.40 after
(unchanged at TDEM01; f = 1 only inside the DTL, beyond this model).

Lattice [DB] (s at the element entrance; lengths in m; bend as a drift [DS])
-----------------------------------------------------------------------------
=======  ===========  =========  =====================================================
s [m]    element      length     notes (a row of several drifts: then their other lengths)
=======  ===========  =========  =====================================================
0.0000   TBDB02                  buncher, start of the model (bunchers ignored [DS])
0.0000   TBDR31       0.20557    TBBA04 (10 mm collimator, [DB] "in") at its exit: left
                                 out as [DS] lists only TDBA01 and the DTL; it is upstream
                                 of every quad, a knob-independent factor 0.9933 on b
0.2056   TBDR32       0.15208    then steerer TBSM05 (s = 0.3577)
0.3577   TBDR33 …34   0.07395    then 0.05286 (TBEM03COL between)
0.4845   TBQL005V01   0.1034     knob, stored G = +0.2080 T/m
0.5879   TBDR35       0.07273
0.6606   TBQL005V02   0.1034     knob, −2.9246 T/m
0.7640   TBDR36       0.07679
0.8408   TBQL005V03   0.1034     knob, +4.8542 T/m
0.9442   TBDR37       0.07679
1.0210   TBQL005V04   0.1034     knob, −2.4535 T/m
1.1244   TBDR38 …41   0.06018    then 0.79308, 0.79308, 0.14283 (slit TBFJ02 out; TBSM06)
2.9135   TBEM04                  f: 0.26 → 0.40
2.9135   TBDR42       0.04748
2.9610   TBQL006V01   0.1034     fixed, +0.8787 T/m
3.0644   TBDR43       0.07679
3.1412   TBQL006V02   0.1034     fixed, −2.9887 T/m
3.2446   TBDR44 …46   0.0421     then 0.08793, 0.06018 (TBEM04COL; slit TBFJ03 out)
3.4348   TBQL006V03   0.1034     knob, +3.7922 T/m
3.5382   TBDR47       0.07273
3.6110   TBQL006V04   0.1034     knob, −1.8338 T/m
3.7144   TBDR48 …49   0.14425    then 0.29965 (TBSM07)
4.1583   TDBM01       0.25717    9° bend, ρ = 1.6372 m × 0.15708 rad, as a drift [DS]
4.4154   TDDR01       0.15835
4.5738   TDBA01                  10 mm aperture
4.5738   TDDR02 …09   0.30645    then 4 × 0.02, 0.36877, 0.11462, 0.08405
                                 (TDDB01, TDSM01, TDEM01)
5.5277   TDQL001V01   0.1028     fixed, −2.5057 T/m
5.6305   TDDR10       0.07717
5.7076   TDQL001V02   0.10278    fixed, +4.6597 T/m ([DB] length; [DS] rounds to 0.1028)
5.8104   TDDR11       0.19756
6.0080   TDQL001V03   0.1028     fixed, −5.9416 T/m
6.1108   TDDR12       0.07846
6.1892   TDQL001V04   0.1028     fixed, +5.2774 T/m
6.2920   TDDR13 …14   0.04219    then 0.35632 ([DB] gives TDDR14 a 10 mm bore; see Transmission)
6.6905   DTL                     DTL entrance, 10 mm aperture; J is read here
=======  ===========  =========  =====================================================

Every number is from [DB] (drift ``length_model``, quad ``length_model`` and
``gradient_model``, dipole ``rho_model·angle_model``); nothing in the lattice is assumed
except the omissions stated. Check: the lengths add up to 6.6905 m [DS 6.69 m]; the steerers
TBSM04/05/06 of the steering plant sit at −0.7575, 0.3577, 2.7707 m here, i.e. at 0, 1.115,
3.528 m from TBSM04 as [DS] gives for that plant.

Optics and sign convention
--------------------------
G is the stored gradient in the magnet's own polarity [DB]. HPSim kicks with
``gradient·charge`` [HP]; for H⁻ (q = −e) k_x = qG/p = −G/Bρ and k_y = −k_x, so a positive
stored gradient defocuses H⁻ in x. (The opposite sign would give another beam, a DTL spot of
0.763 × 1.142 mm instead of 1.435 × 0.683 mm, b₀ = 0.920.) k_x in 1/m², constant inside a quad
(hard edge, effective length [DB]).

Envelope equations and integration
----------------------------------
Per plane [DS], in rms form (the KV equation X'' + kX − 2K/(X+Y) − E²/X³ = 0 with X = 2σ,
E = 4ε becomes exactly this):

    σx'' + kx σx − f K / (2(σx + σy)) − εx²/σx³ = 0,   same for y with ky = −kx.

It is integrated in its equivalent second-moment form (σ² = ⟨x²⟩, linear space-charge force
x'' = −kx + λx with λ = fK/(2σx(σx+σy)); ε² = ⟨x²⟩⟨x'²⟩ − ⟨xx'⟩² is an invariant) by
fixed-step **integrating-factor (Lawson) RK4**: the linear optics of each step is applied
exactly as beam-matrix transport Σ → R Σ Rᵀ with [DS]'s thick-quad matrix, and classical RK4
integrates the space-charge term in that frame. The state carried is (⟨x²⟩, ⟨xx'⟩) per plane;
⟨x'²⟩ = (ε² + ⟨xx'⟩²)/⟨x²⟩ is taken from the invariant at the start of every step (a projection
onto ε = const). Steps are ≤ 1 cm (706 steps), cut at every element edge and aperture station.
Why not plain RK4 on the equation as written, as [DS] suggests: inside the ±15 % bounds some
settings form waists of σ* ≈ 0.1 mm whose length β* = σ*²/ε ≈ 2 mm is not resolved by 1 cm
steps of the ε²/σ³ term. Measured with plain RK4 at 1 cm against the same scheme at 2 mm on
300 random in-bounds settings: relative error in J median 1.1e-5, 99th percentile 50, worst
1.7e8; at ±10 % starts median 2.6e-6, worst 3.8. The scheme used here, against its own 2.5 mm
run on 400 random in-bounds settings: median 1e-9, worst 6.7e-5 (J) and 6.5e-5 (h); at the
default and three random settings J, h agree with cvodes (reltol 1e-12) and with the
independent DOP853 baseline to ≤ 4e-9 (J, relative) and ≤ 1.2e-8 (h). With ``step=0.02``:
1.1e-8 at the default, worst 3.8e-4 in bounds. Without space charge it is exact (drift formula and
R Σ Rᵀ to rounding, tested). The projection removes a rounding random walk of ε in strongly
correlated beams that made J noisy at 1.5e-13 relative (now 5e-15), enough to spoil central
differences at check_plant's step; it also halves the sensitivity state.

Transmission, and where it is evaluated
---------------------------------------
[DS]: b = Π over apertures of T = 1 − 0.9 exp(−r²/s²) − 0.1 exp(−r²/(6.25 s²)),
s² = σx² + σy² at the aperture. Apertures: TDBA01 (r = 10 mm, s = 4.5738 m), the DTL entrance
(10 mm, s = 6.6905 m), and "25.4 mm throughout", discretized as pipe stations every
``station_spacing`` = 0.2 m (s = 0.2, 0.4, …, 6.6 m: 33 stations). The spacing is a free
parameter of the loss model (the pipe becomes one aperture per ℓ of length); 0.2 m reproduces
[DS]'s nominal b ≈ 0.93 and "a quarter unsafe" together. Measured (2000 ±10 % starts, seed
2024): ℓ = 0.1 m: b₀ = 0.858, 67 % unsafe; 0.2 m: 0.921, 26 %; 0.25 m: 0.934, 18 %; 0.3 m:
0.944, 12 %; 0.5 m: 0.960, 5 %; no pipe stations: 0.989, 0.6 %. (One station at the exit of
every drift and quad, HPSim's own aperture checks, gave b₀ = 0.874 and about half unsafe in a
prototype.) At nominal: b = 0.92128 = 0.93108 (pipe) × 0.98965 (TDBA01) × 0.99982 (DTL).

Cost and safety, units
----------------------
J = w_J (σx² + σy²) at the DTL entrance with **σ in cm**, w_J = 50 [P];
h = w_h (b − 0.80), w_h = 100 [P]. Nominal: σ = 1.4352 × 0.6832 mm, J = 1.2633, h = 12.128.
Why cm: [P] wants J and h of order 10; mm gives J = 126 and cm 1.26, neither. With mm the
paper's gains are unstable here (classical ES from the default hits the knob bounds after 38
steps, |G_J| reaches 2.8e4, and after 4000 steps sits in a corner with b = 0.06); with cm it
descends smoothly (J 1.26 → 0.93 in 4000 steps, b 0.918). HPSim's own length unit is the cm
([HP] ``set_dc`` takes β in cm), the likely unit of [P]'s σ; the surrogate's spot at the DTL
is smaller than HPSim's must have been for J ≈ 10.

Knobs
-----
θ is the quad setpoint in the channel's DVM units [DB ``epics_channel``], G = 0.089151 θ T/m
(``Knob.scale``): HPSim's calibration G = 0.01(a1|V| + a2 V²)/l_eff_cal for the TBQL05/06
families (a1 = 8.9151, a2 = −0.003024, l_eff_cal = 1) without its small quadratic term, so the
map is linear. Defaults θ₀ = G/0.089151 = (2.3332, −32.805, 54.449, −27.521, 42.537, −20.569)
reproduce the stored gradients exactly; the database's readbacks (2.335, −33.178, 55.494,
−27.783, 43.169, −20.715) differ from them by the dropped a2 term (≤ 1.9 %). Bounds: θ₀ ±
15 % |θ₀| [DS]. Measured beyond: TBQL006V03 alone at +30 % drives σ to 19.7 mm in the
25.4 mm pipe (b = 0.35); two and three times the step from the default to the unconstrained
optimum give b = 0.22 and 0.004.
Why DVM: a = 0.1 [P] is then 0.0089 T/m, a 0.2 – 4 % dither of each knob. In T/m the dither
would be 48 % of TBQL005V01 (0.208 T/m) and wider than its ±15 % range; as a fraction of the
default it would be a 10 % dither against ±15 % bounds. Measured gradients in DVM units: at
the default |∇J| = 0.248, |∇h| = 1.08; at ±10 % starts (500, seed 2024) |∇J| 0.21 / 0.38 /
0.79 and |∇h| 1.8 / 5.1 / 11.5 (10th / 50th / 90th percentile). With k ω_f = 0.5 s⁻¹ the
parameter speed k ω_f |∇J| ≈ 0.2 DVM/s is well below the dither speed a ω = 0.5 – 1.9 DVM/s
(averaging holds), and 100 s moves θ by O(10) DVM, the size of the ±15 % ranges.

ES defaults
-----------
[P]: dt = 0.005, a = 0.1, k = 0.05, ω_f = 10, ω = 5, 7, 11, 13, 17, 19, c = 1, M⁺ = 1e4.
``warmup_steps`` = 503: two periods of the slowest dither (2 · 2π/5 s / 0.005 s).
``steps`` = 20 000 (100 s). Measured (8 episodes, the default and 7 safe ±10 % starts,
seed 7, classical ES = Safe ES without the filter): in 20 000 steps J falls from the start by
about half (default: 1.263 → 0.690, b 0.921 → 0.854); the two starts near the barrier
(b₀ = 0.825, 0.804) have classical ES at b = 0.780, 0.715 after 20 000 steps (0.759, 0.697
after 100 000) while Safe ES holds b = 0.801 (min 0.789); in the other six neither crosses
the barrier within 100 000 steps (the filter stays off). Exact-gradient descent at the ES
rate from the default crosses b = 0.8 only after ≈ 120 000 steps.

Drift parameters (``p``, nominal in brackets)
---------------------------------------------
current_scale [1] (I/15 mA), f_before_TBEM04 [0.26], f_after_TBEM04 [0.40] (f·I is what
enters: K·f·current_scale), offset_<channel> [0 DVM] (applied setting θ + offset: a power
supply or calibration drift). Use :class:`cbf_tune.LinearDrift` / :class:`SineDrift`.

Signals
-------
b, sigma_x, sigma_y [mm] at the DTL entrance, and the factors b_pipe, b_TDBA01, b_DTL of b.

Checks (``tests/test_plant_lebt.py``; story numbers by ``optimum`` and batched ``values``)
-------------------------------------------------------------------------------------------
* nominal b = 0.9213 [DS ≈ 0.93], h = 12.13, J = 1.2633;
* minimizing J alone, IPOPT within the bounds from the default: J = 0.5083, b = 0.7277 (27 %
  lost, > 20 %), TBQL005V01, V04 and TBQL006V04 at +15 %, V02 at −15 %, V03 at −12.1 %,
  TBQL006V03 at +7.8 %; exact-gradient descent (θ' = −k ω_f ∇J) reaches b < 0.8 after
  ≈ 120 000 steps and b = 0.750 after 200 000 (J = 0.518);
* ±10 % random detuning (``random_starts(2000, spread=0.1)``): 24.1 % unsafe with rng = 0,
  24.1–26.1 % over four draws [DS "about a quarter"];
* IPOPT constrained optimum from the default: J = 0.5259 with b = 0.8000 (on the barrier),
  the same bound pattern with TBQL005V03 at −9.3 %: ignoring safety buys only 3.3 % in J for
  7.2 % of the beam.

Performance
-----------
The graph is CasADi MX: the step is an SX function ``mapaccum``-ed over the 706 steps. The base
class compiles J, h and the envelope to C once into a disk cache (:mod:`cbf_tune.core.codegen`:
``CBF_TUNE_CACHE``, ``CBF_TUNE_JIT=0`` for the virtual machine); the exact Jacobian here is a
forward-sensitivity pass (S = ∂x/∂θ carried with the exact step Jacobian), compiled the same
way at -O2, instead of the base class's one reverse sweep per output. :meth:`LEBTPlant._graphs`
swaps it into the base's ``eval_jac`` slot (a work-around: the base class has no hook for a
plant's own Jacobian). IPOPT (``optimum``) keeps the symbolic graph: ≈ 3 s a solve, its
Hessian running in the virtual machine. Measured on this 2-core machine with other jobs
running (``comparisons/bench_plants.py``'s best-of timing, µs): ``values`` 111, ``exact``
419; per point of a B = 100 batch 92 (0.83× single) and 380 (0.91×); the CasADi calls alone
(``Function.buffer``) 90 and 378; build in a fresh process 2.1 s with an empty cache (four
libraries compiled), 0.6 s from the cache. With ``step=0.02`` (accuracy above): ``values``
69, ``exact`` 241. The numpy/scipy baseline takes 5.3e4 µs for J, h (476×) and 6.9e5 µs with
its finite-difference Jacobian (1660×). A batch costs nearly as much per point as one call:
the compiled call dominates (≈ 130 ns per step, latency-bound on its square roots and
divisions) and ``Function.map`` runs the points serially.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Mapping, Sequence
from functools import cached_property
from typing import Any, ClassVar, Literal

import numpy as np

from cbf_tune.core.codegen import jit_enabled
from cbf_tune.errors import ParameterError, UnknownNameError
from cbf_tune.plant_api import CasadiPlant, Knob, SignalInfo

from .lebt_lattice import (
    B_MIN,
    BRHO,
    CHANNELS,
    CURRENT_A,
    DETUNE_BOUND,
    DVM_TO_T_PER_M,
    EMIT_X,
    EMIT_Y,
    F_AFTER_TBEM04,
    F_BEFORE_TBEM04,
    FIXED_QUADS,
    J_LENGTH_UNIT,
    LATTICE,
    LINE_LENGTH,
    PERVEANCE,
    R_PIPE,
    TUNED_GRADIENTS,
    W_H,
    W_J,
    Element,
    Grid,
    beam_rigidity,
    build_grid,
    generalized_perveance,
    initial_envelope,
    initial_moments,
    transmission,
)

__all__ = [
    "BRHO",
    "CHANNELS",
    "DVM_TO_T_PER_M",
    "LATTICE",
    "PERVEANCE",
    "Element",
    "LEBTPlant",
    "beam_rigidity",
    "generalized_perveance",
    "initial_envelope",
    "initial_moments",
    "transmission",
]


# ----------------------------------------------------------------------------- the plant
def _knobs() -> tuple[Knob, ...]:
    knobs = []
    for ch, g in zip(CHANNELS, TUNED_GRADIENTS):
        d = g / DVM_TO_T_PER_M
        lo, hi = sorted((d * (1 - DETUNE_BOUND), d * (1 + DETUNE_BOUND)))
        knobs.append(
            Knob(
                ch,
                "DVM",
                d,
                lo,
                hi,
                f"quad {ch} setpoint (stored G = {g:.4f} T/m), ±{DETUNE_BOUND:.0%} allowed",
                scale=DVM_TO_T_PER_M,
                physical_unit="T/m",
            )
        )
    return tuple(knobs)


class LEBTPlant(CasadiPlant):
    """750 keV H⁻ LEBT (TBDB02 → DTL), rms envelope with space charge; 6 tuned quads.

    Parameters
    ----------
    current : float
        Beam current [A] (default 0.015); sets the perveance K = 2I/(I₀(βγ)³).
    step : float
        Largest integration step [m] (default 0.01; integrating-factor RK4, see the module
        docstring).
    station_spacing : float or None
        Spacing [m] of the 25.4 mm pipe-aperture stations (default 0.2); None for none (then
        only TDBA01 and the DTL entrance are apertures).
    fixed_gradients : mapping, optional
        Gradients [T/m] overriding the stored ones of fixed quads (``TBQL006V01``,
        ``TBQL006V02``, ``TDQL001V01`` … ``TDQL001V04``), e.g. all 0 to test drift optics.
    drift, noise_J, noise_h, n_average, out_of_bounds, seed
        See :class:`cbf_tune.plant_api.CasadiPlant`. The drift parameters are
        :attr:`drift_info`.
    """

    name: ClassVar[str] = "lebt"
    #: Model version (see :attr:`cbf_tune.Plant.version`): change it when the model changes.
    version: ClassVar[str] = "1"
    title: ClassVar[str] = (
        "LANSCE 750 keV H⁻ LEBT, 6 quads, rms envelope with space charge (surrogate of HPSim)"
    )
    es_defaults: ClassVar[dict[str, Any]] = {
        "dt": 0.005,
        "a": 0.1,
        "k": 0.05,
        "omega_f": 10.0,
        "omegas": (5.0, 7.0, 11.0, 13.0, 17.0, 19.0),
        "c": 1.0,
        "m_plus": 1e4,
        # two periods of the slowest dither: 2 · (2π/5 s) / 0.005 s = 502.65 → 503 steps
        "warmup_steps": 503,
        "steps": 20_000,
    }

    knobs = _knobs()
    cost = SignalInfo(
        "J",
        "1",
        "w_J (σx² + σy²) at the DTL entrance with σ in cm and w_J = 50 cm⁻²",
    )
    safety = (SignalInfo("h", "1", "w_h (b − 0.80) with w_h = 100; b the transmitted fraction"),)
    drift_info: tuple[SignalInfo, ...] = (
        SignalInfo("current_scale", "1", "beam current / nominal current (nominal 1)"),
        SignalInfo("f_before_TBEM04", "1", "space charge left, TBDB02…TBEM04 (nominal 0.26)"),
        SignalInfo("f_after_TBEM04", "1", "space charge left, TBEM04…DTL (nominal 0.40)"),
        *(
            SignalInfo(f"offset_{ch}", "DVM", f"offset of the applied {ch} setpoint (nominal 0)")
            for ch in CHANNELS
        ),
    )
    _DRIFT_NOMINAL = np.array([1.0, F_BEFORE_TBEM04, F_AFTER_TBEM04, *([0.0] * len(CHANNELS))])
    _SIGNALS = (
        SignalInfo("b", "1", "transmitted fraction, TBDB02 → DTL entrance"),
        SignalInfo("sigma_x", "mm", "rms beam size x at the DTL entrance"),
        SignalInfo("sigma_y", "mm", "rms beam size y at the DTL entrance"),
        SignalInfo("b_pipe", "1", "transmission factor of the 25.4 mm pipe stations"),
        SignalInfo("b_TDBA01", "1", "transmission factor of the 10 mm aperture TDBA01"),
        SignalInfo("b_DTL", "1", "transmission factor of the 10 mm DTL entrance"),
    )

    def __init__(
        self,
        *,
        current: float = CURRENT_A,
        step: float = 0.01,
        station_spacing: float | None = 0.2,
        fixed_gradients: Mapping[str, float] | None = None,
        drift: Callable[[float], Any] | str | None = None,
        noise_J: float = 0.0,
        noise_h: float | Sequence[float] = 0.0,
        n_average: int = 1,
        out_of_bounds: Literal["raise", "clip"] = "raise",
        seed: int | np.random.Generator | None = None,
    ) -> None:
        if not (np.isfinite(current) and current >= 0):
            raise ParameterError(f"current must be a finite current ≥ 0 in A, got {current!r}")
        if not (np.isfinite(step) and 0 < step <= 0.1):
            raise ParameterError(f"step must be in (0, 0.1] m, got {step!r}")
        if station_spacing is not None and not (
            np.isfinite(station_spacing) and 0 < station_spacing < LINE_LENGTH
        ):
            raise ParameterError(
                f"station_spacing must be None or in (0, {LINE_LENGTH:.3f}) m, "
                f"got {station_spacing!r}"
            )
        fixed = dict(FIXED_QUADS)
        for k, v in (fixed_gradients or {}).items():
            if k not in FIXED_QUADS:
                raise UnknownNameError(
                    f"{k!r} is not a fixed quad; fixed quads are {', '.join(FIXED_QUADS)} "
                    f"(the tuned ones are knobs)"
                )
            if not np.isfinite(v):
                raise ParameterError(f"fixed gradient of {k} must be finite, got {v!r}")
            fixed[k] = float(v)
        self.current = float(current)
        self.step = float(step)
        self.station_spacing = None if station_spacing is None else float(station_spacing)
        self.fixed_gradients = fixed
        # compiled (cbf_tune.core.codegen, CBF_TUNE_JIT) or virtual-machine graphs: keyed apart
        self._key = (
            type(self).__qualname__,
            self.current,
            self.step,
            self.station_spacing,
            tuple(sorted(fixed.items())),
            jit_enabled(),
        )
        super().__init__(
            drift=drift,
            noise_J=noise_J,
            noise_h=noise_h,
            n_average=n_average,
            out_of_bounds=out_of_bounds,
            seed=seed,
        )

    # ------------------------------------------------------------------ metadata
    @property
    def signal_info(self) -> tuple[SignalInfo, ...]:
        return self._SIGNALS

    @property
    def drift_nominal(self) -> np.ndarray:
        return self._DRIFT_NOMINAL.copy()

    @property
    def perveance(self) -> float:
        """Generalized perveance K at the configured current (before neutralization)."""
        return generalized_perveance(self.current)

    def _model_key(self) -> tuple[Any, ...]:
        return self._key

    @cached_property
    def grid(self) -> Grid:
        """Integration grid, aperture stations and drawn elements of this configuration."""
        return build_grid(self.step, self.station_spacing, self.fixed_gradients)

    @property
    def stations(self) -> tuple[tuple[str, float, float], ...]:
        """Where b is evaluated: (name, s [m], radius [m]) of every aperture station."""
        return tuple((nm, float(self.grid.s[i]), r) for nm, i, r in self.grid.stations)

    # --------------------------------------------------------------- the graphs
    def _step_inputs(self, th: Any, p: Any) -> Any:
        """Per-step inputs U (3×N MX): step h [m], k_x [1/m²], c = f·K·(I/I₀)/2."""
        import casadi as ca

        g = self.grid
        # H⁻: k_x = −G/Bρ with G = scale·(θ + offset) the magnet's gradient [T/m]
        k_tuned = (-DVM_TO_T_PER_M / BRHO) * (th + p[3:])
        krow = ca.mtimes(ca.DM(ca.sparsify(ca.DM(self._select))), k_tuned) + ca.DM(g.kfix)
        kp = self.perveance / 2.0
        crow = ca.mtimes(
            ca.DM(ca.sparsify(ca.DM(self._regions))), ca.vertcat(p[1], p[2]) * (kp * p[0])
        )
        return ca.vertcat(ca.DM(g.h).T, krow.T, crow.T)

    @cached_property
    def _select(self) -> np.ndarray:
        """(N, n) 0/1 matrix: step i lies in tuned quad j."""
        sel = np.zeros((self.grid.h.shape[0], self.n))
        rows = np.flatnonzero(self.grid.quad >= 0)
        sel[rows, self.grid.quad[rows]] = 1.0
        return sel

    @cached_property
    def _regions(self) -> np.ndarray:
        """(N, 2) 0/1 matrix: step i lies before (column 0) or after (1) TBEM04."""
        reg = np.zeros((self.grid.h.shape[0], 2))
        reg[np.arange(self.grid.h.shape[0]), self.grid.region] = 1.0
        return reg

    @staticmethod
    def _rk4_step(sensitivities: int = 0) -> Any:
        """One integrating-factor (Lawson) RK4 step of the second-moment equations.

        State (⟨x²⟩, ⟨xx'⟩, ⟨y²⟩, ⟨yy'⟩) [m², m·rad]; the step first completes it to the
        moments M = (⟨x²⟩, ⟨xx'⟩, ⟨x'²⟩, ⟨y²⟩, ⟨yy'⟩, ⟨y'²⟩) with ⟨x'²⟩ = (ε² + ⟨xx'⟩²)/⟨x²⟩
        (the invariant). Inputs u = (h, k_x, c[, ∂k_x/∂θ (n)]) with c = f·K/2. Per plane
        (k_y = −k_x), with the linear space-charge force x'' = −k x + λ x,
        λ = c / (σ (σx + σy)), σ = √⟨x²⟩:

            M' = L_k M + N(M),   L_k M: (2⟨xx'⟩, ⟨x'²⟩ − k⟨x²⟩, −2k⟨xx'⟩),
                                 N(M) = (0, λ⟨x²⟩, 2λ⟨xx'⟩) = (0, c σ/(σx+σy), …),

        which is the rms envelope equation σ'' + kσ − c/(σx + σy) − ε²/σ³ = 0 exactly
        (σ² = ⟨x²⟩; ε² = ⟨x²⟩⟨x'²⟩ − ⟨xx'⟩² is conserved). The linear part is transported
        exactly, e^{L_k t} M = R(t) Σ R(t)ᵀ with the thick-quad matrix R of the data sheet,
        and classical RK4 integrates the space charge in that frame (Lawson 1967):

            E = e^{L_k h/2},  k₁ = N(M),  k₂ = N(E(M + h/2 k₁)),  k₃ = N(E M + h/2 k₂),
            k₄ = N(E(E M + h k₃)),  M⁺ = E(E(M + h/6 k₁) + h/3 (k₂ + k₃)) + h/6 k₄.

        Exact without space charge, fourth order with it, and robust at tight waists where
        plain RK4 on σ'' = … + ε²/σ³ at 1 cm fails (module docstring, "Integration").
        With ``sensitivities = n`` the state is extended by S = ∂x/∂θ (4×n, column-major)
        and S ← Φ S + (∂x⁺/∂k) ∂k/∂θ with Φ = ∂x⁺/∂x the exact Jacobian of this step: the
        exact derivative of the discrete map.
        """
        import casadi as ca

        x = ca.SX.sym("x", 4)
        u = ca.SX.sym("u", 3 + sensitivities)
        h, k, c = u[0], u[1], u[2]
        half = h / 2
        w = k * half * half  # u = k (h/2)²: the thick-quad series variable
        # C(u) = Σ (−u)ⁿ/(2n)!, S(u)/L = Σ (−u)ⁿ/(2n+1)!, n ≤ 7: exact to rounding for
        # |u| ≤ 0.2 (|k| ≤ 80 m⁻² at h ≤ 0.1 m); even/odd powers give x (u) and y (−u) at once
        w2 = w * w

        def horner(coeffs: list[float]) -> Any:  # Σ coeffs[m] w^(2m), no pow() calls
            acc = coeffs[-1]
            for cm in reversed(coeffs[:-1]):
                acc = cm + w2 * acc
            return acc

        ce = horner([1.0 / math.factorial(4 * m) for m in range(4)])
        co = w * horner([1.0 / math.factorial(4 * m + 2) for m in range(4)])
        se = horner([1.0 / math.factorial(4 * m + 1) for m in range(4)])
        so = w * horner([1.0 / math.factorial(4 * m + 3) for m in range(4)])

        def moment_map(Cc: Any, Ss: Any, kk: Any) -> Callable[[Any, Any, Any], tuple]:
            r00, r01, r10, r11 = Cc, Ss, -kk * Ss, Cc
            q1, q2, q3 = r00 * r00, 2 * r00 * r01, r01 * r01
            q4, q5, q6 = r00 * r10, r00 * r11 + r01 * r10, r01 * r11
            q7, q8, q9 = r10 * r10, 2 * r10 * r11, r11 * r11
            return lambda A, B, G: (
                q1 * A + q2 * B + q3 * G,
                q4 * A + q5 * B + q6 * G,
                q7 * A + q8 * B + q9 * G,
            )

        ex = moment_map(ce - co, half * (se - so), k)
        ey = moment_map(ce + co, half * (se + so), -k)

        def E(m: list) -> list:
            return [*ex(m[0], m[1], m[2]), *ey(m[3], m[4], m[5])]

        def N(m: list) -> list:
            # λx⟨x²⟩ = c σx/(σx+σy), 2λx⟨xx'⟩ = 2c⟨xx'⟩/(σx(σx+σy)): one division per call
            sx, sy = ca.sqrt(m[0]), ca.sqrt(m[3])
            P = sx * sy
            r = c / (P * (sx + sy))
            Pr = P * r
            return [0.0, Pr * sx, 2 * sy * r * m[1], 0.0, Pr * sy, 2 * sx * r * m[4]]

        def axpy(a: Any, v: list, y: list) -> list:
            return [yi + a * vi for vi, yi in zip(v, y)]

        # ⟨x'²⟩ from the invariant: the state is (⟨x²⟩, ⟨xx'⟩, ⟨y²⟩, ⟨yy'⟩)
        M = [
            x[0],
            x[1],
            (EMIT_X**2 + x[1] * x[1]) / x[0],
            x[2],
            x[3],
            (EMIT_Y**2 + x[3] * x[3]) / x[2],
        ]
        k1 = N(M)
        Ek1 = E(k1)
        EM = E(M)
        k2 = N(axpy(half, Ek1, EM))
        k3 = N(axpy(half, k2, EM))
        k4 = N(E(axpy(h, k3, EM)))
        inner = axpy(h / 3, [a + b for a, b in zip(k2, k3)], axpy(h / 6, Ek1, EM))
        m = axpy(h / 6, k4, E(inner))
        xn = ca.vertcat(m[0], m[1], m[3], m[4])  # ⟨x'²⟩, ⟨y'²⟩ follow from ε next step
        if not sensitivities:
            return ca.Function("lebt_lawson_rk4", [x, u], [xn])
        S = ca.SX.sym("S", 4, sensitivities)
        dk = u[3:].T
        Sn = ca.mtimes(ca.jacobian(xn, x), S) + ca.mtimes(ca.jacobian(xn, k), dk)
        return ca.Function(
            "lebt_lawson_rk4_sens", [ca.vertcat(x, ca.vec(S)), u], [ca.vertcat(xn, ca.vec(Sn))]
        )

    def _outputs(self, X: Any) -> tuple[Any, Any, Any, Any]:
        """J, h, signals and ∂log T/∂s² at the stations, from the node moments.

        ``X`` is 4×(N+1), (⟨x²⟩, ⟨xx'⟩, ⟨y²⟩, ⟨yy'⟩) at every node; s² = ⟨x²⟩ + ⟨y²⟩.
        """
        import casadi as ca

        g = self.grid
        N = g.h.shape[0]
        s2, r = ca.SX.sym("s2"), ca.SX.sym("r")
        Ts = 1.0 - 0.9 * ca.exp(-(r * r) / s2) - 0.1 * ca.exp(-(r * r) / (6.25 * s2))
        tfun = ca.Function("lebt_aperture", [s2, r], [Ts, ca.gradient(Ts, s2) / Ts])
        nodes = [i for _, i, _ in g.stations]
        radii = ca.DM([rr for _, _, rr in g.stations]).T
        T, dlog = tfun.map(len(nodes))(X[0, nodes] + X[2, nodes], radii)
        names = [nm for nm, _, _ in g.stations]
        pipe = [j for j, nm in enumerate(names) if nm not in ("TDBA01", "DTL")]
        b_pipe = ca.exp(ca.sum2(ca.log(T[0, pipe]))) if pipe else ca.MX(1.0)
        b_tdba = T[0, names.index("TDBA01")]
        b_dtl = T[0, names.index("DTL")]
        b = b_pipe * b_tdba * b_dtl
        J = (W_J * J_LENGTH_UNIT**2) * (X[0, N] + X[2, N])
        hv = W_H * (b - B_MIN)
        sig = ca.vertcat(b, 1e3 * ca.sqrt(X[0, N]), 1e3 * ca.sqrt(X[2, N]), b_pipe, b_tdba, b_dtl)
        return J, hv, sig, dlog

    def _symbolic(self) -> dict[str, Any]:
        """MX graph of the model: RK4 step mapped over the grid with ``mapaccum``."""
        import casadi as ca

        N = self.grid.h.shape[0]
        th = ca.MX.sym("theta", self.n)
        p = ca.MX.sym("p", len(self.drift_info))
        x0 = ca.DM(initial_moments()[[0, 1, 3, 4]])
        X = ca.horzcat(x0, self._rk4_step().mapaccum("lebt_line", N)(x0, self._step_inputs(th, p)))
        J, hv, sig, _ = self._outputs(X)
        env = (ca.sqrt(X[0, :]).T, ca.sqrt(X[2, :]).T)
        return {"theta": th, "p": p, "J": J, "h": hv, "signals": sig, "envelope": env}

    def _sensitivity_model(self, name: str = "lebt_sens") -> Any:
        """Function (θ, p) → (J, h, ∂J/∂θ [1×n], ∂h/∂θ [1×n], signals) by forward sensitivities.

        One pass carries S = ∂x/∂θ along the line (see :meth:`_rk4_step`); then
        ∂J/∂θ = w_J L² (S⟨x²⟩ + S⟨y²⟩) at the end and ∂h/∂θ = w_h b Σ_stations
        (∂log T/∂s²)(S⟨x²⟩ + S⟨y²⟩). The same numbers as CasADi's reverse AD of
        :meth:`_symbolic` (tested).
        """
        import casadi as ca

        N, n = self.grid.h.shape[0], self.n
        th = ca.MX.sym("theta", n)
        p = ca.MX.sym("p", len(self.drift_info))
        U = ca.vertcat(self._step_inputs(th, p), ca.DM(self._select * (-DVM_TO_T_PER_M / BRHO)).T)
        z0 = ca.DM(np.concatenate([initial_moments()[[0, 1, 3, 4]], np.zeros(4 * n)]))
        Z = ca.horzcat(z0, self._rk4_step(n).mapaccum("lebt_line_sens", N)(z0, U))
        J, hv, sig, dlog = self._outputs(Z[:4, :])
        rows_x = [4 + 4 * j for j in range(n)]  # ∂⟨x²⟩/∂θⱼ in vec(S)
        rows_y = [6 + 4 * j for j in range(n)]  # ∂⟨y²⟩/∂θⱼ
        dJ = (W_J * J_LENGTH_UNIT**2) * (Z[rows_x, N] + Z[rows_y, N]).T
        nodes = [i for _, i, _ in self.grid.stations]
        dh = (W_H * sig[0]) * ca.mtimes(dlog, (Z[rows_x, nodes] + Z[rows_y, nodes]).T)
        return ca.Function(
            name,
            [th, p],
            [J, hv, dJ, dh, sig],
            ["theta", "p"],
            ["J", "h", "dJ", "dh", "signals"],
        )

    def _build_model(self) -> Any:
        import casadi as ca

        s = self._symbolic()
        return ca.Function(
            "lebt",
            [s["theta"], s["p"]],
            [s["J"], s["h"], s["signals"]],
            ["theta", "p"],
            ["J", "h", "signals"],
        )

    def _build_envelope(self) -> tuple[Any, np.ndarray, np.ndarray]:
        import casadi as ca

        s = self._symbolic()
        fe = ca.Function(
            "lebt_envelope",
            [s["theta"], s["p"]],
            list(s["envelope"]),
            ["theta", "p"],
            ["sigma_x", "sigma_y"],
        )
        return fe, self.grid.s.copy(), self._aperture_profile()

    def _aperture_profile(self) -> np.ndarray:
        """Aperture radius [m] at every grid node: 25.4 mm, 10 mm at TDBA01 and the DTL."""
        ap = np.full(self.grid.s.shape, R_PIPE)
        for nm, i, r in self.grid.stations:
            if nm in ("TDBA01", "DTL"):
                ap[i] = r
        return ap

    def _envelope_elements(self) -> list[tuple[str, float, float, str]]:
        return [e for e in self.grid.elements if e[3] != "drift"]

    def _build_jacobian(self) -> Any:
        """The forward-sensitivity Jacobian (module docstring, "Performance"): one forward
        pass carrying S = ∂x/∂θ, about 2.5× cheaper here than the base's reverse sweep.
        The base compiles it (disk-cached) like the model."""
        tag = hashlib.sha256(repr(self._key).encode()).hexdigest()[:10]
        return self._sensitivity_model(f"lebt_sens_{tag}")

    @property
    def is_compiled(self) -> bool:
        """Whether evaluation runs through compiled C code (False: CasADi virtual machine)."""
        return bool(self._graphs()["compiled"])

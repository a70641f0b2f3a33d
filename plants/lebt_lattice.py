"""The LEBT surrogate's beam constants, lattice and integration grid (for :mod:`~.lebt`).

Every number and its source is documented in :mod:`cbf_tune.plants.lebt` (module docstring,
and the comments below). This module holds data and small helpers, not a plant: the plant
is :class:`cbf_tune.plants.lebt.LEBTPlant`, which re-exports the public names here.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "ALPHA_X",
    "ALPHA_Y",
    "BETA_GAMMA",
    "BETA_X",
    "BETA_Y",
    "BRHO",
    "B_MIN",
    "CHANNELS",
    "CURRENT_A",
    "C_LIGHT",
    "DETUNE_BOUND",
    "DVM_TO_T_PER_M",
    "EMIT_X",
    "EMIT_Y",
    "EPS0",
    "FIXED_QUADS",
    "F_AFTER_TBEM04",
    "F_BEFORE_TBEM04",
    "I0_A",
    "J_LENGTH_UNIT",
    "KINETIC_MEV",
    "LATTICE",
    "LINE_LENGTH",
    "MASS_MEV",
    "PERVEANCE",
    "P_MEV",
    "R_DTL",
    "R_PIPE",
    "R_TDBA01",
    "TUNED_GRADIENTS",
    "W_H",
    "W_J",
    "Element",
    "Grid",
    "beam_rigidity",
    "build_grid",
    "generalized_perveance",
    "initial_envelope",
    "initial_moments",
    "transmission",
]


# ----------------------------------------------------------------------------- beam constants
#: H⁻ rest energy mc² [MeV] (data sheet "Constants"; HPSim script ``mass=939.294``).
MASS_MEV = 939.294
#: Kinetic energy T [MeV] (data sheet; HPSim ``set_ref_w(0.750)``).
KINETIC_MEV = 0.750
#: Speed of light [m/s] (exact).
C_LIGHT = 299_792_458.0
#: Vacuum permittivity ε₀ [F/m] (CODATA 2018).
EPS0 = 8.8541878128e-12
#: Beam current [A] (data sheet; HPSim ``current=0.015``).
CURRENT_A = 0.015

#: Momentum p = √(T² + 2·T·mc²) [MeV/c].
P_MEV = float(np.sqrt(KINETIC_MEV**2 + 2.0 * KINETIC_MEV * MASS_MEV))
#: βγ = p/(mc).
BETA_GAMMA = P_MEV / MASS_MEV
#: Characteristic current I₀ = 4π ε₀ m c³ / q = 4π ε₀ c · (mc²/e) [A] (≈ 3.133e7 A).
I0_A = 4.0 * np.pi * EPS0 * C_LIGHT * MASS_MEV * 1e6

#: Twiss parameters and geometric rms emittances at TBDB02 (data sheet). HPSim's script
#: ``pytest/sim-lbeg.py`` starts the beam there with ``set_dc(0.095, 47.0, 0.00327, -0.102, 60.0,
#: 0.002514, …)`` (β in cm, ε in cm·rad): the data sheet's rms values are those emittances
#: divided by 6, the total-to-rms ratio of a 4-D waterbag; the data sheet's reading is used.
ALPHA_X, BETA_X, EMIT_X = 0.095, 0.47, 5.45e-6
ALPHA_Y, BETA_Y, EMIT_Y = -0.102, 0.60, 4.19e-6

#: Space-charge fraction left after neutralization: HPSim ``spch_comp`` 4 (after TBEM03, which
#: lies upstream of TBDB02) and 5 (after TBEM04).
F_BEFORE_TBEM04 = 0.26
F_AFTER_TBEM04 = 0.40

#: Pipe radius [m] (HPSim ``aperture_model`` of every drift and quad) and the two 10 mm
#: apertures of the data sheet (TDBA01, HPSim ``caperture``; the DTL entrance).
R_PIPE = 0.0254
R_TDBA01 = 0.010
R_DTL = 0.010

#: Cost and safety weights (paper): J = w_J (σx² + σy²) [σ in cm], h = w_h (b − b_min).
W_J = 50.0
W_H = 100.0
B_MIN = 0.80
#: J uses σ in centimetres (see the module docstring): σ[cm] = 100 σ[m].
J_LENGTH_UNIT = 100.0

#: Linear part of HPSim's quad calibration for the TBQL05/06 families (``quad_family`` a1 =
#: 8.9151, G = 0.01·a1·V/l_eff_cal with l_eff_cal = 1): T/m per DVM unit of the channel.
DVM_TO_T_PER_M = 0.089151

#: Relative detuning allowed on each knob (data sheet: beyond about ±15 % the envelope blows up).
DETUNE_BOUND = 0.15


def beam_rigidity() -> float:
    """Magnetic rigidity Bρ = p / (299.792458 MeV/(T·m)) [T·m] of 750 keV H⁻ (≈ 0.12523)."""
    return P_MEV / 299.792458


def generalized_perveance(current: float) -> float:
    """Generalized perveance K = 2I / (I₀ (βγ)³) (dimensionless); 15 mA gives ≈ 1.4995e-5."""
    return 2.0 * float(current) / (I0_A * BETA_GAMMA**3)


BRHO = beam_rigidity()
PERVEANCE = generalized_perveance(CURRENT_A)


def initial_envelope() -> np.ndarray:
    """Envelope state (σx, σx', σy, σy') at TBDB02 from the Twiss parameters [m, rad].

    σ = √(βε) and σ' = −α √(ε/β), so that ⟨xx'⟩ = σσ' = −αε.
    """
    return np.array(
        [
            np.sqrt(BETA_X * EMIT_X),
            -ALPHA_X * np.sqrt(EMIT_X / BETA_X),
            np.sqrt(BETA_Y * EMIT_Y),
            -ALPHA_Y * np.sqrt(EMIT_Y / BETA_Y),
        ]
    )


def initial_moments() -> np.ndarray:
    """Second moments (⟨x²⟩, ⟨xx'⟩, ⟨x'²⟩, ⟨y²⟩, ⟨yy'⟩, ⟨y'²⟩) at TBDB02: ε(β, −α, γ) per plane."""
    return np.array(
        [
            EMIT_X * BETA_X,
            -EMIT_X * ALPHA_X,
            EMIT_X * (1 + ALPHA_X**2) / BETA_X,
            EMIT_Y * BETA_Y,
            -EMIT_Y * ALPHA_Y,
            EMIT_Y * (1 + ALPHA_Y**2) / BETA_Y,
        ]
    )


def transmission(sigma_x: Any, sigma_y: Any, radius: Any) -> Any:
    """Fraction of the beam passing a round aperture (Gaussian core plus a 10 % halo).

    T = 1 − 0.9·exp(−r²/s²) − 0.1·exp(−r²/(6.25 s²)),  s² = σx² + σy²

    (data sheet), for floats or numpy arrays; all lengths in one unit.
    """
    s2 = np.asarray(sigma_x) ** 2 + np.asarray(sigma_y) ** 2
    r2 = np.asarray(radius) ** 2
    return 1.0 - 0.9 * np.exp(-r2 / s2) - 0.1 * np.exp(-r2 / (6.25 * s2))


# ----------------------------------------------------------------------------- lattice
@dataclass(frozen=True)
class Element:
    """One element of the modelled line, in beam order.

    Attributes
    ----------
    name : str
        EPICS channel name for quads (``TBQL005V01``: HPSim element ``TBQL05V1``), HPSim
        element name otherwise.
    kind : str
        ``"drift"``, ``"quad"``, ``"bend"`` (modelled as a drift), or a zero-length marker:
        ``"aperture"``, ``"monitor"``, ``"steerer"``, ``"buncher"``, ``"neutralization"``.
    length : float
        Effective length [m] (0 for markers).
    gradient : float
        Stored gradient G [T/m] in the magnet's own polarity (quads only).
    """

    name: str
    kind: str
    length: float = 0.0
    gradient: float = 0.0


#: The modelled line, TBDB02 → DTL entrance, from HPSim's LANSCE database ``db/sql/tbtd.sql``
#: (github.com/apphys/hpsim, tables ``drift``, ``quad``, ``dipole``, ``caperture``,
#: ``diagnostics``, ``steerer``, ``spch_comp``, ordered by ``view_index`` 51 … 107).
LATTICE: tuple[Element, ...] = (
    Element("TBDB02", "buncher"),  # start of the model (buncher ignored)
    Element("TBDR31", "drift", 0.20557),
    Element("TBDR32", "drift", 0.15208),  # TBBA04 (10 mm) sits before it: see docstring
    Element("TBSM05", "steerer"),
    Element("TBDR33", "drift", 0.07395),
    Element("TBEM03COL", "monitor"),
    Element("TBDR34", "drift", 0.05286),
    Element("TBQL005V01", "quad", 0.1034, 0.208002709716),
    Element("TBDR35", "drift", 0.07273),
    Element("TBQL005V02", "quad", 0.1034, -2.92456430035584),
    Element("TBDR36", "drift", 0.07679),
    Element("TBQL005V03", "quad", 0.1034, 4.85421897275136),
    Element("TBDR37", "drift", 0.07679),
    Element("TBQL005V04", "quad", 0.1034, -2.45354012550864),
    Element("TBDR38", "drift", 0.06018),
    Element("TBDR39", "drift", 0.79308),
    Element("TBDR40", "drift", 0.79308),
    Element("TBSM06", "steerer"),
    Element("TBDR41", "drift", 0.14283),
    Element("TBEM04", "monitor"),
    Element("TBEM04_neutralization", "neutralization"),  # spch_comp_5: f = 0.40 from here
    Element("TBDR42", "drift", 0.04748),
    Element("TBQL006V01", "quad", 0.1034, 0.878745552096),
    Element("TBDR43", "drift", 0.07679),
    Element("TBQL006V02", "quad", 0.1034, -2.98868619386496),
    Element("TBDR44", "drift", 0.0421),
    Element("TBEM04COL", "monitor"),
    Element("TBDR45", "drift", 0.08793),
    Element("TBDR46", "drift", 0.06018),
    Element("TBQL006V03", "quad", 0.1034, 3.79220538715536),
    Element("TBDR47", "drift", 0.07273),
    Element("TBQL006V04", "quad", 0.1034, -1.833786641556),
    Element("TBDR48", "drift", 0.14425),
    Element("TBSM07", "steerer"),
    Element("TBDR49", "drift", 0.29965),
    # 9° bend: ρ = 1.6372 m, angle 0.15707963267949 rad → arc 0.25718 m, treated as a drift
    Element("TDBM01", "bend", 1.6372 * 0.15707963267949),
    Element("TDDR01", "drift", 0.15835),
    Element("TDBA01", "aperture"),
    Element("TDDR02", "drift", 0.30645),
    Element("TDDR03", "drift", 0.02),
    Element("TDDR04", "drift", 0.02),
    Element("TDDB01", "buncher"),  # ignored
    Element("TDDR05", "drift", 0.02),
    Element("TDDR06", "drift", 0.02),
    Element("TDDR07", "drift", 0.36877),
    Element("TDSM01", "steerer"),
    Element("TDDR08", "drift", 0.11462),
    Element("TDEM01", "monitor"),
    Element("TDDR09", "drift", 0.08405),
    Element("TDQL001V01", "quad", 0.1028, -2.50565511698528),
    Element("TDDR10", "drift", 0.07717),
    Element("TDQL001V02", "quad", 0.10278, 4.65965900699259),
    Element("TDDR11", "drift", 0.19756),
    Element("TDQL001V03", "quad", 0.1028, -5.94156896619775),
    Element("TDDR12", "drift", 0.07846),
    Element("TDQL001V04", "quad", 0.1028, 5.27735624624285),
    Element("TDDR13", "drift", 0.04219),
    Element("TDEM01COL", "monitor"),
    Element("TDDR14", "drift", 0.35632),
    Element("DTL", "aperture"),  # DTL entrance
)

#: The six tuned quads (the paper's channels), in beam order.
CHANNELS: tuple[str, ...] = (
    "TBQL005V01",
    "TBQL005V02",
    "TBQL005V03",
    "TBQL005V04",
    "TBQL006V03",
    "TBQL006V04",
)
#: The fixed quads and their stored gradients [T/m].
FIXED_QUADS: dict[str, float] = {
    e.name: e.gradient for e in LATTICE if e.kind == "quad" and e.name not in CHANNELS
}
#: Stored gradients of the tuned quads [T/m].
TUNED_GRADIENTS: tuple[float, ...] = tuple(
    next(e.gradient for e in LATTICE if e.name == ch) for ch in CHANNELS
)
#: Length of the modelled line [m] (6.69054).
LINE_LENGTH = float(sum(e.length for e in LATTICE))


@dataclass(frozen=True)
class Grid:
    """The fixed-step RK4 grid and where the model reads the envelope.

    ``N`` steps; node 0 is TBDB02 and node i the state after step i.
    """

    h: np.ndarray  # (N,) step lengths [m]
    quad: np.ndarray  # (N,) index of the tuned quad of each step, −1 if none
    kfix: np.ndarray  # (N,) focusing strength k_x of fixed quads [1/m²] (0 elsewhere)
    region: np.ndarray  # (N,) 0 before TBEM04, 1 after
    s: np.ndarray  # (N+1,) node positions [m]
    stations: tuple[tuple[str, int, float], ...]  # (name, node, radius [m])
    elements: tuple[tuple[str, float, float, str], ...]  # (name, s_start, s_end, kind)


def build_grid(step: float, station_spacing: float | None, fixed: Mapping[str, float]) -> Grid:
    """Cut the line at element edges and aperture stations; RK4 steps of at most ``step``.

    Pipe stations sit at s = ℓ, 2ℓ, … strictly inside the line (ℓ = ``station_spacing``);
    every interval between cuts gets ⌈length/step⌉ equal steps, so each station and each
    element edge is a node.
    """
    tol = 1e-9
    pipe: list[float] = []
    if station_spacing is not None:
        pipe = [
            i * station_spacing
            for i in range(1, int(LINE_LENGTH / station_spacing) + 2)
            if i * station_spacing < LINE_LENGTH - tol
        ]
    h_list: list[float] = []
    quad_list: list[int] = []
    kfix_list: list[float] = []
    region_list: list[int] = []
    s_nodes = [0.0]
    stations: list[tuple[str, int, float]] = []
    elements: list[tuple[str, float, float, str]] = []
    region = 0
    s0 = 0.0
    for e in LATTICE:
        if e.kind == "neutralization":
            region = 1
            elements.append((e.name, s0, s0, e.kind))
            continue
        if e.length == 0.0:
            if e.kind == "aperture":
                radius = R_TDBA01 if e.name == "TDBA01" else R_DTL
                stations.append((e.name, len(h_list), radius))
            elements.append((e.name, s0, s0, e.kind))
            continue
        s1 = s0 + e.length
        q, kf = -1, 0.0
        if e.kind == "quad":
            q = CHANNELS.index(e.name) if e.name in CHANNELS else -1
            # H⁻ (q = −e): k_x = qG/p = −G/Bρ for the stored (magnet) polarity G; k_y = −k_x
            kf = 0.0 if q >= 0 else -float(fixed[e.name]) / BRHO
        cuts = [s0, *(x for x in pipe if s0 + tol < x < s1 - tol), s1]
        for a, b in itertools.pairwise(cuts):
            n = max(1, int(np.ceil((b - a) / step - 1e-9)))
            for _ in range(n):
                h_list.append((b - a) / n)
                quad_list.append(q)
                kfix_list.append(kf)
                region_list.append(region)
                s_nodes.append(s_nodes[-1] + (b - a) / n)
            s_nodes[-1] = b  # no round-off drift of the node positions
            stations.extend(
                (f"pipe@{x:.2f}m", len(h_list), R_PIPE) for x in pipe if abs(b - x) <= tol
            )
        elements.append((e.name, s0, s1, e.kind))
        s0 = s1
    stations.sort(key=lambda st: st[1])
    return Grid(
        h=np.array(h_list),
        quad=np.array(quad_list, dtype=int),
        kfix=np.array(kfix_list),
        region=np.array(region_list, dtype=int),
        s=np.array(s_nodes),
        stations=tuple(stations),
        elements=tuple(elements),
    )

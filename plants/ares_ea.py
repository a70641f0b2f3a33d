"""The ARES experimental area (DESY) as a lattice plant: ``lattices/ares_ea.toml``.

Three quadrupoles (AREAMQZM1–3, k1 ∈ [−30, 30] 1/m²) and two correctors (AREAMCVM1 vertical,
AREAMCHM1 horizontal, ±6.1782 mrad) before the screen AREABSCR1: the transverse tuning task of
the Cheetah and ARES literature (element positions from the Cheetah README and Kaiser et al.,
Phys. Rev. Accel. Beams 27, 054601 (2024); the task, actuator limits and screen from Kaiser et
al., ICML 2022; sources in the lattice file). Knobs in the task's order Q1, Q2, CV, Q3, CH
(angles in mrad).

J [mm²]: squared distance of the beam's (μx, μy, σx, σy) on the screen from the target
(0.5, −0.3, 0.1, 0.1) mm. Safety, an operator's: the beam's footprint, centroid ± 3σ, stays on
the screen (4.06 × 2.50 mm half extents). The four margins to the edges [mm] are signals;
h [mm] is their smooth minimum −τ log Σ exp(−mᵢ/τ), τ = 0.1 mm, a lower bound of the least
margin within τ log 4 = 0.14 mm (so h ≥ 0 keeps every margin ≥ 0).

Safe ES defaults: dt = 0.01 s, a = 0.05, k = 0.01 (hand-picked, in raw knob units); the
``ares-ea`` study designs better ones (``cbf-tune design ares_ea``).

Incoming beam: 107.32 MeV electrons, σ = 0.2 mm, σ' ≈ 3.7 µrad, a few µm/0.1 µrad off axis
(the file's choice). No space charge, no aperture loss (the EA beam pipe is far wider than the
screen). Linear transport of the moments, as Cheetah's ``ParameterBeam`` tracking, which it
equals (``tests/test_lattice_cheetah.py``).
"""

from __future__ import annotations

from importlib.resources import files
from typing import ClassVar

from cbf_tune.lattice import LatticePlant, PlantSpec, load_spec

__all__ = ["LATTICE_FILE", "AresEAPlant"]

#: The lattice file (package data of cbf_tune.plants).
LATTICE_FILE = files("cbf_tune.plants") / "lattices" / "ares_ea.toml"


class AresEAPlant(LatticePlant):
    """The ARES EA transverse tuning task (module docstring)."""

    spec: ClassVar[PlantSpec] = load_spec(str(LATTICE_FILE))

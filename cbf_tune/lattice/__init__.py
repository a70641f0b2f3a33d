"""Any beamline as a plant: a lattice in, a CasADi model out.

* :mod:`.elements`: drift, thick quadrupole, sector dipole with edges, horizontal and vertical
  correctors, screen, BPM, marker, aperture; each supplies its transfer map.
* :mod:`.beam`: the entrance beam (centroid and σ-matrix) and the reference particle.
* :mod:`.transport`: the lattice and its one tracking routine (moments, the loss model,
  optional space charge).
* :mod:`.plant`: a :class:`PlantSpec` (knobs on element attributes, J and h as expressions of
  observables) and :class:`LatticePlant`, a :class:`cbf_tune.CasadiPlant`.
* :mod:`.io`: TOML lattice files (:func:`load_spec`, :func:`lattice_plant`).
* :mod:`.cheetah`: a Cheetah ``Segment`` in and out (the ``cheetah`` extra).

Guide: ``docs/beamline.md`` ("Your beamline in cbf_tune").
"""

from .beam import COORDINATES, SPECIES, Beam, Optics
from .elements import (
    BPM,
    ELEMENT_TYPES,
    Aperture,
    Dipole,
    Drift,
    Element,
    HorizontalCorrector,
    Marker,
    Quadrupole,
    Screen,
    VerticalCorrector,
)
from .io import element_from_mapping, lattice_plant, load_spec, spec_from_mapping
from .plant import KnobSpec, LatticePlant, PlantSpec, Quantity, StartRule, plant_class
from .transport import Lattice, LossModel, Track, track

__all__ = [
    "BPM",
    "COORDINATES",
    "ELEMENT_TYPES",
    "SPECIES",
    "Aperture",
    "Beam",
    "Dipole",
    "Drift",
    "Element",
    "HorizontalCorrector",
    "KnobSpec",
    "Lattice",
    "LatticePlant",
    "LossModel",
    "Marker",
    "Optics",
    "PlantSpec",
    "Quadrupole",
    "Quantity",
    "Screen",
    "StartRule",
    "Track",
    "VerticalCorrector",
    "element_from_mapping",
    "lattice_plant",
    "load_spec",
    "plant_class",
    "spec_from_mapping",
    "track",
]

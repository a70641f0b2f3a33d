"""pRad Line C rebuilt from its lattice file (``lattices/prad_line_c.toml``, cbf_tune.lattice).

The same line, beam, loss model, knobs, J, h, signals, Safe ES defaults and random starts as
:class:`cbf_tune.plants.prad.PRadPlant` (the data sheet's surrogate; see that module for the
physics and the paper's story), written as a lattice file instead of by hand. It equals
``PRadPlant``: J, h and signals to about 1e-12 relative and exact gradients to about 1e-11
relative (different association of the same products over 275 slices, amplified by the
line's strong focusing; ``tests/test_lattice_prad.py``), and the random starts bit for bit;
so the paper's pRad studies give the same numbers on it (``tests/test_lattice_prad.py``).

Drift parameters: ``d_AQM1`` … ``d_XQM4`` (relative gradient errors, as PRadPlant's ``dG_*``)
and ``beam_scale``.
"""

from __future__ import annotations

from importlib.resources import files
from typing import ClassVar

from cbf_tune.lattice import LatticePlant, PlantSpec, load_spec

__all__ = ["LATTICE_FILE", "PRadLatticePlant"]

#: The lattice file (package data of cbf_tune.plants).
LATTICE_FILE = files("cbf_tune.plants") / "lattices" / "prad_line_c.toml"


class PRadLatticePlant(LatticePlant):
    """pRad Line C from ``lattices/prad_line_c.toml`` (module docstring)."""

    spec: ClassVar[PlantSpec] = load_spec(str(LATTICE_FILE))

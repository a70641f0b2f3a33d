"""Any TOML lattice file as a plant: ``cbf-tune run lattice --option file=my_line.toml``.

The registered factory :func:`lattice` reads the file with :func:`cbf_tune.lattice.lattice_plant`
(format: :mod:`cbf_tune.lattice.io`; guide: ``docs/beamline.md``). Without ``file`` it builds
the shipped example, the ARES experimental area (``lattices/ares_ea.toml``), so that
``cbf-tune check-plant lattice`` and ``cbf-tune describe lattice`` work out of the box. The
plant's version is the file's version plus a fingerprint of its contents: a record made with
another lattice is never replayed as this one.
"""

from __future__ import annotations

from importlib.resources import files
from os import PathLike
from typing import Any

from cbf_tune.lattice import LatticePlant, lattice_plant

__all__ = ["EXAMPLE_FILE", "lattice"]

#: The lattice built when no file is given.
EXAMPLE_FILE = files("cbf_tune.plants") / "lattices" / "ares_ea.toml"


def lattice(*, file: str | PathLike[str] | None = None, **options: Any) -> LatticePlant:
    """The plant of lattice file ``file`` (default: the ARES EA example).

    Parameters
    ----------
    file : path, optional
        A TOML lattice file.
    **options
        Plant options: slice_length, drift, noise_J, noise_h, n_average, out_of_bounds, seed
        (see :class:`cbf_tune.lattice.LatticePlant`).
    """
    return lattice_plant(str(EXAMPLE_FILE) if file is None else file, **options)

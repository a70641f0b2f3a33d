"""Sweeps: one batched run per cell over a grid or a list of configs, resumable, on a local
process pool or a Dask cluster, into one xarray Dataset.

>>> from cbf_tune import RunConfig
>>> from cbf_tune.sweep import Sweep, run_sweep
>>> sw = Sweep(base=RunConfig(plant="quadratic", steps=200), grid={"params.c": [0.5, 1.0]})
>>> res = run_sweep(sw, processes=1)           # doctest: +SKIP
>>> res.dataset["h_min"].sel(episode=0)        # doctest: +SKIP

* :mod:`.spec` — :class:`Sweep` (base config, grid, list), :class:`Cell`, :func:`cell_key`;
* :mod:`.engine` — :func:`run_sweep`, :class:`SweepResult`, the failure policy;
* :mod:`.executors` — where cells run (local pool, Dask);
* :mod:`.store` — the sweep's folder and the assembled Dataset (:func:`open_sweep`);
* :mod:`.plot` — summary heat maps and lines (``cbf-tune plot SWEEP``);
* :mod:`.cli` — ``cbf-tune sweep``.
"""

from typing import TYPE_CHECKING

from .._lazy import attach

if TYPE_CHECKING:  # the names, for type checkers and linters; imported lazily below
    from .engine import SweepResult, run_cell, run_sweep
    from .spec import Cell, Sweep, cell_key, plant_version
    from .store import SUMMARY, SweepStore, is_sweep, open_sweep

__getattr__, __dir__ = attach(
    __name__,
    {
        ".engine": (
            "SweepResult",
            "run_cell",
            "run_sweep",
        ),
        ".spec": (
            "Cell",
            "Sweep",
            "cell_key",
            "plant_version",
        ),
        ".store": (
            "SUMMARY",
            "SweepStore",
            "is_sweep",
            "open_sweep",
        ),
    },
)

__all__ = [
    "SUMMARY",
    "Cell",
    "Sweep",
    "SweepResult",
    "SweepStore",
    "cell_key",
    "is_sweep",
    "open_sweep",
    "plant_version",
    "run_cell",
    "run_sweep",
]

"""A sweep's folder: one NetCDF file per finished cell, an index, and the assembled Dataset.

Layout of ``OUT/``::

    index.json              the plan: the sweep, and every cell's index, key and axis values
    cells/KEY.nc            a finished cell: its per-episode summaries
    cells/KEY.traces.nc     ... and every step (a run record: ``cbf-tune plot`` reads it)
    failed/KEY.json         a cell that raised: its error and traceback (run again next time)
    sweep.nc                the assembled Dataset (:func:`assemble`), written at the end

A cell file holds the summaries as one variable ``summary`` (episode, summary_stat) and the
cell's status, error, steps, stop reason and run time as attributes (:func:`cell_dataset`).
Every file is written atomically (to ``NAME.part``, then renamed), so a cell file is complete
or absent. A cell counts as finished when its file exists (a ``.traces.nc`` file also serves a
sweep without traces); its name is the cell's key (:func:`~cbf_tune.sweep.spec.cell_key`), so a
cell whose config, plant version or cbf_tune version changed has another name and runs again.
Files of cells that are no longer in the plan stay (a reverted change finds them again).

The assembled Dataset
---------------------
Dimensions ``cell`` (every cell of the plan, in order) and ``episode`` (the most episodes of
any cell; fewer are padded with NaN); with traces also those of the run records (``step``,
``knob``, ``constraint``: :meth:`cbf_tune.RunResult.to_xarray`). Coordinates on ``cell``:
``key`` and one per swept axis, named by its path (``params.c``, ``seed``, ``label``; a value
that is not a number, string or boolean is stored as JSON text). Variables (:data:`SUMMARY`):
per cell ``status`` (done, stopped: the run ended on an error and its steps up to there are
summarized, failed: no result, missing: not run yet), ``error``, ``n_steps``,
``stop_reason``, ``wall_time_s`` (the only variable that depends on the machine); per
(cell, episode) the numbers of :class:`cbf_tune.runs.summary.EpisodeSummary` and
``frac_unsafe``.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .._version import __version__
from ..errors import RecordError
from ..runs.integrity import CHECKSUM_ATTR, content_digest
from ..runs.records import RunResult
from .spec import Cell, Sweep, canonical_json

if TYPE_CHECKING:
    import xarray as xr

__all__ = [
    "FORMAT",
    "SUMMARY",
    "CellOutcome",
    "SweepStore",
    "assemble",
    "cell_dataset",
    "is_sweep",
    "open_sweep",
    "summarize",
]

log = logging.getLogger(__name__)

#: The ``format`` attribute of an assembled sweep Dataset and of ``index.json``.
FORMAT = "cbf_tune sweep"
CELL_FORMAT = "cbf_tune sweep cell"

#: Per-episode summary variables: name → (units key of the record or unit, description).
SUMMARY: dict[str, tuple[str, str]] = {
    "J_start": ("J", "measured J at the first step"),
    "J_end": ("J", "measured J at the last step"),
    "h_start": ("h", "measured h at the first step (smallest over the constraints)"),
    "h_end": ("h", "measured h at the last step (smallest over the constraints)"),
    "h_min": ("h", "smallest measured h over the run and the constraints"),
    "steps_unsafe": ("1", "steps with a measured h < 0"),
    "frac_unsafe": ("1", "fraction of the steps with a measured h < 0"),
    "steps_relaxed": ("1", "steps where the safety QP was infeasible and relaxed"),
    "steps_held": ("1", "steps where the safety QP held θ̂ (no admissible step)"),
}


@dataclass
class CellOutcome:
    """What a worker returns for one cell (:func:`cbf_tune.sweep.engine.run_cell`).

    Attributes
    ----------
    key : str
    status : {"done", "stopped", "failed"}
        done: the run ended normally; stopped: it ended on a cbf_tune error and its record up
        to there is summarized; failed: it raised (no result).
    error : str or None
    summary : dict
        :data:`SUMMARY` name → array (episode,), and ``n_steps``, ``stop_reason``,
        ``wall_time_s``, ``units`` (for done and stopped cells).
    record : RunResult or None
        The full run record (sweeps with traces).
    plant_version, cbf_tune_version : object
        What the worker ran (checked against the cell's key by the driver).
    worker : str
        ``host:pid`` of the process that ran it.
    traceback : str
    """

    key: str
    status: str
    error: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    record: RunResult | None = None
    plant_version: Any = None
    cbf_tune_version: str = __version__
    worker: str = ""
    traceback: str = ""


def summarize(rec: RunResult) -> dict[str, Any]:
    """The per-episode summary arrays of a record (:data:`SUMMARY`) and its cell numbers."""
    s = rec.summary()
    eps = s.episodes
    out: dict[str, Any] = {
        name: np.array([getattr(e, name) for e in eps], dtype=float)
        for name in SUMMARY
        if name != "frac_unsafe"
    }
    n = max(s.steps, 1)
    out["frac_unsafe"] = out["steps_unsafe"] / n if s.steps else np.full(len(eps), np.nan)
    out["n_steps"] = int(s.steps)
    out["stop_reason"] = s.stop_reason
    out["wall_time_s"] = float(s.wall_time_s)
    out["units"] = {k: rec.units.get(k, "") for k in ("J", "h")}
    return out


# -------------------------------------------------------------- one cell
def cell_dataset(cell: Cell, outcome: CellOutcome, *, traces: bool) -> xr.Dataset:
    """A finished cell as a Dataset: its summaries as one variable ``summary`` (dims
    ``episode``, ``summary_stat``: the names of :data:`SUMMARY`, in ``attrs``), the cell's
    numbers in ``attrs``, and with ``traces`` the record's arrays (a run record).

    One variable, not one per number: a NetCDF variable costs a few ms to write (HDF5).
    """
    import xarray as xr

    sm = outcome.summary
    table = np.stack([np.asarray(sm[name], dtype=float) for name in SUMMARY], axis=-1)
    units = sm.get("units", {})
    summary = xr.Variable(
        ("episode", "summary_stat"),
        table,
        {
            "description": "per-episode summaries, columns named by summary_stats_json",
            "summary_stats_json": json.dumps(list(SUMMARY)),
            "units_json": json.dumps({k: units.get(u, u) for k, (u, _) in SUMMARY.items()}),
        },
    )
    attrs: dict[str, Any] = {} if traces else {"format": CELL_FORMAT}
    attrs.update(
        sweep_key=cell.key,
        sweep_status=outcome.status,
        sweep_error=outcome.error or "",
        sweep_n_steps=int(sm["n_steps"]),
        sweep_stop_reason=str(sm["stop_reason"]),
        sweep_wall_time_s=float(sm["wall_time_s"]),
        sweep_config_json=canonical_json(cell.config.to_dict()),
        sweep_plant_version=json.dumps(outcome.plant_version),
        sweep_cbf_tune_version=str(outcome.cbf_tune_version),
        sweep_worker=outcome.worker,
    )
    if traces and outcome.record is not None:
        ds = outcome.record.to_xarray()
        ds = ds.assign(summary=summary)
        ds.attrs.update(attrs)
        # still a run record: its checksum covers the summary and the sweep attributes too
        ds.attrs[CHECKSUM_ATTR] = content_digest(ds)
        return ds
    return xr.Dataset({"summary": summary}, attrs=attrs)


def _write_atomic(path: Path, write: Any) -> Path:
    """``write(tmp)`` then rename ``tmp`` to ``path``: the file is complete or absent. The
    temporary file is removed on any exception, SIGINT (KeyboardInterrupt) included."""
    tmp = path.with_name(path.name + ".part")
    try:
        write(tmp)
        os.replace(tmp, path)
    except (OSError, ValueError, TypeError) as exc:
        tmp.unlink(missing_ok=True)
        raise RecordError(f"cannot write {path}: {exc}") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


class SweepStore:
    """The folder of a sweep (module docstring)."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.cells_dir = self.root / "cells"
        self.failed_dir = self.root / "failed"
        self.index_path = self.root / "index.json"
        self.dataset_path = self.root / "sweep.nc"

    def prepare(self, sweep: Sweep, cells: Sequence[Cell]) -> None:
        """Make the folders and write the plan (``index.json``)."""
        try:
            self.cells_dir.mkdir(parents=True, exist_ok=True)
            self.failed_dir.mkdir(exist_ok=True)
        except OSError as exc:
            raise RecordError(f"cannot make the sweep folder {self.root}: {exc}") from exc
        index = {
            "format": FORMAT,
            "cbf_tune_version": __version__,
            "sweep": sweep.to_dict(),
            "axes": sweep.axes,
            "cells": [{"cell": c.index, "key": c.key, "values": c.values} for c in cells],
        }
        text = json.dumps(index, indent=1, default=str) + "\n"
        _write_atomic(self.index_path, lambda p: p.write_text(text, encoding="utf-8"))

    def cell_path(self, key: str, *, traces: bool) -> Path:
        return self.cells_dir / (f"{key}.traces.nc" if traces else f"{key}.nc")

    def finished(self, key: str, *, traces: bool) -> Path | None:
        """The file of a finished cell that serves a sweep with or without traces, or None.

        A cell stopped on an error (its record stored beside ``failed/KEY.json``) is not
        finished: it runs again."""
        if (self.failed_dir / f"{key}.json").exists():
            return None
        full = self.cell_path(key, traces=True)
        if full.exists():
            return full
        short = self.cell_path(key, traces=False)
        return short if not traces and short.exists() else None

    def write_cell(self, cell: Cell, ds: xr.Dataset, *, traces: bool) -> Path:
        """Write a finished cell's Dataset (:func:`cell_dataset`) atomically and drop an older
        failure of it."""
        path = self.cell_path(cell.key, traces=traces)
        _write_atomic(path, lambda p: ds.to_netcdf(p, engine="h5netcdf"))
        (self.failed_dir / f"{cell.key}.json").unlink(missing_ok=True)
        return path

    def write_dataset(self, ds: xr.Dataset) -> Path:
        """Write the assembled Dataset to ``sweep.nc`` atomically."""
        return _write_atomic(self.dataset_path, lambda p: ds.to_netcdf(p, engine="h5netcdf"))

    def write_failure(self, cell: Cell, outcome: CellOutcome) -> Path:
        """Record a failed cell's error (it runs again on the next run of the sweep)."""
        info = {
            "cell": cell.index,
            "key": cell.key,
            "values": cell.values,
            "error": outcome.error,
            "worker": outcome.worker,
            "traceback": outcome.traceback,
        }
        text = json.dumps(info, indent=1, default=str) + "\n"
        path = self.failed_dir / f"{cell.key}.json"
        return _write_atomic(path, lambda p: p.write_text(text, encoding="utf-8"))

    def failure(self, key: str) -> dict[str, Any] | None:
        path = self.failed_dir / f"{key}.json"
        if not path.exists():
            return None
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {"error": f"unreadable failure file {path}"}

    def load_cell(self, cell: Cell, *, traces: bool) -> xr.Dataset | None:
        """The Dataset of a finished cell (checked against the cell's key and config)."""
        import xarray as xr

        path = self.finished(cell.key, traces=traces)
        if path is None:
            return None
        try:
            with xr.open_dataset(path, engine="h5netcdf") as ds:
                ds.load()
        except (OSError, ValueError) as exc:
            raise RecordError(f"cannot read sweep cell {path}: {exc}") from exc
        if ds.attrs.get("sweep_key") != cell.key or ds.attrs.get(
            "sweep_config_json"
        ) != canonical_json(cell.config.to_dict()):
            raise RecordError(f"{path} is not the cell {cell.index} of this sweep (another config)")
        return ds

    def read_index(self) -> dict[str, Any]:
        try:
            index = json.loads(self.index_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise RecordError(f"{self.root} is not a sweep folder ({exc})") from exc
        if index.get("format") != FORMAT:
            raise RecordError(f"{self.index_path} is not a cbf_tune sweep index")
        return index


# ------------------------------------------------------------- assembly
def _coord(values: list[Any]) -> np.ndarray:
    """An axis's values as a coordinate: numbers, strings or booleans as such, else JSON."""
    if values and all(isinstance(v, bool) for v in values):
        return np.array(values, dtype=bool)
    if values and all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return np.array(values, dtype=np.int64)
    if values and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return np.array(values, dtype=float)
    if values and all(isinstance(v, str) for v in values):
        return np.array(values, dtype=object)
    return np.array([canonical_json(v) for v in values], dtype=object)


def assemble(
    cells: Sequence[Cell],
    axes: Sequence[str],
    data: Mapping[str, xr.Dataset],
    failures: Mapping[str, str | None],
    *,
    sweep: Sweep | None = None,
    traces: bool = False,
) -> xr.Dataset:
    """The sweep's Dataset (module docstring) from the finished cells' Datasets by key.

    ``failures`` maps the keys of failed cells to their errors; the other cells without data
    are ``missing``.
    """
    import xarray as xr

    n = len(cells)
    B = max((d.sizes.get("episode", 0) for d in data.values()), default=0)
    per_ep = {name: np.full((n, B), np.nan) for name in SUMMARY}
    status = np.empty(n, dtype=object)
    error = np.empty(n, dtype=object)
    n_steps = np.zeros(n, dtype=np.int64)
    stop = np.empty(n, dtype=object)
    wall = np.full(n, np.nan)
    units_of: dict[str, str] = {}
    for i, c in enumerate(cells):
        d = data.get(c.key)
        if d is None:
            failed = c.key in failures
            status[i] = "failed" if failed else "missing"
            error[i] = (failures.get(c.key) or "") if failed else ""
            stop[i] = ""
            continue
        at = d.attrs
        status[i] = at.get("sweep_status", "done")
        error[i] = at.get("sweep_error", "")
        table = d["summary"].values
        names = json.loads(d["summary"].attrs["summary_stats_json"])
        units = json.loads(d["summary"].attrs.get("units_json", "{}"))
        for k, name in enumerate(names):
            if name in per_ep:
                per_ep[name][i, : table.shape[0]] = table[:, k]
                units_of.setdefault(name, units.get(name, ""))
        n_steps[i] = int(at["sweep_n_steps"])
        stop[i] = str(at["sweep_stop_reason"])
        wall[i] = float(at["sweep_wall_time_s"])
    coords: dict[str, Any] = {
        "cell": np.arange(n),
        "key": ("cell", np.array([c.key for c in cells], dtype=object)),
    }
    for a in axes:
        coords[a] = ("cell", _coord([c.values.get(a) for c in cells]))
    data_vars: dict[str, Any] = {
        "status": ("cell", status, {"description": "done, stopped, failed or missing"}),
        "error": ("cell", error, {"description": "the error of a stopped or failed cell"}),
        "n_steps": ("cell", n_steps, {"description": "steps run (warm-up included)"}),
        "stop_reason": ("cell", stop, {"description": "why the run ended"}),
        "wall_time_s": ("cell", wall, {"units": "s", "description": "run time of the cell"}),
    }
    for name, (unit, desc) in SUMMARY.items():
        a = {"units": units_of.get(name, unit), "description": desc}
        data_vars[name] = (("cell", "episode"), per_ep[name], a)
    ds = xr.Dataset(data_vars, coords={**coords, "episode": np.arange(B)})
    if traces and data:
        ds = _with_traces(ds, cells, data)
    ds.attrs = {
        "format": FORMAT,
        "cbf_tune_version": __version__,
        "axes_json": json.dumps(list(axes)),
        "n_cells": n,
        "n_done": int((status == "done").sum()),
        "n_stopped": int((status == "stopped").sum()),
        "n_failed": int((status == "failed").sum()),
        "n_missing": int((status == "missing").sum()),
    }
    if sweep is not None:
        ds.attrs["sweep_json"] = canonical_json(sweep.to_dict())
    return ds


def _with_traces(ds: xr.Dataset, cells: Sequence[Cell], data: Mapping[str, xr.Dataset]):
    """Add the record arrays of every cell that has them (dims cell, step, ...)."""
    import xarray as xr

    parts, idx = [], []
    for i, c in enumerate(cells):
        d = data.get(c.key)
        if d is not None and "step" in d.dims:
            parts.append(d.drop_vars("summary").drop_attrs())
            idx.append(i)
    if not parts:
        return ds
    tr = xr.concat(parts, dim="cell", join="outer", coords="minimal", compat="override")
    tr = tr.assign_coords(cell=np.asarray(idx)).reindex(cell=ds["cell"].values)
    tr = tr.drop_vars([v for v in ("episode",) if v in tr.coords])
    return ds.merge(tr.drop_vars([c for c in tr.coords if c in ds.coords and c != "cell"]))


def is_sweep(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a sweep folder (with ``index.json``) or an assembled sweep file."""
    p = Path(path)
    if p.is_dir():
        return (p / "index.json").exists()
    if p.suffix == ".nc" and p.exists():
        import xarray as xr

        try:
            with xr.open_dataset(p, engine="h5netcdf") as ds:
                return ds.attrs.get("format") == FORMAT
        except Exception:
            return False
    return False


def open_sweep(path: str | os.PathLike, *, traces: bool | None = None) -> xr.Dataset:
    """A sweep's Dataset: from ``sweep.nc`` or, for a folder, from its cell files (so also of
    a sweep that was interrupted: its cells not run yet are ``missing``).

    Parameters
    ----------
    path : path
        The sweep folder or an assembled ``sweep.nc``.
    traces : bool, optional
        Include the full traces (default: as the sweep was run).
    """
    import xarray as xr

    p = Path(path)
    if p.is_file():
        try:
            with xr.open_dataset(p, engine="h5netcdf") as ds:
                ds.load()
        except (OSError, ValueError) as exc:
            raise RecordError(f"cannot read sweep {p}: {exc}") from exc
        if ds.attrs.get("format") != FORMAT:
            raise RecordError(f"{p} is not an assembled cbf_tune sweep")
        return ds
    store = SweepStore(p)
    index = store.read_index()
    sweep = Sweep.from_mapping(index["sweep"])
    cells = sweep.expand(validate=False)
    keys = [c["key"] for c in index["cells"]]
    if [c.key for c in cells] != keys:
        log.warning(
            "%s: the cell keys of the index differ from this installation's (another cbf_tune "
            "or plant version); reading the cells of the index",
            p,
        )
        cells = [
            Cell(index=i, config=c.config, values=e["values"], key=e["key"])
            for i, (c, e) in enumerate(zip(cells, index["cells"]))
        ]
    want = sweep.traces if traces is None else traces
    data = {c.key: d for c in cells if (d := store.load_cell(c, traces=want)) is not None}
    failures = {
        c.key: (f or {}).get("error")
        for c in cells
        if c.key not in data and (f := store.failure(c.key)) is not None
    }
    return assemble(cells, index["axes"], data, failures, sweep=sweep, traces=want)

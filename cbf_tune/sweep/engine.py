"""Run a sweep: each cell once, resumably, on a local pool or a Dask cluster.

:func:`run_sweep` expands the sweep into cells (:meth:`~cbf_tune.sweep.spec.Sweep.expand`,
which validates every cell first), skips the cells whose file is already in the sweep's
folder, submits the others to a backend (:mod:`cbf_tune.sweep.executors`) and writes each
result as it arrives (:class:`~cbf_tune.sweep.store.SweepStore`, atomically), then assembles
the Dataset (:func:`~cbf_tune.sweep.store.assemble`) and writes ``sweep.nc``.

Failure policy
--------------
* A cell that raises is **failed**: its error and traceback go to ``failed/KEY.json``, the
  sweep goes on, and the next run of the sweep tries it again.
* A run that ends on an error (a setting out of bounds, a NaN measurement: the run's own
  ``on_error="stop"``) is **stopped**: its record up to that step is summarized and stored
  (to be looked at), its error goes to ``failed/KEY.json`` too, the sweep exits 1, and the
  next run of the sweep tries it again (it is not a finished cell).
* A run that records an interruption (its ``stop_reason`` is
  :attr:`~cbf_tune.runs.stop.StopReason.INTERRUPTED`: a signal reached the worker) is
  **failed**: it is not stored and is retried.
* A result whose worker ran another cbf_tune or plant version than the cell's key names is
  failed, not stored (the cluster's installation differs from this one).
* A worker process that dies is replaced: a local pool is started again and the unfinished
  cells are submitted again (at most :data:`MAX_RESTARTS` times); on Dask the scheduler
  reruns them on the other workers.
* SIGINT (KeyboardInterrupt) ends the running cells at once; every cell finished before it is
  on disk, and running the sweep again runs only the others.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .._version import __version__
from ..errors import ConfigError
from ..runs.records import RunResult
from ..runs.runner import RunConfig, run
from ..runs.stop import StopReason
from .executors import Backend, PoolBroken, make_backend
from .spec import Cell, Sweep
from .store import CellOutcome, SweepStore, assemble, cell_dataset, summarize

if TYPE_CHECKING:
    import xarray as xr

__all__ = ["MAX_RESTARTS", "SweepResult", "run_cell", "run_sweep"]

log = logging.getLogger(__name__)

#: Times a broken local pool is started again before the unfinished cells are failed.
MAX_RESTARTS = 3


def run_cell(key: str, config: dict[str, Any], traces: bool) -> CellOutcome:
    """Run one cell (on a worker) and return its outcome; never raises for the cell's own
    failure (module docstring, "Failure policy")."""
    worker = f"{socket.gethostname()}:{os.getpid()}"
    lib = logging.getLogger("cbf_tune")
    level = lib.level
    # the run's own log records (e.g. "run stopped at step ...") are not printed by the
    # worker: the outcome carries the error, which the driver logs and stores
    lib.setLevel(logging.CRITICAL)
    try:
        rec = run(RunConfig.from_mapping(config), progress=False)
    except Exception as exc:  # any failure of this cell is its outcome, not the sweep's
        return CellOutcome(
            key=key,
            status="failed",
            error=f"{type(exc).__name__}: {exc}",
            worker=worker,
            traceback=traceback.format_exc(),
        )
    finally:
        lib.setLevel(level)
    if rec.stop_reason is StopReason.INTERRUPTED:  # older records' "interrupted (SIGINT)" too
        return CellOutcome(
            key=key, status="failed", error=rec.error or rec.stop_reason, worker=worker
        )
    return CellOutcome(
        key=key,
        status="stopped" if rec.error else "done",
        error=rec.error,
        summary=summarize(rec),
        record=rec if traces else None,
        plant_version=rec.meta.get("plant_version"),
        cbf_tune_version=__version__,
        worker=worker,
    )


@dataclass
class SweepResult:
    """What :func:`run_sweep` returns.

    Attributes
    ----------
    sweep : Sweep
    cells : list of Cell
    out : Path or None
        The sweep's folder (None: nothing was written).
    ran, reused : int
        Cells run now; cells found finished in ``out``.
    done, stopped, failed : int
        Cells by status after this run (module docstring).
    records : dict
        Key → RunResult of the cells run now (with ``keep_records``).
    """

    sweep: Sweep
    cells: list[Cell]
    out: Path | None
    ran: int = 0
    reused: int = 0
    done: int = 0
    stopped: int = 0
    failed: int = 0
    records: dict[str, RunResult] = field(default_factory=dict)
    _data: dict[str, Any] = field(default_factory=dict, repr=False)
    _failures: dict[str, str | None] = field(default_factory=dict, repr=False)

    @cached_property
    def dataset(self) -> xr.Dataset:
        """The assembled Dataset (:mod:`cbf_tune.sweep.store`)."""
        return assemble(
            self.cells,
            self.sweep.axes,
            self._data,
            self._failures,
            sweep=self.sweep,
            traces=self.sweep.traces,
        )

    def record(self, cell: int | Cell) -> RunResult:
        """The full record of a cell (a sweep with traces)."""
        c = self.cells[cell] if isinstance(cell, int) else cell
        if c.key in self.records:
            return self.records[c.key]
        d = self._data.get(c.key)
        if d is None or "step" not in d.dims:
            raise ConfigError(
                f"cell {c.index} has no record here (status: {self.status(c)}; run the sweep "
                f"with traces = true)"
            )
        return RunResult.from_xarray(d)

    def error(self, cell: Cell) -> str | None:
        """The error of a failed or stopped cell (None: none)."""
        d = self._data.get(cell.key)
        if d is not None:
            return d.attrs.get("sweep_error") or None
        return self._failures.get(cell.key)

    def status(self, cell: Cell) -> str:
        """done, stopped, failed or missing (:mod:`cbf_tune.sweep.store`)."""
        d = self._data.get(cell.key)
        if d is not None:
            return str(d.attrs.get("sweep_status", "done"))
        return "failed" if cell.key in self._failures else "missing"


class _Progress:
    """A rich progress bar of the cells (done, failed, ETA), or log lines off a terminal."""

    def __init__(self, total: int, *, reused: int, enabled: bool | None, where: str) -> None:
        self.total, self.done, self.failed = total, 0, 0
        self.bar = None
        self.where = where
        if enabled if enabled is not None else sys.stderr.isatty():
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.bar = Progress(
                TextColumn("[bold]sweep"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("cells · [red]{task.fields[failed]} failed[/red]"),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                TextColumn("{task.fields[note]}"),
                transient=False,
            )
            self.bar.start()
            note = f"({reused} finished before)" if reused else ""
            self.task = self.bar.add_task("cells", total=total, failed=0, note=note)
        log.info("sweep: %d cell(s) to run (%d finished before) on %s", total, reused, where)

    def advance(self, cell: Cell, outcome: CellOutcome) -> None:
        self.done += 1
        bad = outcome.status == "failed"
        self.failed += bad
        if self.bar is not None:
            self.bar.update(self.task, advance=1, failed=self.failed)
        level = logging.WARNING if bad else logging.INFO
        log.log(
            level,
            "cell %d/%d %s (%s)%s",
            self.done,
            self.total,
            outcome.status,
            ", ".join(f"{k}={v}" for k, v in cell.values.items()) or cell.key,
            f": {outcome.error}" if outcome.error else "",
        )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _check_versions(cell: Cell, out: CellOutcome) -> CellOutcome:
    """A result made with another cbf_tune or plant version than the cell's key is failed."""
    if out.status == "failed":
        return out
    if out.cbf_tune_version != __version__ or out.plant_version != cell.plant_version:
        return CellOutcome(
            key=cell.key,
            status="failed",
            error=(
                f"worker {out.worker} ran cbf_tune {out.cbf_tune_version} with plant version "
                f"{out.plant_version!r}, this sweep is cbf_tune {__version__} with plant "
                f"version {cell.plant_version!r}: install the same versions on the workers"
            ),
            worker=out.worker,
        )
    return out


def _drive(
    backend: Backend,
    cells: Sequence[Cell],
    traces: bool,
    on_outcome: Callable[[Cell, CellOutcome], None],
    check: Callable[[], None] | None = None,
) -> None:
    """Submit every cell, hand each outcome to ``on_outcome``; restart a broken pool."""
    todo = list(cells)
    restarts = 0
    while todo:
        futures = {backend.submit(run_cell, c.key, c.config.to_dict(), traces): c for c in todo}
        finished: set[str] = set()
        broken: PoolBroken | None = None
        for fut in backend.as_completed(futures):
            cell = futures[fut]
            try:
                outcome = backend.result(fut)
            except PoolBroken as exc:
                broken = exc
                continue
            except Exception as exc:  # e.g. distributed's KilledWorker: this cell failed
                outcome = CellOutcome(
                    key=cell.key, status="failed", error=f"{type(exc).__name__}: {exc}"
                )
            finished.add(cell.key)
            on_outcome(cell, _check_versions(cell, outcome))
            if check is not None:
                check()
        todo = [c for c in todo if c.key not in finished]
        if todo:
            restarts += 1
            if restarts > MAX_RESTARTS:
                for c in todo:
                    on_outcome(
                        c,
                        CellOutcome(
                            key=c.key,
                            status="failed",
                            error=f"worker processes died {restarts} times ({broken})",
                        ),
                    )
                return
            log.warning("%s; starting the pool again for %d cell(s)", broken, len(todo))
            backend.restart()


def run_sweep(
    sweep: Sweep,
    out: str | os.PathLike | None = None,
    *,
    processes: int | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    backend: Backend | None = None,
    progress: bool | None = None,
    keep_records: bool = False,
    check: Callable[[], None] | None = None,
) -> SweepResult:
    """Run every cell of ``sweep`` that is not finished in ``out``.

    Parameters
    ----------
    sweep : Sweep
    out : path, optional
        The sweep's folder (:mod:`cbf_tune.sweep.store`): finished cells there are reused,
        new ones written as they finish, the Dataset written to ``out/sweep.nc``. None: run
        every cell and keep the results in memory only.
    processes : int, optional
        Size of the local process pool (default: every core).
    workers : int, optional
        Start a local Dask cluster of this many worker processes instead.
    scheduler : str, optional
        Run on the Dask cluster of this scheduler (``tcp://HOST:8786``; default
        ``$DASK_SCHEDULER_ADDRESS`` if set).
    client : distributed.Client, optional
        Run on this Dask client's cluster.
    backend : Backend, optional
        A backend made by the caller (it is not closed here).
    progress : bool, optional
        Progress bar (default: only when stderr is a terminal).
    keep_records : bool
        Keep the full record of every cell run now in :attr:`SweepResult.records` (needs
        ``sweep.traces``).
    check : callable, optional
        Called after each finished cell (its result already stored); what it raises ends
        the sweep like a KeyboardInterrupt does (``cbf-tune sweep`` passes
        :meth:`cbf_tune.signals.SignalGuard.check`).

    Raises
    ------
    ConfigError
        A cell's config is invalid (before anything runs).
    KeyboardInterrupt
        On SIGINT, after ending the running cells; the finished ones are on disk.
    """
    if not isinstance(sweep, Sweep):
        raise ConfigError(f"sweep must be a cbf_tune.sweep.Sweep, got {type(sweep).__name__}")
    if keep_records and not sweep.traces:
        raise ConfigError("keep_records needs a sweep with traces = true")
    cells = sweep.expand()
    store = SweepStore(out) if out is not None else None
    res = SweepResult(sweep=sweep, cells=cells, out=None if store is None else store.root)
    traces = sweep.traces
    unique: dict[str, Cell] = {}
    if store is not None:
        store.prepare(sweep, cells)
    for c in cells:
        if c.key in unique or c.key in res._data:
            continue
        if store is not None and store.finished(c.key, traces=traces):
            res._data[c.key] = store.load_cell(c, traces=traces)
            res.reused += 1
        else:
            unique[c.key] = c
    todo = list(unique.values())

    def on_outcome(cell: Cell, outcome: CellOutcome) -> None:
        res.ran += 1
        if outcome.status == "failed":
            res._failures[cell.key] = outcome.error
            if store is not None:
                store.write_failure(cell, outcome)
        else:
            ds = cell_dataset(cell, outcome, traces=traces)
            if store is not None:
                store.write_cell(cell, ds, traces=traces)
                if outcome.status == "stopped":  # kept to look at, retried next time
                    store.write_failure(cell, outcome)
            res._data[cell.key] = ds
            if keep_records and outcome.record is not None:
                res.records[cell.key] = outcome.record
        bar.advance(cell, outcome)

    own = backend is None
    if todo:
        if own:
            backend = make_backend(
                n_cells=len(todo),
                processes=processes,
                workers=workers,
                scheduler=scheduler,
                client=client,
            )
        assert backend is not None
        bar = _Progress(len(todo), reused=res.reused, enabled=progress, where=backend.description)
        t0 = time.perf_counter()
        clean = False
        try:
            _drive(backend, todo, traces, on_outcome, check)
            clean = True
        finally:
            bar.close()
            if own:
                backend.close(kill=not clean)
        log.info("sweep: %d cell(s) in %.1f s", len(todo), time.perf_counter() - t0)
    statuses = [res.status(c) for c in cells]
    res.done, res.stopped = statuses.count("done"), statuses.count("stopped")
    res.failed = statuses.count("failed")
    if store is not None:
        store.write_dataset(res.dataset)
    return res

"""A study's runs as the cells of one sweep (:func:`cbf_tune.sweep.run_sweep`).

:func:`sweep_runs` is :func:`cbf_tune.comparisons.study.load_or_run` for many runs at once: a
run whose record another study saved (same config, same plant version, no error) is loaded
from there; the others run together as one list sweep (:meth:`cbf_tune.sweep.Sweep.from_configs`
with traces), on a local process pool of every core, or on the Dask cluster of
``$DASK_SCHEDULER_ADDRESS`` when it is set. Each run is rebuilt from its config in its own
process with its own seed, so its record is the one :func:`cbf_tune.run` makes in this process
(the studies' numbers do not depend on where the runs ran). Records are saved where asked.

:func:`run_parts` does the same for a study made of parts (:class:`Deferred`: the configs of a
part's runs and the measurement of their records): every part's runs are cells of one sweep.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

from cbf_tune.comparisons.study import StudyContext, find_record

from cbf_tune import RunConfig, RunResult
from cbf_tune.errors import PlantError
from cbf_tune.sweep import Sweep, run_sweep

__all__ = ["Deferred", "PlannedRun", "run_parts", "sweep_runs"]

log = logging.getLogger(__name__)

T = TypeVar("T")


@dataclass(frozen=True)
class PlannedRun:
    """One run of a study.

    Attributes
    ----------
    config : RunConfig
    filename : str, optional
        The record's file name: where ``search`` is looked in and ``save_to`` writes.
    search : sequence of Path
        Folders whose record of the same config is reused (other studies' folders).
    save_to : Path, optional
        Folder to save the record in when it is run here.
    """

    config: RunConfig
    filename: str | None = None
    search: Sequence[Path] = ()
    save_to: Path | None = None


def sweep_runs(
    ctx: StudyContext | None, runs: Sequence[PlannedRun], *, stopped: str = "keep"
) -> list[RunResult]:
    """The records of ``runs``, in order: reused where another study saved them, else run as
    one sweep (module docstring).

    Parameters
    ----------
    ctx : StudyContext, optional
        Notes where each named record came from in ``ctx.sources``.
    runs : sequence of PlannedRun
    stopped : {"keep", "raise"}
        A run that ended on an error: return its record (logged), or raise.

    Raises
    ------
    PlantError
        A run raised (no record), or stopped on an error with ``stopped="raise"``.
    """
    records: list[RunResult | None] = [None] * len(runs)
    todo: list[int] = []
    for i, r in enumerate(runs):
        found = find_record(r.config, r.filename, r.search) if r.filename and r.search else None
        if found is None:
            todo.append(i)
            continue
        records[i] = found[0]
        if ctx is not None and r.filename:
            ctx.sources[r.filename] = found[1]
    if todo:
        sweep = Sweep.from_configs([runs[i].config for i in todo], traces=True)
        res = run_sweep(sweep, progress=False, keep_records=True)
        for cell, i in zip(res.cells, todo):
            r = runs[i]
            status = res.status(cell)
            if status == "failed":
                raise PlantError(f"run {r.filename or i} of the study failed: {res.error(cell)}")
            rec = res.record(cell)
            if rec.error:
                if stopped == "raise":
                    raise PlantError(f"run {r.filename or i} stopped: {rec.error}")
                log.warning("%s stopped: %s", r.filename or f"run {i}", rec.error)
            if r.save_to is not None and r.filename:
                Path(r.save_to).mkdir(parents=True, exist_ok=True)
                rec.save(Path(r.save_to) / r.filename)
            if ctx is not None and r.filename:
                wall = float(rec.meta.get("wall_time_s", 0.0))
                ctx.sources[r.filename] = f"run here ({wall:.1f} s, a cell of a sweep)"
            records[i] = rec
    return [r for r in records if r is not None]


@dataclass
class Deferred(Generic[T]):
    """Runs planned now and measured after one sweep of every part's runs (:func:`run_parts`).

    Attributes
    ----------
    configs : list of RunConfig
        The part's runs.
    analyze : callable(list of RunResult) -> T
        Its measurement, given the records of ``configs`` in order.
    """

    configs: list[RunConfig]
    analyze: Callable[[list[RunResult]], T]


def run_parts(
    ctx: StudyContext | None, parts: Mapping[str, Deferred[Any]], *, stopped: str = "raise"
) -> dict[str, Any]:
    """Run the configs of every part as one sweep (:func:`sweep_runs`), then each part's
    ``analyze`` on its records: part name → its result."""
    flat = [PlannedRun(cfg) for p in parts.values() for cfg in p.configs]
    recs = sweep_runs(ctx, flat, stopped=stopped)
    out: dict[str, Any] = {}
    i = 0
    for name, p in parts.items():
        n = len(p.configs)
        out[name] = p.analyze(recs[i : i + n])
        i += n
    return out

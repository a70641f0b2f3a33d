"""Runs end to end: the runner, the run records (one schema, two encodings) and the figures.

* :mod:`cbf_tune.runs.runner` — :class:`RunConfig`, :func:`run`, :func:`tune`, :func:`replay`;
* :mod:`cbf_tune.runs.records` — :data:`SCHEMA`, :class:`RunResult`, NetCDF records and the
  crash-safe JSON-lines journal; :mod:`cbf_tune.runs.integrity` checks a record read back
  (format version, variables, checksum);
* :mod:`cbf_tune.signals` — SIGINT/SIGTERM stop a run between steps, its record kept;
* :mod:`cbf_tune.runs.figures` — the run figure and the teaching pictures.
"""

from .records import RunResult, load_record
from .runner import RunConfig, default_params, replay, run, tune
from .schema import SCHEMA, step_row
from .summary import EpisodeSummary, RunSummary

__all__ = [
    "SCHEMA",
    "EpisodeSummary",
    "RunConfig",
    "RunResult",
    "RunSummary",
    "default_params",
    "load_record",
    "replay",
    "run",
    "step_row",
    "tune",
]

"""Run records: :class:`RunResult` and its two encodings.

A record holds a run's configuration (enough to replay it), the library and
dependency versions, and every per-step array of :data:`~cbf_tune.runs.schema.SCHEMA`.

NetCDF (``.nc``, via xarray + h5netcdf)
    for simulated runs, written once at the end (atomically: into ``NAME.part``, then
    renamed; a process killed while saving leaves at most that visible ``.part`` file,
    which the next save to the same name replaces): a standard self-describing format
    (ncdump, xarray, netCDF4, MATLAB and most analysis tools read it). It carries its
    ``format_version`` and a checksum of its content, both checked on load
    (:mod:`cbf_tune.runs.integrity`).
Journal (``.jsonl``, JSON Lines, :mod:`cbf_tune.runs.journal`)
    for runs on a real machine, appended and flushed after every step, readable up to
    the last completed step after any crash.

:func:`load_record` reads both into the same :class:`RunResult`, and
:func:`journal_to_netcdf` converts a journal.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import RecordError
from ..filters.base import FilterStatus
from .integrity import CHECKSUM_ATTR, check_dataset, content_digest
from .journal import Journal, journal_arrays, read_journal
from .schema import FORMAT_VERSION, SCHEMA, SIGNAL_PREFIX, STEP_ARRAYS, _unjson, dumps
from .stop import StopReason
from .summary import EpisodeSummary, RunSummary

if TYPE_CHECKING:
    from ..plant_api.base import Plant

__all__ = ["RunResult", "journal_to_netcdf", "load_record"]

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """Every recorded array of a run, with its config and metadata.

    Arrays have a leading ``step`` axis of length N and an ``episode`` axis of
    length B (also for one episode): ``theta (N, B, n)``, ``J (N, B)``,
    ``h (N, B, m)``, ``G_h (N, B, m, n)``, ...; see :data:`cbf_tune.runs.schema.SCHEMA`
    for every variable and its units. ``theta_hat_final (B, n)`` is θ̂ after the
    last step. Exact-model arrays are None when not recorded. ``nonfinite (N, B)``
    marks the steps at which an episode was held for a NaN/inf measurement (all False
    when read from a version-1 record, which did not have it); ``capped (N, B)`` the steps
    shortened by the trust radius (all False in a record without it).
    """

    config: dict[str, Any]
    knob_names: list[str]
    constraint_names: list[str]
    t: np.ndarray
    theta: np.ndarray
    theta_hat: np.ndarray
    J: np.ndarray
    h: np.ndarray
    G_J: np.ndarray
    eta_J: np.ndarray
    G_h: np.ndarray
    eta_h: np.ndarray
    correction: np.ndarray
    safety_active: np.ndarray
    filter_status: np.ndarray
    theta_hat_final: np.ndarray
    J_exact: np.ndarray | None = None
    h_exact: np.ndarray | None = None
    grad_J: np.ndarray | None = None
    grad_h: np.ndarray | None = None
    nonfinite: np.ndarray | None = None
    capped: np.ndarray | None = None
    signals: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.nonfinite is None:
            self.nonfinite = np.zeros(np.shape(self.J), dtype=bool)
        if self.capped is None:
            self.capped = np.zeros(np.shape(self.J), dtype=bool)

    @property
    def n_steps(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_episodes(self) -> int:
        return int(self.theta_hat_final.shape[0])

    @property
    def stop_reason(self) -> StopReason:
        """Why the run ended (:class:`~cbf_tune.runs.stop.StopReason`; older records'
        free-text reasons are mapped)."""
        return StopReason.parse(self.meta.get("stop_reason", ""))

    @property
    def stop_detail(self) -> str:
        """Where and why it ended (``meta["stop_detail"]``; an older record's free text)."""
        detail = self.meta.get("stop_detail")
        if detail is not None:
            return str(detail)
        raw = str(self.meta.get("stop_reason", ""))
        return "" if raw in StopReason._value2member_map_ else raw

    @property
    def error(self) -> str | None:
        return self.meta.get("error")

    # ---------------------------------------------------------- summaries
    def summary(self, plant: Plant | None = None, *, optimum: bool = False) -> RunSummary:
        """Per-episode start/end J and h, min h, unsafe steps; with ``optimum`` and a
        model plant, the distance of the final θ̂ to IPOPT's constrained optimum from the
        episode's start."""
        N, B = self.J.shape
        hmin_step = self.h.min(axis=2) if self.h.size else np.zeros((N, B))
        held = np.asarray(self.nonfinite, dtype=bool)
        capped = np.asarray(self.capped, dtype=bool)
        eps = []
        for b in range(B):
            # an episode held for a NaN/inf: its start, end and minimum are those of its
            # finite measurements (the held steps are counted in steps_nonfinite)
            ok_J = np.flatnonzero(np.isfinite(self.J[:, b]))
            ok_h = np.flatnonzero(np.isfinite(hmin_step[:, b]))
            dist = None
            if optimum and plant is not None and plant.has_exact and N:
                try:
                    opt = plant.optimum(self.theta_hat[0, b], constrained=True)
                    if opt.success:
                        dist = float(np.linalg.norm(self.theta_hat_final[b] - opt.theta))
                except Exception as exc:  # IPOPT trouble: report no distance
                    log.warning("optimum of episode %d failed: %s", b, exc)
            eps.append(
                EpisodeSummary(
                    episode=b,
                    J_start=float(self.J[ok_J[0], b]) if ok_J.size else math.nan,
                    J_end=float(self.J[ok_J[-1], b]) if ok_J.size else math.nan,
                    h_start=float(hmin_step[ok_h[0], b]) if ok_h.size else math.nan,
                    h_end=float(hmin_step[ok_h[-1], b]) if ok_h.size else math.nan,
                    h_min=float(hmin_step[ok_h, b].min()) if ok_h.size else math.nan,
                    steps_unsafe=int((hmin_step[:, b] < 0).sum()),
                    dist_to_optimum=dist,
                    steps_relaxed=int((self.filter_status[:, b] == FilterStatus.RELAXED).sum()),
                    steps_held=int((self.filter_status[:, b] == FilterStatus.HELD).sum()),
                    steps_nonfinite=int(held[:, b].sum()) if held.size else 0,
                    steps_capped=int(capped[:, b].sum()) if capped.size else 0,
                )
            )
        return RunSummary(
            plant=str(self.config.get("plant", "")),
            algo=str(self.config.get("algo", "")),
            steps=N,
            stop_reason=self.stop_reason,
            stop_detail=self.stop_detail,
            episodes=eps,
            wall_time_s=float(self.meta.get("wall_time_s", 0.0)),
            error=self.error,
        )

    # ------------------------------------------------------------ xarray
    def _arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for name in STEP_ARRAYS:
            val = getattr(self, name)
            if val is not None:
                out[name] = val
        return out

    def to_xarray(self):
        """The record as an ``xarray.Dataset`` (dims step, episode, knob, constraint)."""
        import xarray as xr

        N, B = self.J.shape
        coords = {
            "step": np.arange(N),
            "episode": np.arange(B),
            "knob": list(self.knob_names),
            "constraint": list(self.constraint_names),
        }
        data_vars = {
            "t": (("step",), self.t, {"units": "s", "description": SCHEMA["t"].description})
        }
        for name, arr in self._arrays().items():
            spec = SCHEMA[name]
            data_vars[name] = (
                ("step", *spec.dims),
                arr,
                {"units": self.units.get(name, spec.units), "description": spec.description},
            )
        for sname, arr in self.signals.items():
            data_vars[SIGNAL_PREFIX + sname] = (
                ("step", "episode"),
                arr,
                {
                    "units": self.units.get(SIGNAL_PREFIX + sname, ""),
                    "description": f"plant signal {sname}",
                },
            )
        final = SCHEMA["theta_hat_final"]
        data_vars["theta_hat_final"] = (
            final.dims,
            self.theta_hat_final,
            {"units": self.units.get("theta_hat", final.units), "description": final.description},
        )
        attrs = {
            "title": "cbf_tune run record: "
            f"{self.config.get('plant', '')} / {self.config.get('algo', '')}",
            "format": "cbf_tune run record",
            "format_version": FORMAT_VERSION,
            "config_json": dumps(self.config),
            "meta_json": dumps(self.meta),
            "units_json": dumps(self.units),
        }
        ds = xr.Dataset(data_vars, coords=coords, attrs=attrs)
        ds.attrs[CHECKSUM_ATTR] = content_digest(ds)
        return ds

    @classmethod
    def from_xarray(cls, ds) -> RunResult:

        def get(name):
            return ds[name].values if name in ds.variables else None

        signals = {
            str(v)[len(SIGNAL_PREFIX) :]: ds[v].values
            for v in ds.data_vars
            if str(v).startswith(SIGNAL_PREFIX)
        }
        return cls(
            config=_unjson(json.loads(ds.attrs.get("config_json", "{}"))),
            knob_names=[str(k) for k in ds["knob"].values],
            constraint_names=[str(k) for k in ds["constraint"].values],
            t=ds["t"].values,
            theta_hat_final=ds["theta_hat_final"].values,
            signals=signals,
            meta=_unjson(json.loads(ds.attrs.get("meta_json", "{}"))),
            units=_unjson(json.loads(ds.attrs.get("units_json", "{}"))),
            **{name: get(name) for name in STEP_ARRAYS},
        )

    def save(self, path: str | os.PathLike, *, overwrite: bool = True) -> Path:
        """Write a NetCDF record (atomically: a complete file or none).

        With ``overwrite=False`` an existing file at ``path`` is an error
        (:class:`~cbf_tune.errors.RecordError`) instead of being replaced.
        """
        path = Path(path)
        if not overwrite and path.exists():
            raise RecordError(f"{path} exists; choose another path or pass overwrite=True")
        tmp = path.with_name(path.name + ".part")
        try:
            self.to_xarray().to_netcdf(tmp, engine="h5netcdf")
            os.replace(tmp, path)
        except (OSError, ValueError, ImportError) as exc:
            tmp.unlink(missing_ok=True)
            raise RecordError(f"cannot write record {path}: {exc}") from exc
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> RunResult:
        """Read a NetCDF record written by :meth:`save`, checking its format version, its
        variables and its checksum (:func:`~cbf_tune.runs.integrity.check_dataset`)."""
        import xarray as xr

        try:
            with xr.open_dataset(path, engine="h5netcdf") as ds:
                ds.load()
                check_dataset(ds, path)
                return cls.from_xarray(ds)
        except RecordError:
            raise
        except Exception as exc:  # a damaged file can fail anywhere in HDF5 or the decoders
            raise RecordError(f"cannot read record {path}: {type(exc).__name__}: {exc}") from exc

    @classmethod
    def from_journal(cls, journal: Journal) -> RunResult:
        """Assemble a result from a machine-run journal (:func:`~.journal.read_journal`).

        Raises :class:`~cbf_tune.errors.RecordError` naming the journal line of any value
        that is not what the schema says (a string for J, a wrong length, ...).
        """
        hd = journal.header
        knobs, cons = hd["knob"], hd["constraint"]
        n = len(knobs)
        steps = journal.steps
        arrays = journal_arrays(journal)
        meta = dict(hd.get("meta", {}))
        meta["events"] = journal.events
        meta["torn_tail"] = journal.torn_tail
        if journal.footer:
            meta.update(journal.footer)
        else:
            meta.setdefault("stop_reason", str(StopReason.UNFINISHED))
            meta.setdefault("stop_detail", "no footer: the run did not finish")
        # θ̂ after the last step is in the footer; a journal cut short (no footer) ends
        # at the θ̂ of its last completed step, or at the start if it has none
        if journal.footer and journal.footer.get("theta_hat_final") is not None:
            final = arrays.pop("theta_hat_final")
        elif steps:
            final = arrays["theta_hat"][-1]
        else:
            final = arrays.pop("theta0", np.full((1, n), np.nan))
        arrays.pop("theta0", None)
        arrays.pop("theta_hat_final", None)
        t = arrays.pop("t")
        signals = arrays.pop("signals")
        return cls(
            config=hd.get("config", {}),
            knob_names=list(knobs),
            constraint_names=list(cons),
            t=t,
            **arrays,
            theta_hat_final=np.asarray(final, dtype=float).reshape(1, n),
            signals=signals,
            meta=meta,
            units=hd.get("units", {}),
        )

    def to_pandas(self):
        """A long table: one row per (step, episode); vector variables as one column each."""
        import pandas as pd

        N, B = self.J.shape
        cols: dict[str, np.ndarray] = {
            "step": np.repeat(np.arange(N), B),
            "episode": np.tile(np.arange(B), N),
            "t": np.repeat(self.t, B),
        }
        for name, arr in self._arrays().items():
            spec = SCHEMA[name]
            flat = arr.reshape(N * B, -1)
            labels = _labels(spec.dims[1:], self.knob_names, self.constraint_names)
            if not labels:
                cols[name] = flat[:, 0]
            else:
                for j, lab in enumerate(labels):
                    cols[f"{name}[{lab}]"] = flat[:, j]
        for sname, arr in self.signals.items():
            cols[sname] = arr.reshape(-1)
        return pd.DataFrame(cols).set_index(["step", "episode"])


def _labels(dims: Sequence[str], knobs: list[str], cons: list[str]) -> list[str]:
    if not dims:
        return []
    lists = [knobs if d == "knob" else cons for d in dims]
    if len(lists) == 1:
        return list(lists[0])
    return [f"{a},{b}" for a in lists[0] for b in lists[1]]


def load_record(path: str | os.PathLike):
    """Load a run record (``.nc`` or ``.jsonl``) as a :class:`RunResult`, checked
    (:mod:`cbf_tune.runs.loader`): a damaged file is a RecordError naming it."""
    from .loader import check_result, check_size

    path = Path(path)
    if not path.exists():
        raise RecordError(f"no record at {path}")
    check_size(path)
    res = (
        RunResult.from_journal(read_journal(path))
        if path.suffix == ".jsonl"
        else RunResult.load(path)
    )
    check_result(res, path)  # shapes and finite values (runs.loader)
    return res


def journal_to_netcdf(journal: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Convert a machine-run journal into a NetCDF record with the same schema."""
    res = load_record(journal)
    return res.save(out)

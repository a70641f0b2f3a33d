"""Tuning runs end to end: drive ask → measure → tell, record everything.

Three lines of Python::

    from cbf_tune import RunConfig, run
    result = run(RunConfig(plant="prad", algo="safe", steps=2500))
    print(result.summary())

or, with objects you built yourself::

    result = tune(plant, SafeES(params, plant.default), steps=2500)

A :class:`RunConfig` is everything needed to rebuild the run (plant and its
options, algorithm, ES parameters, filter and solver, starts, seed), so a
record made by :func:`run` can be replayed exactly (:func:`replay`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ._validation import reject_unknown
from ._version import __version__
from .errors import CBFTuneError, ConfigError, ParameterError, RecordError, UnknownNameError
from .es import ClassicalES, SafeES, _ESBase
from .filters import FilterStatus, make_filter
from .params import ESParams
from .plant import Plant
from .records import FORMAT_VERSION, SCHEMA, SIGNAL_PREFIX, dumps, versions
from .registry import make_plant

__all__ = [
    "ALGORITHMS",
    "EpisodeSummary",
    "RunConfig",
    "RunResult",
    "RunSummary",
    "build",
    "default_params",
    "replay",
    "run",
    "tune",
]

log = logging.getLogger(__name__)

ALGORITHMS = ("safe", "classical", "penalty")
FILTERS = ("closed-form", "qp", "cvxpy")


def default_params(plant: Plant, **overrides: Any) -> ESParams:
    """ESParams from the plant's table of the paper's parameters, with overrides."""
    table = {k: v for k, v in plant.es_defaults.items() if k != "steps"}
    if not table and not overrides:
        raise ConfigError(
            f"plant {plant.name!r} has no default ES parameters; give them with --set "
            f"(dt, a, k, omega_f, omegas) or a config file"
        )
    return ESParams.from_mapping(table, **overrides)


@dataclass
class RunConfig:
    """Everything that defines a run (and lets it be replayed).

    Attributes
    ----------
    plant : str
        Registered plant name (``cbf-tune plants``).
    plant_options : dict
        Keyword options of the plant's constructor (e.g. noise, drift-free settings).
    algo : {"safe", "classical", "penalty"}
        Safe ES; Classical ES; Classical ES on J − w·Σh (set ``params["penalty"] = w``).
    params : dict
        ES parameters overriding the plant's table (keys of :class:`ESParams`).
    filter : {"closed-form", "qp", "cvxpy"}
        Safety filter of Safe ES.
    solver : str, optional
        QP backend (``qp``: a qpsolvers name, default osqp; ``cvxpy``: a cvxpy solver).
    filter_options : dict
        Options of the filter (``max_step``, ``on_infeasible``, ...).
    respect_bounds : bool
        Keep θ̂ within the plant's bounds shrunk by the dither amplitude (so the
        measured θ = θ̂ + S stays inside): adds bound rows to a QP filter.
    steps : int, optional
        Number of steps (warm-up included); default the plant's table.
    episodes : int
        B, the number of episodes advanced together.
    start : {"default", "random"}
        Start at the plant's default, or at random starts (``plant.random_starts``
        with ``spread``). ``theta0`` overrides both.
    spread : float
        Relative perturbation of random starts (0.2 = up to ±20 %).
    theta0 : list, optional
        Explicit start(s), shape (n,) or (B, n).
    seed : int, optional
        Seed of the plant's noise and of random starts.
    record_exact : bool
        Record the model's exact J, h, ∇J, ∇h at θ̂ each step (model plants).
    goal : float, optional
        Stop early when every episode has J ≤ goal.
    h_floor : float, optional
        Stop when any measured h falls below this floor (the higher-level shutdown).
    """

    plant: str = "quadratic"
    plant_options: dict[str, Any] = field(default_factory=dict)
    algo: Literal["safe", "classical", "penalty"] = "safe"
    params: dict[str, Any] = field(default_factory=dict)
    filter: Literal["closed-form", "qp", "cvxpy"] = "closed-form"
    solver: str | None = None
    filter_options: dict[str, Any] = field(default_factory=dict)
    respect_bounds: bool = False
    steps: int | None = None
    episodes: int = 1
    start: Literal["default", "random"] = "default"
    spread: float = 0.2
    theta0: list | None = None
    seed: int | None = 0
    record_exact: bool = True
    goal: float | None = None
    h_floor: float | None = None

    def __post_init__(self) -> None:
        if self.algo not in ALGORITHMS:
            raise UnknownNameError(
                f"unknown algorithm {self.algo!r}; choose one of {', '.join(ALGORITHMS)}"
            )
        if self.filter not in FILTERS:
            raise UnknownNameError(
                f"unknown filter {self.filter!r}; choose one of {', '.join(FILTERS)}"
            )
        if self.start not in ("default", "random"):
            raise ConfigError(f"start must be 'default' or 'random', got {self.start!r}")
        if (
            isinstance(self.episodes, bool)
            or int(self.episodes) != self.episodes
            or self.episodes < 1
        ):
            raise ConfigError(f"episodes must be an integer >= 1, got {self.episodes!r}")
        self.episodes = int(self.episodes)
        if self.steps is not None:
            if isinstance(self.steps, bool) or int(self.steps) != self.steps or self.steps < 1:
                raise ConfigError(f"steps must be an integer >= 1, got {self.steps!r}")
            self.steps = int(self.steps)
        if not (isinstance(self.spread, (int, float)) and 0 <= self.spread < 1):
            raise ConfigError(f"spread must be a number in [0, 1), got {self.spread!r}")
        if self.algo == "penalty" and not float(self.params.get("penalty", 0)) > 0:
            raise ConfigError(
                "algo 'penalty' (Classical ES on J − w·h) needs a weight: set params "
                "penalty=W (CLI: --set penalty=0.07)"
            )
        if self.algo != "safe" and (self.filter != "closed-form" or self.solver):
            raise ConfigError(f"algo {self.algo!r} has no safety filter; drop --filter/--solver")
        reject_unknown("ES parameter", self.params, ESParams.field_names())

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> RunConfig:
        """From a dict/TOML table; unknown keys are rejected naming the valid ones."""
        reject_unknown("run option", d, cls.field_names())
        return cls(**dict(d))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def build(config: RunConfig) -> tuple[Plant, _ESBase, int]:
    """Build the plant, the controller and the step count from a config."""
    opts = dict(config.plant_options)
    if "seed" not in opts:
        opts["seed"] = config.seed
    plant = make_plant(config.plant, **opts)
    params = default_params(plant, **config.params)
    steps = config.steps if config.steps is not None else int(plant.es_defaults.get("steps", 0))
    if steps < 1:
        raise ConfigError(f"plant {plant.name!r} has no default episode length; give steps")
    theta0 = starts(plant, config)
    if config.algo == "safe":
        fopts = dict(config.filter_options)
        if config.respect_bounds:
            if config.filter == "closed-form":
                raise ConfigError(
                    "respect_bounds adds bound rows to the QP: use filter 'qp' (or 'cvxpy')"
                )
            a = params.amplitudes(plant.n)
            fopts.setdefault("lower", plant.lower + a)
            fopts.setdefault("upper", plant.upper - a)
        filt = make_filter(config.filter, config.solver, **fopts)
        ctrl: _ESBase = SafeES(params, theta0, safety_filter=filt, n_constraints=plant.m)
    else:
        ctrl = ClassicalES(params, theta0)
    return plant, ctrl, steps


def starts(plant: Plant, config: RunConfig) -> np.ndarray:
    """The start(s) θ̂₀ of a config: (n,) for one episode, (B, n) for several."""
    B = config.episodes
    if config.theta0 is not None:
        th = np.asarray(config.theta0, dtype=float)
        if th.ndim == 1:
            th = np.repeat(th[None], B, axis=0) if B > 1 else th
        elif th.shape[0] != B:
            raise ConfigError(f"theta0 has {th.shape[0]} starts but episodes = {B}")
        plant.check_theta(th, name="theta0")
        return th
    if config.start == "random":
        rng = np.random.default_rng(None if config.seed is None else config.seed + 7919)
        th = plant.random_starts(B, rng=rng, spread=config.spread)
        return th if B > 1 else th[0]
    d = plant.default
    return np.repeat(d[None], B, axis=0) if B > 1 else d


# ------------------------------------------------------------------ results
@dataclass
class EpisodeSummary:
    episode: int
    J_start: float
    J_end: float
    h_start: float
    h_end: float
    h_min: float
    steps_unsafe: int
    dist_to_optimum: float | None = None
    steps_relaxed: int = 0
    steps_held: int = 0


@dataclass
class RunSummary:
    """Start and end J, h, the minimum h over the run, unsafe steps, distance to θ*."""

    plant: str
    algo: str
    steps: int
    stop_reason: str
    episodes: list[EpisodeSummary]
    wall_time_s: float
    error: str | None = None

    def to_pandas(self):
        import pandas as pd

        return pd.DataFrame([dataclasses.asdict(e) for e in self.episodes]).set_index("episode")

    def aggregate(self) -> dict[str, float]:
        """Batch aggregates: median end J, worst min h, episodes ending safe."""
        hmin = np.array([e.h_min for e in self.episodes])
        hend = np.array([e.h_end for e in self.episodes])
        jend = np.array([e.J_end for e in self.episodes])
        return {
            "median_J_end": float(np.median(jend)),
            "worst_h_min": float(hmin.min()),
            "ending_safe": int((hend >= 0).sum()),
            "ending_safe_2pct": int((hend >= -0.02).sum()),
            "episodes": len(self.episodes),
        }

    def __str__(self) -> str:
        lines = [
            f"{self.plant} · {self.algo} · {self.steps} steps · stop: {self.stop_reason}"
            f" · {self.wall_time_s:.2f} s"
        ]
        if self.error:
            lines.append(f"error: {self.error}")
        head = (
            f"{'ep':>3} {'J start':>11} {'J end':>11} {'h start':>9} {'h end':>9} "
            f"{'min h':>9} {'h<0':>5} {'|θ̂−θ*|':>9}"
        )
        lines.append(head)
        for e in self.episodes[:20]:
            d = "" if e.dist_to_optimum is None else f"{e.dist_to_optimum:9.4f}"
            lines.append(
                f"{e.episode:>3} {e.J_start:11.4g} {e.J_end:11.4g} {e.h_start:9.4f} "
                f"{e.h_end:9.4f} {e.h_min:9.4f} {e.steps_unsafe:5d} {d}"
            )
        if len(self.episodes) > 20:
            lines.append(f"... {len(self.episodes) - 20} more episodes")
        relaxed = sum(e.steps_relaxed for e in self.episodes)
        held = sum(e.steps_held for e in self.episodes)
        if relaxed or held:
            lines.append(
                f"safety QP: {relaxed} step(s) relaxed (infeasible: slack used), {held} held "
                f"(no admissible step: θ̂ kept); see filter_status in the record"
            )
        if len(self.episodes) > 1:
            agg = self.aggregate()
            lines.append(
                f"median J end {agg['median_J_end']:.4g} · worst min h {agg['worst_h_min']:.4f} · "
                f"ending safe {agg['ending_safe']}/{agg['episodes']} "
                f"(h >= -0.02: {agg['ending_safe_2pct']})"
            )
        return "\n".join(lines)


_ARRAYS = [name for name in SCHEMA if name != "t"]


@dataclass
class RunResult:
    """Every recorded array of a run, with its config and metadata.

    Arrays have a leading ``step`` axis of length N and an ``episode`` axis of
    length B (also for one episode): ``theta (N, B, n)``, ``J (N, B)``,
    ``h (N, B, m)``, ``G_h (N, B, m, n)``, ...; see :data:`cbf_tune.records.SCHEMA`
    for every variable and its units. ``theta_hat_final (B, n)`` is θ̂ after the
    last step. Exact-model arrays are None when not recorded.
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
    signals: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_episodes(self) -> int:
        return int(self.theta_hat_final.shape[0])

    @property
    def stop_reason(self) -> str:
        return str(self.meta.get("stop_reason", ""))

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
        eps = []
        for b in range(B):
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
                    J_start=float(self.J[0, b]) if N else math.nan,
                    J_end=float(self.J[-1, b]) if N else math.nan,
                    h_start=float(hmin_step[0, b]) if N else math.nan,
                    h_end=float(hmin_step[-1, b]) if N else math.nan,
                    h_min=float(hmin_step[:, b].min()) if N else math.nan,
                    steps_unsafe=int((hmin_step[:, b] < 0).sum()),
                    dist_to_optimum=dist,
                    steps_relaxed=int((self.filter_status[:, b] == FilterStatus.RELAXED).sum()),
                    steps_held=int((self.filter_status[:, b] == FilterStatus.HELD).sum()),
                )
            )
        return RunSummary(
            plant=str(self.config.get("plant", "")),
            algo=str(self.config.get("algo", "")),
            steps=N,
            stop_reason=self.stop_reason,
            episodes=eps,
            wall_time_s=float(self.meta.get("wall_time_s", 0.0)),
            error=self.error,
        )

    # ------------------------------------------------------------ xarray
    def _arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for name in _ARRAYS:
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
        data_vars["theta_hat_final"] = (
            ("episode", "knob"),
            self.theta_hat_final,
            {"units": self.units.get("theta_hat", "")},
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
        return xr.Dataset(data_vars, coords=coords, attrs=attrs)

    @classmethod
    def from_xarray(cls, ds) -> RunResult:
        import json

        from .records import _unjson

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
            **{name: get(name) for name in _ARRAYS},
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write a NetCDF record (atomically: a complete file or none)."""
        path = Path(path)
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
        """Read a NetCDF record written by :meth:`save`."""
        import xarray as xr

        try:
            with xr.open_dataset(path, engine="h5netcdf") as ds:
                ds.load()
                if ds.attrs.get("format") != "cbf_tune run record":
                    raise RecordError(f"{path} is not a cbf_tune run record")
                return cls.from_xarray(ds)
        except (OSError, ValueError, KeyError, ImportError) as exc:
            raise RecordError(f"cannot read record {path}: {exc}") from exc

    @classmethod
    def from_journal(cls, journal) -> RunResult:
        """Assemble a result from a machine-run journal (:func:`cbf_tune.records.read_journal`)."""
        hd = journal.header
        knobs, cons = hd["knob"], hd["constraint"]
        n, m = len(knobs), len(cons)
        steps = journal.steps
        N = len(steps)

        def stack(name, shape, dtype=float):
            arr = np.full((N, 1, *shape), np.nan if dtype is float else 0, dtype=dtype)
            for i, s in enumerate(steps):
                if name in s and s[name] is not None:
                    arr[i, 0] = np.asarray(s[name], dtype=dtype).reshape(shape)
            return arr

        sig_names = hd.get("signals", [])
        signals = {
            nm: np.array([[float(s.get("signals", {}).get(nm, np.nan))] for s in steps]).reshape(
                N, 1
            )
            for nm in sig_names
        }
        final = np.asarray(hd.get("theta0", [np.nan] * n), dtype=float)[None]
        if steps and "theta_hat_next" in steps[-1]:
            final = np.asarray(steps[-1]["theta_hat_next"], dtype=float)[None]
        meta = dict(hd.get("meta", {}))
        meta["events"] = journal.events
        meta["torn_tail"] = journal.torn_tail
        if journal.footer:
            meta.update(journal.footer)
        else:
            meta.setdefault("stop_reason", "interrupted (no footer: the run did not finish)")
        return cls(
            config=hd.get("config", {}),
            knob_names=list(knobs),
            constraint_names=list(cons),
            t=np.array([s.get("t", np.nan) for s in steps], dtype=float),
            theta=stack("theta", (n,)),
            theta_hat=stack("theta_hat", (n,)),
            J=stack("J", ()),
            h=stack("h", (m,)),
            G_J=stack("G_J", (n,)),
            eta_J=stack("eta_J", ()),
            G_h=stack("G_h", (m, n)),
            eta_h=stack("eta_h", (m,)),
            correction=stack("correction", (n,)),
            safety_active=stack("safety_active", (), bool),
            filter_status=stack("filter_status", (), np.int8),
            theta_hat_final=final,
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


# --------------------------------------------------------------------- running
def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
    except ImportError:  # pragma: no cover - rich is a dependency
        return None
    prog = Progress(
        TextColumn("[bold]tuning"),
        BarColumn(),
        TextColumn("step {task.completed}/{task.total}"),
        TextColumn("J {task.fields[J]}"),
        TextColumn("min h {task.fields[hmin]}"),
        TimeRemainingColumn(),
        transient=True,
    )
    prog.start()
    task = prog.add_task("run", total=total, J="-", hmin="-")
    return prog, task


def tune(
    plant: Plant,
    controller: _ESBase,
    steps: int,
    *,
    record_exact: bool = True,
    goal: float | None = None,
    h_floor: float | None = None,
    progress: bool | None = None,
    on_error: Literal["stop", "raise"] = "stop",
    callback: Callable[[int, Any, Any], None] | None = None,
    config: Mapping[str, Any] | None = None,
) -> RunResult:
    """Run ``controller`` on ``plant`` for ``steps`` steps and record everything.

    Parameters
    ----------
    plant : Plant
    controller : SafeES or ClassicalES
        Its θ̂₀ (one episode or a batch) is the start.
    steps : int
        Number of ask/measure/tell steps (warm-up included).
    record_exact : bool
        Also record the model's exact J, h, ∇J, ∇h at θ̂ each step (model plants).
    goal : float, optional
        Stop when every episode's measured J ≤ goal.
    h_floor : float, optional
        Stop when any measured h < h_floor (the higher-level shutdown of the paper).
    progress : bool, optional
        Show a progress bar (default: only when stderr is a terminal).
    on_error : {"stop", "raise"}
        On a cbf_tune error mid-run (a setting out of bounds, a NaN measurement, ...):
        return the steps completed so far with ``stop_reason = "error"`` (default),
        or raise.
    callback : callable(step, measurement, info), optional
        Called after every step.
    config : mapping, optional
        Stored in the result (a :class:`RunConfig`'s dict makes it replayable).
    """
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise ParameterError(f"steps must be an integer >= 1, got {steps!r}")
    steps = int(steps)
    B, n, m = controller.B, controller.n, plant.m
    if n != plant.n:
        raise ParameterError(f"controller has {n} parameters, plant {plant.name!r} has {plant.n}")
    exact = record_exact and plant.has_exact
    nan = np.nan
    arr = {
        "theta": np.full((steps, B, n), nan),
        "theta_hat": np.full((steps, B, n), nan),
        "J": np.full((steps, B), nan),
        "h": np.full((steps, B, m), nan),
        "G_J": np.full((steps, B, n), nan),
        "eta_J": np.full((steps, B), nan),
        "G_h": np.full((steps, B, m, n), nan),
        "eta_h": np.full((steps, B, m), nan),
        "correction": np.zeros((steps, B, n)),
        "safety_active": np.zeros((steps, B), dtype=bool),
        "filter_status": np.full((steps, B), FilterStatus.WARMUP, dtype=np.int8),
    }
    if exact:
        arr["J_exact"] = np.full((steps, B), nan)
        arr["h_exact"] = np.full((steps, B, m), nan)
        arr["grad_J"] = np.full((steps, B, n), nan)
        arr["grad_h"] = np.full((steps, B, m, n), nan)
    t = np.full(steps, nan)
    signals: dict[str, np.ndarray] = {}
    show = progress if progress is not None else sys.stderr.isatty()
    bar = _progress(steps, bool(show))
    t0 = time.perf_counter()
    stop_reason, error = "steps", None
    done = 0
    try:
        for i in range(steps):
            ti = controller.t
            theta = np.asarray(controller.ask()).reshape(B, n)
            st = controller.get_state()
            meas = plant.measure(theta, t=ti)
            J = np.asarray(meas.J, dtype=float).reshape(B)
            h = np.asarray(meas.h, dtype=float).reshape(B, m)
            if exact:
                ex = plant.exact(st.theta_hat, t=ti)
            info = controller.tell(
                J if controller.batched else float(J[0]), h if controller.batched else h[0]
            )
            t[i] = ti
            arr["theta"][i] = theta
            arr["theta_hat"][i] = st.theta_hat
            arr["J"][i] = J
            arr["h"][i] = h
            arr["G_J"][i] = st.G_J
            arr["eta_J"][i] = st.eta_J if st.initialized else J
            if st.G_h.shape[1] == m:
                arr["G_h"][i] = st.G_h
                arr["eta_h"][i] = st.eta_h if st.initialized else h
            arr["correction"][i] = np.asarray(info.correction).reshape(B, n)
            arr["safety_active"][i] = np.asarray(info.safety_active).reshape(B)
            arr["filter_status"][i] = np.asarray(info.status).reshape(B)
            if exact:
                arr["J_exact"][i] = ex.J
                arr["h_exact"][i] = ex.h
                arr["grad_J"][i] = ex.grad_J
                arr["grad_h"][i] = ex.grad_h
            for k, v in meas.signals.items():
                if k not in signals:
                    signals[k] = np.full((steps, B), nan)
                signals[k][i] = np.asarray(v, dtype=float).reshape(B)
            done = i + 1
            if callback is not None:
                callback(i, meas, info)
            if bar is not None and (i % 25 == 0 or i == steps - 1):
                bar[0].update(
                    bar[1],
                    completed=done,
                    J=f"{np.median(J):.4g}",
                    hmin=f"{np.nanmin(arr['h'][:done]):.4g}",
                )
            if h_floor is not None and float(h.min()) < h_floor:
                stop_reason = f"h below floor {h_floor:g} at step {i}"
                break
            if goal is not None and float(J.max()) <= goal:
                stop_reason = f"goal J <= {goal:g} reached at step {i}"
                break
    except CBFTuneError as exc:
        if on_error == "raise":
            raise
        stop_reason, error = "error", f"{type(exc).__name__}: {exc}"
        log.error("run stopped at step %d: %s", done, error)
    except KeyboardInterrupt:
        stop_reason = "interrupted"
    finally:
        if bar is not None:
            bar[0].stop()
    wall = time.perf_counter() - t0
    units = {
        "theta": plant.knobs[0].unit
        if len({k.unit for k in plant.knobs}) == 1
        else "see knob_units",
        "J": plant.cost.unit,
        "h": ",".join(s.unit for s in plant.safety),
    }
    units["theta_hat"] = units["theta"]
    units["knob_units"] = ",".join(k.unit for k in plant.knobs)
    for s in plant.signal_info:
        units[SIGNAL_PREFIX + s.name] = s.unit
    filt = getattr(controller, "safety_filter", None)
    meta = {
        "cbf_tune_version": __version__,
        "versions": versions(),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "wall_time_s": wall,
        "stop_reason": stop_reason,
        "error": error,
        "plant_description": plant.describe(),
        "es_params": controller.params.to_dict(),
        "controller": type(controller).__name__,
        "filter": None if filt is None else filt.describe(),
    }
    cut = slice(0, done)
    return RunResult(
        config=dict(config)
        if config is not None
        else {"plant": plant.name, "algo": type(controller).__name__},
        knob_names=plant.knob_names,
        constraint_names=[s.name for s in plant.safety],
        t=t[cut],
        theta_hat_final=np.asarray(controller.theta_hat).reshape(B, n),
        signals={k: v[cut] for k, v in signals.items()},
        meta=meta,
        units=units,
        **{k: v[cut] for k, v in arr.items()},
    )


def run(config: RunConfig | Mapping[str, Any], *, progress: bool | None = None) -> RunResult:
    """Build everything from ``config`` and :func:`tune`; the result is replayable."""
    if not isinstance(config, RunConfig):
        config = RunConfig.from_mapping(config)
    plant, ctrl, steps = build(config)
    return tune(
        plant,
        ctrl,
        steps,
        record_exact=config.record_exact,
        goal=config.goal,
        h_floor=config.h_floor,
        progress=progress,
        config=config.to_dict(),
    )


def replay(record: RunResult | str | os.PathLike) -> tuple[RunResult, float]:
    """Re-run a record's config; return the new result and the largest difference in θ̂, J, h.

    Needs a record made by :func:`run` (its config names the plant, parameters and seed).
    """
    from .records import load_record

    res = record if isinstance(record, RunResult) else load_record(record)
    cfg = dict(res.config)
    try:
        config = RunConfig.from_mapping(cfg)
    except (CBFTuneError, TypeError) as exc:
        raise RecordError(
            f"this record's config cannot be replayed ({exc}); use cbf_tune.run"
        ) from exc
    new = run(config, progress=False)
    diffs = [0.0]
    for name in ("theta_hat", "J", "h"):
        a, b = getattr(res, name), getattr(new, name)
        if a.shape != b.shape:
            return new, math.inf
        diffs.append(float(np.nanmax(np.abs(a - b))) if a.size else 0.0)
    return new, max(diffs)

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
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal

import numpy as np

from .._version import __version__
from ..core.es import ClassicalES, SafeES, _ESBase
from ..core.params import ESParams
from ..errors import CBFTuneError, ConfigError, ParameterError, RecordError, UnknownNameError
from ..filters import make_filter
from ..plant_api.base import Plant
from ..plant_api.registry import get_plant_class, make_plant
from ..validation import integer, reject_unknown
from .records import RunResult
from .schema import SIGNAL_PREFIX, allocate, step_row, versions

__all__ = [
    "ALGORITHMS",
    "RunConfig",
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
        self.episodes = integer("episodes", self.episodes, minimum=1, error=ConfigError)
        if self.steps is not None:
            self.steps = integer("steps", self.steps, minimum=1, error=ConfigError)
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
    steps = integer("steps", steps, minimum=1)
    B, n, m = controller.B, controller.n, plant.m
    if n != plant.n:
        raise ParameterError(f"controller has {n} parameters, plant {plant.name!r} has {plant.n}")
    exact = record_exact and plant.has_exact
    nan = np.nan
    arr = allocate(steps, B, n, m, exact=exact)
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
            for name, val in step_row(theta, J, h, st, info).items():
                arr[name][i] = val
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
        "plant_version": type(plant).version,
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
    Raises :class:`~cbf_tune.errors.RecordError` if the record's ``meta["plant_version"]``
    differs from the installed plant's :attr:`~cbf_tune.Plant.version`.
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
    factory = get_plant_class(config.plant)  # the version is a class attribute of the plant
    current = factory.version if isinstance(factory, type) else type(build(config)[0]).version
    recorded = res.meta.get("plant_version")
    if recorded != current:
        made = "no version (older than plant versions)" if recorded is None else repr(recorded)
        raise RecordError(
            f"this record of plant {config.plant!r} has plant version {made}, the installed "
            f"plant is version {current!r}: the model differs, so a replay would not reproduce "
            f"it. Run the config again with cbf_tune.run(RunConfig.from_mapping(record.config))"
        )
    new = run(config, progress=False)
    diffs = [0.0]
    for name in ("theta_hat", "J", "h"):
        a, b = getattr(res, name), getattr(new, name)
        if a.shape != b.shape:
            return new, math.inf
        diffs.append(float(np.nanmax(np.abs(a - b))) if a.size else 0.0)
    return new, max(diffs)

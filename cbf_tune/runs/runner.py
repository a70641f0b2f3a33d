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

A run never loses its completed steps: whatever stops it — a cbf_tune error, any
exception from the plant or the callback, a measurement of the wrong shape, SIGINT or
SIGTERM (:mod:`cbf_tune.signals`) — :func:`tune` returns the steps done so far with
``stop_reason`` ``"error"`` or ``"interrupted (SIGTERM)"`` and the cause in
``meta["error"]``. The config stored in such a record has ``steps`` = the completed
steps (``meta["steps_requested"]`` keeps what was asked), so it replays exactly.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import math
import os
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal

import numpy as np

from .._version import __version__
from ..core.es import ClassicalES, SafeES, _ESBase
from ..core.params import ESParams
from ..errors import (
    CBFTuneError,
    ConfigError,
    NonFiniteError,
    ParameterError,
    PlantError,
    RecordError,
    UnknownNameError,
)
from ..filters import ClosedFormFilter, CvxpyFilter, QPFilter, make_filter
from ..plant_api.base import Plant
from ..plant_api.registry import get_plant_class, make_plant
from ..signals import RunInterrupted, SignalGuard, signal_name
from ..validation import integer, number, reject_unknown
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
_FILTER_CLASSES = {"closed-form": ClosedFormFilter, "qp": QPFilter, "cvxpy": CvxpyFilter}
ON_NONFINITE = ("hold", "stop")


def _filter_option_names(kind: str) -> list[str]:
    """The keyword options of a filter's constructor (what ``filter_options`` may hold)."""
    sig = inspect.signature(_FILTER_CLASSES[kind].__init__)
    return [
        name
        for name, par in sig.parameters.items()
        if par.kind is inspect.Parameter.KEYWORD_ONLY and name != "solver"
    ]


def _flag(name: str, value: Any) -> bool:
    """A true boolean (a TOML ``true``/``false``, unquoted); "no" or 1 is refused."""
    if not isinstance(value, bool | np.bool_):
        raise ConfigError(
            f"{name} must be true or false (a boolean, unquoted in TOML), got {value!r}; "
            f'a string such as "no" or "false" is not a boolean'
        )
    return bool(value)


def _seed(name: str, value: Any) -> int | None:
    if value is None:
        return None
    fix = "e.g. seed = 4 (TOML) or --seed 4"
    return integer(name, value, minimum=0, fix=fix, error=ConfigError)


def _mapping(name: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise ConfigError(
            f"{name} must be a table of KEY = VALUE (a dict with string keys), got {value!r:.80}"
        )
    return dict(value)


def _optional_number(name: str, value: Any) -> float | None:
    return None if value is None else number(name, value, error=ConfigError)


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
    on_nonfinite : {"hold", "stop"}
        An episode of a batch measured NaN/inf: hold it, the others go on (default), or
        stop the run with an error. One episode always stops (a NaN raises).

    Notes
    -----
    Every field is checked at construction (:class:`~cbf_tune.errors.ConfigError`,
    naming the field and the expected form): names among their choices, counts integers,
    flags true booleans, numbers finite, tables dicts; unknown keys are refused.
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
    on_nonfinite: Literal["hold", "stop"] = "hold"

    def __post_init__(self) -> None:
        if not isinstance(self.plant, str) or not self.plant:
            raise ConfigError(f"plant must be a plant name (cbf-tune plants), got {self.plant!r}")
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
        if self.on_nonfinite not in ON_NONFINITE:
            raise ConfigError(f"on_nonfinite must be 'hold' or 'stop', got {self.on_nonfinite!r}")
        self.plant_options = _mapping("plant_options", self.plant_options)
        if "seed" in self.plant_options:
            self.plant_options["seed"] = _seed("plant_options.seed", self.plant_options["seed"])
        self.params = _mapping("params", self.params)
        self.filter_options = _mapping("filter_options", self.filter_options)
        if self.solver is not None and not isinstance(self.solver, str):
            raise ConfigError(f"solver must be a solver name, got {self.solver!r}")
        self.respect_bounds = _flag("respect_bounds", self.respect_bounds)
        self.record_exact = _flag("record_exact", self.record_exact)
        self.episodes = integer("episodes", self.episodes, minimum=1, error=ConfigError)
        if self.steps is not None:
            self.steps = integer("steps", self.steps, minimum=1, error=ConfigError)
        spread = number("spread", self.spread, nonneg=True, error=ConfigError)
        if not spread < 1:
            raise ConfigError(f"spread must be a number in [0, 1), got {self.spread!r}")
        self.seed = _seed("seed", self.seed)
        self.goal = _optional_number("goal", self.goal)
        self.h_floor = _optional_number("h_floor", self.h_floor)
        if self.theta0 is not None:
            if isinstance(self.theta0, str) or np.ndim(self.theta0) not in (1, 2):
                raise ConfigError(
                    f"theta0 must be a list of numbers (one start) or a list of such lists, "
                    f"got {self.theta0!r:.80}"
                )
        if self.algo == "penalty" and not _is_positive(self.params.get("penalty", 0)):
            raise ConfigError(
                "algo 'penalty' (Classical ES on J − w·h) needs a weight: set params "
                "penalty=W (CLI: --set penalty=0.07)"
            )
        if self.algo != "safe" and (self.filter != "closed-form" or self.solver):
            raise ConfigError(f"algo {self.algo!r} has no safety filter; drop --filter/--solver")
        reject_unknown("ES parameter", self.params, ESParams.field_names())
        valid = _filter_option_names(self.filter)
        try:
            reject_unknown(f"{self.filter} filter option", self.filter_options, valid)
        except CBFTuneError as exc:
            raise ConfigError(f"{exc} (see cbf_tune.filters for what each filter takes)") from exc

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


def _is_positive(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and value > 0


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
        ctrl: _ESBase = SafeES(
            params,
            theta0,
            safety_filter=filt,
            n_constraints=plant.m,
            on_nonfinite=config.on_nonfinite,
        )
    else:
        ctrl = ClassicalES(params, theta0, on_nonfinite=config.on_nonfinite)
    return plant, ctrl, steps


def starts(plant: Plant, config: RunConfig) -> np.ndarray:
    """The start(s) θ̂₀ of a config: (n,) for one episode, (B, n) for several."""
    B = config.episodes
    if config.theta0 is not None:
        th = _measured_array("theta0", config.theta0, ConfigError)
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


def _measured_array(name: str, value: Any, error: type[CBFTuneError] = PlantError) -> np.ndarray:
    """``value`` as a float array, refusing None, strings, bools and objects."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} = {value!r:.80} is not an array of numbers") from exc
    if arr.dtype.kind not in "fiu":
        raise error(f"{name} = {value!r:.80} is not a number or an array of numbers")
    return arr.astype(float)


def _measurement(plant: Plant, meas: Any, B: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """J (B,) and h (B, m) of a plant's measurement, or a PlantError naming what is wrong."""
    where = f"plant {plant.name!r}: measure()"
    if not (hasattr(meas, "J") and hasattr(meas, "h") and hasattr(meas, "signals")):
        raise PlantError(
            f"{where} returned {meas!r:.80}, not a Measurement (with J, h and signals)"
        )
    J = _measured_array(f"{where}.J", meas.J)
    h = _measured_array(f"{where}.h", meas.h)
    if J.size != B or h.size != B * m:
        raise PlantError(
            f"{where} returned J of shape {J.shape} and h of shape {h.shape}; expected "
            f"{B} value(s) of J and {B}×{m} of h for {B} episode(s) and {m} safety metric(s)"
        )
    return J.reshape(B), h.reshape(B, m)


def _finite_min(x: np.ndarray) -> float:
    """The smallest finite value of ``x`` (inf if none: held episodes measure NaN)."""
    low = float(x.min())
    return low if math.isfinite(low) else float(np.min(x, initial=np.inf, where=np.isfinite(x)))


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
        On an error mid-run — a cbf_tune error (a setting out of bounds, a NaN
        measurement, ...), any exception from the plant or the callback, a measurement
        of the wrong shape: return the steps completed so far with
        ``stop_reason = "error"`` and the cause in ``meta["error"]`` (default), or raise.
        SIGINT/SIGTERM always return the completed steps (``stop_reason =
        "interrupted (SIGTERM)"``, ``meta["signal"]``).
    callback : callable(step, measurement, info), optional
        Called after every step.
    config : mapping, optional
        Stored in the result (a :class:`RunConfig`'s dict makes it replayable). If the
        run stops on an error or a signal, its ``steps`` is set to the completed steps.
    """
    steps = integer("steps", steps, minimum=1)
    goal = None if goal is None else number("goal", goal)
    h_floor = None if h_floor is None else number("h_floor", h_floor)
    if not isinstance(record_exact, bool):
        raise ParameterError(f"record_exact must be True or False, got {record_exact!r}")
    if on_error not in ("stop", "raise"):
        raise ParameterError(f"on_error must be 'stop' or 'raise', got {on_error!r}")
    if callback is not None and not callable(callback):
        raise ParameterError(f"callback must be callable(step, meas, info), got {callback!r}")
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
    stop_reason, error, trace, signum = "steps", None, None, None
    done, st, st_step = 0, None, -1
    guard = SignalGuard(armed=False)
    try:
        with guard:
            guard.armed = True
            for i in range(steps):
                ti = controller.t
                theta = np.asarray(controller.ask()).reshape(B, n)
                st = controller.get_state()
                st_step = i
                meas = plant.measure(theta, t=ti)
                J, h = _measurement(plant, meas, B, m)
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
                        J=f"{np.nanmedian(J):.4g}" if np.isfinite(J).any() else "nan",
                        hmin=f"{np.nanmin(arr['h'][:done]):.4g}",
                    )
                if arr["nonfinite"][i].all():
                    raise NonFiniteError(
                        f"step {i}: the J or h of every episode was NaN/inf (all {B} held); "
                        f"the plant gives no usable measurement"
                    )
                if h_floor is not None and _finite_min(h) < h_floor:
                    stop_reason = f"h below floor {h_floor:g} at step {i}"
                    break
                if goal is not None and float(J.max()) <= goal:
                    stop_reason = f"goal J <= {goal:g} reached at step {i}"
                    break
                guard.check()  # a signal whose raise was swallowed (signals module)
            guard.armed = False
    except KeyboardInterrupt as exc:  # SIGINT/SIGTERM (RunInterrupted), or Ctrl-C elsewhere
        signum = exc.signum if isinstance(exc, RunInterrupted) else 2
        stop_reason = f"interrupted ({signal_name(signum)})"
        error = f"interrupted by {signal_name(signum)} at step {done}"
        log.warning("run %s after %d completed step(s)", stop_reason, done)
    except Exception as exc:
        guard.armed = False
        if on_error == "raise":
            raise
        stop_reason, error = "error", f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, CBFTuneError):  # a bug in a plant or callback: keep where
            trace = traceback.format_exc()
            log.debug("run stopped after %d completed step(s):\n%s", done, trace)
        log.error("run stopped after %d completed step(s): %s", done, error)
    finally:
        if bar is not None:
            bar[0].stop()
    if signum is None and guard.received is not None:  # a signal after the last step
        signum = guard.received
        stop_reason = f"interrupted ({signal_name(signum)})"
        error = f"interrupted by {signal_name(signum)} after the last step"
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
        "steps_completed": done,
    }
    if trace is not None:
        meta["traceback"] = trace
    if signum is not None:
        meta["signal"] = signal_name(signum)
    cfg = {"plant": plant.name, "algo": type(controller).__name__}
    if config is not None:
        cfg = dict(config)
    if error is not None and done >= 1 and config is not None:
        meta["steps_requested"] = steps
        cfg["steps"] = done  # the record replays exactly what was done
    # θ̂ after the last completed step: a step cut short (a signal inside tell) may have
    # moved the controller, so take the state saved before that step
    final = st.theta_hat if st is not None and st_step == done else controller.theta_hat
    final = np.asarray(final).reshape(B, n).copy()
    cut = slice(0, done)
    return RunResult(
        config=cfg,
        knob_names=plant.knob_names,
        constraint_names=[s.name for s in plant.safety],
        t=t[cut],
        theta_hat_final=final,
        signals={k: v[cut] for k, v in signals.items()},
        meta=meta,
        units=units,
        **{k: v[cut] for k, v in arr.items()},
    )


def run(
    config: RunConfig | Mapping[str, Any],
    *,
    progress: bool | None = None,
    built: tuple[Plant, _ESBase, int] | None = None,
) -> RunResult:
    """Build everything from ``config`` and :func:`tune`; the result is replayable.

    ``built``: the ``(plant, controller, steps)`` of :func:`build` (config), if the
    caller built them already (to check more before the run starts).
    """
    if not isinstance(config, RunConfig):
        config = RunConfig.from_mapping(config)
    plant, ctrl, steps = build(config) if built is None else built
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
    A run stopped by an error or a signal replays its completed steps (its config's
    ``steps``). The difference is ``inf`` when the two differ in length; NaN (held
    measurements) equals NaN.
    """
    from .records import load_record

    res = record if isinstance(record, RunResult) else load_record(record)
    if res.n_steps == 0:
        raise RecordError(f"this record has no completed step to replay ({res.stop_reason})")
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
        if not np.array_equal(np.isnan(a), np.isnan(b)):
            return new, math.inf
        d = np.abs(a - b)
        diffs.append(float(d[~np.isnan(d)].max(initial=0.0)))
    return new, max(diffs)

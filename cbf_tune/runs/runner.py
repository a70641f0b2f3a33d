"""Tuning runs end to end: drive ask → measure → tell, record everything.

Three lines of Python::

    from cbf_tune import RunConfig, run
    result = run(RunConfig(plant="prad", algo="safe", steps=2500))
    print(result.summary())

or, with objects you built yourself::

    result = tune(plant, SafeES(params, plant.default), steps=2500)

A :class:`RunConfig` is everything needed to rebuild the run (plant and its
options, algorithm, ES parameters, scaling, filter and solver, starts, seed), so a
record made by :func:`run` can be replayed exactly (:func:`replay`).

A run never loses its completed steps: whatever stops it — a cbf_tune error, any
exception from the plant or the callback, a measurement of the wrong shape, SIGINT or
SIGTERM (:mod:`cbf_tune.signals`) — :func:`tune` returns the steps done so far with
``stop_reason`` :class:`~cbf_tune.runs.stop.StopReason` ``"error"`` or
``"interrupted"`` (``meta["stop_detail"]``: the signal and the step) and the cause in
``meta["error"]``. The config stored in such a record has ``steps`` = the completed
steps (``meta["steps_requested"]`` keeps what was asked), so it replays exactly.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import sys
from collections.abc import Callable, Iterable, Mapping
from datetime import UTC, datetime
from typing import Any, Literal

import numpy as np

from .._version import __version__
from ..core.controllers import ALGORITHMS
from ..errors import CBFTuneError, ParameterError, RecordError
from ..plant_api.base import Plant
from ..plant_api.registry import get_plant_class
from ..signals import signal_name
from ..validation import integer
from .build import build, starts
from .config import RunConfig, default_params
from .exact import fill_exact
from .hooks import Callback, Progress
from .loop import Hook, Loop, Outcome, StopRules
from .records import RunResult
from .schema import SIGNAL_PREFIX, versions
from .sinks import ArraySink
from .sources import PlantSource
from .stop import Stop, StopReason

__all__ = [
    "ALGORITHMS",
    "RunConfig",
    "build",
    "default_params",
    "replay",
    "run",
    "starts",
    "tune",
]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------- running
def _left_bounds(plant: Plant, theta_hat: np.ndarray, i: int) -> str | None:
    """The stop reason if some episode's θ̂ is outside the knob bounds (or not finite).

    A plant that clips (``out_of_bounds="clip"``) applies a setting beyond a bound at the
    bound, so θ̂ may overshoot there (the studies count such steps); for it the limit is
    the bounds widened by one bound range on each side: θ̂ that far out is running away.
    """
    th = np.asarray(theta_hat)
    lo, hi = plant.lower, plant.upper
    if getattr(plant, "out_of_bounds", "raise") == "clip":
        lo, hi = lo - (hi - lo), hi + (hi - lo)
    out = ~((th >= lo) & (th <= hi))  # NaN counts as outside
    if not out.any():
        return None
    b, j = (int(x[0]) for x in np.nonzero(out))
    return (
        f"theta_hat left the knob bounds at step {i}: episode {b}, theta_hat[{b}, {j}] = "
        f"{th[b, j]:.6g} ({plant.knob_names[j]}) is outside its bounds [{lo[j]:g}, {hi[j]:g}]"
    )


def tune(
    plant: Plant,
    controller: Any,
    steps: int,
    *,
    record_exact: bool = True,
    goal: float | None = None,
    h_floor: float | None = None,
    stop_outside: bool = True,
    progress: bool | None = None,
    on_error: Literal["stop", "raise"] = "stop",
    callback: Callable[[int, Any, Any], None] | None = None,
    hooks: Iterable[Hook] = (),
    config: Mapping[str, Any] | None = None,
) -> RunResult:
    """Run ``controller`` on ``plant`` for ``steps`` steps and record everything.

    The run is :class:`~cbf_tune.runs.loop.Loop` with a
    :class:`~cbf_tune.runs.sources.PlantSource` and an
    :class:`~cbf_tune.runs.sinks.ArraySink` (the loop's step, hard floor, signals and
    errors are stated there).

    Parameters
    ----------
    plant : Plant
    controller : SafeES or ClassicalES
        Its θ̂₀ (one episode or a batch) is the start.
    steps : int
        Number of ask/measure/tell steps (warm-up included).
    record_exact : bool
        Also record the model's exact J, h, ∇J, ∇h at θ̂ each step (model plants;
        evaluated after the loop in batched calls: :mod:`cbf_tune.runs.exact`).
    goal : float, optional
        Stop when every episode's measured J ≤ goal (``stop_reason`` ``"goal"``).
    h_floor : float, optional
        Stop when any measured h < h_floor (the higher-level shutdown of the paper;
        ``"h_floor"``); that step is recorded and the controller is not told it.
    stop_outside : bool
        Stop, before measuring, when some episode's θ̂ has left the knob bounds (default
        True; for a clipping plant the bounds widened by their range on each side): a
        :class:`~cbf_tune.errors.BoundsError` "theta_hat left the knob bounds at step i:
        episode b, theta_hat[b, j] = value (knob) is outside its bounds [lower, upper]",
        handled by ``on_error`` (the default returns the record up to the step before;
        ``stop_reason`` ``"error"``, the loop's ``StopRules.outside``).
    progress : bool, optional
        Show a progress bar (default: only when stderr is a terminal).
    on_error : {"stop", "raise"}
        On an error mid-run — a cbf_tune error (a setting out of bounds, a NaN
        measurement, ...), any exception from the plant or the callback, a measurement
        of the wrong shape: return the steps completed so far with
        ``stop_reason = "error"`` and the cause in ``meta["error"]`` (default), or raise.
        SIGINT/SIGTERM always return the completed steps (``stop_reason =
        "interrupted"``, ``meta["signal"]``).
    callback : callable(step, measurement, info), optional
        Called after every step.
    hooks : iterable of :class:`~cbf_tune.runs.loop.Hook`
        More per-step hooks (after the callback).
    config : mapping, optional
        Stored in the result (a :class:`RunConfig`'s dict makes it replayable). If the
        run stops on an error or a signal, its ``steps`` is set to the completed steps.
    """
    steps = integer("steps", steps, minimum=1)
    outside = functools.partial(_left_bounds, plant) if stop_outside else None
    rules = StopRules(h_floor=h_floor, goal=goal, outside=outside)
    _check_options(record_exact, on_error, callback)
    B, n, m = controller.B, controller.n, plant.m
    if n != plant.n:
        raise ParameterError(f"controller has {n} parameters, plant {plant.name!r} has {plant.n}")
    exact = plant if record_exact and plant.has_exact else None
    sink = ArraySink(steps, B, n, m, exact=exact is not None)
    show = progress if progress is not None else sys.stderr.isatty()
    every = [Progress()] if show else []
    every += [Callback(callback)] if callback is not None else []
    loop = Loop(controller, PlantSource(plant, B), sink, rules=rules, hooks=[*every, *hooks])
    out = loop.run(steps, on_error=on_error)
    if exact is not None:
        _record_exact(plant, sink, out)
    return _result(plant, controller, sink, out, steps, config)


def _check_options(record_exact: Any, on_error: Any, callback: Any) -> None:
    if not isinstance(record_exact, bool):
        raise ParameterError(f"record_exact must be True or False, got {record_exact!r}")
    if on_error not in ("stop", "raise"):
        raise ParameterError(f"on_error must be 'stop' or 'raise', got {on_error!r}")
    if callback is not None and not callable(callback):
        raise ParameterError(f"callback must be callable(step, meas, info), got {callback!r}")


def _record_exact(plant: Plant, sink: ArraySink, out: Outcome) -> None:
    """The model at every recorded θ̂_i, in batched calls after the loop; a signal while it
    was evaluated marks the run interrupted after its last step."""
    late = fill_exact(plant, sink.arr, sink.t, out.done)
    if late is not None and out.stop.signum is None:
        name = signal_name(late)
        out.stop = Stop(StopReason.INTERRUPTED, f"{name} after the last step", signum=late)
        out.error = f"interrupted by {name} after the last step"


def _units(plant: Plant) -> dict[str, str]:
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
    return units


def _result(
    plant: Plant,
    controller: Any,
    sink: ArraySink,
    out: Outcome,
    steps: int,
    config: Mapping[str, Any] | None,
) -> RunResult:
    """The record of a finished :class:`~cbf_tune.runs.loop.Loop` run on a plant."""
    filt = getattr(controller, "safety_filter", None)
    scaling = getattr(controller, "scaling", None)
    done, stop = out.done, out.stop
    meta = {
        "cbf_tune_version": __version__,
        "versions": versions(),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "wall_time_s": out.wall_s,
        "stop_reason": str(stop.reason),
        "error": out.error,
        "plant_description": plant.describe(),
        "plant_version": type(plant).version,
        "es_params": controller.params.to_dict(),
        "controller": type(getattr(controller, "inner", controller)).__name__,
        "scaling": None if scaling is None else scaling.to_dict(),
        "filter": None if filt is None else filt.describe(),
        "steps_completed": done,
    }
    if stop.detail:
        meta["stop_detail"] = stop.detail
    if out.traceback is not None:
        meta["traceback"] = out.traceback
    if stop.signum is not None:
        meta["signal"] = signal_name(stop.signum)
    cfg = {"plant": plant.name, "algo": meta["controller"]}
    if config is not None:
        cfg = dict(config)
    if out.error is not None and done >= 1 and config is not None:
        meta["steps_requested"] = steps
        cfg["steps"] = done  # the record replays exactly what was done
    arrays = sink.arrays()
    return RunResult(
        config=cfg,
        knob_names=plant.knob_names,
        constraint_names=[s.name for s in plant.safety],
        theta_hat_final=out.theta_hat.reshape(controller.B, controller.n),
        meta=meta,
        units=_units(plant),
        **arrays,
    )


def run(
    config: RunConfig | Mapping[str, Any],
    *,
    progress: bool | None = None,
    built: tuple[Plant, Any, int] | None = None,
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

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
``stop_reason`` ``"error"`` or ``"interrupted (SIGTERM)"`` and the cause in
``meta["error"]``. The config stored in such a record has ``steps`` = the completed
steps (``meta["steps_requested"]`` keeps what was asked), so it replays exactly.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from typing import Any, Literal

import numpy as np

from .._version import __version__
from ..core.controllers import ALGORITHMS
from ..errors import (
    BoundsError,
    CBFTuneError,
    NonFiniteError,
    ParameterError,
    PlantError,
    RecordError,
)
from ..plant_api.base import Plant
from ..plant_api.registry import get_plant_class
from ..signals import RunInterrupted, SignalGuard, signal_name
from ..validation import integer, number
from .build import _measured_array, build, starts
from .config import RunConfig, default_params
from .exact import fill_exact
from .records import RunResult
from .schema import SIGNAL_PREFIX, allocate, step_row, versions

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
        Also record the model's exact J, h, ∇J, ∇h at θ̂ each step (model plants;
        evaluated after the loop in batched calls: :mod:`cbf_tune.runs.exact`).
    goal : float, optional
        Stop when every episode's measured J ≤ goal.
    h_floor : float, optional
        Stop when any measured h < h_floor (the higher-level shutdown of the paper);
        ``stop_reason`` "h below floor ...".
    stop_outside : bool
        Stop, before measuring, when some episode's θ̂ has left the knob bounds (default
        True; for a clipping plant the bounds widened by their range on each side): a
        :class:`~cbf_tune.errors.BoundsError` "theta_hat left the knob bounds at step i:
        episode b, theta_hat[b, j] = value (knob) is outside its bounds [lower, upper]",
        handled by ``on_error`` (the default returns the record up to the step before).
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
                if stop_outside and (why := _left_bounds(plant, st.theta_hat, i)) is not None:
                    raise BoundsError(why)  # stops (on_error="stop") with the record
                meas = plant.measure(theta, t=ti)
                J, h = _measurement(plant, meas, B, m)
                info = controller.tell(
                    J if controller.batched else float(J[0]), h if controller.batched else h[0]
                )
                t[i] = ti
                for name, val in step_row(theta, J, h, st, info).items():
                    arr[name][i] = val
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
    if exact:  # the model at every recorded θ̂_i, in batched calls after the loop
        late = fill_exact(plant, arr, t, done)
        guard.received = guard.received if guard.received is not None else late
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
    scaling = getattr(controller, "scaling", None)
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
        "controller": type(getattr(controller, "inner", controller)).__name__,
        "scaling": None if scaling is None else scaling.to_dict(),
        "filter": None if filt is None else filt.describe(),
        "steps_completed": done,
    }
    if trace is not None:
        meta["traceback"] = trace
    if signum is not None:
        meta["signal"] = signal_name(signum)
    cfg = {"plant": plant.name, "algo": meta["controller"]}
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

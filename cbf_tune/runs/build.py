"""From a :class:`~cbf_tune.runs.config.RunConfig` to the plant, the controller and the steps.

:func:`build` makes the plant (with the config's seed), the parameters of the algorithm
(:mod:`cbf_tune.core.controllers`: the plant's table with the config's overrides), the
start(s) (:func:`starts`), the safety filter and the controller. With a ``scaling`` the
controller runs in scaled coordinates (:class:`~cbf_tune.core.scaling.ScaledController`);
the filter's bounds and step limit, given in the plant's raw units, are converted to u:
``lower``, ``upper`` → (bound − ref) ⊘ scale, ``max_step`` → max_step ⊘ scale, and
``respect_bounds`` shrinks the box by the dither amplitude a in u.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..core.controllers import SAFE_ALGORITHMS, make_controller
from ..core.scaling import Scaling
from ..errors import CBFTuneError, ConfigError, PlantError
from ..filters import make_filter
from ..plant_api.base import Plant
from ..plant_api.registry import make_plant
from .config import RunConfig, default_params

__all__ = ["build", "scaling_of", "starts"]


def _measured_array(name: str, value: Any, error: type[CBFTuneError] = PlantError) -> np.ndarray:
    """``value`` as a float array, refusing None, strings, bools and objects."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} = {value!r:.80} is not an array of numbers") from exc
    if arr.dtype.kind not in "fiu":
        raise error(f"{name} = {value!r:.80} is not a number or an array of numbers")
    return arr.astype(float)


def scaling_of(plant: Plant, config: RunConfig) -> Scaling | None:
    """The config's :class:`~cbf_tune.core.scaling.Scaling` for ``plant`` (None: raw units)."""
    sc = Scaling.from_option(config.scaling, plant.lower, plant.upper)
    if sc is None:
        return None
    try:
        sc.h_to_scaled(np.zeros(plant.m))  # one h scale, or one per safety metric
    except CBFTuneError as exc:
        raise ConfigError(f"scaling: {exc}") from exc
    missing = [k for k in ("a", "k") if k not in config.params]
    if missing and not sc.is_identity:
        raise ConfigError(
            f"with a scaling the gains are in scaled units, but {', '.join(missing)} would come "
            f"from plant {plant.name!r}'s table of the paper's raw-unit parameters; give them "
            f"(cbf-tune design {plant.name} --out gains.toml writes a complete [es] table)"
        )
    return sc


def build(config: RunConfig) -> tuple[Plant, Any, int]:
    """Build the plant, the controller and the step count from a config."""
    opts = dict(config.plant_options)
    if "seed" not in opts:
        opts["seed"] = config.seed
    plant = make_plant(config.plant, **opts)
    params = default_params(plant, algo=config.algo, **config.params)
    steps = config.steps if config.steps is not None else int(plant.es_defaults.get("steps", 0))
    if steps < 1:
        raise ConfigError(f"plant {plant.name!r} has no default episode length; give steps")
    theta0 = starts(plant, config)
    sc = scaling_of(plant, config)
    filt = None
    if config.algo in SAFE_ALGORITHMS:
        fopts = dict(config.filter_options)
        if sc is not None:
            for key in ("lower", "upper"):
                if fopts.get(key) is not None:
                    fopts[key] = sc.to_scaled(_measured_array(key, fopts[key], ConfigError))
            if fopts.get("max_step") is not None:
                fopts["max_step"] = sc.step_to_scaled(
                    _measured_array("max_step", fopts["max_step"], ConfigError)
                )
        if config.respect_bounds:
            if config.filter == "closed-form":
                raise ConfigError(
                    "respect_bounds adds bound rows to the QP: use filter 'qp' (or 'cvxpy')"
                )
            a = params.amplitudes(plant.n)
            lo, hi = (
                (plant.lower, plant.upper)
                if sc is None
                else sc.bounds_to_scaled(plant.lower, plant.upper)
            )
            fopts.setdefault("lower", lo + a)
            fopts.setdefault("upper", hi - a)
        filt = make_filter(config.filter, config.solver, **fopts)
    ctrl = make_controller(
        config.algo,
        params,
        theta0,
        safety_filter=filt,
        n_constraints=plant.m if filt is not None else None,
        on_nonfinite=config.on_nonfinite,
        scaling=sc,
    )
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

"""The run configuration: :class:`RunConfig`, validated at construction.

A :class:`RunConfig` is everything needed to rebuild a run (plant and its options,
algorithm, ES parameters, scaling, filter and solver, starts, seed), so a record made by
:func:`cbf_tune.run` can be replayed exactly (:func:`cbf_tune.replay`). From a TOML file
(``cbf-tune run --config``) it reads the run options at the top level, the tables
``[params]``, ``[plant_options]``, ``[filter_options]`` and ``[scaling]``, and an ``[es]``
table as ``cbf-tune design --out`` writes it (its ``algo`` sets the algorithm, the rest
are ES parameters), so a designed gain file runs as it is.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ..core.controllers import ALGORITHMS, SAFE_ALGORITHMS, check_param_names, params_from_mapping
from ..core.params import ESParams
from ..errors import CBFTuneError, ConfigError, UnknownNameError
from ..filters import ClosedFormFilter, CvxpyFilter, QPFilter
from ..plant_api.base import Plant
from ..validation import integer, number, reject_unknown

__all__ = ["ALGORITHMS", "FILTERS", "ON_NONFINITE", "RunConfig", "default_params"]

FILTERS = ("closed-form", "qp", "cvxpy")
_FILTER_CLASSES = {"closed-form": ClosedFormFilter, "qp": QPFilter, "cvxpy": CvxpyFilter}
ON_NONFINITE = ("hold", "stop")
#: Keys of a ``scaling`` table.
SCALING_KEYS = ("scale", "ref", "J_scale", "h_scale", "source")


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


def default_params(plant: Plant, *, algo: str = "safe", **overrides: Any) -> ESParams:
    """The plant's table of the paper's parameters, with overrides.

    ``algo = "newton"`` gives :class:`~cbf_tune.core.fast_es.NewtonParams` (the table plus
    the Newton keys among the overrides); every other algorithm
    :class:`~cbf_tune.core.params.ESParams`. The table is in the plant's raw units.
    """
    table = {k: v for k, v in plant.es_defaults.items() if k != "steps"}
    if not table and not overrides:
        raise ConfigError(
            f"plant {plant.name!r} has no default ES parameters; give them with --set "
            f"(dt, a, k, omega_f, omegas) or a config file"
        )
    return params_from_mapping(algo, table, **overrides)


@dataclass
class RunConfig:
    """Everything that defines a run (and lets it be replayed).

    Attributes
    ----------
    plant : str
        Registered plant name (``cbf-tune plants``).
    plant_options : dict
        Keyword options of the plant's constructor (e.g. noise, drift-free settings).
    algo : {"safe", "classical", "penalty", "compensated", "newton"}
        Safe ES (the paper's); Classical ES; Classical ES on J − w·Σh (set
        ``params["penalty"] = w``); Γ-compensated Safe ES; Newton-based Safe ES
        (:mod:`cbf_tune.core.controllers`). The compensated and Newton controllers hold no
        episode of a batch: a NaN/inf measurement stops the run (``on_nonfinite`` is
        "stop" for them).
    params : dict
        ES parameters overriding the plant's table (keys of :class:`ESParams`; with
        ``algo = "newton"`` also those of :class:`~cbf_tune.core.fast_es.NewtonParams`).
        With a ``scaling`` they are in scaled units, and ``a`` and ``k`` must be given
        (the plant's table is in its raw units).
    scaling : None, "bounds" or dict
        Run the controller in scaled coordinates θ = ref + scale ⊙ u, J_u = J/J_scale,
        h_u = h/h_scale (:class:`~cbf_tune.core.scaling.Scaling`): ``"bounds"`` for the
        default scales (half each knob's bound range, ref the box centre), or a table of
        ``scale`` and ``ref`` (a number or one per knob), ``J_scale``, ``h_scale`` and
        ``source`` (as ``cbf-tune design`` writes it). None (default): raw units, the
        paper's parameters bit for bit. The record stores it (``meta["scaling"]``).
    filter : {"closed-form", "qp", "cvxpy"}
        Safety filter of the safe algorithms.
    solver : str, optional
        QP backend (``qp``: a qpsolvers name, default osqp; ``cvxpy``: a cvxpy solver).
    filter_options : dict
        Options of the filter (``max_step``, ``on_infeasible``, ...); ``lower``, ``upper``
        and ``max_step`` in the plant's raw knob units (converted with the scaling).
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
    algo: Literal["safe", "classical", "penalty", "compensated", "newton"] = "safe"
    params: dict[str, Any] = field(default_factory=dict)
    scaling: str | dict[str, Any] | None = None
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
        if self.algo not in SAFE_ALGORITHMS and (self.filter != "closed-form" or self.solver):
            raise ConfigError(f"algo {self.algo!r} has no safety filter; drop --filter/--solver")
        check_param_names(self.algo, self.params)
        if self.scaling is not None and not isinstance(self.scaling, str):
            self.scaling = _mapping("scaling", self.scaling)
            reject_unknown("scaling key", self.scaling, SCALING_KEYS, error=ConfigError)
        elif isinstance(self.scaling, str) and self.scaling != "bounds":
            raise ConfigError(
                f'scaling = {self.scaling!r}: give "bounds" (half the bound range per knob) or '
                f"a table of {', '.join(SCALING_KEYS)}"
            )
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
        """From a dict/TOML table; unknown keys are rejected naming the valid ones.

        An ``es`` table (``cbf-tune design --out``) is read as the gains: its ``algo`` sets
        ``algo`` (a different top-level ``algo`` is an error), its other keys are ES
        parameters, under those of ``params`` (which win).
        """
        d = dict(d)
        es = d.pop("es", None)
        if es is not None:
            es = dict(_mapping("es", es))
            algo = es.pop("algo", None)
            if algo is not None:
                if "algo" in d and d["algo"] != algo:
                    raise ConfigError(
                        f"algo = {d['algo']!r} but the [es] table says algo = {algo!r}; keep one"
                    )
                d["algo"] = algo
            d["params"] = {**es, **_mapping("params", d.get("params", {}))}
        reject_unknown("run option", d, [*cls.field_names(), "es"])
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _is_positive(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and value > 0

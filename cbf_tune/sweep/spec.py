"""What a sweep is: a base run config and the axes it varies; the cells and their keys.

A :class:`Sweep` is a base :class:`~cbf_tune.RunConfig` plus

* a **grid**: axis → list of values, every combination is a cell;
* a **list** of cells (``cells``): each entry a set of overrides, combined with every point
  of the grid (no grid: the entries are the cells; no entries: the grid points are).

An axis is a path into the run config: a field (``algo``, ``filter``, ``seed``, ``steps``,
``theta0``, ...) or a key of one of its tables: ``params.c`` (an ES parameter),
``plant_options.noise`` (a plant option), ``filter_options.max_step``. A value given for a
whole table (``params = {c = 1, k = 0.05}``) is merged into the base's table.

Each cell is one batched run (``episodes`` episodes advanced together). Its **key** is the
SHA-256 of the cell's complete config, the ``version`` of the plant class it runs and the
cbf_tune version (:func:`cell_key`): a changed config, plant model or library is a new key,
so it is never taken for a finished cell. Seeds are part of each cell's config, so where a
cell runs changes no number.

A sweep file (TOML; ``cbf-tune sweep --help``)::

    traces = false            # also store every step (the full run records)

    [base]                    # a run config: the keys of ``cbf-tune run --config``
    plant = "lebt"
    plant_options = { out_of_bounds = "clip" }
    steps = 2000

    [grid]                    # every combination
    "params.c" = [0.5, 1.0, 2.0]
    seed = [0, 1]

    [[cells]]                 # optional: variants, each combined with the grid
    label = "Safe ES"
    [[cells]]
    label = "Classical ES"
    algo = "classical"
"""

from __future__ import annotations

import hashlib
import itertools
import json
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._version import __version__
from ..errors import CBFTuneError, ConfigError
from ..plant_api.registry import get_plant_class, make_plant
from ..runs.build import starts
from ..runs.runner import RunConfig, default_params
from ..validation import reject_unknown

__all__ = ["DICT_FIELDS", "SWEEP_KEYS", "Cell", "Sweep", "cell_key", "plant_version"]

#: Run-config fields that are tables: an axis may name one of their keys (``params.c``).
DICT_FIELDS = ("params", "plant_options", "filter_options")
#: The top-level keys of a sweep file.
SWEEP_KEYS = ("base", "grid", "cells", "traces", "out")
#: Keys of a ``[[cells]]`` entry that are not run options.
LABEL = "label"


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"{type(x).__name__} is not a value of a run config")


def canonical_json(x: Any) -> str:
    """JSON with sorted keys and no spaces (the text a key is hashed from)."""
    return json.dumps(x, sort_keys=True, separators=(",", ":"), default=_jsonable)


def plant_version(plant: str, plant_options: Mapping[str, Any] | None = None) -> Any:
    """The ``version`` of the plant class that ``plant`` names (None if it has none).

    A factory that is not a class is called with ``plant_options`` to find its class.
    """
    factory = get_plant_class(plant)
    cls = factory if isinstance(factory, type) else type(factory(**dict(plant_options or {})))
    return getattr(cls, "version", None)


def cell_key(config: RunConfig, version: Any = ...) -> str:
    """The key of a cell: 20 hex digits of the SHA-256 of its config, plant and library version.

    Parameters
    ----------
    config : RunConfig
    version : optional
        The plant class's ``version`` (looked up when not given).
    """
    if version is ...:
        version = plant_version(config.plant, config.plant_options)
    payload = {"config": config.to_dict(), "plant_version": version, "cbf_tune": __version__}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()[:20]


@dataclass(frozen=True)
class Cell:
    """One cell of a sweep: one batched run.

    Attributes
    ----------
    index : int
        Position in the sweep (the ``cell`` coordinate).
    config : RunConfig
        The complete run config.
    values : dict
        Axis → this cell's value (only the swept axes).
    key : str
        :func:`cell_key` of the config.
    plant_version : object
        The plant class's ``version`` the key was made with.
    """

    index: int
    config: RunConfig
    values: dict[str, Any]
    key: str
    plant_version: Any = None


def _flatten(what: str, d: Mapping[str, Any]) -> dict[str, Any]:
    """``{"params": {"c": x}}`` → ``{"params.c": x}`` (only for the table fields)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if k in DICT_FIELDS and isinstance(v, Mapping) and v:
            for sub, val in v.items():
                out[f"{k}.{sub}"] = val
        else:
            out[str(k)] = v
    for path in out:
        _check_path(what, path)
    return out


def _check_path(what: str, path: str) -> None:
    head, _, sub = path.partition(".")
    if path == LABEL and what.startswith("cells"):
        return
    reject_unknown(f"{what} key", [head], RunConfig.field_names(), error=ConfigError)
    if sub and head not in DICT_FIELDS:
        raise ConfigError(
            f"{what}: {path!r} names a key of {head!r}, which is not a table; tables are "
            f"{', '.join(DICT_FIELDS)} (e.g. 'params.c')"
        )
    if head == "params" and sub:
        from ..core.fast_es import NewtonParams  # every ES parameter (the cell checks algo)

        reject_unknown("ES parameter", [sub], NewtonParams.field_names(), error=ConfigError)


def _apply(base: dict[str, Any], path: str, value: Any) -> None:
    head, _, sub = path.partition(".")
    if sub:
        base[head] = {**base.get(head, {}), sub: value}
    elif head in DICT_FIELDS and isinstance(value, Mapping):
        base[head] = {**base.get(head, {}), **value}
    else:
        base[head] = value


@dataclass
class Sweep:
    """A base run config and the axes it varies (module docstring).

    Parameters
    ----------
    base : RunConfig or mapping
        The run every cell starts from.
    grid : mapping of str to sequence
        Axis → values; the cells are every combination (in the order given, the last axis
        fastest).
    cells : sequence of mapping
        Variants (axis → value, and an optional ``label``), each combined with the grid.
    traces : bool
        Store every step of every cell (the full run records), not only the summaries.
    """

    base: RunConfig | Mapping[str, Any] = field(default_factory=RunConfig)
    grid: Mapping[str, Sequence[Any]] = field(default_factory=dict)
    cells: Sequence[Mapping[str, Any]] = ()
    traces: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.base, RunConfig):
            base = self.base.to_dict()
        elif isinstance(self.base, Mapping):
            reject_unknown("base run option", self.base, RunConfig.field_names(), error=ConfigError)
            base = dict(self.base)
        else:
            raise ConfigError(f"base must be a RunConfig or a table, got {self.base!r}")
        self.base = base
        if not isinstance(self.grid, Mapping):
            raise ConfigError(f"grid must be a table of axis = [values], got {self.grid!r}")
        grid = _flatten("grid", self.grid)
        for axis, vals in grid.items():
            if isinstance(vals, (str, bytes, Mapping)) or not isinstance(vals, Sequence):
                raise ConfigError(
                    f"grid axis {axis!r} must be a list of values, got {vals!r} (write "
                    f"{axis} = [{vals!r}] for one value, or move it to [base])"
                )
            if len(vals) == 0:
                raise ConfigError(f"grid axis {axis!r} has no values")
        self.grid = grid
        if isinstance(self.cells, (str, Mapping)) or not isinstance(self.cells, Iterable):
            raise ConfigError(f"cells must be a list of tables, got {self.cells!r}")
        entries = []
        for i, entry in enumerate(self.cells):
            if not isinstance(entry, Mapping):
                raise ConfigError(f"cells[{i}] must be a table of overrides, got {entry!r}")
            entries.append(_flatten(f"cells[{i}]", entry))
        clash = sorted({p for e in entries for p in e} & set(grid))
        if clash:
            raise ConfigError(
                f"{', '.join(map(repr, clash))} is both a grid axis and set in [[cells]]; set "
                f"each axis in one place"
            )
        self.cells = entries
        if not isinstance(self.traces, bool):
            raise ConfigError(f"traces must be true or false, got {self.traces!r}")

    # -------------------------------------------------------------- reading
    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> Sweep:
        """From a sweep file's table; unknown keys are rejected with the closest valid one."""
        reject_unknown("sweep key", d, SWEEP_KEYS, error=ConfigError)
        if "base" not in d:
            raise ConfigError("a sweep needs a [base] table: the run config every cell starts from")
        return cls(
            base=d["base"],
            grid=d.get("grid", {}),
            cells=d.get("cells", ()),
            traces=d.get("traces", False),
        )

    @classmethod
    def from_toml(cls, path: str | Path) -> Sweep:
        """Read a sweep file (module docstring)."""
        try:
            with open(path, "rb") as f:
                d = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"cannot read sweep file {path}: {exc}") from exc
        try:
            return cls.from_mapping(d)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from exc

    @classmethod
    def from_configs(cls, configs: Sequence[RunConfig], *, traces: bool = False) -> Sweep:
        """A list sweep of complete run configs: one cell per config, in order.

        The base is ``RunConfig()``; each cell sets the fields (and table keys, ``params.c``)
        where its config differs from it, so the swept axes are the paths that some config
        sets.
        """
        if isinstance(configs, RunConfig) or not all(isinstance(c, RunConfig) for c in configs):
            raise ConfigError("configs must be a sequence of RunConfig")
        default = RunConfig().to_dict()
        cells = []
        for cfg in configs:
            d = json.loads(canonical_json(cfg.to_dict()))
            over: dict[str, Any] = {}
            for k, v in d.items():
                if k in DICT_FIELDS:
                    over.update({f"{k}.{sub}": val for sub, val in v.items()})
                elif v != default[k]:
                    over[k] = v
            cells.append(over)
        return cls(base=default, cells=cells, traces=traces)

    def to_dict(self) -> dict[str, Any]:
        """The sweep as a table (what :meth:`from_mapping` reads)."""
        return {
            "base": dict(self.base),
            "grid": {k: list(v) for k, v in self.grid.items()},
            "cells": [dict(e) for e in self.cells],
            "traces": self.traces,
        }

    # ---------------------------------------------------------------- cells
    @property
    def axes(self) -> list[str]:
        """The swept axes: the paths set in ``cells`` (first seen first), then the grid's."""
        seen = dict.fromkeys(p for e in self.cells for p in e)
        return [*seen, *self.grid]

    def expand(self, *, validate: bool = True) -> list[Cell]:
        """The cells, in order: each ``cells`` entry with every grid point (last axis fastest).

        With ``validate`` each distinct plant is built once and each cell's ES parameters are
        checked against it, so a bad value fails here, naming the cell, before anything runs.
        """
        entries = self.cells or [{}]
        axes = self.axes
        points = list(itertools.product(*self.grid.values())) if self.grid else [()]
        versions: dict[str, Any] = {}
        plants: dict[str, Any] = {}
        out: list[Cell] = []
        for entry in entries:
            for point in points:
                over = {**entry, **dict(zip(self.grid, point))}
                label = over.pop(LABEL, None)
                d = json.loads(canonical_json(self.base))  # a deep copy
                for path, val in over.items():
                    _apply(d, path, val)
                i = len(out)
                where = ", ".join(f"{k}={v!r}" for k, v in {**entry, **over}.items())
                try:
                    cfg = RunConfig.from_mapping(d)
                    pkey = canonical_json([cfg.plant, cfg.plant_options])
                    if pkey not in versions:
                        versions[pkey] = plant_version(cfg.plant, cfg.plant_options)
                        if validate:
                            opts = {"seed": cfg.seed, **cfg.plant_options}
                            plants[pkey] = make_plant(cfg.plant, **opts)
                    if validate:
                        default_params(plants[pkey], algo=cfg.algo, **cfg.params)
                        if cfg.theta0 is not None:  # its length and bounds, as a run checks
                            starts(plants[pkey], cfg)
                except (CBFTuneError, TypeError) as exc:
                    raise ConfigError(f"cell {i} ({where or 'the base'}): {exc}") from exc
                values = {a: _get(cfg, a) for a in axes if a != LABEL}
                if LABEL in axes:
                    values = {LABEL: "" if label is None else str(label), **values}
                out.append(
                    Cell(
                        index=i,
                        config=cfg,
                        values=values,
                        key=cell_key(cfg, versions[pkey]),
                        plant_version=versions[pkey],
                    )
                )
        return out


def _get(cfg: RunConfig, path: str) -> Any:
    """The value of an axis in a config (None where a table lacks the key)."""
    head, _, sub = path.partition(".")
    val = getattr(cfg, head)
    return val.get(sub) if sub else val

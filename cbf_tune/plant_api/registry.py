"""Plant registry: the plants the CLI and the studies can list and build.

Plants are found through the ``cbf_tune.plants`` entry-point group, the same
way for the built-in plants (declared in cbf_tune's own ``pyproject.toml``)
and for a user's package::

    # in your package's pyproject.toml
    [project.entry-points."cbf_tune.plants"]
    mymachine = "mypkg.plant:MyMachine"

A plant can also be registered at run time with :func:`register_plant`.
Entry points are loaded lazily, on the first lookup; one that fails to import
is reported by name (with the import error) when it is asked for, and does not
hide the others.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Callable
from importlib import metadata
from typing import Any

from ..errors import PlantError, UnknownNameError
from ..validation import reject_unknown
from .base import Plant

__all__ = ["PlantRegistry", "get_plant_class", "make_plant", "plant_names", "register_plant"]

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "cbf_tune.plants"

PlantFactory = Callable[..., Plant]


class PlantRegistry:
    """Name → plant factory, filled from entry points and :meth:`register`."""

    def __init__(self, group: str = ENTRY_POINT_GROUP) -> None:
        self.group = group
        self._factories: dict[str, PlantFactory] = {}
        self._entry_points: dict[str, metadata.EntryPoint] | None = None
        self._broken: dict[str, str] = {}

    def _scan(self) -> dict[str, metadata.EntryPoint]:
        if self._entry_points is None:
            self._entry_points = {ep.name: ep for ep in metadata.entry_points(group=self.group)}
        return self._entry_points

    def register(self, name: str, factory: PlantFactory, *, overwrite: bool = False) -> None:
        """Register ``factory`` (a Plant subclass or a callable returning a Plant) as ``name``."""
        if not name or not name.replace("-", "_").replace(".", "_").isidentifier():
            raise UnknownNameError(
                f"plant name {name!r} must be a non-empty identifier-like string (e.g. 'prad')"
            )
        if not callable(factory):
            raise TypeError(f"factory for {name!r} must be callable, got {factory!r}")
        if not overwrite and name in self._factories:
            raise UnknownNameError(
                f"plant {name!r} is already registered; pass overwrite=True to replace it"
            )
        self._factories[name] = factory

    def names(self) -> list[str]:
        """Every registered plant name, sorted."""
        return sorted(set(self._factories) | set(self._scan()))

    def get(self, name: str) -> PlantFactory:
        """The factory registered as ``name``."""
        if name in self._factories:
            return self._factories[name]
        ep = self._scan().get(name)
        if ep is None:
            raise UnknownNameError(
                f"unknown plant {name!r}; registered plants are: {', '.join(self.names())}. "
                f"Add your own with cbf_tune.register_plant(name, PlantClass) or an entry point "
                f"in the {self.group!r} group"
            )
        try:
            factory = ep.load()
        except Exception as exc:  # import errors of a third-party plant
            raise PlantError(
                f"plant {name!r} (entry point {ep.value!r}) failed to import: {exc}"
            ) from exc
        self._factories[name] = factory
        return factory

    def make(self, name: str, **options: Any) -> Plant:
        """Build the plant ``name`` with keyword ``options``."""
        factory = self.get(name)
        try:
            sig = inspect.signature(factory)
        except (TypeError, ValueError):  # builtins without a signature: let the call decide
            sig = None
        if sig is not None and not any(
            p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values()
        ):
            valid = [
                p.name
                for p in sig.parameters.values()
                if p.kind
                in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
            ]
            reject_unknown(f"option of plant {name!r}", options, valid)
        plant = factory(**options)
        if not isinstance(plant, Plant):
            raise PlantError(
                f"factory for plant {name!r} returned {type(plant).__name__}, not a "
                f"cbf_tune.Plant; subclass cbf_tune.Plant (or CasadiPlant)"
            )
        return plant


_DEFAULT = PlantRegistry()


def register_plant(name: str, factory: PlantFactory, *, overwrite: bool = False) -> None:
    """Register a plant under ``name`` in the default registry."""
    _DEFAULT.register(name, factory, overwrite=overwrite)


def plant_names() -> list[str]:
    """Names of every plant in the default registry."""
    return _DEFAULT.names()


def get_plant_class(name: str) -> PlantFactory:
    """The factory (usually the class) registered as ``name``."""
    return _DEFAULT.get(name)


def make_plant(name: str, **options: Any) -> Plant:
    """Build a registered plant: ``make_plant("prad", seed=1)``."""
    return _DEFAULT.make(name, **options)

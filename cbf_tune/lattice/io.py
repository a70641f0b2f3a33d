"""Lattice files: a plain TOML file becomes a :class:`~.plant.PlantSpec` (and a plant).

The format, table by table (units as in :mod:`.elements` and :mod:`.beam`)::

    [plant]                       # name, title, version; slice_length [m] (default 0.1)
    name = "my_line"
    title = "My line: 3 quads, spot size on a screen"
    version = "1"

    [beam]                        # Beam.from_parameters keys; energy = total [eV]
    species = "electron"          # or mass [eV]; kinetic_energy [eV] instead of energy
    energy = 107e6
    sigma_x = 2e-4                # mu_<c>, sigma_<c>, cov_<a><b>, current [A]
    sigma_px = 4e-6

    [loss]                        # the paper's loss model (used with an aperture)
    k1 = 0.02                     # [1/m²]
    k2 = 100.0                    # [1/m³]

    [constants]                   # names usable in expressions
    target = 5e-5

    [[element]]                   # in beam order; type: drift, quadrupole, dipole,
    type = "drift"                # horizontal_corrector, vertical_corrector, screen, bpm,
    name = "D1"                   # marker, aperture; then the element's fields
    length = 0.5

    [[knob]]                      # attribute = θ · scale
    name = "Q1"
    target = "Q1.k1"
    unit = "1/m^2"
    default = 10.0
    lower = -30.0
    upper = 30.0

    [cost]                        # name, expr, unit, description
    expr = "(SCREEN.sigma_x - target)**2"

    [[safety]]                    # one table per metric h (safe where h >= 0)
    name = "on_screen"
    expr = "SCREEN.half_width - 3*SCREEN.sigma_x - SCREEN.mu_x"

    [[signal]]                    # diagnostics reported with every measurement
    name = "sigma_x"
    expr = "SCREEN.sigma_x"

    [es]                          # the plant's Safe ES defaults (cbf_tune.ESParams keys, steps)
    [starts]                      # optional: keep random starts where signal >= min
    keep = "b"
    min = 0.2

Unknown tables and keys are errors (a typo is not silently ignored).
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import Any

from ..errors import ConfigError, ParameterError
from ..plant_api import Knob
from .beam import beam_from_mapping
from .elements import ELEMENT_TYPES, Element
from .plant import KnobSpec, LatticePlant, PlantSpec, Quantity, StartRule, plant_class
from .transport import Lattice, LossModel

__all__ = ["element_from_mapping", "lattice_plant", "load_spec", "spec_from_mapping"]

_TABLES = {
    "plant", "beam", "loss", "constants", "element", "knob", "cost", "safety", "signal", "es",
    "starts",
}  # fmt: skip


def _keys(what: str, d: Mapping[str, Any], allowed: set[str], required: set[str] = set()) -> None:  # noqa: B006
    unknown = set(d) - allowed
    if unknown:
        raise ConfigError(
            f"{what}: unknown key(s) {', '.join(sorted(unknown))}; allowed: "
            f"{', '.join(sorted(allowed))}"
        )
    missing = required - set(d)
    if missing:
        raise ConfigError(f"{what}: missing key(s) {', '.join(sorted(missing))}")


def element_from_mapping(d: Mapping[str, Any]) -> Element:
    """An element from a ``[[element]]`` table (``type``, ``name`` and the element's fields)."""
    d = dict(d)
    t = d.pop("type", None)
    cls = ELEMENT_TYPES.get(t)  # type: ignore[arg-type]
    if cls is None:
        raise ConfigError(
            f"element {d.get('name', '?')!r}: type {t!r} is not one of {', '.join(ELEMENT_TYPES)}"
        )
    allowed = {f.name for f in dataclasses.fields(cls)}
    _keys(f"{t} {d.get('name', '?')!r}", d, allowed, {"name"})
    if "misalignment" in d:
        d["misalignment"] = tuple(d["misalignment"])
    try:
        return cls(**d)
    except TypeError as exc:
        raise ConfigError(f"element {d.get('name')!r}: {exc}") from exc


def _quantity(what: str, d: Mapping[str, Any], default_name: str | None = None) -> Quantity:
    d = dict(d)
    if default_name is not None:
        d.setdefault("name", default_name)
    _keys(what, d, {"name", "expr", "unit", "description"}, {"name", "expr"})
    return Quantity(**d)


def _knob(d: Mapping[str, Any]) -> KnobSpec:
    d = dict(d)
    _keys(
        f"knob {d.get('name', '?')!r}",
        d,
        {"name", "target", "unit", "default", "lower", "upper", "scale", "physical_unit",
         "description"},
        {"name", "target", "lower", "upper"},
    )  # fmt: skip
    target = d.pop("target")
    d.setdefault("unit", "1")
    d.setdefault("default", 0.0)
    d.setdefault("description", f"tunes {target}")
    return KnobSpec(Knob(**d), target)


def spec_from_mapping(d: Mapping[str, Any], *, source: str = "lattice") -> PlantSpec:
    """A :class:`PlantSpec` from the tables of a lattice file (module docstring)."""
    _keys(source, d, _TABLES, {"plant", "beam", "element", "knob", "cost", "safety"})
    pl = dict(d["plant"])
    _keys(f"{source} [plant]", pl, {"name", "title", "version", "slice_length"}, {"name"})
    loss = dict(d.get("loss", {}))
    _keys(f"{source} [loss]", loss, {"k1", "k2"})
    starts = d.get("starts")
    if starts is not None:
        _keys(f"{source} [starts]", starts, {"keep", "min"}, {"keep", "min"})
        starts = StartRule(starts["keep"], float(starts["min"]))
    try:
        return PlantSpec(
            name=pl["name"],
            title=pl.get("title", pl["name"]),
            version=str(pl.get("version", "1")),
            lattice=Lattice(tuple(element_from_mapping(e) for e in d["element"])),
            beam=beam_from_mapping(d["beam"]),
            knobs=tuple(_knob(k) for k in d["knob"]),
            cost=_quantity(f"{source} [cost]", d["cost"], "J"),
            safety=tuple(_quantity(f"{source} [[safety]]", q) for q in d["safety"]),
            signals=tuple(_quantity(f"{source} [[signal]]", q) for q in d.get("signal", ())),
            loss=LossModel(**loss),
            slice_length=float(pl.get("slice_length", 0.1)),
            constants={k: float(v) for k, v in dict(d.get("constants", {})).items()},
            es_defaults={
                k: tuple(v) if isinstance(v, list) else v for k, v in d.get("es", {}).items()
            },
            starts=starts,
        )
    except ParameterError as exc:
        raise ConfigError(f"{source}: {exc}") from exc


def load_spec(path: str | PathLike[str]) -> PlantSpec:
    """Read a TOML lattice file into a :class:`PlantSpec`."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"lattice file {str(p)!r} does not exist") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"lattice file {str(p)!r} is not valid TOML: {exc}") from exc
    return spec_from_mapping(data, source=str(p))


def lattice_plant(path: str | PathLike[str], **options: Any) -> LatticePlant:
    """The plant of a TOML lattice file: ``lattice_plant("my_line.toml", seed=0)``.

    Its version is the file's ``version`` plus the spec's fingerprint, so a record made with
    another lattice is never replayed or reused as if it were this one.
    """
    spec = load_spec(path)
    spec = dataclasses.replace(spec, version=f"{spec.version}+{spec.fingerprint()}")
    return plant_class(spec)(**options)

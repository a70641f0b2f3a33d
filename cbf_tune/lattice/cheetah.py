"""Cheetah in and out: a ``cheetah.Segment`` becomes a plant in one call (the ``cheetah`` extra).

* :func:`plant_from_cheetah`: Segment + incoming ``ParameterBeam`` + knobs + J/h expressions
  → a :class:`~.plant.LatticePlant`.
* :func:`lattice_from_cheetah`, :func:`beam_from_cheetah`: the pieces.
* :func:`to_cheetah`, :func:`beam_to_cheetah`, :func:`cheetah_moments`: the way back, for the
  cross-check of this package's transport against Cheetah's ``ParameterBeam`` tracking
  (``tests/test_lattice_cheetah.py``).

Cheetah (DESY's differentiable beam dynamics in PyTorch, Kaiser et al., Phys. Rev. Accel.
Beams 27, 054601 (2024)) is optional: install it with ``pip install torch==2.13.0`` (the CPU
wheel) and then ``pip install "cbf-tune[cheetah]"``. Without it these functions raise
:class:`~cbf_tune.errors.PlantError` saying so.

Element types read: Drift, Quadrupole (k1, misalignment; no tilt), Dipole (sector bend:
angle, k1, dipole_e1/e2, gap, fringe integrals; no tilt), HorizontalCorrector,
VerticalCorrector, Screen (its half extents from resolution × pixel size; no misalignment),
BPM, Marker, Aperture (x_max, y_max); nested Segments are flattened. Anything else, or a
tilted or misaligned element the maps here do not model, is an error naming the element.
Cheetah's coordinates (x, px, y, py, tau, p) map to (x, px, y, py, p) here (τ is not tracked,
:mod:`.beam`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import PlantError
from ..plant_api import Knob
from .beam import Beam
from .elements import (
    BPM,
    Aperture,
    Dipole,
    Drift,
    Element,
    HorizontalCorrector,
    Marker,
    Quadrupole,
    Screen,
    VerticalCorrector,
)
from .plant import KnobSpec, LatticePlant, PlantSpec, Quantity, plant_class
from .transport import Lattice, LossModel

__all__ = [
    "beam_from_cheetah",
    "beam_to_cheetah",
    "cheetah_moments",
    "lattice_from_cheetah",
    "plant_from_cheetah",
    "to_cheetah",
]

_KNOWN = ("electron", "positron", "proton")
#: Indices of (x, px, y, py, p) in Cheetah's 7-vector (x, px, y, py, tau, p, 1).
IDX = [0, 1, 2, 3, 5]


def _cheetah() -> Any:
    try:
        import cheetah
    except ImportError as exc:
        raise PlantError(
            "Cheetah is not installed: pip install torch==2.13.0 (the CPU wheel), then "
            'pip install "cbf-tune[cheetah]"'
        ) from exc
    return cheetah


def _f(t: Any) -> float:
    return float(t.detach().reshape(()).item()) if hasattr(t, "detach") else float(t)


def _zero(t: Any) -> bool:
    return t is None or bool((abs(t.detach()) == 0).all())


def _element(e: Any) -> Element:
    ch = _cheetah()
    name = e.name
    kind = type(e).__name__
    if getattr(e, "tilt", None) is not None and not _zero(e.tilt):
        raise PlantError(f"{kind} {name}: tilted elements are not modelled (tilt = {e.tilt})")
    if isinstance(e, ch.Drift):
        return Drift(name, _f(e.length))
    if isinstance(e, ch.Quadrupole):
        mis = tuple(_f(v) for v in e.misalignment.reshape(-1))
        return Quadrupole(name, _f(e.length), k1=_f(e.k1), misalignment=mis)  # type: ignore[arg-type]
    if isinstance(e, ch.Dipole) and not isinstance(e, getattr(ch, "RBend", ())):
        if e.fringe_at != "both" and not (_zero(e.fringe_integral) and _zero(e.gap)):
            raise PlantError(f"Dipole {name}: fringe_at={e.fringe_at!r} is not modelled")
        return Dipole(
            name,
            _f(e.length),
            angle=_f(e.angle),
            k1=_f(e.k1),
            e1=_f(e.dipole_e1),
            e2=_f(e.dipole_e2),
            gap=_f(e.gap),
            fint=_f(e.fringe_integral),
            fint_exit=_f(e.fringe_integral_exit),
        )
    if isinstance(e, ch.HorizontalCorrector):
        return HorizontalCorrector(name, _f(e.length), angle=_f(e.angle))
    if isinstance(e, ch.VerticalCorrector):
        return VerticalCorrector(name, _f(e.length), angle=_f(e.angle))
    if isinstance(e, ch.Screen):
        if not _zero(e.misalignment):
            raise PlantError(f"Screen {name}: misalignment is not modelled")
        w, hgt = (int(v) for v in e.resolution)
        px, py = (_f(v) for v in e.pixel_size.reshape(-1))
        return Screen(name, half_width=w * px / 2.0, half_height=hgt * py / 2.0)
    if isinstance(e, ch.BPM):
        return BPM(name)
    if isinstance(e, ch.Marker):
        return Marker(name)
    if isinstance(e, ch.Aperture):
        return Aperture(name, radius_x=_f(e.x_max), radius_y=_f(e.y_max))
    raise PlantError(
        f"{kind} {name}: element type not modelled; cbf_tune.lattice reads Drift, Quadrupole, "
        f"Dipole, HorizontalCorrector, VerticalCorrector, Screen, BPM, Marker, Aperture"
    )


def lattice_from_cheetah(segment: Any) -> Lattice:
    """The :class:`~.transport.Lattice` of a Cheetah ``Segment`` (flattened)."""
    ch = _cheetah()
    if not isinstance(segment, ch.Segment):
        raise PlantError(f"expected a cheetah.Segment, got {type(segment).__name__}")
    return Lattice(tuple(_element(e) for e in segment.flattened().elements))


def beam_from_cheetah(beam: Any) -> Beam:
    """The :class:`~.beam.Beam` (moments of x, px, y, py, p) of a Cheetah ``ParameterBeam``."""
    ch = _cheetah()
    if not isinstance(beam, ch.ParameterBeam):
        raise PlantError(
            f"expected a cheetah.ParameterBeam, got {type(beam).__name__}; make one with "
            f"cheetah.ParameterBeam.from_parameters(...) (or ParticleBeam.as_parameter_beam())"
        )
    mu = beam.mu.detach().double().numpy().reshape(-1, 7)
    cov = beam.cov.detach().double().numpy().reshape(-1, 7, 7)
    if mu.shape[0] != 1:
        raise PlantError("a batched ParameterBeam: give one beam")
    return Beam(
        energy=_f(beam.energy),
        species=beam.species.name,
        mass=_f(beam.species.mass_eV),
        mu=mu[0][IDX],
        cov=cov[0][np.ix_(IDX, IDX)],
    )


def _knob_specs(knobs: Iterable[KnobSpec | Mapping[str, Any]]) -> tuple[KnobSpec, ...]:
    out = []
    for k in knobs:
        if isinstance(k, KnobSpec):
            out.append(k)
            continue
        d = dict(k)
        target = d.pop("target")
        d.setdefault("name", target.replace(".", "_"))
        d.setdefault("unit", "1")
        d.setdefault("default", 0.0)
        out.append(KnobSpec(Knob(**d), target))
    return tuple(out)


def plant_from_cheetah(
    segment: Any,
    incoming: Any,
    *,
    knobs: Iterable[KnobSpec | Mapping[str, Any]],
    cost: str | Quantity,
    safety: Sequence[str | Quantity],
    signals: Sequence[Quantity] = (),
    name: str = "cheetah_segment",
    title: str | None = None,
    version: str = "1",
    constants: Mapping[str, float] | None = None,
    es_defaults: Mapping[str, Any] | None = None,
    loss: LossModel | None = None,
    slice_length: float = 0.1,
    **options: Any,
) -> LatticePlant:
    """A plant from a Cheetah ``Segment`` and incoming ``ParameterBeam``, in one call.

    Parameters
    ----------
    segment, incoming
        The Cheetah line and beam.
    knobs : iterable
        :class:`~.plant.KnobSpec` or dicts with ``target`` (``"AREAMQZM1.k1"``), ``lower``,
        ``upper`` and optionally ``name``, ``unit``, ``default``, ``scale``,
        ``physical_unit``, ``description`` (attribute = θ · scale).
    cost, safety
        Expressions of observables (:mod:`.plant`), or :class:`~.plant.Quantity`.
    signals, name, title, version, constants, es_defaults, loss, slice_length
        As in :class:`~.plant.PlantSpec` (``es_defaults`` needs at least ``dt`` [s]).
    **options
        Plant options (noise_J, seed, ...).

    Examples
    --------
    >>> plant = plant_from_cheetah(  # doctest: +SKIP
    ...     segment, beam,
    ...     knobs=[{"target": "AREAMQZM1.k1", "lower": -30, "upper": 30}],
    ...     cost="(AREABSCR1.sigma_x - 1e-4)**2 / 1e-6",
    ...     safety=["(AREABSCR1.half_width - AREABSCR1.mu_x - 3*AREABSCR1.sigma_x) / 1e-3"],
    ...     es_defaults={"dt": 0.1})
    """

    def q(x: str | Quantity, nm: str) -> Quantity:
        return x if isinstance(x, Quantity) else Quantity(nm, x)

    spec = PlantSpec(
        name=name,
        title=title or f"{name} (from a Cheetah Segment)",
        version=version,
        lattice=lattice_from_cheetah(segment),
        beam=beam_from_cheetah(incoming),
        knobs=_knob_specs(knobs),
        cost=q(cost, "J"),
        safety=tuple(q(s, f"h{i}" if len(safety) > 1 else "h") for i, s in enumerate(safety)),
        signals=tuple(signals),
        loss=loss or LossModel(),
        slice_length=slice_length,
        constants=dict(constants or {}),
        es_defaults=dict(es_defaults or {}),
    )
    return plant_class(spec)(**options)


# ------------------------------------------------------------------ the way back
def _t(v: Any, torch: Any) -> Any:
    return v if hasattr(v, "detach") else torch.tensor(float(v), dtype=torch.float64)


def to_cheetah(lattice: Lattice, beam: Beam, values: Mapping[str, Mapping[str, Any]] = {}) -> Any:
    """A Cheetah ``Segment`` (float64) of ``lattice``; ``values`` override attributes.

    Values may be torch tensors (for autograd through Cheetah). A quadrupole's ``gradient``
    becomes k1 = gradient / Bρ of ``beam``.
    """
    ch = _cheetah()
    import torch

    f64 = {"dtype": torch.float64}
    out = []
    for e in lattice.elements:
        v = e.merged(values.get(e.name, {}))
        L = torch.tensor(e.length, **f64)
        if isinstance(e, Drift):
            out.append(ch.Drift(L, name=e.name, **f64))
        elif isinstance(e, Quadrupole):
            k1 = v["gradient"] / beam.optics.brho if "gradient" in v else v["k1"]
            mis = torch.tensor(e.misalignment, **f64)
            out.append(ch.Quadrupole(L, k1=_t(k1, torch), misalignment=mis, name=e.name, **f64))
        elif isinstance(e, Dipole):
            out.append(
                ch.Dipole(
                    L,
                    angle=_t(v["angle"], torch),
                    k1=_t(v["k1"], torch),
                    dipole_e1=_t(v["e1"], torch),
                    dipole_e2=_t(v["e2"], torch),
                    gap=_t(e.gap, torch),
                    fringe_integral=_t(e.fint, torch),
                    fringe_integral_exit=_t(e.fint if e.fint_exit is None else e.fint_exit, torch),
                    name=e.name,
                    **f64,
                )
            )
        elif isinstance(e, VerticalCorrector):
            out.append(ch.VerticalCorrector(L, angle=_t(v["angle"], torch), name=e.name, **f64))
        elif isinstance(e, HorizontalCorrector):
            out.append(ch.HorizontalCorrector(L, angle=_t(v["angle"], torch), name=e.name, **f64))
        elif isinstance(e, Screen):
            out.append(ch.Screen(name=e.name, **f64))
        elif isinstance(e, BPM):
            out.append(ch.BPM(name=e.name, **f64))
        elif isinstance(e, Aperture):
            big = 1e3  # Cheetah's aperture cuts particles only; a ParameterBeam passes
            rx = e.radius_x if math.isfinite(e.radius_x) else big
            ry = e.radius_y if math.isfinite(e.radius_y) else big  # type: ignore[arg-type]
            out.append(ch.Aperture(x_max=_t(rx, torch), y_max=_t(ry, torch), name=e.name, **f64))
        elif isinstance(e, Marker):
            out.append(ch.Marker(name=e.name, **f64))
        else:  # pragma: no cover - every element type is handled above
            raise PlantError(f"no Cheetah element for {type(e).__name__}")
    return ch.Segment(out, name="cbf_tune_lattice")


def beam_to_cheetah(beam: Beam, *, beam_scale: float = 1.0) -> Any:
    """A Cheetah ``ParameterBeam`` (float64) with the moments of ``beam`` (τ spread 0)."""
    ch = _cheetah()
    import torch

    mu = np.zeros(7)
    mu[IDX] = beam.mu
    mu[6] = 1.0
    cov = np.zeros((7, 7))
    cov[np.ix_(IDX, IDX)] = beam.cov * beam_scale**2
    charge = {"electron": -1, "positron": 1, "proton": 1, "h-": -1}.get(beam.species, 1)
    known = ch.Species(beam.species, dtype=torch.float64) if beam.species in _KNOWN else None
    if known is not None and abs(float(known.mass_eV) - beam.mass) == 0:
        species = known
    else:
        species = ch.Species(
            f"{beam.species}_m",
            num_elementary_charges=torch.tensor(charge, dtype=torch.float64),
            mass_eV=torch.tensor(beam.mass, dtype=torch.float64),
            dtype=torch.float64,
        )
    return ch.ParameterBeam(
        mu=torch.tensor(mu, dtype=torch.float64),
        cov=torch.tensor(cov, dtype=torch.float64),
        energy=torch.tensor(beam.energy, dtype=torch.float64),
        species=species,
        dtype=torch.float64,
    )


def cheetah_moments(segment: Any, incoming: Any, points: Iterable[str]) -> dict[str, Any]:
    """Cheetah's (μ (5,), Σ (5, 5)) torch tensors after each element named in ``points``.

    ``"end"`` is the end of the line.
    """
    wanted = set(points)
    out: dict[str, Any] = {}
    beam = incoming
    for e in segment.elements:
        beam = e.track(beam)
        if e.name in wanted:
            out[e.name] = _five(beam)
    if "end" in wanted:
        out["end"] = _five(beam)
    return out


def _five(beam: Any) -> tuple[Any, Any]:
    mu = beam.mu.reshape(7)[IDX]
    cov = beam.cov.reshape(7, 7)[IDX][:, IDX]
    return mu, cov

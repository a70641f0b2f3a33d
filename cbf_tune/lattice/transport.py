r"""The lattice and its one tracking routine: moments through linear transport, the loss model.

Tracking (every element, every beam)
------------------------------------
Each element of length L is cut into n equal slices, n even and at least
2·⌈L / (2 ``slice_length``)⌉ (and enough that every slice has |u| = |K| ℓ² ≤ 1, see
:mod:`.elements`); zero-length elements are one point. Through each slice map z ↦ R z + r

    μ ↦ R μ + r,     Σ ↦ R Σ Rᵀ,

exact for linear transport (no truncation: slicing only places the sample points). At every
slice end the moments are sampled: s, and the rms excursions from the pipe axis
X = sqrt(μₓ² + Σₓₓ), Y = sqrt(μ_y² + Σ_yy) (σ when the beam is centred, as in the paper).

Space charge (``Beam.current`` > 0): the linear force of a uniform (KV-equivalent) beam,
x'' = λₓ (x − μₓ) with λₓ = K / (2 σₓ (σₓ + σ_y)) and K = 2I / (I₀ (βγ)³) the generalized
perveance (I₀ = 4πε₀ mc³/e), as the LEBT plant's envelope equation
σ'' + kσ − K/(2(σₓ + σ_y)) − ε²/σ³ = 0 has it. It acts as a thin kick of half a slice before
and after every slice's map, with λ from the moments there (Strang splitting: second order in
the slice length; the LEBT plant's Lawson RK4 is fourth order). It is off by default.

Loss (the paper's model, as the pRad plant has it)
--------------------------------------------------
From the first :class:`~.elements.Aperture` on, the beam runs in a pipe of half-apertures
(r_x, r_y) (each aperture sets them until the next) and, with loss coefficients k₁ [1/m²],
k₂ [1/m³],

    b = 1 − k₁ ∫ (X + Y) ds − k₂ ∫ [((X − r_x)⁺)² + ((Y − r_y)⁺)²] ds,     x⁺ = max(x, 0),

integrated by Simpson's rule element by element over its (even number of) slices. With a
centred beam, one pipe radius and the pRad slicing this is the pRad plant's b exactly.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ParameterError
from .beam import Beam, Optics
from .elements import U_MAX, Aperture, Element, series_terms

__all__ = ["Lattice", "LossModel", "Track", "track"]

#: Vacuum permittivity × 4π × c [1/Ω]: I₀ = mc² [V] · 4πε₀ c (the Alfvén-type current).
_FOUR_PI_EPS0_C = 1.0 / (1e-7 * 299_792_458.0)


@dataclass(frozen=True)
class LossModel:
    """The paper's loss coefficients: k₁ [1/m²] (halo) and k₂ [1/m³] (pipe contact)."""

    k1: float = 0.02
    k2: float = 100.0

    def __post_init__(self) -> None:
        for nm in ("k1", "k2"):
            v = getattr(self, nm)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParameterError(f"loss {nm} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class Lattice:
    """An ordered beamline of :class:`~.elements.Element` with unique names.

    ``end`` is reserved: it names the observation point at the end of the line.
    """

    elements: tuple[Element, ...]

    def __post_init__(self) -> None:
        els = tuple(self.elements)
        if not els:
            raise ParameterError("a lattice needs at least one element")
        seen: set[str] = set()
        for e in els:
            if not isinstance(e, Element):
                raise ParameterError(f"lattice elements must be Element instances, got {e!r}")
            if e.name in seen or e.name == "end":
                raise ParameterError(
                    f"element name {e.name!r} is used twice (or is the reserved 'end'); "
                    f"give every element its own name"
                )
            seen.add(e.name)
        object.__setattr__(self, "elements", els)

    def __getitem__(self, name: str) -> Element:
        for e in self.elements:
            if e.name == name:
                return e
        raise ParameterError(
            f"no element {name!r} in the lattice; elements: "
            f"{', '.join(e.name for e in self.elements)}"
        )

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.elements]

    @property
    def length(self) -> float:
        """Total length [m]."""
        return float(sum(e.length for e in self.elements))

    def positions(self) -> list[tuple[Element, float, float]]:
        """(element, s_start, s_end) [m] for every element."""
        out, s = [], 0.0
        for e in self.elements:
            out.append((e, s, s + e.length))
            s += e.length
        return out

    @property
    def observation_points(self) -> list[str]:
        """Names of the screens, BPMs, markers and apertures, and ``end``."""
        return [e.name for e in self.elements if e.OBSERVES] + ["end"]

    @property
    def has_pipe(self) -> bool:
        return any(isinstance(e, Aperture) for e in self.elements)


def slice_plan(
    element: Element, slice_length: float, bound: float, optics: Optics
) -> tuple[int, int]:
    """(number of slices n, series terms) for an element; ``bound`` on its attribute sizes."""
    if element.length == 0:
        return 1, 1
    half = max(1, math.ceil(element.length / (2.0 * slice_length) - 1e-9))
    n = 2 * half
    K = element.strength_bound(bound, optics) if bound else 0.0  # type: ignore[arg-type]
    u = K * (element.length / n) ** 2
    if u > U_MAX:
        n = 2 * math.ceil(math.sqrt(u / U_MAX) * half)
        u = K * (element.length / n) ** 2
    return n, series_terms(u)


@dataclass
class Track:
    """What :func:`track` returns (CasADi expressions).

    Attributes
    ----------
    s : ndarray
        Sample positions [m].
    X, Y : casadi.SX
        rms excursions from the axis at the samples [m], column vectors.
    at : dict
        Observation point → (μ (5×1), Σ (5×5)) there.
    halo, contact : casadi.SX or None
        k₁∫(X+Y)ds and k₂∫[((X−r_x)⁺)² + ((Y−r_y)⁺)²]ds over the pipe (None without one).
    radius_x : ndarray
        Pipe half-aperture at the samples [m] (nan outside the pipe).
    """

    s: np.ndarray
    X: Any
    Y: Any
    at: dict[str, tuple[Any, Any]]
    halo: Any = None
    contact: Any = None
    radius_x: np.ndarray = field(default_factory=lambda: np.zeros(0))


def _simpson(f: Sequence[Any], ell: float) -> Any:
    """Composite Simpson on n+1 equally spaced values (n even)."""
    odd = sum(f[1:-1:2])
    even = sum(f[2:-1:2])
    return ell / 3.0 * (f[0] + f[-1] + 4.0 * odd + 2.0 * even)


def _perveance(beam: Beam) -> float:
    o = beam.optics
    i0 = o.mass * _FOUR_PI_EPS0_C
    bg = o.beta * o.gamma
    return 2.0 * beam.current / (i0 * bg**3)


def _sc_kick(mu: Any, cov: Any, K: float, ell: float):
    """Space-charge kick over ``ell`` [m]: px += ell·λx (x − μx), same in y."""
    import casadi as ca

    sx, sy = ca.sqrt(cov[0, 0]), ca.sqrt(cov[2, 2])
    lx = K / (2.0 * sx * (sx + sy)) * ell
    ly = K / (2.0 * sy * (sx + sy)) * ell
    R = ca.SX.eye(5)
    R[1, 0] = lx
    R[3, 2] = ly
    r = ca.SX(5, 1)
    r[1] = -lx * mu[0]
    r[3] = -ly * mu[2]
    return R, r


def track(
    lattice: Lattice,
    beam: Beam,
    values: Mapping[str, Mapping[str, Any]],
    *,
    slice_length: float,
    bounds: Mapping[str, Mapping[str, float]] | None = None,
    beam_scale: Any = 1.0,
    loss: LossModel | None = None,
) -> Track:
    """Track the moments of ``beam`` through ``lattice`` (module docstring).

    Parameters
    ----------
    lattice, beam
        The line and the beam at its entrance.
    values : mapping
        Element name → attribute → value (number or CasADi expression); attributes not given
        keep the element's own value.
    slice_length : float
        Largest slice [m].
    bounds : mapping, optional
        Element name → attribute → bound on the magnitude of a tuned attribute (for the slice
        plan and the series terms; fixed attributes bound themselves).
    beam_scale : float or casadi.SX
        Factor on the entrance σ's (Σ ↦ beam_scale² Σ).
    loss : LossModel, optional
        Loss coefficients (default ``LossModel()``); used only with an aperture.
    """
    import casadi as ca

    if not (slice_length > 0 and math.isfinite(slice_length)):
        raise ParameterError(f"slice_length must be > 0 [m], got {slice_length!r}")
    optics = beam.optics
    loss = loss or LossModel()
    K_sc = _perveance(beam) if beam.current > 0 else 0.0
    mu = ca.SX(ca.sparsify(ca.DM(beam.mu)))
    cov = ca.SX(ca.sparsify(ca.DM(beam.cov))) * beam_scale**2
    bounds = bounds or {}

    def excursion(m: Any, c: Any) -> tuple[Any, Any]:
        return ca.sqrt(m[0] ** 2 + c[0, 0]), ca.sqrt(m[2] ** 2 + c[2, 2])

    x0, y0 = excursion(mu, cov)
    s_list, X, Y, rad = [0.0], [x0], [y0], [math.nan]
    at: dict[str, tuple[Any, Any]] = {}
    pipe: tuple[float, float] | None = None
    halo: list[Any] = []
    contact: list[Any] = []
    for el, s0, _ in lattice.positions():
        vals = el.merged(values.get(el.name, {}))
        own = {a: abs(float(v)) for a, v in el.values().items()}
        given = dict(bounds.get(el.name, {}))
        bd = {a: max(own.get(a, 0.0), given.get(a, 0.0)) for a in {*own, *given}}
        n, n_terms = slice_plan(el, slice_length, bd, optics)
        ell = el.length / n if el.length else 0.0
        fx, fy = [X[-1]], [Y[-1]]
        for i, m in enumerate(el.maps(vals, optics, n, n_terms)):
            if K_sc and ell:
                R, r = _sc_kick(mu, cov, K_sc, ell / 2.0)
                mu, cov = ca.mtimes(R, mu) + r, ca.mtimes(ca.mtimes(R, cov), R.T)
            mu = ca.mtimes(m.R, mu) + m.r
            cov = ca.mtimes(ca.mtimes(m.R, cov), m.R.T)
            if K_sc and ell:
                R, r = _sc_kick(mu, cov, K_sc, ell / 2.0)
                mu, cov = ca.mtimes(R, mu) + r, ca.mtimes(ca.mtimes(R, cov), R.T)
            if el.length:
                xs, ys = excursion(mu, cov)
                fx.append(xs)
                fy.append(ys)
                s_list.append(s0 + (i + 1) * ell)
                X.append(xs)
                Y.append(ys)
                rad.append(pipe[0] if pipe else math.nan)
        if isinstance(el, Aperture):
            pipe = (float(el.radius_x), float(el.radius_y))  # type: ignore[arg-type]
            rad[-1] = pipe[0]
        if el.OBSERVES:
            at[el.name] = (mu, cov)
        if pipe is not None and el.length:
            halo.append(_simpson([a + b for a, b in zip(fx, fy)], ell))
            cont = [
                ca.fmax(a - pipe[0], 0.0) ** 2 + ca.fmax(b - pipe[1], 0.0) ** 2
                for a, b in zip(fx, fy)
            ]
            contact.append(_simpson(cont, ell))
    at["end"] = (mu, cov)
    out = Track(
        s=np.array(s_list), X=ca.vertcat(*X), Y=ca.vertcat(*Y), at=at, radius_x=np.array(rad)
    )
    if lattice.has_pipe:
        out.halo = loss.k1 * _sum(halo)
        out.contact = loss.k2 * _sum(contact)
    return out


def _sum(terms: Iterable[Any]) -> Any:
    total: Any = 0.0
    for t in terms:
        total = total + t
    return total

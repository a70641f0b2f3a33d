r"""Lattice elements: each supplies its linear transfer map; :mod:`.transport` tracks once.

A map acts on the coordinates z = (x, px, y, py, p) of :mod:`.beam` as an affine map
z ↦ R z + r (R 5×5, r the kick of a corrector or the offset of a misaligned quadrupole), so
the moments go as μ ↦ R μ + r, Σ ↦ R Σ Rᵀ. A thick element is tracked in ``n`` equal slices
(:mod:`.transport` chooses n); :meth:`Element.maps` returns the n slice maps, the entrance and
exit effects (dipole edges, a corrector's kick) folded into the first and last.

Every attribute value may be a number or a CasADi expression (a knob), so one element class
serves for the fixed lattice and for the tuned one. The focusing functions of a slice of
length ℓ with strength K (x'' = −K x) are the smooth series

    C = Σₙ (−u)ⁿ/(2n)!,  S = ℓ Σₙ (−u)ⁿ/(2n+1)!,  D = ℓ² Σₙ (−u)ⁿ/(2n+2)!,   u = K ℓ²,

that is cos(√K ℓ), sin(√K ℓ)/√K and (1 − cos √K ℓ)/K for K > 0, their cosh/sinh forms for
K < 0 and ℓ, ℓ²/2 at K = 0, without a branch: the CasADi graph and its derivatives are smooth
through K = 0 (as the pRad plant's quadrupoles). :func:`series_terms` picks the number of terms
from a bound on |u| (Lagrange remainder |u|ᴺ cosh(√|u|)/(2N)! below 1e-17).

The maps are Cheetah's linear ("first order") maps for the same elements: a drift, a thick
quadrupole, a sector bend (combined-function k1 allowed) with the linear edge-focusing of its
pole faces (e1, e2) and fringe-field correction (gap, fringe integral), correctors that drift
their length and then kick at the exit, and zero-length screens, BPMs, markers and apertures.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar

from ..errors import ParameterError
from .beam import Optics

__all__ = [
    "BPM",
    "ELEMENT_TYPES",
    "Aperture",
    "Dipole",
    "Drift",
    "Element",
    "HorizontalCorrector",
    "Marker",
    "Quadrupole",
    "Screen",
    "VerticalCorrector",
    "focusing_series",
    "series_terms",
]

#: Bound on the first omitted term of the focusing series (a tenth of ulp(1.0)).
SERIES_TOL = 1e-17
#: Largest |u| = |K| ℓ² of one slice; thicker or stronger slices are cut further.
U_MAX = 1.0


def series_terms(u_max: float, tol: float = SERIES_TOL) -> int:
    """Terms N (n = 0..N−1) of the focusing series so the remainder is below ``tol``.

    The Lagrange remainder of C after N terms is at most |u|ᴺ cosh(√|u|)/(2N)! (and smaller
    for S/ℓ and D/ℓ²), for any u.

    Parameters
    ----------
    u_max : float
        Largest |u| = |K| ℓ² the series is used for (≥ 0).
    tol : float
        Bound on the remainder.
    """
    if not (math.isfinite(u_max) and u_max >= 0):
        raise ParameterError(f"u_max must be finite and >= 0, got {u_max!r}")
    bound = math.cosh(math.sqrt(u_max))
    n = 1
    while u_max**n * bound / math.factorial(2 * n) > tol:
        n += 1
    return n


def focusing_series(K: Any, length: float, n_terms: int) -> tuple[Any, Any, Any]:
    """C, S [m], D [m²] of a slice of length ℓ and strength K [1/m²] (module docstring).

    Horner's rule; works on floats, numpy arrays and CasADi symbols alike.
    """
    x = -K * length**2
    c = 1.0 / math.factorial(2 * n_terms - 2)
    s = 1.0 / math.factorial(2 * n_terms - 1)
    d = 1.0 / math.factorial(2 * n_terms)
    for n in range(n_terms - 2, -1, -1):
        c = c * x + 1.0 / math.factorial(2 * n)
        s = s * x + 1.0 / math.factorial(2 * n + 1)
        d = d * x + 1.0 / math.factorial(2 * n + 2)
    return c, s * length, d * length**2


def _is_zero(v: Any) -> bool:
    return isinstance(v, (int, float)) and v == 0


class AffineMap:
    """z ↦ R z + r on the 5 coordinates, R and r sparse CasADi SX (structural zeros kept)."""

    __slots__ = ("R", "r")

    def __init__(
        self, entries: Mapping[tuple[int, int], Any] = {}, offsets: Mapping[int, Any] = {}
    ):
        import casadi as ca

        self.R = ca.SX.eye(5)
        for (i, j), v in entries.items():
            if not (_is_zero(v) and i != j):
                self.R[i, j] = v
        self.r = ca.SX(5, 1)
        for i, v in (offsets or {}).items():
            if not _is_zero(v):
                self.r[i] = v

    def then(self, other: AffineMap) -> AffineMap:
        """The map ``other ∘ self`` (self first)."""
        import casadi as ca

        out = AffineMap.__new__(AffineMap)
        out.R = ca.mtimes(other.R, self.R)
        out.r = ca.mtimes(other.R, self.r) + other.r
        return out


@dataclass(frozen=True)
class Element:
    """Base of every element: a name and a length [m].

    Subclasses list their tunable attributes with units in :attr:`ATTRIBUTES` and implement
    :meth:`body` (the map of one slice); entrance and exit effects go in :meth:`entrance`
    and :meth:`exit`. The base assembles :meth:`maps`.
    """

    name: str
    length: float = 0.0

    #: Type name in a lattice file (``type = "drift"``).
    TYPE: ClassVar[str] = ""
    #: Tunable attribute → unit.
    ATTRIBUTES: ClassVar[dict[str, str]] = {}
    #: Zero-length element whose position is an observation point.
    OBSERVES: ClassVar[bool] = False
    #: Kind for envelope drawings (Envelope.elements).
    KIND: ClassVar[str] = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.replace("-", "_").isidentifier():
            raise ParameterError(
                f"element name {self.name!r} must be an identifier (letters, digits, _), so "
                f"that expressions can name it"
            )
        for f in fields(self):
            if f.name == "name":
                continue
            v = getattr(self, f.name)
            inf_ok = (
                f.name in ("half_width", "half_height", "radius_x", "radius_y") and v == math.inf
            )
            if isinstance(v, (int, float)) and not (
                isinstance(v, bool) or math.isfinite(v) or inf_ok
            ):
                raise ParameterError(f"{self.name}.{f.name} must be finite, got {v!r}")
        if self.length < 0:
            raise ParameterError(f"{self.name}.length must be >= 0 [m], got {self.length!r}")

    # -------------------------------------------------------------- attributes
    def values(self) -> dict[str, Any]:
        """The tunable attributes' values (numbers) by name."""
        return {a: getattr(self, a) for a in self.ATTRIBUTES}

    def merged(self, overrides: Mapping[str, Any]) -> dict[str, Any]:
        """:meth:`values` with ``overrides`` (knob expressions) in place of the own values."""
        return {**self.values(), **dict(overrides)}

    def strength(self, values: Mapping[str, Any], optics: Optics) -> tuple[Any, Any]:
        """Focusing strengths (K_x, K_y) [1/m²] of the body (0 for a field-free element)."""
        return 0.0, 0.0

    def strength_bound(self, bounds: Mapping[str, float], optics: Optics) -> float:
        """Bound on |K_x|, |K_y| [1/m²] given bounds on the attributes' magnitudes."""
        return 0.0

    # -------------------------------------------------------------- the maps
    def body(self, values: Mapping[str, Any], optics: Optics, ell: float, n_terms: int):
        """Map of a body slice of length ``ell`` [m]: by default focusing (K_x, K_y)."""
        kx, ky = self.strength(values, optics)
        cx, sx, _ = focusing_series(kx, ell, n_terms)
        cy, sy, _ = focusing_series(ky, ell, n_terms)
        return AffineMap(
            {
                (0, 0): cx, (0, 1): sx, (1, 0): -kx * sx, (1, 1): cx,
                (2, 2): cy, (2, 3): sy, (3, 2): -ky * sy, (3, 3): cy,
            }
        )  # fmt: skip

    def entrance(self, values: Mapping[str, Any], optics: Optics) -> AffineMap | None:
        """Map applied before the first slice (None: nothing)."""
        return None

    def exit(self, values: Mapping[str, Any], optics: Optics) -> AffineMap | None:
        """Map applied after the last slice (None: nothing)."""
        return None

    def maps(
        self, values: Mapping[str, Any], optics: Optics, n: int, n_terms: int
    ) -> list[AffineMap]:
        """The maps of the n slices (n = 1 for a zero-length element)."""
        if self.length == 0:
            out = [AffineMap()]
        else:
            body = self.body(values, optics, self.length / n, n_terms)
            out = [body] * n
        ent, ex = self.entrance(values, optics), self.exit(values, optics)
        if ent is not None:
            out[0] = ent.then(out[0])
        if ex is not None:
            out[-1] = out[-1].then(ex)
        return out


@dataclass(frozen=True)
class Drift(Element):
    """Field-free drift of ``length`` [m]."""

    TYPE: ClassVar[str] = "drift"

    def body(self, values, optics, ell, n_terms):
        return AffineMap({(0, 1): ell, (2, 3): ell})


@dataclass(frozen=True)
class Quadrupole(Element):
    """Thick quadrupole: ``length`` [m], strength ``k1`` [1/m²] (> 0 focuses x, defocuses y).

    Give either ``k1`` or ``gradient`` [T/m] (then k1 = gradient / Bρ of the beam); a knob may
    tune either. ``misalignment`` (dx, dy) [m] offsets the magnetic axis (the map is
    T(d) R T(−d): a misaligned quadrupole steers the centroid).
    """

    k1: float = 0.0
    gradient: float | None = None
    misalignment: tuple[float, float] = (0.0, 0.0)

    TYPE: ClassVar[str] = "quadrupole"
    ATTRIBUTES: ClassVar[dict[str, str]] = {"k1": "1/m^2", "gradient": "T/m"}
    KIND: ClassVar[str] = "quad"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.length <= 0:
            raise ParameterError(f"quadrupole {self.name}: length must be > 0 [m] (thick)")
        if self.gradient is not None and self.k1 != 0:
            raise ParameterError(f"quadrupole {self.name}: give k1 or gradient, not both")
        m = tuple(float(v) for v in self.misalignment)
        if len(m) != 2 or not all(math.isfinite(v) for v in m):
            raise ParameterError(f"{self.name}.misalignment must be two finite numbers [m]")
        object.__setattr__(self, "misalignment", m)

    def values(self) -> dict[str, Any]:
        if self.gradient is not None:
            return {"gradient": self.gradient}
        return {"k1": self.k1}

    def merged(self, overrides: Mapping[str, Any]) -> dict[str, Any]:
        if "k1" in overrides and "gradient" in overrides:
            raise ParameterError(f"quadrupole {self.name}: tune k1 or gradient, not both")
        if overrides:  # a tuned k1 (or gradient) replaces the element's own strength
            return dict(overrides)
        return self.values()

    def _k1(self, values: Mapping[str, Any], optics: Optics) -> Any:
        if "gradient" in values:
            return values["gradient"] / optics.brho
        return values["k1"]

    def strength(self, values, optics):
        k = self._k1(values, optics)
        return k, -k

    def strength_bound(self, bounds, optics):
        return max(bounds.get("k1", 0.0), bounds.get("gradient", 0.0) / optics.brho)

    def maps(self, values, optics, n, n_terms):
        out = super().maps(values, optics, n, n_terms)
        dx, dy = self.misalignment
        if dx == 0 and dy == 0:
            return out
        import casadi as ca

        d = AffineMap(offsets={0: dx, 2: dy}).r
        shifted = []
        for m in out:  # r' = r + d − R d
            mm = AffineMap.__new__(AffineMap)
            mm.R = m.R
            mm.r = m.r + d - ca.mtimes(m.R, d)
            shifted.append(mm)
        return shifted


@dataclass(frozen=True)
class Dipole(Element):
    """Sector bend: ``length`` [m] of arc, bending ``angle`` [rad] (curvature h = angle/length).

    ``k1`` [1/m²] combined-function gradient (K_x = k1 + h², K_y = −k1); ``e1``, ``e2`` [rad]
    pole-face angles of entrance and exit (edge focusing R₂₁ = h tan e, R₄₃ = −h tan(e − ψ),
    ψ = fint·h·gap·(1 + sin² e)/cos e); ``gap`` [m] full gap, ``fint`` [1] fringe integral
    (``fint_exit`` defaults to ``fint``). The energy deviation p disperses:
    R₁₅ = h D/β, R₂₅ = h S/β (D, S of the module docstring).
    """

    angle: float = 0.0
    k1: float = 0.0
    e1: float = 0.0
    e2: float = 0.0
    gap: float = 0.0
    fint: float = 0.0
    fint_exit: float | None = None

    TYPE: ClassVar[str] = "dipole"
    ATTRIBUTES: ClassVar[dict[str, str]] = {"angle": "rad", "k1": "1/m^2", "e1": "rad", "e2": "rad"}
    KIND: ClassVar[str] = "bend"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.length <= 0:
            raise ParameterError(f"dipole {self.name}: length must be > 0 [m] (sector bend)")

    def strength(self, values, optics):
        h = values["angle"] / self.length
        return values["k1"] + h * h, -values["k1"]

    def strength_bound(self, bounds, optics):
        h = bounds.get("angle", 0.0) / self.length
        return bounds.get("k1", 0.0) + h * h

    def body(self, values, optics, ell, n_terms):
        h = values["angle"] / self.length
        kx, ky = self.strength(values, optics)
        cx, sx, dx = focusing_series(kx, ell, n_terms)
        cy, sy, _ = focusing_series(ky, ell, n_terms)
        b = optics.beta
        return AffineMap(
            {
                (0, 0): cx, (0, 1): sx, (0, 4): h * dx / b,
                (1, 0): -kx * sx, (1, 1): cx, (1, 4): h * sx / b,
                (2, 2): cy, (2, 3): sy, (3, 2): -ky * sy, (3, 3): cy,
            }
        )  # fmt: skip

    def _edge(self, e: Any, fint: float, h: Any) -> AffineMap:
        import casadi as ca

        psi = fint * h * self.gap * (1.0 + ca.sin(e) ** 2) / ca.cos(e)
        return AffineMap({(1, 0): h * ca.tan(e), (3, 2): -h * ca.tan(e - psi)})

    def entrance(self, values, optics):
        return self._edge(values["e1"], self.fint, values["angle"] / self.length)

    def exit(self, values, optics):
        f = self.fint if self.fint_exit is None else self.fint_exit
        return self._edge(values["e2"], f, values["angle"] / self.length)


@dataclass(frozen=True)
class HorizontalCorrector(Element):
    """Horizontal steerer: drifts its ``length`` [m], then kicks px by ``angle`` [rad]."""

    angle: float = 0.0

    TYPE: ClassVar[str] = "horizontal_corrector"
    ATTRIBUTES: ClassVar[dict[str, str]] = {"angle": "rad"}
    KIND: ClassVar[str] = "steerer"
    _ROW: ClassVar[int] = 1

    def body(self, values, optics, ell, n_terms):
        return AffineMap({(0, 1): ell, (2, 3): ell})

    def exit(self, values, optics):
        return AffineMap(offsets={self._ROW: values["angle"]})


@dataclass(frozen=True)
class VerticalCorrector(HorizontalCorrector):
    """Vertical steerer: drifts its ``length`` [m], then kicks py by ``angle`` [rad]."""

    TYPE: ClassVar[str] = "vertical_corrector"
    _ROW: ClassVar[int] = 3


@dataclass(frozen=True)
class Marker(Element):
    """Zero-length observation point: every moment may be read here (a model quantity)."""

    TYPE: ClassVar[str] = "marker"
    OBSERVES: ClassVar[bool] = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.length != 0:
            raise ParameterError(f"{self.TYPE} {self.name} has no length, got {self.length!r}")


@dataclass(frozen=True)
class Screen(Marker):
    """Zero-length screen: the beam's centroid and sizes are read here.

    ``half_width``, ``half_height`` [m]: the screen's half extents (observables
    ``NAME.half_width``, ``NAME.half_height`` for a "beam stays on the screen" metric).
    """

    half_width: float = math.inf
    half_height: float = math.inf

    TYPE: ClassVar[str] = "screen"
    KIND: ClassVar[str] = "screen"


@dataclass(frozen=True)
class BPM(Marker):
    """Zero-length beam-position monitor: only the centroid (mu_x, mu_y) is read here."""

    TYPE: ClassVar[str] = "bpm"
    KIND: ClassVar[str] = "bpm"


@dataclass(frozen=True)
class Aperture(Marker):
    """Zero-length start of a beam pipe of half-apertures ``radius_x``, ``radius_y`` [m].

    From here to the next aperture (or the end) the paper's loss model integrates over the
    pipe with these radii (:mod:`.transport`). ``radius_y`` defaults to ``radius_x``.
    """

    radius_x: float = math.inf
    radius_y: float | None = None

    TYPE: ClassVar[str] = "aperture"
    KIND: ClassVar[str] = "aperture"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.radius_y is None:
            object.__setattr__(self, "radius_y", self.radius_x)
        if not (self.radius_x > 0 and self.radius_y > 0):  # type: ignore[operator]
            raise ParameterError(f"aperture {self.name}: radii must be > 0 [m]")


#: Lattice-file type name → element class.
ELEMENT_TYPES: dict[str, type[Element]] = {
    c.TYPE: c
    for c in (
        Drift,
        Quadrupole,
        Dipole,
        HorizontalCorrector,
        VerticalCorrector,
        Marker,
        Screen,
        BPM,
        Aperture,
    )
}

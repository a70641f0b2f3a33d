"""The beam entering a lattice: species, energy, first and second moments.

Phase-space coordinates (the convention of Cheetah, so that moments compare one to one)::

    z = (x, px, y, py, p)

``x``, ``y`` [m] transverse positions; ``px``, ``py`` [rad] transverse momenta over the reference
momentum (Pₓ/P₀, the slope x' to first order); ``p`` [1] the energy deviation ΔE/(P₀ c).
The longitudinal position τ is not tracked: no element here (static magnets, no cavities)
couples τ back into z, so leaving it out changes no moment of z.

The moments are the centroid μ = E[z] (5,) and the σ-matrix Σ = Cov[z] (5, 5).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ParameterError

__all__ = ["COORDINATES", "SPECIES", "Beam", "Optics"]

#: Names of the tracked coordinates, in order.
COORDINATES = ("x", "px", "y", "py", "p")
#: Rest energies [eV] of the species a lattice file may name (CODATA 2018).
SPECIES: dict[str, float] = {
    "electron": 0.51099895000e6,
    "positron": 0.51099895000e6,
    "proton": 938.27208816e6,
    "h-": 939.29400e6,  # proton + 2 electrons − binding energy (0.754 eV, negligible)
}
#: Speed of light [m/s].
C_LIGHT = 299_792_458.0


@dataclass(frozen=True)
class Optics:
    """Relativistic factors of the reference particle (what transfer maps depend on).

    Attributes
    ----------
    energy : float
        Total energy E [eV].
    mass : float
        Rest energy mc² [eV].
    """

    energy: float
    mass: float

    @property
    def gamma(self) -> float:
        """Lorentz factor γ = E / mc²."""
        return self.energy / self.mass

    @property
    def beta(self) -> float:
        """β = v/c = sqrt(1 − 1/γ²)."""
        return math.sqrt(1.0 - 1.0 / self.gamma**2)

    @property
    def momentum(self) -> float:
        """Reference momentum P₀c = sqrt(E² − (mc²)²) [eV]."""
        return math.sqrt((self.energy - self.mass) * (self.energy + self.mass))

    @property
    def brho(self) -> float:
        """Magnetic rigidity Bρ = P₀ / e [T·m] = P₀c [eV] / c [m/s]."""
        return self.momentum / C_LIGHT


def _finite(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"beam {name} must be a number, got {value!r}") from exc
    if not math.isfinite(v):
        raise ParameterError(f"beam {name} must be finite, got {v!r}")
    return v


@dataclass(frozen=True)
class Beam:
    """A beam as its first and second moments at the lattice entrance.

    Parameters
    ----------
    energy : float
        Total energy of the reference particle [eV] (Cheetah's ``energy``).
    species : str
        One of :data:`SPECIES` (``"electron"``, ``"proton"``, ...), or give ``mass``.
    mu : array_like, shape (5,)
        Centroid (x [m], px [rad], y [m], py [rad], p [1]).
    cov : array_like, shape (5, 5)
        σ-matrix, symmetric positive semi-definite, in the units of ``mu`` squared.
    mass : float, optional
        Rest energy [eV] (overrides ``species``).
    current : float
        Beam current [A] for space charge (0: none).
    """

    energy: float
    species: str = "electron"
    mu: np.ndarray = field(default_factory=lambda: np.zeros(5))
    cov: np.ndarray = field(default_factory=lambda: np.zeros((5, 5)))
    mass: float | None = None
    current: float = 0.0

    def __post_init__(self) -> None:
        e = _finite("energy", self.energy)
        if self.mass is None and self.species not in SPECIES:
            raise ParameterError(
                f"unknown species {self.species!r}; use one of {', '.join(SPECIES)} or give "
                f"mass [eV]"
            )
        m = SPECIES[self.species] if self.mass is None else _finite("mass", self.mass)
        if not 0 < m < e:
            raise ParameterError(
                f"beam energy {e:g} eV must be the total energy, above the rest energy {m:g} eV"
            )
        mu = np.array(self.mu, dtype=float)
        cov = np.array(self.cov, dtype=float)
        if mu.shape != (5,) or cov.shape != (5, 5):
            raise ParameterError(
                f"beam mu must have shape (5,) and cov (5, 5) over {COORDINATES}, got "
                f"{mu.shape} and {cov.shape}"
            )
        if not (np.isfinite(mu).all() and np.isfinite(cov).all()):
            raise ParameterError("beam mu and cov must be finite")
        if not np.allclose(cov, cov.T, rtol=0, atol=1e-15 * max(1.0, np.abs(cov).max())):
            raise ParameterError("beam cov must be symmetric")
        if np.linalg.eigvalsh(cov).min() < -1e-12 * max(np.abs(cov).max(), 1e-300):
            raise ParameterError("beam cov must be positive semi-definite")
        if _finite("current", self.current) < 0:
            raise ParameterError(f"beam current must be >= 0 [A], got {self.current!r}")
        mu.flags.writeable = False
        cov.flags.writeable = False
        object.__setattr__(self, "mu", mu)
        object.__setattr__(self, "cov", cov)
        object.__setattr__(self, "mass", m)
        object.__setattr__(self, "energy", e)

    @property
    def optics(self) -> Optics:
        """The reference particle's relativistic factors."""
        return Optics(self.energy, float(self.mass))

    @classmethod
    def from_parameters(cls, *, energy: float, species: str = "electron", **kw: Any) -> Beam:
        """A beam from named moments, as Cheetah's ``ParameterBeam.from_parameters`` names them.

        Keywords: ``mu_x, mu_px, mu_y, mu_py, mu_p`` (centroid), ``sigma_x, sigma_px, sigma_y,
        sigma_py, sigma_p`` (rms, default 0), ``cov_xpx, cov_ypy, cov_xy, ...`` (any
        off-diagonal ``cov_<a><b>`` of the coordinates), ``mass`` [eV], ``current`` [A].
        """
        mu = np.zeros(5)
        cov = np.zeros((5, 5))
        extra = {k: kw.pop(k) for k in ("mass", "current") if k in kw}
        for key, value in kw.items():
            v = _finite(key, value)
            kind, _, rest = key.partition("_")
            if kind == "mu" and rest in COORDINATES:
                mu[COORDINATES.index(rest)] = v
            elif kind == "sigma" and rest in COORDINATES:
                if v < 0:
                    raise ParameterError(f"beam {key} must be >= 0, got {v!r}")
                i = COORDINATES.index(rest)
                cov[i, i] = v * v
            elif kind == "cov" and _pair(rest) is not None:
                i, j = _pair(rest)  # type: ignore[misc]
                cov[i, j] = cov[j, i] = v
            else:
                raise ParameterError(
                    f"unknown beam parameter {key!r}; use mu_<c>, sigma_<c> or cov_<a><b> with "
                    f"coordinates {COORDINATES}, energy, species, mass or current"
                )
        return cls(energy=energy, species=species, mu=mu, cov=cov, **extra)

    def to_dict(self) -> dict[str, Any]:
        """The beam as ``from_parameters`` keywords (non-zero entries only)."""
        out: dict[str, Any] = {"energy": self.energy, "species": self.species}
        if self.species not in SPECIES or SPECIES[self.species] != self.mass:
            out["mass"] = self.mass
        for i, c in enumerate(COORDINATES):
            if self.mu[i]:
                out[f"mu_{c}"] = float(self.mu[i])
            if self.cov[i, i]:
                out[f"sigma_{c}"] = math.sqrt(self.cov[i, i])
            for j in range(i + 1, 5):
                if self.cov[i, j]:
                    out[f"cov_{c}{COORDINATES[j]}"] = float(self.cov[i, j])
        if self.current:
            out["current"] = self.current
        return out


def _pair(name: str) -> tuple[int, int] | None:
    """``"xpx"`` → (0, 1): the two coordinates an off-diagonal ``cov_`` name joins."""
    for i, a in enumerate(COORDINATES):
        if name.startswith(a):
            rest = name[len(a) :]
            if rest in COORDINATES and COORDINATES.index(rest) != i:
                return i, COORDINATES.index(rest)
    return None


def beam_from_mapping(d: Mapping[str, Any]) -> Beam:
    """A :class:`Beam` from a lattice file's ``[beam]`` table (``from_parameters`` keys)."""
    d = dict(d)
    if "kinetic_energy" in d:
        if "energy" in d:
            raise ParameterError("give the beam's energy (total) or kinetic_energy [eV], not both")
        species = d.get("species", "electron")
        mass = d.get("mass", SPECIES.get(species))
        if mass is None:
            raise ParameterError(f"unknown species {species!r}; give mass [eV]")
        d["energy"] = _finite("kinetic_energy", d.pop("kinetic_energy")) + _finite("mass", mass)
    if "energy" not in d:
        raise ParameterError(
            "the [beam] table needs energy (total energy [eV]) or kinetic_energy [eV]"
        )
    return Beam.from_parameters(**d)

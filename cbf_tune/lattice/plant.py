r"""A lattice, a beam, knobs and expressions for J and h: a :class:`~cbf_tune.CasadiPlant`.

:class:`PlantSpec` says everything a plant needs: the lattice and the entrance beam
(:mod:`.transport`), the knobs (each tunes one element attribute, attribute = θ · scale), the
cost J, the safety metrics h and the diagnostic signals as expressions of observables
(:mod:`.expressions`), the paper's loss coefficients, the slice length, the Safe ES defaults
and the rule for random starts. :class:`LatticePlant` turns it into one CasADi graph, so
exact gradients, Hessians, IPOPT optima and everything else of the plant interface come from
the base class.

Observables
-----------
At every observation point P (each screen, BPM, marker and aperture, by name, and ``end``):
``P.mu_<c>`` and ``P.sigma_<c>`` for c in x, px, y, py, p [m, rad, 1] and ``P.cov_<a><b>``
(e.g. ``P.cov_xpx`` [m·rad], ``P.cov_xy`` [m²]); at a BPM only ``mu_x``, ``mu_y`` (what it
measures). A screen adds its constants ``P.half_width``, ``P.half_height`` [m]. With an
aperture in the line: ``b`` (beam remaining, paper's loss model), ``loss_halo``,
``loss_contact`` [1]. Constants of the spec (``constants``) by name.

Drift parameters (input ``p``)
------------------------------
``d_<knob>`` [1] for each knob: relative error of the tuned attribute,
attribute = θ · scale · (1 + d) (nominal 0); ``beam_scale`` [1]: factor on the entrance σ's,
Σ ↦ beam_scale² Σ (nominal 1). The pRad plant's drift parameters are exactly these.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

from ..errors import ParameterError
from ..plant_api import CasadiPlant, DriftFn, Knob, SignalInfo
from .beam import COORDINATES, Beam
from .elements import BPM, Screen
from .expressions import evaluate, names_in
from .transport import Lattice, LossModel, track

__all__ = ["KnobSpec", "LatticePlant", "PlantSpec", "Quantity", "StartRule", "plant_class"]


@dataclass(frozen=True)
class KnobSpec:
    """A knob and the element attribute it tunes (``"QF1.k1"``): attribute = θ · knob.scale."""

    knob: Knob
    target: str

    @property
    def element(self) -> str:
        return self.target.split(".", 1)[0]

    @property
    def attribute(self) -> str:
        return self.target.split(".", 1)[1]


@dataclass(frozen=True)
class Quantity:
    """A named expression of observables: the cost, a safety metric or a signal."""

    name: str
    expr: str
    unit: str = ""
    description: str = ""

    @property
    def info(self) -> SignalInfo:
        return SignalInfo(self.name, self.unit, self.description or self.expr)


@dataclass(frozen=True)
class StartRule:
    """Random starts kept only where signal ``keep`` ≥ ``keep_min`` (as the paper's pRad)."""

    keep: str
    keep_min: float


def _point_names(lattice: Lattice) -> set[str]:
    out: set[str] = set()
    pair = [f"cov_{a}{b}" for i, a in enumerate(COORDINATES) for b in COORDINATES[i + 1 :]]
    for e in [*lattice.elements, None]:
        if e is not None and not e.OBSERVES:
            continue
        p = "end" if e is None else e.name
        if isinstance(e, BPM):
            out |= {f"{p}.mu_x", f"{p}.mu_y"}
            continue
        out |= {f"{p}.mu_{c}" for c in COORDINATES} | {f"{p}.sigma_{c}" for c in COORDINATES}
        out |= {f"{p}.{q}" for q in pair}
        if isinstance(e, Screen):
            out |= {f"{p}.half_width", f"{p}.half_height"}
    if lattice.has_pipe:
        out |= {"b", "loss_halo", "loss_contact"}
    return out


@dataclass(frozen=True)
class PlantSpec:
    """Everything a lattice plant is (module docstring); validated when made.

    Attributes
    ----------
    name, title, version : str
        Registry name, one-line title, model version (see :attr:`cbf_tune.Plant.version`).
    lattice : Lattice
    beam : Beam
    knobs : tuple of KnobSpec
    cost : Quantity
    safety : tuple of Quantity
    signals : tuple of Quantity
    loss : LossModel
        Used when the lattice has an aperture.
    slice_length : float
        Largest slice [m] (sample spacing of the envelope and the loss integrals).
    constants : mapping
        Names usable in expressions → numbers.
    es_defaults : mapping
        Safe ES parameters (keys of :class:`cbf_tune.ESParams`) and ``steps``; at least
        ``dt``, the time between two measurements [s] (the gain designer chooses the rest).
    starts : StartRule or None
        Rejection rule of :meth:`LatticePlant.random_starts`.
    """

    name: str
    title: str
    version: str
    lattice: Lattice
    beam: Beam
    knobs: tuple[KnobSpec, ...]
    cost: Quantity
    safety: tuple[Quantity, ...]
    signals: tuple[Quantity, ...] = ()
    loss: LossModel = field(default_factory=LossModel)
    slice_length: float = 0.1
    constants: Mapping[str, float] = field(default_factory=dict)
    es_defaults: Mapping[str, Any] = field(default_factory=dict)
    starts: StartRule | None = None

    def __post_init__(self) -> None:
        for nm in ("name", "title", "version"):
            if not isinstance(getattr(self, nm), str) or not getattr(self, nm):
                raise ParameterError(f"plant {nm} must be a non-empty string")
        object.__setattr__(self, "knobs", tuple(self.knobs))
        object.__setattr__(self, "safety", tuple(self.safety))
        object.__setattr__(self, "signals", tuple(self.signals))
        if not self.knobs:
            raise ParameterError(f"plant {self.name!r}: give at least one knob")
        if not self.safety:
            raise ParameterError(f"plant {self.name!r}: give at least one safety metric h")
        if not (self.slice_length > 0 and math.isfinite(self.slice_length)):
            raise ParameterError(f"slice_length must be > 0 [m], got {self.slice_length!r}")
        seen: set[str] = set()
        for ks in self.knobs:
            if ks.knob.name in seen:
                raise ParameterError(f"knob name {ks.knob.name!r} is used twice")
            seen.add(ks.knob.name)
            if "." not in ks.target:
                raise ParameterError(
                    f"knob {ks.knob.name!r}: target {ks.target!r} must be ELEMENT.attribute"
                )
            el = self.lattice[ks.element]
            if ks.attribute not in el.ATTRIBUTES:
                raise ParameterError(
                    f"knob {ks.knob.name!r}: {el.TYPE} {el.name} has no tunable attribute "
                    f"{ks.attribute!r}; it has {', '.join(el.ATTRIBUTES) or 'none'}"
                )
        if len({k.target for k in self.knobs}) != len(self.knobs):
            raise ParameterError("two knobs tune the same element attribute")
        available = _point_names(self.lattice) | set(self.constants)
        for q in (self.cost, *self.safety, *self.signals):
            unknown = names_in(q.expr, q.name) - available
            if unknown:
                raise ParameterError(
                    f"{q.name} = {q.expr!r} uses unknown name(s) {', '.join(sorted(unknown))}; "
                    f"available: observation points {', '.join(self.lattice.observation_points)} "
                    f"(POINT.mu_x, POINT.sigma_x, POINT.cov_xpx, ...)"
                    + (", b, loss_halo, loss_contact" if self.lattice.has_pipe else "")
                    + (f", constants {', '.join(self.constants)}" if self.constants else "")
                )
        dt = self.es_defaults.get("dt")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ParameterError(
                f"plant {self.name!r}: the Safe ES defaults need dt, the time between two "
                f"measurements of the machine [s] (> 0), got {dt!r}; e.g. [es] dt = 0.1 in a "
                f"lattice file (the gain designer chooses the rest)"
            )
        if self.starts is not None and self.starts.keep not in {s.name for s in self.signals}:
            raise ParameterError(
                f"start rule keeps on {self.starts.keep!r}, which is not one of the signals"
            )

    def fingerprint(self) -> str:
        """SHA-256 (16 hex digits) of everything the graph depends on."""
        payload = {
            "lattice": [repr(e) for e in self.lattice.elements],
            "beam": self.beam.to_dict(),
            "knobs": [(repr(k.knob), k.target) for k in self.knobs],
            "q": [repr(q) for q in (self.cost, *self.safety, *self.signals)],
            "loss": repr(self.loss),
            "slice": self.slice_length,
            "constants": sorted((k, float(v)) for k, v in self.constants.items()),
        }
        raw = json.dumps(payload, sort_keys=True, default=str).encode()
        return hashlib.sha256(raw).hexdigest()[:16]


def _observables(spec: PlantSpec, tr: Any, lookup_extra: Mapping[str, Any]):
    import casadi as ca

    def lookup(name: str) -> Any:
        if name in lookup_extra:
            return lookup_extra[name]
        if name in spec.constants:
            return float(spec.constants[name])
        if name == "b":
            return 1.0 - tr.halo - tr.contact
        if name == "loss_halo":
            return tr.halo
        if name == "loss_contact":
            return tr.contact
        point, _, q = name.partition(".")
        mu, cov = tr.at[point]
        kind, _, c = q.partition("_")
        if q in ("half_width", "half_height"):
            return float(getattr(spec.lattice[point], q))
        if kind == "mu":
            return mu[COORDINATES.index(c)]
        if kind == "sigma":
            i = COORDINATES.index(c)
            return ca.sqrt(cov[i, i])
        for i, a in enumerate(COORDINATES):
            for j, b in enumerate(COORDINATES):
                if i < j and c == a + b:
                    return cov[i, j]
        raise ParameterError(f"unknown observable {name!r}")  # unreachable: validated

    return lookup


class LatticePlant(CasadiPlant):
    """A plant built from a :class:`PlantSpec` (module docstring).

    Subclass with ``spec = PlantSpec(...)`` (or :func:`cbf_tune.lattice.load_spec`) as a
    class attribute; name, title, version, knobs, cost, safety and Safe ES defaults follow
    from it. :func:`plant_class` makes such a subclass from a spec.

    Parameters
    ----------
    slice_length : float, optional
        Override the spec's slice length [m].
    drift, noise_J, noise_h, n_average, out_of_bounds, seed
        See :class:`cbf_tune.CasadiPlant`; drift parameters in :attr:`drift_info`.
    """

    spec: ClassVar[PlantSpec]

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        spec = cls.__dict__.get("spec")
        if spec is None:
            return
        cls.name = spec.name
        cls.title = spec.title
        cls.version = spec.version
        cls.es_defaults = dict(spec.es_defaults)
        cls.knobs = tuple(k.knob for k in spec.knobs)
        cls.cost = spec.cost.info
        cls.safety = tuple(q.info for q in spec.safety)
        cls.drift_info = (
            *(
                SignalInfo(
                    f"d_{k.knob.name}",
                    "1",
                    f"relative error of {k.target}: value = θ·scale·(1 + d)",
                )
                for k in spec.knobs
            ),
            SignalInfo("beam_scale", "1", "factor on the entrance σ's (Σ × scale²)"),
        )

    def __init__(
        self,
        *,
        slice_length: float | None = None,
        drift: DriftFn | None = None,
        noise_J: float = 0.0,
        noise_h: float | Sequence[float] = 0.0,
        n_average: int = 1,
        out_of_bounds: Literal["raise", "clip"] = "raise",
        seed: int | np.random.Generator | None = None,
    ) -> None:
        if "spec" not in type(self).__dict__ and not hasattr(type(self), "spec"):
            raise ParameterError(
                "LatticePlant needs a spec: use cbf_tune.lattice.plant_class(spec) or "
                "cbf_tune.lattice.lattice_plant(path)"
            )
        ell = self.spec.slice_length if slice_length is None else slice_length
        try:
            ell = float(ell)
        except (TypeError, ValueError) as exc:
            raise ParameterError(f"slice_length must be a number [m], got {ell!r}") from exc
        if not (math.isfinite(ell) and ell > 0):
            raise ParameterError(f"slice_length must be a finite length > 0 [m], got {ell!r}")
        self.slice_length = ell
        super().__init__(
            drift=drift,
            noise_J=noise_J,
            noise_h=noise_h,
            n_average=n_average,
            out_of_bounds=out_of_bounds,
            seed=seed,
        )

    # ----------------------------------------------------------------- graph
    @property
    def signal_info(self) -> tuple[SignalInfo, ...]:
        info = self.__dict__.get("_signal_info")
        if info is None:
            info = self.__dict__["_signal_info"] = tuple(q.info for q in self.spec.signals)
        return info

    @property
    def drift_nominal(self) -> np.ndarray:
        return np.r_[np.zeros(len(self.spec.knobs)), 1.0]

    def _model_key(self) -> tuple[Any, ...]:
        key = self.__dict__.get("_key")
        if key is None:  # the hot path asks for it on every call: hash the spec once
            key = (type(self).__qualname__, self.spec.fingerprint(), self.slice_length)
            self.__dict__["_key"] = key
        return key

    def _track(self) -> tuple[Any, Any, Any]:
        import casadi as ca

        spec = self.spec
        th = ca.SX.sym("theta", self.n)
        p = ca.SX.sym("p", self.n + 1)
        values: dict[str, dict[str, Any]] = {}
        bounds: dict[str, dict[str, float]] = {}
        for i, ks in enumerate(spec.knobs):
            k = ks.knob
            values.setdefault(ks.element, {})[ks.attribute] = th[i] * k.scale * (1.0 + p[i])
            # room for a drift of the attribute of up to +100 % (as the pRad plant's series)
            big = 2.0 * max(abs(k.lower), abs(k.upper)) * abs(k.scale)
            bounds.setdefault(ks.element, {})[ks.attribute] = big
        for el in spec.lattice.elements:  # fixed attributes bound themselves
            b = bounds.setdefault(el.name, {})
            for a, v in el.values().items():
                b.setdefault(a, abs(float(v)))
        tr = track(
            spec.lattice,
            spec.beam,
            values,
            slice_length=self.slice_length,
            bounds=bounds,
            beam_scale=p[self.n],
            loss=spec.loss,
        )
        return th, p, tr

    def _build_model(self) -> Any:
        import casadi as ca

        th, p, tr = self._track()
        lookup = _observables(self.spec, tr, {})
        J = evaluate(self.spec.cost.expr, lookup, self.spec.cost.name)
        h = [evaluate(q.expr, lookup, q.name) for q in self.spec.safety]
        sig = [evaluate(q.expr, lookup, q.name) for q in self.spec.signals]
        return ca.Function(
            self.spec.name,
            [th, p],
            [ca.SX(J), ca.vertcat(*h), ca.vertcat(*sig) if sig else ca.SX(0, 1)],
            ["theta", "p"],
            ["J", "h", "signals"],
        )

    def _build_envelope(self) -> tuple[Any, np.ndarray, np.ndarray | None]:
        import casadi as ca

        th, p, tr = self._track()
        f = ca.Function(
            f"{self.spec.name}_envelope", [th, p], [tr.X, tr.Y], ["theta", "p"],
            ["sigma_x", "sigma_y"],
        )  # fmt: skip
        ap = tr.radius_x if self.spec.lattice.has_pipe else None
        return f, tr.s, ap

    def _envelope_elements(self) -> list[tuple[str, float, float, str]]:
        return [(e.name, a, b, e.KIND) for e, a, b in self.spec.lattice.positions() if e.KIND]

    def moments(
        self, theta: Any, point: str = "end", *, t: float = 0.0, jacobian: bool = False
    ) -> tuple[Any, ...]:
        """Centroid μ (5,) and σ-matrix Σ (5, 5) at observation point ``point`` (one setting).

        Coordinates (x, px, y, py, p) [m, rad, m, rad, 1] (:mod:`cbf_tune.lattice.beam`).
        With ``jacobian=True`` also their exact derivatives ∂μ/∂θ (5, n) and ∂Σ/∂θ (5, 5, n)
        (CasADi AD of the same graph).
        """
        import casadi as ca

        arr = self.check_theta(theta)[0]
        if arr.shape[0] != 1:
            raise ParameterError("moments() takes one setting, shape (n,)")
        cache = self.__dict__.setdefault("_moment_fns", {})
        if point not in cache:
            if point not in self.spec.lattice.observation_points:
                raise ParameterError(
                    f"no observation point {point!r}; points: "
                    f"{', '.join(self.spec.lattice.observation_points)}"
                )
            th, p, tr = self._track()
            mu, cov = (ca.densify(x) for x in tr.at[point])
            jac = ca.jacobian(ca.vertcat(mu, ca.vec(cov)), th)
            cache[point] = ca.Function("moments", [th, p], [mu, cov, ca.densify(jac)])
        mu, cov, jac = cache[point](arr[0], self._p_at(t))
        mu, cov, jac = np.array(mu).ravel(), np.array(cov), np.array(jac)
        if not jacobian:
            return mu, cov
        dcov = jac[5:].reshape(5, 5, self.n, order="F")  # vec() stacks columns
        return mu, cov, jac[:5], dcov

    # ----------------------------------------------------------------- starts
    def random_starts(
        self,
        count: int,
        *,
        rng: int | np.random.Generator | None = None,
        spread: float = 0.2,
    ) -> np.ndarray:
        """Random starts: the default perturbed by up to ±spread (as :meth:`cbf_tune.Plant`'s).

        With a start rule (``spec.starts``) draws are made as the pRad plant makes them,
        θ = default·(1 + spread·U(−1, 1)) (± spread·half-range for a knob whose default is 0),
        in batches of max(2·count, 16), and kept where the rule's signal ≥ its minimum.
        """
        rule = self.spec.starts
        if rule is None:
            return super().random_starts(count, rng=rng, spread=spread)
        if int(count) != count or count < 1:
            raise ParameterError(f"count must be an integer >= 1, got {count!r}")
        if not 0.0 <= float(spread) <= 1.0:
            raise ParameterError(f"spread must be in [0, 1], got {spread!r}")
        g = np.random.default_rng(rng)
        d, lo, hi = self.default, self.lower, self.upper
        half = 0.5 * (hi - lo)
        out: list[np.ndarray] = []
        have = 0
        for _ in range(100):
            u = spread * g.uniform(-1.0, 1.0, (max(2 * int(count), 16), self.n))
            draw = np.where(d != 0, d * (1.0 + u), half * u)
            draw = np.clip(draw, lo, hi)
            keep = self.values(draw)[2][rule.keep] >= rule.keep_min
            out.append(draw[keep])
            have += int(keep.sum())
            if have >= count:
                return np.concatenate(out)[: int(count)]
        raise ParameterError(
            f"fewer than {count} starts with {rule.keep} >= {rule.keep_min} in 100 batches of "
            f"draws at spread {spread}; lower the spread"
        )


def plant_class(spec: PlantSpec, *, base: type[LatticePlant] = LatticePlant) -> type[LatticePlant]:
    """A :class:`LatticePlant` subclass for ``spec`` (its name, version, knobs, ...)."""
    cls_name = "".join(w.capitalize() for w in spec.name.replace("-", "_").split("_")) + "Plant"
    return type(cls_name, (base,), {"spec": spec, "__module__": __name__})

r"""What the teaching page computes, without any web code (testable on its own).

A :class:`Settings` is everything a student can change on the page: the plant (a 2-knob
model plant), the sliders c, k, a, ω_f, M⁺ and the warm-up, the number of steps, the start
θ̂₀ (set by a click) and the safety filter (the paper's closed form, or the CBF-QP with a
qpsolvers backend). :func:`compute` turns it into a :class:`Lesson`:

* two runs of the library's controllers on the plant, each built from a
  :class:`~cbf_tune.RunConfig` (:meth:`Settings.run_config`) by the runner's ``build`` and
  stepped by :func:`cbf_tune.teach.trace.trace` (the same arrays as :func:`cbf_tune.run`):
  Safe ES with the chosen filter and Classical ES, from the same start, with the same
  dither. The exact values along the Safe ES path come from one batched call of
  ``plant.exact`` (CasADi's algorithmic derivatives) after the run, the same numbers as
  the runner's ``record_exact``;
* the barrier bound of the paper's practical-safety theorem (eq. practical_safety_inequality),
  drawn from the end of the warm-up t_w, when θ̂ starts to move, for each safety row j:

  .. math:: h_j(\hat\theta(t)) \ge h_j(\hat\theta(t_w))\,e^{-c k \omega_f (t - t_w)} + O(\delta);

* the filter's vector field on a thinned grid (:func:`vector_field`): at each grid point the
  nominal direction −∇J and the filtered direction −∇J + v, with v from the selected
  :mod:`cbf_tune.filters` filter evaluated at the exact ∇J, ∇h, h and the current c and M⁺.

:func:`cbf_tune.teach.step.step_view` explains one step of the Safe ES run.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import time
import tomllib
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ..errors import ConfigError, ParameterError, UnknownNameError
from ..filters import SafetyFilter, make_filter
from ..plant_api.base import Plant
from ..plant_api.datatypes import Exact
from ..plant_api.registry import make_plant
from ..runs.runner import RunConfig, default_params
from ..validation import integer, positive
from .trace import Trace, trace

__all__ = [
    "PAGE_STEPS",
    "SLIDERS",
    "TEACHING_PLANTS",
    "BoundCheck",
    "Field",
    "Lesson",
    "PlaneView",
    "Settings",
    "SliderSpec",
    "barrier_bound",
    "bound_check",
    "compute",
    "explain_stop",
    "make_page_filter",
    "plane_view",
    "teaching_plant",
    "vector_field",
]

#: The 2-D teaching problems offered on the page (any registered 2-knob model plant works).
TEACHING_PLANTS = ("quadratic", "nonconvex", "two_constraints")
#: Default run length on the page: 2,000 steps (20 s of the teaching plants' dt = 0.01 s).
PAGE_STEPS = 2000


@dataclass(frozen=True)
class SliderSpec:
    """Range of one slider on the page (units: those of the ES parameter)."""

    name: str
    label: str
    start: float
    end: float
    step: float


#: The sliders of the page, in order. M⁺ takes the powers of ten 1e1 … 1e6 (paper: 1e4).
SLIDERS: tuple[SliderSpec, ...] = (
    SliderSpec("c", "c (CBF rate)", 0.1, 10.0, 0.1),
    SliderSpec("k", "k (adaptation gain)", 0.005, 0.2, 0.005),
    SliderSpec("a", "a (dither amplitude)", 0.005, 0.25, 0.005),
    SliderSpec("omega_f", "ω_f (estimator rate) [rad/s]", 0.2, 10.0, 0.1),
    SliderSpec("m_plus", "M⁺ (cap on ‖G_h‖⁻²)", 1e1, 1e6, 10.0),
    SliderSpec("warmup_steps", "warm-up [steps]", 0, 1000, 10),
    SliderSpec("steps", "steps", 200, 12000, 100),
)

_SLIDER_FIELDS = ("c", "k", "a", "omega_f", "m_plus", "warmup_steps")


@dataclass(frozen=True, kw_only=True)
class Settings:
    """Everything the page lets a student change (one lesson).

    Attributes
    ----------
    plant : str
        A registered 2-knob model plant (the page offers :data:`TEACHING_PLANTS`).
    c : float
        CBF rate c > 0 (ḣ ≥ −c·h) [1/s of the ES time scale].
    k : float
        Adaptation gain k ≥ 0.
    a : float
        Dither amplitude a > 0 [knob units].
    omega_f : float
        Estimator filter rate ω_f > 0 [rad/s].
    m_plus : float
        M⁺ > 0, the cap on ‖G_h‖⁻².
    warmup_steps : int
        Steps with k = 0 at the start.
    steps : int
        Number of steps of each run (warm-up included).
    theta0 : tuple of 2 floats, optional
        Start θ̂₀ (default: the plant's default setting).
    filter : {"closed-form", "qp"}
        Safe ES's filter; a plant with several safety metrics needs ``"qp"``.
    solver : str
        qpsolvers backend of the QP filter (``cbf_tune.filters.available_solvers()``).
    """

    plant: str = "quadratic"
    c: float
    k: float
    a: float
    omega_f: float
    m_plus: float
    warmup_steps: int
    steps: int = PAGE_STEPS
    theta0: tuple[float, float] | None = None
    filter: Literal["closed-form", "qp"] = "closed-form"
    solver: str = "daqp"

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("c", "a", "omega_f", "m_plus"):
            set_(self, name, positive(name, getattr(self, name)))
        set_(self, "k", positive("k", self.k, allow_zero=True))
        set_(self, "warmup_steps", integer("warmup_steps", self.warmup_steps, minimum=0))
        set_(self, "steps", integer("steps", self.steps, minimum=2))
        if self.filter not in ("closed-form", "qp"):
            raise UnknownNameError(
                f"filter must be 'closed-form' or 'qp' on the teaching page, got {self.filter!r}"
            )
        if self.theta0 is not None:
            th = tuple(float(x) for x in np.asarray(self.theta0, dtype=float).ravel())
            if len(th) != 2 or not all(math.isfinite(x) for x in th):
                raise ParameterError(
                    f"theta0 must be two finite numbers (a start in the plane), got {self.theta0!r}"
                )
            set_(self, "theta0", th)

    @classmethod
    def for_plant(cls, plant: str = "quadratic", **overrides: Any) -> Settings:
        """The plant's teaching parameters (its ``es_defaults``), with overrides.

        Raises
        ------
        ConfigError
            If the plant does not have 2 knobs and an exact model.
        """
        p = teaching_plant(plant)
        d = default_params(p)
        a = d.a if isinstance(d.a, float) else float(d.a[0])
        base: dict[str, Any] = {
            "plant": plant,
            "c": d.c,
            "k": d.k,
            "a": a,
            "omega_f": d.omega_f,
            "m_plus": d.m_plus,
            "warmup_steps": d.warmup_steps,
            "filter": "closed-form" if p.m == 1 else "qp",
        }
        base.update(overrides)
        return cls(**base)

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> Settings:
        """The settings of a run config the page exported (:meth:`to_toml`), as a dict.

        Raises
        ------
        ConfigError
            If the config is not a Safe ES run of a teaching plant with the page's keys.
        """
        if cfg.get("algo", "safe") != "safe":
            raise ConfigError(
                f"the teaching page draws a Safe ES run config (algo = 'safe'), got algo = "
                f"{cfg.get('algo')!r}; export one from the page (Export run config)"
            )
        params = dict(cfg.get("params") or {})
        bad = sorted(set(params) - set(_SLIDER_FIELDS))
        if bad:
            raise ConfigError(
                f"params {', '.join(bad)} are not the page's sliders ({', '.join(_SLIDER_FIELDS)});"
                f" remove them to draw this config on the page"
            )
        theta0 = cfg.get("theta0")
        over: dict[str, Any] = {"steps": int(cfg.get("steps", PAGE_STEPS)), **params}
        if theta0 is not None:
            over["theta0"] = tuple(theta0)
        over["filter"] = cfg.get("filter", "closed-form")
        if cfg.get("solver"):
            over["solver"] = cfg["solver"]
        return cls.for_plant(str(cfg.get("plant", "quadratic")), **over)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Settings:
        """:meth:`from_config` of a TOML file (``cbf-tune teach --config FILE``)."""
        try:
            with open(path, "rb") as f:
                cfg = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"cannot read the run config {path}: {exc}") from exc
        return cls.from_config(cfg)

    def replace(self, **changes: Any) -> Settings:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def params(self) -> dict[str, Any]:
        """The ES parameters the sliders set (dt and the frequencies stay the plant's)."""
        return {name: getattr(self, name) for name in _SLIDER_FIELDS}

    def run_config(self, algo: Literal["safe", "classical"]) -> RunConfig:
        """The :class:`~cbf_tune.RunConfig` of one of the page's two runs."""
        safe = algo == "safe"
        return RunConfig(
            plant=self.plant,
            algo=algo,
            params=self.params(),
            filter=self.filter if safe else "closed-form",
            solver=self.solver if safe and self.filter == "qp" else None,
            steps=self.steps,
            theta0=None if self.theta0 is None else list(self.theta0),
            seed=0,
            record_exact=False,
        )

    def to_toml(self) -> str:
        """The Safe ES run as a TOML file for ``cbf-tune run --config FILE``.

        Keys with no value (None) are left out; ``record_exact`` is left at its default
        (True), so the command line also records the exact gradients. The θ̂ path it
        produces is the page's (the exact model does not feed back into the run).
        """
        import tomli_w

        cfg = self.run_config("safe").to_dict()
        cfg.pop("record_exact", None)
        cfg = {k: v for k, v in cfg.items() if v is not None and v != {}}
        cfg["params"] = self.params()
        header = (
            "# Safe ES run exported by the cbf-tune teaching page.\n"
            "# Run it:  cbf-tune run --config THIS_FILE --out runs/teach\n"
            '# Classical ES from the same start: set algo = "classical" and remove the\n'
            "# filter and solver keys.\n"
        )
        return header + tomli_w.dumps(cfg)


def teaching_plant(name: str) -> Plant:
    """Build a plant and check it can be taught in the plane (2 knobs, exact model)."""
    plant = make_plant(name)
    if plant.n != 2 or not plant.has_exact:
        raise ConfigError(
            f"the teaching page draws the parameter plane: it needs a 2-knob plant with an "
            f"exact model, and {name!r} has {plant.n} knobs"
            + ("" if plant.has_exact else " and no exact model")
            + f"; use one of {', '.join(TEACHING_PLANTS)}"
        )
    return plant


# ------------------------------------------------------------------- the plane
@dataclass(frozen=True)
class PlaneView:
    """The fixed window of a plant's parameter plane, with what does not change in it.

    Attributes
    ----------
    x, y : ndarray (G,)
        Grid of the contours [knob units].
    J : ndarray (G, G)
        J on the grid (rows follow y).
    H : ndarray (m, G, G)
        Each safety metric on the grid.
    arrows : ndarray (A, 2)
        The thinned grid of the vector field.
    arrow_exact : Exact
        ∇J, ∇h, h at the arrow grid (batched).
    spacing : float
        Distance between two arrow-grid points [knob units].
    optimum : ndarray (2,) or None
        IPOPT's constrained optimum from the default start.
    """

    x: np.ndarray
    y: np.ndarray
    J: np.ndarray
    H: np.ndarray
    arrows: np.ndarray
    arrow_exact: Exact
    spacing: float
    optimum: np.ndarray | None

    @property
    def x_range(self) -> tuple[float, float]:
        return float(self.x[0]), float(self.x[-1])

    @property
    def y_range(self) -> tuple[float, float]:
        return float(self.y[0]), float(self.y[-1])


def plane_view(plant: Plant, *, grid: int = 121, arrows: int = 12) -> PlaneView:
    """A square window holding the default start, IPOPT's constrained optimum and the
    unconstrained one (with a margin), clipped to the knob bounds.

    ``arrows`` per axis is the thinned density of the vector field: 12 × 12 arrows on a
    plot about 500 pixels wide leaves about 40 pixels per arrow.
    """
    pts = [plant.default]
    opt = None
    for constrained in (True, False):
        try:
            o = plant.optimum(plant.default, constrained=constrained)
        except Exception:  # no optimum (IPOPT trouble): the window is built without it
            continue
        if o.success:
            pts.append(np.asarray(o.theta, dtype=float))
            if constrained:
                opt = np.asarray(o.theta, dtype=float)
    P = np.vstack(pts)
    mid = 0.5 * (P.min(axis=0) + P.max(axis=0))
    half = 0.5 * float(np.ptp(P, axis=0).max()) + 1.0
    lo = np.maximum(mid - half, plant.lower)
    hi = np.minimum(mid + half, plant.upper)
    x = np.linspace(lo[0], hi[0], grid)
    y = np.linspace(lo[1], hi[1], grid)
    X, Y = np.meshgrid(x, y)
    J, H, _ = plant.values(np.column_stack([X.ravel(), Y.ravel()]))
    # the arrows sit in the middle of equal cells (no arrow on the window's edge)
    cell = (hi - lo) / arrows
    ax = lo[0] + cell[0] * (np.arange(arrows) + 0.5)
    ay = lo[1] + cell[1] * (np.arange(arrows) + 0.5)
    AX, AY = np.meshgrid(ax, ay)
    apts = np.column_stack([AX.ravel(), AY.ravel()])
    return PlaneView(
        x=x,
        y=y,
        J=J.reshape(X.shape),
        H=np.moveaxis(H.reshape(grid, grid, plant.m), 2, 0),
        arrows=apts,
        arrow_exact=plant.exact(apts),
        spacing=float(cell.min()),
        optimum=opt,
    )


@dataclass(frozen=True)
class Field:
    """The filter's vector field on the arrow grid of a :class:`PlaneView`.

    Attributes
    ----------
    base : ndarray (A, 2)
        Arrow tails.
    nominal, filtered : ndarray (A, 2)
        −∇J and −∇J + v at each point.
    active : ndarray of bool (A,)
        The filter changed the direction there (v ≠ 0).
    status : ndarray of int8 (A,)
        :class:`~cbf_tune.filters.FilterStatus` of each solve.
    """

    base: np.ndarray
    nominal: np.ndarray
    filtered: np.ndarray
    active: np.ndarray
    status: np.ndarray

    def segments(self, length: float) -> tuple[np.ndarray, np.ndarray]:
        """Arrow heads for drawing: (nominal_end, filtered_end), each (A, 2).

        Both are scaled by the same factor per point, ``length/‖∇J‖``: the nominal arrow has
        the drawn length ``length``, the filtered one is shorter where the filter slows the
        approach (‖−∇J + v‖ < ‖∇J‖ on the safe side) and turns where it bends the path. The
        filtered length is capped at 1.5·length (on the unsafe side v can lengthen it).
        """
        nrm = np.linalg.norm(self.nominal, axis=1)
        scale = np.where(nrm > 0, length / np.where(nrm > 0, nrm, 1.0), 0.0)
        nom = self.base + self.nominal * scale[:, None]
        f = self.filtered * scale[:, None]
        fl = np.linalg.norm(f, axis=1)
        cap = np.where(fl > 1.5 * length, 1.5 * length / np.where(fl > 0, fl, 1.0), 1.0)
        return nom, self.base + f * cap[:, None]


def make_page_filter(settings: Settings) -> SafetyFilter:
    """The filter of the settings, built as the runner builds it (cbf_tune.filters)."""
    if settings.filter == "qp":
        return make_filter("qp", settings.solver)
    return make_filter("closed-form")


def vector_field(view: PlaneView, filt: SafetyFilter, *, c: float, m_plus: float) -> Field:
    """The filtered gradient flow −∇J + v on the arrow grid, v from ``filt`` at the exact
    ∇J, ∇h, h (the paper's QP1–QP2, whose solution is eq. sf_term_exact for one row)."""
    ex = view.arrow_exact
    res = filt.solve(ex.grad_J, ex.grad_h, ex.h, c, m_plus=m_plus)
    nominal = -ex.grad_J
    return Field(
        base=view.arrows,
        nominal=nominal,
        filtered=nominal + res.v,
        active=np.asarray(res.active, dtype=bool),
        status=np.asarray(res.status, dtype=np.int8),
    )


def barrier_bound(
    h_exact: np.ndarray, t: np.ndarray, *, c: float, k: float, omega_f: float, warmup: int
) -> np.ndarray:
    """h_j(θ̂(t_w))·e^{−c·k·ω_f·(t − t_w)} for t ≥ t_w (NaN before), each row j.

    Parameters
    ----------
    h_exact : ndarray (N, m)
        h(θ̂) along the run.
    t : ndarray (N,)
        Times [s].
    warmup : int
        Steps of warm-up: t_w = t[warmup] (θ̂ is frozen before it).
    """
    N = t.shape[0]
    out = np.full(h_exact.shape, np.nan)
    w = min(warmup, N - 1)
    decay = np.exp(-c * k * omega_f * (t[w:] - t[w]))
    out[w:] = h_exact[w][None, :] * decay[:, None]
    return out


@dataclass(frozen=True)
class BoundCheck:
    """How the Safe ES run stands against its drawn bound (Theorem 2 without its O(δ)).

    Attributes
    ----------
    fraction_below : float
        Share of the steps after the warm-up where some h_j(θ̂) is below its bound.
    worst_gap : float
        Largest bound_j − h_j(θ̂) over those steps (≤ 0: never below) [units of h].
    end_h : float
        min_j h_j(θ̂) at the last step (exact at θ̂).
    start_unsafe : bool
        Some h_j(θ̂) < 0 at the end of the warm-up: the bound rises towards 0.
    """

    fraction_below: float
    worst_gap: float
    end_h: float
    start_unsafe: bool


def bound_check(lesson: Lesson) -> BoundCheck:
    """Compare h(θ̂) exact at θ̂ with the drawn bound after the warm-up (see
    :class:`BoundCheck`). The theorem's O(δ) term (O(a), O(1/ω)) is what the gap measures."""
    w = min(lesson.settings.warmup_steps, lesson.n_steps - 1)
    h, b = lesson.exact.h[w:], lesson.bound[w:]
    gap = b - h
    return BoundCheck(
        fraction_below=float(np.mean(np.any(gap > 0, axis=1))),
        worst_gap=float(np.max(gap)),
        end_h=float(lesson.exact.h[-1].min()),
        start_unsafe=bool(np.any(lesson.exact.h[w] < 0)),
    )


# ------------------------------------------------------------------ the lesson
@dataclass
class Lesson:
    """Both runs of one :class:`Settings`, with what the page draws from them.

    Attributes
    ----------
    settings : Settings
    plant : Plant
    view : PlaneView
    safe, classical : Trace
        The two runs.
    exact : Exact
        Exact J, h, ∇J, ∇h at the Safe ES θ̂ of every step (batched over steps).
    h_classical : ndarray (N, m)
        Exact h at the Classical ES θ̂ (NaN after its last step if it stopped early).
    bound : ndarray (N, m)
        :func:`barrier_bound` of the Safe ES run.
    field : Field
    timings : dict
        Wall time [s] of each part of :func:`compute` (``safe``, ``classical`` (0 when
        reused), ``exact``, ``field``).
    notes : list of str
        Why a run stopped before its last step (it is drawn up to there).
    """

    settings: Settings
    plant: Plant
    view: PlaneView
    safe: Trace
    classical: Trace
    exact: Exact
    h_classical: np.ndarray
    bound: np.ndarray
    field: Field
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def n_steps(self) -> int:
        return self.safe.n_steps


def _classical_key(s: Settings) -> tuple:
    # Classical ES sees neither c, M⁺ nor the filter: a change of those reuses its run.
    return (s.plant, s.k, s.a, s.omega_f, s.warmup_steps, s.steps, s.theta0)


def _field_key(s: Settings) -> tuple:
    # the field is the filter at the exact gradients: it sees c, M⁺ and the filter only
    return (s.plant, s.c, s.m_plus, s.filter, s.solver)


_OUT_OF_BOUNDS = re.compile(r"= ([-+0-9.eE]+) \((\w+)\) is outside its bounds \[([^\]]+)\]")


def explain_stop(error: str) -> str:
    """A run's error as a student reads it: which knob left which bound, and what to do.

    The library's message (its exception class, the plant option that would clip) is for
    the log; the page says what happened in the lesson's terms."""
    m = _OUT_OF_BOUNDS.search(error)
    if m:
        value, knob, bounds = m.groups()
        return (
            f"θ = θ̂ + a·sin(ωt) left the knob range: {knob} = {float(value):.3g} is outside "
            f"[{bounds}]. The run is drawn up to there; a smaller k or a keeps it inside"
        )
    return re.sub(r"^.*?\b\w+Error: ", "", error)


def _stopped(result: Trace, label: str) -> str | None:
    """A run that stopped early (a setting left the knob bounds, ...) is kept up to its
    last completed step, as the runner records it; this says why, or raises if nothing is
    left to draw."""
    if not result.error:
        return None
    if result.n_steps < 2:
        raise ParameterError(
            f"the {label} run stopped at its first step: {explain_stop(result.error)}. "
            f"Choose another start (a click inside the knob bounds) or smaller k or a"
        )
    return f"{label} stopped at step {result.n_steps}: {explain_stop(result.error)}"


def compute(
    settings: Settings,
    *,
    previous: Lesson | None = None,
    view: PlaneView | None = None,
) -> Lesson:
    """Run Safe ES and Classical ES for ``settings`` and derive what the page draws.

    ``previous`` lets a lesson reuse the Classical ES run (when only c, M⁺ or the filter
    changed), the vector field (when none of those changed) and the plane view (same
    plant). A run that stops early (the runner's
    ``on_error="stop"``: e.g. Classical ES wandering out of the knob bounds) is kept up to
    its last step and explained in :attr:`Lesson.notes`. Raises a
    :class:`~cbf_tune.errors.CBFTuneError` for bad settings (the message says what to
    change).
    """
    t0 = time.perf_counter()
    plant = teaching_plant(settings.plant)
    if settings.filter == "closed-form" and plant.m > 1:
        raise ParameterError(
            f"plant {settings.plant!r} has {plant.m} safety metrics; the closed form handles "
            f"one. Use the QP filter (filter='qp')"
        )
    same_plant = previous is not None and previous.settings.plant == settings.plant
    if view is None:
        view = previous.view if same_plant else plane_view(plant)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    safe = trace(settings.run_config("safe"))
    timings["safe"] = time.perf_counter() - t
    notes = [n for n in [_stopped(safe, "Safe ES")] if n]
    t = time.perf_counter()
    if same_plant and _classical_key(previous.settings) == _classical_key(settings):
        classical = previous.classical
        timings["classical"] = 0.0
    else:
        classical = trace(settings.run_config("classical"))
        timings["classical"] = time.perf_counter() - t
    note = _stopped(classical, "Classical ES")
    if note:
        notes.append(note)
    t = time.perf_counter()
    ex = plant.exact(safe.theta_hat)
    _, h_cl, _ = plant.values(classical.theta_hat)
    h_classical = np.full((safe.n_steps, plant.m), np.nan)
    n_cl = min(classical.n_steps, safe.n_steps)
    h_classical[:n_cl] = np.asarray(h_cl).reshape(classical.n_steps, plant.m)[:n_cl]
    bound = barrier_bound(
        ex.h,
        safe.t,
        c=settings.c,
        k=settings.k,
        omega_f=settings.omega_f,
        warmup=settings.warmup_steps,
    )
    timings["exact"] = time.perf_counter() - t
    t = time.perf_counter()
    if same_plant and _field_key(previous.settings) == _field_key(settings):
        fld = previous.field
    else:
        fld = vector_field(view, make_page_filter(settings), c=settings.c, m_plus=settings.m_plus)
    timings["field"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    return Lesson(
        settings=settings,
        plant=plant,
        view=view,
        safe=safe,
        classical=classical,
        exact=ex,
        h_classical=h_classical,
        bound=bound,
        field=fld,
        timings=timings,
        notes=notes,
    )

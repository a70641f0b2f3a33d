"""Conformance checker: run any plant, built-in or your own, through the interface contract.

>>> from cbf_tune import check_plant, make_plant
>>> report = check_plant(make_plant("quadratic"))      # doctest: +SKIP
>>> print(report)                                       # doctest: +SKIP

Organized like Gymnasium's ``env_checker``: every rule of the contract is one public
function ``check_*(plant, options)`` that returns a short detail when the plant passes and
raises :class:`CheckFailed` with a message naming what is wrong and how to fix it when it
does not. :data:`CHECKS` lists them in order, each with its name in the report and, where
a rule does not apply to every plant, the reason it is skipped. :func:`check_plant` runs
them all and collects a :class:`ConformanceReport`; one check failing does not stop the
others.

The checks, in order (the names are those of the report):

==========================================  =========================================
check                                       what it requires
==========================================  =========================================
version                                     a non-empty ``str`` class attribute
knobs                                       at least one :class:`Knob`, names unique
cost and safety described                   :class:`SignalInfo` for J and each h row
es_defaults parse as ESParams               the table (without ``steps``) builds an
                                            :class:`~cbf_tune.ESParams` for the n
                                            knobs without a warning; ``steps`` an
                                            int ≥ 1
random_starts within bounds                 shape (count, n), finite, inside the
                                            bounds, the same for the same seed
measure one setting                         J of shape (), h of shape (m,), finite
measure a batch                             J of shape (B,), h (B, m), finite
signals match signal_info                   ``Measurement.signals`` (and
                                            ``Exact.signals``) has exactly the names
                                            of ``signal_info``, a scalar each for one
                                            setting and (B,) for a batch
reset(seed) reproducibility                 equal seeds give equal measurements
NaN setting raises NonFiniteError           bad input raises the matching
wrong shape raises ShapeError               :mod:`cbf_tune.errors` exception
out-of-bounds setting raises BoundsError    (skipped for ``out_of_bounds="clip"``)
exact shapes and finite                     model plants only (``exact``): shapes
                                            (), (m,), (n,), (m, n), and batched
exact batch equals single                   a batch row equals the single evaluation
noise-free measure equals exact             noise-free model plants only
gradients match central differences         ‖g − g_fd‖ ≤ rtol·‖g‖ + atol for ∇J and
                                            each ∇hᵢ
==========================================  =========================================
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.params import ESParams
from ..errors import BoundsError, NonFiniteError, PlantError, ShapeError
from ..validation import reject_unknown
from .base import Knob, Plant, SignalInfo

__all__ = [
    "CHECKS",
    "CheckFailed",
    "CheckOptions",
    "CheckResult",
    "ConformanceReport",
    "PlantCheck",
    "check_bad_shape",
    "check_cost_and_safety",
    "check_es_defaults",
    "check_exact_batch",
    "check_exact_shapes",
    "check_gradients",
    "check_knobs",
    "check_measure_batch",
    "check_measure_single",
    "check_nan",
    "check_noise_free_exact",
    "check_out_of_bounds",
    "check_plant",
    "check_random_starts",
    "check_reproducibility",
    "check_signals",
    "check_version",
]


class CheckFailed(PlantError):
    """A conformance check failed; the message says what is wrong and how to fix it."""


@dataclass(frozen=True, kw_only=True)
class CheckOptions:
    """Options shared by the checks.

    Attributes
    ----------
    seed : int
        Seed of the random settings and of the reproducibility and ``random_starts`` checks.
    n_random : int
        Number of random settings (inside the bounds, within ``margin`` of the default).
    rtol, atol : float
        Gradient check: ``‖g − g_fd‖ ≤ rtol·‖g‖ + atol`` for ∇J and each ∇hᵢ.
    fd_step : float
        Central-difference step as a fraction of each knob's range: step
        ``fd_step·(upper − lower)``, truncation error O(step²) ≈ 1e-12 relative for the
        default, far below the default ``rtol``.
    margin : float
        Fraction of the range (towards the default) kept away from the bounds.
    """

    seed: int = 0
    n_random: int = 5
    rtol: float = 1e-6
    atol: float = 1e-9
    fd_step: float = 1e-6
    margin: float = 0.5

    def settings(self, plant: Plant) -> np.ndarray:
        """``n_random`` random settings (n_random, n), shrunk by ``margin`` towards the default."""
        rng = np.random.default_rng(self.seed)
        lo, hi, d = plant.lower, plant.upper, plant.default
        lo_s = d + (lo - d) * (1 - self.margin)
        hi_s = d + (hi - d) * (1 - self.margin)
        return lo_s + (hi_s - lo_s) * rng.random((self.n_random, plant.n))


@dataclass(frozen=True)
class CheckResult:
    """Outcome of one check: passed (``ok``), failed, or ``skipped`` (then ``ok`` is True)."""

    name: str
    ok: bool
    detail: str = ""
    skipped: bool = False


@dataclass
class ConformanceReport:
    """Every check's :class:`CheckResult` for one plant, in the order of :data:`CHECKS`."""

    plant: str
    results: list[CheckResult] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether no check failed (skipped checks do not fail)."""
        return all(r.ok for r in self.results)

    @property
    def failures(self) -> list[CheckResult]:
        return [r for r in self.results if not r.ok]

    def __getitem__(self, name: str) -> CheckResult:
        """The result of the check called ``name``."""
        for r in self.results:
            if r.name == name:
                return r
        names = [r.name for r in self.results]
        raise KeyError(f"no check {name!r} in this report; checks: {names}")

    def __str__(self) -> str:
        lines = [f"conformance of plant {self.plant!r}: {'OK' if self.ok else 'FAILED'}"]
        for r in self.results:
            tag = "skip" if r.skipped else "ok" if r.ok else "FAIL"
            lines.append(f"  [{tag}] {r.name}" + (f": {r.detail}" if r.detail else ""))
        return "\n".join(lines)


# --------------------------------------------------------------------------- helpers
def _call(what: str, fn: Callable[[], Any]) -> Any:
    """``fn()``, with any exception turned into :class:`CheckFailed` naming ``what``."""
    try:
        return fn()
    except Exception as exc:
        raise CheckFailed(f"{what} raised {type(exc).__name__}: {exc}") from exc


def _shape(x: Any) -> tuple[int, ...]:
    return tuple(np.shape(x))


def _all_finite(*arrays: Any) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(a, dtype=float)))) for a in arrays)


# --------------------------------------------------------------------------- metadata
def check_version(plant: Plant, options: CheckOptions | None = None) -> str:
    """``type(plant).version`` is a non-empty ``str``."""
    v = getattr(type(plant), "version", None)
    if not isinstance(v, str) or not v.strip():
        raise CheckFailed(
            f"{type(plant).__name__}.version is {v!r}; set the class attribute version to a "
            f'non-empty str (e.g. version = "1") and change it whenever the model changes, '
            f"so that replay refuses records made with another model"
        )
    return f"version {v!r}"


def _described(what: str, items: Any, kind: type, *, allow_empty: bool, fix: str) -> list[str]:
    """The names of ``items`` (each a ``kind``, named, names unique), or :class:`CheckFailed`."""
    items = tuple(items)
    if not items and not allow_empty:
        raise CheckFailed(f"{what} is empty; {fix}")
    for i, item in enumerate(items):
        if not isinstance(item, kind):
            raise CheckFailed(f"{what}[{i}] is {type(item).__name__}, not a {kind.__name__}")
        if not item.name:
            raise CheckFailed(f"{what}[{i}] has an empty name")
    names = [item.name for item in items]
    dup = sorted({nm for nm in names if names.count(nm) > 1})
    if dup:
        raise CheckFailed(f"{what}: names must be unique, repeated: {', '.join(dup)}")
    return names


def check_knobs(plant: Plant, options: CheckOptions | None = None) -> str:
    """At least one knob, each a :class:`Knob`, with unique non-empty names."""
    fix = "set knobs = (Knob(name, unit, default, lower, upper), ...)"
    return ", ".join(_described("knobs", plant.knobs, Knob, allow_empty=False, fix=fix))


def check_cost_and_safety(plant: Plant, options: CheckOptions | None = None) -> str:
    """``cost`` is a named :class:`SignalInfo`; ``safety`` one or more, names unique."""
    if not isinstance(plant.cost, SignalInfo) or not plant.cost.name:
        raise CheckFailed(f"cost is {plant.cost!r}; set cost = SignalInfo(name, unit, description)")
    fix = "describe each row with SignalInfo(name, unit, description)"
    names = _described("safety", plant.safety, SignalInfo, allow_empty=False, fix=fix)
    return f"J={plant.cost.name!r}, h={names}"


def check_es_defaults(plant: Plant, options: CheckOptions | None = None) -> str:
    """``es_defaults`` without ``steps`` parses as :class:`ESParams` for the plant's n knobs.

    A warning from :class:`ESParams` (too few samples per dither period) fails the check:
    a plant's default parameters should not give a poor gradient estimate.
    """
    table = dict(plant.es_defaults)
    steps = table.pop("steps", None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            params = ESParams.from_mapping(table)
            params.frequencies(plant.n)
            params.amplitudes(plant.n)
    except Exception as exc:
        raise CheckFailed(
            f"es_defaults do not parse as ESParams for {plant.n} knobs: {type(exc).__name__}: {exc}"
        ) from exc
    if steps is not None and (
        isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1
    ):
        raise CheckFailed(
            f"es_defaults['steps'] must be an int >= 1 (the episode length), got {steps!r}"
        )
    return f"{plant.n} dither frequencies, c={params.c:g}" + (
        "" if steps is None else f", steps={steps}"
    )


#: Spreads at which :func:`check_random_starts` draws (the runner's default and a wide one).
RANDOM_START_SPREADS = (0.2, 0.9)


def check_random_starts(plant: Plant, options: CheckOptions | None = None) -> str:
    """``random_starts(count, rng=seed, spread=s)``: shape (count, n), finite, in the bounds,
    equal for equal seeds, at each spread of :data:`RANDOM_START_SPREADS`."""
    o = options or CheckOptions()
    count, lo, hi = o.n_random, plant.lower, plant.upper
    for spread in RANDOM_START_SPREADS:
        call = f"random_starts({count}, rng={o.seed}, spread={spread:g})"
        a = _call(call, lambda s=spread: plant.random_starts(count, rng=o.seed, spread=s))
        if _shape(a) != (count, plant.n):
            raise CheckFailed(f"{call} returned shape {_shape(a)}, expected ({count}, {plant.n})")
        a = np.asarray(a, dtype=float)
        if not _all_finite(a):
            raise CheckFailed(f"{call} returned NaN or inf")
        outside = np.argwhere((a < lo) | (a > hi))
        if outside.size:
            b, j = (int(i) for i in outside[0])
            k = plant.knobs[j]
            raise CheckFailed(
                f"{call}[{b}, {j}] = {a[b, j]:.6g} ({k.name}) is outside its bounds "
                f"[{k.lower:g}, {k.upper:g}]; clip the starts to plant.lower/plant.upper"
            )
        again = np.asarray(plant.random_starts(count, rng=o.seed, spread=spread), dtype=float)
        if not np.array_equal(a, again):
            raise CheckFailed(f"{call} differs between two calls with the same seed")
    return f"{count} starts at spreads {', '.join(f'{s:g}' for s in RANDOM_START_SPREADS)}"


# --------------------------------------------------------------------------- measure
def _check_measure(plant: Plant, what: str, arg: np.ndarray, want: tuple, rule: str) -> str:
    meas = _call(what, lambda: plant.measure(arg))
    got = (_shape(meas.J), _shape(meas.h))
    if got != want:
        raise CheckFailed(
            f"{what} returned J of shape {got[0]} and h of shape {got[1]}; {rule} must give J "
            f"of shape {want[0]} and h of shape {want[1]}"
        )
    if not _all_finite(meas.J, meas.h):
        raise CheckFailed(f"{what} returned NaN or inf: J={meas.J}, h={meas.h}")
    return f"J {got[0]}, h {got[1]}"


def check_measure_single(plant: Plant, options: CheckOptions | None = None) -> str:
    """``measure(default)``: J of shape (), h of shape (m,), both finite."""
    want = ((), (plant.m,))
    return _check_measure(plant, "measure(default)", plant.default, want, "one setting")


def check_measure_batch(plant: Plant, options: CheckOptions | None = None) -> str:
    """``measure`` of B settings: J of shape (B,), h of shape (B, m), both finite."""
    pts = (options or CheckOptions()).settings(plant)
    B = pts.shape[0]
    return _check_measure(plant, f"measure of {B} settings", pts, ((B,), (B, plant.m)), "a batch")


def _check_signal_dict(what: str, signals: Any, names: list[str], shape: tuple[int, ...]) -> None:
    if not isinstance(signals, Mapping):
        raise CheckFailed(f"{what}.signals is {type(signals).__name__}, not a dict")
    got = list(signals)
    if set(got) != set(names):
        missing = [nm for nm in names if nm not in signals]
        extra = [nm for nm in got if nm not in names]
        raise CheckFailed(
            f"{what}.signals has {got} but signal_info names {names} (missing {missing}, "
            f"not described {extra}); describe every signal in signal_info and return each"
        )
    for nm in names:
        if _shape(signals[nm]) != shape:
            raise CheckFailed(
                f"{what}.signals[{nm!r}] has shape {_shape(signals[nm])}, expected {shape}"
            )


def check_signals(plant: Plant, options: CheckOptions | None = None) -> str:
    """The signals of ``measure`` (and of ``exact``, for model plants) are those of
    ``signal_info``: the same names, a scalar each for one setting and (B,) for B settings."""
    names = _described("signal_info", plant.signal_info, SignalInfo, allow_empty=True, fix="")
    pts = (options or CheckOptions()).settings(plant)
    B = pts.shape[0]
    calls = [("measure(default)", plant.measure, plant.default, ())]
    calls.append((f"measure of {B} settings", plant.measure, pts, (B,)))
    if plant.has_exact:
        calls.append(("exact(default)", plant.exact, plant.default, ()))
        calls.append((f"exact of {B} settings", plant.exact, pts, (B,)))
    for what, fn, arg, shape in calls:
        out = _call(what, lambda fn=fn, arg=arg: fn(arg))
        _check_signal_dict(what, out.signals, names, shape)
    return ", ".join(names) if names else "no signals"


def check_reproducibility(plant: Plant, options: CheckOptions | None = None) -> str:
    """``reset(seed=s)`` then ``measure`` gives the same values twice."""
    o = options or CheckOptions()
    pts = o.settings(plant)

    def once() -> Any:
        plant.reset(seed=o.seed)
        return plant.measure(pts)

    a = _call(f"reset(seed={o.seed}) then measure", once)
    b = _call(f"reset(seed={o.seed}) then measure", once)
    if not (np.array_equal(a.J, b.J) and np.array_equal(a.h, b.h)):
        raise CheckFailed(
            f"two measurements after reset(seed={o.seed}) differ; draw all noise from the "
            f"generator that reset(seed=...) re-seeds (self.rng)"
        )
    return f"seed {o.seed}"


def _expect_raise(plant: Plant, what: str, exc_type: type[BaseException], arg: Any) -> str:
    try:
        plant.measure(arg)
    except exc_type as exc:
        return type(exc).__name__
    except Exception as exc:
        raise CheckFailed(
            f"measure({what}) raised {type(exc).__name__} instead of {exc_type.__name__}: {exc}"
        ) from exc
    raise CheckFailed(
        f"measure({what}) raised no {exc_type.__name__}; validate settings with "
        f"plant.check_theta(theta)"
    )


def check_nan(plant: Plant, options: CheckOptions | None = None) -> str:
    """A setting with a NaN raises :class:`~cbf_tune.errors.NonFiniteError`."""
    bad = plant.default
    bad[0] = np.nan
    return _expect_raise(plant, "a setting with NaN", NonFiniteError, bad)


def check_bad_shape(plant: Plant, options: CheckOptions | None = None) -> str:
    """A setting of n + 1 values raises :class:`~cbf_tune.errors.ShapeError`."""
    return _expect_raise(plant, f"{plant.n + 1} values", ShapeError, np.zeros(plant.n + 1))


def check_out_of_bounds(plant: Plant, options: CheckOptions | None = None) -> str:
    """A setting above the first knob's upper bound raises :class:`~cbf_tune.errors.BoundsError`."""
    far = plant.default
    far[0] = plant.upper[0] + 1.0 + abs(plant.upper[0])
    return _expect_raise(plant, "a setting above the upper bound", BoundsError, far)


# --------------------------------------------------------------------------- exact model
def check_exact_shapes(plant: Plant, options: CheckOptions | None = None) -> str:
    """``exact`` at one setting and at B settings: the documented shapes, finite values."""
    pts = (options or CheckOptions()).settings(plant)
    n, m, B = plant.n, plant.m, pts.shape[0]
    for what, arg, want in (
        ("exact(default)", plant.default, ((), (m,), (n,), (m, n))),
        (f"exact of {B} settings", pts, ((B,), (B, m), (B, n), (B, m, n))),
    ):
        ex = _call(what, lambda arg=arg: plant.exact(arg))
        got = tuple(_shape(a) for a in (ex.J, ex.h, ex.grad_J, ex.grad_h))
        if got != want:
            raise CheckFailed(
                f"{what} returned shapes (J, h, grad_J, grad_h) = {got}, expected {want}"
            )
        if not _all_finite(ex.J, ex.h, ex.grad_J, ex.grad_h):
            raise CheckFailed(f"{what} returned NaN or inf")
    return "one setting and a batch"


def check_exact_batch(plant: Plant, options: CheckOptions | None = None) -> str:
    """Each row of ``exact`` over a batch equals ``exact`` of that setting alone
    (relative 1e-12: the same graph, only the evaluation order may differ)."""
    pts = (options or CheckOptions()).settings(plant)
    batch = _call(f"exact of {pts.shape[0]} settings", lambda: plant.exact(pts))
    for i, p in enumerate(pts):
        one = _call(f"exact(settings[{i}])", lambda p=p: plant.exact(p))
        for nm in ("J", "h", "grad_J", "grad_h"):
            a, b = np.asarray(getattr(one, nm)), np.asarray(getattr(batch, nm))[i]
            if not np.allclose(a, b, rtol=1e-12, atol=1e-300):
                raise CheckFailed(
                    f"exact(settings[{i}]).{nm} = {np.array2string(a, precision=6)} differs "
                    f"from row {i} of the batch, {np.array2string(b, precision=6)}"
                )
    return f"{pts.shape[0]} settings"


def check_noise_free_exact(plant: Plant, options: CheckOptions | None = None) -> str:
    """A noise-free plant measures what its model says: ``measure`` equals ``exact``."""
    pts = (options or CheckOptions()).settings(plant)
    meas = _call(f"measure of {pts.shape[0]} settings", lambda: plant.measure(pts))
    ex = _call(f"exact of {pts.shape[0]} settings", lambda: plant.exact(pts))
    shapes = {nm: (_shape(getattr(meas, nm)), _shape(getattr(ex, nm))) for nm in ("J", "h")}
    for nm, (a, b) in shapes.items():
        if a != b:
            raise CheckFailed(f"measure returns {nm} of shape {a} but exact of shape {b}")
    dJ = float(np.max(np.abs(np.asarray(meas.J) - ex.J)))
    dh = float(np.max(np.abs(np.asarray(meas.h) - ex.h)))
    if not (
        np.allclose(meas.J, ex.J, rtol=1e-12, atol=0)
        and np.allclose(meas.h, ex.h, rtol=1e-12, atol=1e-15)
    ):
        raise CheckFailed(
            f"the plant says it is noise-free (noisy is False) but measure differs from exact "
            f"by up to {dJ:.3g} in J and {dh:.3g} in h; report noisy = True if measure adds "
            f"noise"
        )
    return f"max |ΔJ| = {dJ:.3g}, max |Δh| = {dh:.3g}"


def _central_fd(plant: Plant, theta: np.ndarray, step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central finite differences of J and h at ``theta`` (n,) with per-knob ``step``."""
    n = plant.n
    pts = np.repeat(theta[None, :], 2 * n, axis=0)
    for j in range(n):
        pts[2 * j, j] += step[j]
        pts[2 * j + 1, j] -= step[j]
    ex = plant.exact(pts)
    dJ = (ex.J[0::2] - ex.J[1::2]) / (2 * step)
    dh = ((ex.h[0::2] - ex.h[1::2]) / (2 * step)[:, None]).T
    return dJ, dh


def check_gradients(plant: Plant, options: CheckOptions | None = None) -> str:
    """∇J and every ∇hᵢ from ``exact`` agree with central differences of ``exact``'s J, h,
    ``‖g − g_fd‖ ≤ rtol·‖g‖ + atol``, at the default and the random settings."""
    o = options or CheckOptions()
    step = o.fd_step * (plant.upper - plant.lower)
    points = np.vstack([plant.default[None, :], o.settings(plant)])
    worst, failing = 0.0, []
    for idx, p in enumerate(points):
        ex = _call("exact", lambda p=p: plant.exact(p))
        dJ, dh = _call("exact (central differences)", lambda p=p: _central_fd(plant, p, step))
        rows = [("∇J", np.asarray(ex.grad_J), dJ)]
        rows += [(f"∇h[{i}]", np.asarray(ex.grad_h)[i], dh[i]) for i in range(plant.m)]
        for what, g, g_fd in rows:
            ratio = float(np.linalg.norm(g - g_fd) / (o.rtol * np.linalg.norm(g) + o.atol))
            worst = max(worst, ratio)
            if not ratio <= 1.0:
                failing.append((idx, what, ratio, g, g_fd))
    if failing:
        idx, what, ratio, g, g_fd = failing[0]
        where = "the default" if idx == 0 else f"settings[{idx - 1}]"
        pts = {i for i, *_ in failing}
        raise CheckFailed(
            f"{what} at {where} = {np.array2string(points[idx], precision=4)} is "
            f"{np.array2string(g, precision=6)}, central differences give "
            f"{np.array2string(g_fd, precision=6)}: error/tolerance = {ratio:.3g} with "
            f"rtol={o.rtol:g}, atol={o.atol:g} ({len(pts)} of {len(points)} settings fail); "
            f"exact() must return the derivative of the J and h it returns"
        )
    return f"error/tolerance ≤ {worst:.3g} at {len(points)} settings (rtol={o.rtol:g})"


# --------------------------------------------------------------------------- the list
@dataclass(frozen=True)
class PlantCheck:
    """One named check: the function, and when it does not apply, why (``skip_reason``)."""

    name: str
    func: Callable[[Plant, CheckOptions], str]
    skip_reason: Callable[[Plant], str | None] = lambda plant: None


def _no_exact(plant: Plant) -> str | None:
    return None if plant.has_exact else "no exact model (the plant does not implement exact)"


def _noisy(plant: Plant) -> str | None:
    if not plant.has_exact:
        return _no_exact(plant)
    return "the plant is noisy (noisy is True)" if plant.noisy else None


def _no_defaults(plant: Plant) -> str | None:
    if plant.es_defaults:
        return None
    return "es_defaults is empty: runs need the ES parameters from --set or a config file"


def _clips(plant: Plant) -> str | None:
    if plant.out_of_bounds == "clip":
        return "the plant clips settings to the bounds (out_of_bounds='clip')"
    return None


#: Every check, in the order :func:`check_plant` runs them.
CHECKS: tuple[PlantCheck, ...] = (
    PlantCheck("version", check_version),
    PlantCheck("knobs", check_knobs),
    PlantCheck("cost and safety described", check_cost_and_safety),
    PlantCheck("es_defaults parse as ESParams", check_es_defaults, _no_defaults),
    PlantCheck("random_starts within bounds", check_random_starts),
    PlantCheck("measure one setting", check_measure_single),
    PlantCheck("measure a batch", check_measure_batch),
    PlantCheck("signals match signal_info", check_signals),
    PlantCheck("reset(seed) reproducibility", check_reproducibility),
    PlantCheck("NaN setting raises NonFiniteError", check_nan),
    PlantCheck("wrong shape raises ShapeError", check_bad_shape),
    PlantCheck("out-of-bounds setting raises BoundsError", check_out_of_bounds, _clips),
    PlantCheck("exact shapes and finite", check_exact_shapes, _no_exact),
    PlantCheck("exact batch equals single", check_exact_batch, _no_exact),
    PlantCheck("noise-free measure equals exact", check_noise_free_exact, _noisy),
    PlantCheck("gradients match central differences", check_gradients, _no_exact),
)


def check_plant(
    plant: Plant,
    *,
    seed: int = 0,
    n_random: int = 5,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    fd_step: float = 1e-6,
    margin: float = 0.5,
    skip: Collection[str] = (),
    raise_on_failure: bool = True,
) -> ConformanceReport:
    """Run ``plant`` through every check of :data:`CHECKS`.

    Parameters
    ----------
    plant : Plant
    seed, n_random, rtol, atol, fd_step, margin
        See :class:`CheckOptions`.
    skip : collection of str
        Names of checks not to run (reported as skipped), e.g.
        ``{"reset(seed) reproducibility"}`` for a plant that reads a real machine.
    raise_on_failure : bool
        Raise :class:`CheckFailed` (a :class:`~cbf_tune.errors.PlantError`) listing every
        check (default), or return the report.

    Returns
    -------
    ConformanceReport
        One :class:`CheckResult` per check. A check that raises anything else than
        :class:`CheckFailed` fails with that exception's type and message.
    """
    reject_unknown("check name", skip, [c.name for c in CHECKS])
    options = CheckOptions(
        seed=seed, n_random=n_random, rtol=rtol, atol=atol, fd_step=fd_step, margin=margin
    )
    report = ConformanceReport(plant=plant.name or type(plant).__name__)
    for check in CHECKS:
        reason = "skipped by the caller" if check.name in skip else check.skip_reason(plant)
        if reason is not None:
            report.results.append(CheckResult(check.name, True, reason, skipped=True))
            continue
        try:
            detail = check.func(plant, options)
        except CheckFailed as exc:
            report.results.append(CheckResult(check.name, False, str(exc)))
        except Exception as exc:
            report.results.append(CheckResult(check.name, False, f"{type(exc).__name__}: {exc}"))
        else:
            report.results.append(CheckResult(check.name, True, detail))
    if raise_on_failure and not report.ok:
        raise CheckFailed(str(report))
    return report

"""Conformance checker: run any plant, built-in or your own, through the interface contract.

>>> from cbf_tune import check_plant, make_plant
>>> report = check_plant(make_plant("quadratic"))      # doctest: +SKIP
>>> print(report)                                       # doctest: +SKIP

What is checked (each a named entry of the report):

* metadata: knob names unique, defaults inside bounds, J and h described;
* ``measure`` at the default and at random settings: shapes ``()``/``(m,)`` for
  one setting and ``(B,)``/``(B, m)`` for a batch, finite values;
* reproducibility: ``reset(seed=s)`` then ``measure`` twice gives equal values;
* bad input: NaN/inf, a wrong shape and (unless the plant clips) a setting out
  of bounds raise the matching :mod:`cbf_tune.errors` exception;
* for model plants (``exact``): batch equals single evaluation, ``measure`` of
  a noise-free plant equals ``exact``, and ∇J, ∇h agree with central finite
  differences to a relative error ``rtol`` (norm-wise, with floor ``atol``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import BoundsError, NonFiniteError, PlantError, ShapeError
from .base import Plant

__all__ = ["CheckResult", "ConformanceReport", "check_plant"]


@dataclass(frozen=True)
class CheckResult:
    name: str
    ok: bool
    detail: str = ""


@dataclass
class ConformanceReport:
    plant: str
    results: list[CheckResult] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.results)

    @property
    def failures(self) -> list[CheckResult]:
        return [r for r in self.results if not r.ok]

    def __str__(self) -> str:
        lines = [f"conformance of plant {self.plant!r}: {'OK' if self.ok else 'FAILED'}"]
        for r in self.results:
            lines.append(
                f"  [{'ok' if r.ok else 'FAIL'}] {r.name}" + (f": {r.detail}" if r.detail else "")
            )
        return "\n".join(lines)


def _random_settings(
    plant: Plant, rng: np.random.Generator, count: int, margin: float
) -> np.ndarray:
    """Random settings inside the bounds, shrunk by ``margin`` of the range towards the default."""
    lo, hi, d = plant.lower, plant.upper, plant.default
    lo_s = d + (lo - d) * (1 - margin)
    hi_s = d + (hi - d) * (1 - margin)
    return lo_s + (hi_s - lo_s) * rng.random((count, plant.n))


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


def check_plant(
    plant: Plant,
    *,
    seed: int = 0,
    n_random: int = 5,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    fd_step: float = 1e-6,
    margin: float = 0.5,
    raise_on_failure: bool = True,
) -> ConformanceReport:
    """Check ``plant`` against the interface contract.

    Parameters
    ----------
    plant : Plant
    seed : int
        Seed of the random settings and of the reproducibility check.
    n_random : int
        Number of random settings (inside the bounds, within ``margin`` of the default).
    rtol, atol : float
        Gradient check: ``‖g − g_fd‖ ≤ rtol·‖g‖ + atol`` for ∇J and each ∇hᵢ.
        Central differences with step ``fd_step·(upper − lower)`` have a truncation
        error O(step²) ≈ 1e-12 relative, far below the default ``rtol``.
    margin : float
        Fraction of the range (towards the default) kept away from the bounds.
    raise_on_failure : bool
        Raise :class:`PlantError` listing every failed check (default), or return the report.
    """
    report = ConformanceReport(plant=plant.name or type(plant).__name__)
    add = report.results.append
    rng = np.random.default_rng(seed)
    n, m = plant.n, plant.m

    # -- metadata
    names = plant.knob_names
    add(CheckResult("knob names unique", len(set(names)) == len(names), ", ".join(names)))
    add(CheckResult("at least one knob and one safety metric", n >= 1 and m >= 1, f"n={n}, m={m}"))
    add(
        CheckResult(
            "J and h described",
            bool(plant.cost.name) and all(s.name for s in plant.safety),
            f"J={plant.cost.name!r}, h={[s.name for s in plant.safety]}",
        )
    )

    # -- measure shapes
    def _try(name: str, fn: Any) -> Any:
        try:
            return fn()
        except Exception as exc:
            add(CheckResult(name, False, f"{type(exc).__name__}: {exc}"))
            return None

    x0 = plant.default
    pts = _random_settings(plant, rng, n_random, margin)
    meas = _try("measure(default)", lambda: plant.measure(x0))
    if meas is not None:
        ok = np.shape(meas.J) == () and np.shape(meas.h) == (m,)
        add(
            CheckResult(
                "measure single shapes J () and h (m,)",
                ok,
                f"{np.shape(meas.J)}, {np.shape(meas.h)}",
            )
        )
        add(
            CheckResult(
                "measure single finite", bool(np.isfinite(meas.J) and np.all(np.isfinite(meas.h)))
            )
        )
    mb = _try("measure(batch)", lambda: plant.measure(pts))
    if mb is not None:
        ok = np.shape(mb.J) == (n_random,) and np.shape(mb.h) == (n_random, m)
        add(
            CheckResult(
                "measure batch shapes J (B,) and h (B, m)",
                ok,
                f"{np.shape(mb.J)}, {np.shape(mb.h)}",
            )
        )
        add(
            CheckResult(
                "measure batch finite",
                bool(np.all(np.isfinite(mb.J)) and np.all(np.isfinite(mb.h))),
            )
        )

    # -- reproducibility
    def _repro() -> bool:
        plant.reset(seed=seed)
        a = plant.measure(pts)
        plant.reset(seed=seed)
        b = plant.measure(pts)
        return bool(np.array_equal(a.J, b.J) and np.array_equal(a.h, b.h))

    r = _try("reset(seed) reproducibility", _repro)
    if r is not None:
        add(CheckResult("reset(seed) reproducibility", r))

    # -- bad input
    def _raises(name: str, exc_type: type[BaseException], arg: Any) -> None:
        try:
            plant.measure(arg)
        except exc_type as exc:
            add(CheckResult(name, True, f"{type(exc).__name__}"))
        except Exception as exc:
            add(
                CheckResult(
                    name,
                    False,
                    f"raised {type(exc).__name__} instead of {exc_type.__name__}: {exc}",
                )
            )
        else:
            add(CheckResult(name, False, f"no {exc_type.__name__} raised"))

    bad = x0.copy()
    bad[0] = np.nan
    _raises("NaN setting raises NonFiniteError", NonFiniteError, bad)
    _raises("wrong shape raises ShapeError", ShapeError, np.zeros(n + 1))
    if plant.out_of_bounds == "raise":
        far = x0.copy()
        far[0] = plant.upper[0] + 1.0 + abs(plant.upper[0])
        _raises("out-of-bounds setting raises BoundsError", BoundsError, far)

    # -- exact model
    if plant.has_exact:
        ex_b = _try("exact(batch)", lambda: plant.exact(pts))
        if ex_b is not None:
            shapes = (
                np.shape(ex_b.J),
                np.shape(ex_b.h),
                np.shape(ex_b.grad_J),
                np.shape(ex_b.grad_h),
            )
            want = ((n_random,), (n_random, m), (n_random, n), (n_random, m, n))
            add(CheckResult("exact batch shapes", shapes == want, f"{shapes}"))
            singles = [plant.exact(p) for p in pts]
            same = all(
                np.allclose(s.J, ex_b.J[i], rtol=1e-12, atol=0)
                and np.allclose(s.grad_J, ex_b.grad_J[i], rtol=1e-12, atol=1e-300)
                and np.allclose(s.grad_h, ex_b.grad_h[i], rtol=1e-12, atol=1e-300)
                for i, s in enumerate(singles)
            )
            add(CheckResult("exact batch equals single", same))
            finite = all(np.all(np.isfinite(a)) for a in (ex_b.J, ex_b.h, ex_b.grad_J, ex_b.grad_h))
            add(CheckResult("exact finite", bool(finite)))
        if not plant.noisy and ex_b is not None and mb is not None:
            same = np.allclose(mb.J, ex_b.J, rtol=1e-12, atol=0) and np.allclose(
                mb.h, ex_b.h, rtol=1e-12, atol=1e-15
            )
            add(CheckResult("noise-free measure equals exact", bool(same)))
        step = fd_step * (plant.upper - plant.lower)
        worst = 0.0
        detail = ""
        for p in np.vstack([x0[None, :], pts]):
            ex = plant.exact(p)
            dJ, dh = _central_fd(plant, p, step)
            errs = [np.linalg.norm(ex.grad_J - dJ) / (rtol * np.linalg.norm(ex.grad_J) + atol)]
            errs += [
                np.linalg.norm(ex.grad_h[i] - dh[i]) / (rtol * np.linalg.norm(ex.grad_h[i]) + atol)
                for i in range(m)
            ]
            if max(errs) > worst:
                worst = float(max(errs))
                detail = f"worst at theta={np.array2string(p, precision=4)}"
        add(
            CheckResult(
                f"gradients match central differences (rtol={rtol:g})",
                worst <= 1.0,
                f"error/tolerance = {worst:.3g}; {detail}",
            )
        )

    if raise_on_failure and not report.ok:
        raise PlantError(str(report))
    return report

"""The result of a gain design: the gains, every margin, a table and an ``[es]`` TOML block."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.params import ESParams
from ..core.scaling import Scaling
from .rules import Margin

__all__ = ["GainDesign", "step_interval"]


@dataclass(frozen=True)
class GainDesign:
    """A recommended gain set, in the controller's scaled units, and why.

    Attributes
    ----------
    algo : str
        ``"safe"`` (the paper's SafeES), ``"compensated"`` or ``"newton"``.
    params : ESParams or NewtonParams
        The gains (scaled units; ``hessian0`` for Newton when designed from one start).
    scaling : Scaling
    margins : tuple of Margin
        Every margin with value, limit and pass/fail; ``binding`` marks the one that set k.
    predicted_steps : ndarray or None
        Averaged-loop steps to the goal per design start (−1: not within the horizon).
    goal : ndarray or None
        The J (raw units) the prediction counts to, per start.
    source : str
        ``"model"`` or ``"probe"``.
    notes : tuple of str
    candidates : tuple of dict
        Each (ω, ω_f, max_condition) tried, its k and predicted median steps.
    verified_steps : ndarray or None
        Steps to the goal per design start of the real controller on the noise-free model
        (−1: not within the horizon); candidates were ranked by it.
    step_interval : tuple of float or None
        The predicted steps' interval (5th, 95th percentile; inf: beyond the horizon):
        of the probe's Monte Carlo runs (:func:`cbf_tune.design.probe.predict_steps`), or
        of the validation episodes (:mod:`cbf_tune.design.validate`).
    validation : Validation or None
        The check on starts the design did not use (:mod:`cbf_tune.design.validate`).
    initial_hessian : ndarray (B, n, n) or None
        Newton designed per start: the start Hessians (scaled) to pass to
        ``NewtonSafeES(..., initial_hessian=...)`` (one start: in ``params.hessian0``).
    """

    algo: str
    params: ESParams
    scaling: Scaling
    margins: tuple[Margin, ...]
    predicted_steps: np.ndarray | None = None
    goal: np.ndarray | None = None
    source: str = "model"
    notes: tuple[str, ...] = ()
    candidates: tuple[dict[str, Any], ...] = field(default=(), repr=False)
    initial_hessian: np.ndarray | None = field(default=None, repr=False)
    verified_steps: np.ndarray | None = None
    speed_factor: float | None = None
    step_interval: tuple[float, float] | None = None
    validation: Any = field(default=None, repr=False)

    def start_hessians(self, H_J: Any, grad_J: Any) -> np.ndarray:
        """Newton: start Hessians (scaled units) for new starts, by the design's speed rule.

        The model Hessian at each start, H_b, gives P₀ = H_r(H_b)⁻¹ (``max_condition`` of
        the design); where its speed factor s_b = ∇Jᵀ P₀ ∇J/‖∇J‖ exceeds the designed
        one (the path maximum the k rule used), H_b is multiplied by s_b/s_design, so that
        k·ω_f·s_b/(a·ω_min) stays within the speed limit at every start, not only at the
        design starts.

        Parameters
        ----------
        H_J : (B, n, n)
            ∇²J at the starts, scaled units.
        grad_J : (B, n)
            ∇J at the starts, scaled units.
        """
        from ..core.fast_es import regularize_curvature, spd_inverse

        if self.algo != "newton" or self.speed_factor is None:
            raise ValueError("start_hessians is for a Newton design")
        H = np.asarray(H_J, dtype=float)
        g = np.asarray(grad_J, dtype=float)
        p = self.params
        P = spd_inverse(regularize_curvature(H, p.curvature_floor, p.max_condition, math.inf)[0])
        gn = np.linalg.norm(g, axis=1)
        s = np.einsum("bi,bij,bj->b", g, P, g) / np.where(gn > 0, gn, 1.0)
        f = np.maximum(1.0, s / self.speed_factor)
        return H * f[:, None, None]

    @property
    def ok(self) -> bool:
        """Every margin holds."""
        return all(m.ok for m in self.margins)

    @property
    def binding(self) -> str:
        """The margin that set k (or ``""``)."""
        return next((m.name for m in self.margins if m.binding), "")

    def table(self) -> str:
        """A readable table: margin, value, limit, pass/fail."""
        rows = [("margin", "value", "limit", "pass/fail")]
        for m in self.margins:
            tag = "pass" if m.ok else "FAIL"
            if not m.applies:
                tag = f"n/a ({m.note})" if m.note else "n/a"
            if m.binding:
                tag += " (binds)"
            rows.append((m.name, _fmt(m.value), f"{m.kind} {_fmt(m.limit)}", tag))
        w = [max(len(r[i]) for r in rows) for i in range(4)]
        lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows]
        lines.insert(1, "  ".join("-" * x for x in w))
        p = self.params
        head = [
            f"design ({self.source}, {self.algo}): a = {_fmt(p.a)}, k = {_fmt(p.k)}, "
            f"ω = {[round(w, 4) for w in p.omegas]} rad/s, ω_f = {_fmt(p.omega_f)} rad/s, "
            f"c = {_fmt(p.c)}, M⁺ = {_fmt(p.m_plus)}, warm-up {p.warmup_steps} steps, "
            f"trust radius ρ = {_fmt(p.trust_radius)}, dither margin κ = {_fmt(p.dither_margin)}",
        ]
        for label, steps in (
            ("predicted (averaged loop)", self.predicted_steps),
            ("verified (the controller on the noise-free model)", self.verified_steps),
        ):
            if steps is not None:
                hit = steps[steps >= 0]
                med = f"{np.median(hit):.0f}" if hit.size else "-"
                head.append(
                    f"{label}: goal reached from {hit.size}/{steps.size} starts, median {med} "
                    f"steps (warm-up included)"
                )
        tail = [f"note: {n}" for n in self.notes]
        if self.validation is not None:
            tail.append(self.validation.row())
        return "\n".join(head + lines + tail)

    def to_toml(self) -> str:
        """An ``[es]`` block (and ``[scaling]``) that a run or machine config can read."""
        d = self.params.to_dict()
        d["algo"] = self.algo
        lines = [f"# designed by cbf_tune.design ({self.source}); gains in scaled units", "[es]"]
        for key in ("algo", *[k for k in d if k != "algo"]):
            v = d[key]
            if v is None or (key == "penalty" and not v):
                continue
            lines.append(f"{key} = {_toml(v)}")
        lines += ["", "[scaling]"]
        for key, v in self.scaling.to_dict().items():
            lines.append(f"{key} = {_toml(v)}")
        return "\n".join(lines) + "\n"


def step_interval(steps: Any) -> tuple[float, float]:
    """(5th, 95th percentile) of steps to the goal, an episode that does not reach it
    counting as infinitely many (−1 in ``steps``); both inf when fewer than half reach it.
    Percentiles are order statistics (no interpolation), so a finite end is a measured
    count."""
    s = np.asarray(steps, dtype=float).ravel()
    hit = s >= 0
    if not hit.any() or hit.sum() < 0.5 * s.size:
        return (math.inf, math.inf)
    v = np.where(hit, s, math.inf)
    lo = float(np.percentile(v, 5, method="lower"))
    hi = float(np.percentile(v, 95, method="higher"))
    return lo, hi


def _fmt(x: Any) -> str:
    if isinstance(x, tuple | list):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    if isinstance(x, bool | np.bool_):
        return str(bool(x))
    x = float(x)
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:.4g}"


def _toml(v: Any) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    x = float(v)
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)

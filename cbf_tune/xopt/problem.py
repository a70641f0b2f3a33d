r"""From an Xopt VOCS to Safe ES's knobs, cost and safety rows (checked, with clear errors).

Coordinates
-----------
Safe ES works in Xopt's normalized coordinates, exactly as Xopt's own
``ExtremumSeekingGenerator`` does: for a variable with bounds [ℓ, u],

.. math::  \theta = 2\,(x - m)/d, \qquad x = \theta\,d/2 + m, \qquad
           m = (u + \ell)/2,\ d = u - \ell,

so the box maps to θ ∈ [−1, 1] and every ES quantity (θ̂, the dither amplitude a, a rate
limit, bounds of a QP filter) is in units of half the variable's range. A box [−1, 1] is
the identity (bit for bit: θ·2/2 + 0 = θ).

Cost
----
The VOCS objective y becomes J = y (MINIMIZE) or J = −y (MAXIMIZE), in y's own unit.

Safety rows
-----------
Each VOCS constraint on an output y becomes rows of h (safe where h ≥ 0):

* ``GREATER_THAN b``: h = (y − b)/s;
* ``LESS_THAN b``: h = (b − y)/s;
* ``BOUNDS [b₁, b₂]``: two rows, (y − b₁)/s and (b₂ − y)/s;

with the scale s > 0 from ``constraint_scales`` (default s = 1, one unit of y). The scale
does not change what is safe (h ≥ 0 ⇔ the constraint holds) nor, for one constraint, the
CBF condition (ḣ ≥ −c·h is homogeneous in h); it enters only through the M⁺ cap
(min{‖G_h‖⁻², M⁺} with G_h in units of h per normalized knob) and the QP's slack weight.
The paper's steering metric h = 10/mA·(I_c + 0.5 mA) is ``I_c GREATER_THAN −0.5`` with
s = 0.1 mA.

Errors (:class:`VOCSConfigError`, a :class:`~cbf_tune.errors.ConfigError` and an Xopt
``VOCSError``): no objective or more than one, an EXPLORE objective, an equality
constraint, a name both an observable and a constraint, a variable without finite bounds
(discrete, contextual, infinite or missing domain), a scale for a name that is not a
constraint.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from xopt.errors import DataError, VOCSError

from ..errors import ConfigError, NonFiniteError
from ..validation import positive, reject_unknown

__all__ = [
    "MeasurementError",
    "Problem",
    "SafetyRow",
    "VOCSConfigError",
    "check_raw_vocs",
    "problem_from_vocs",
]

#: Constraint type names that mean "equal to", in the forms a user might write them.
_EQUALITY = {"EQUAL", "EQUALS", "EQUAL_TO", "EQUALITY", "EQ", "EQUALITYCONSTRAINT"}


class VOCSConfigError(ConfigError, VOCSError):
    """The VOCS cannot be posed as a Safe ES problem (the message says why and the fix)."""


class MeasurementError(NonFiniteError, DataError):
    """An evaluated row lacks the objective or a constraint, or holds NaN/inf.

    Also an Xopt ``DataError``, so ``Xopt(strict=False)`` logs and skips it. The
    controller's state is untouched: the next candidate is the same point again.
    """


@dataclass(frozen=True)
class SafetyRow:
    """One row of h: h = sign·(y − bound)/scale for the VOCS output ``name``."""

    name: str
    kind: str  # "GREATER_THAN", "LESS_THAN", "BOUNDS lower", "BOUNDS upper"
    bound: float
    sign: float
    scale: float

    def describe(self) -> str:
        y = self.name
        s = f"{self.scale:g}"
        if self.sign > 0:
            return f"h = ({y} − {self.bound:g})/{s}  [{self.kind}]"
        return f"h = ({self.bound:g} − {y})/{s}  [{self.kind}]"


@dataclass(frozen=True)
class Problem:
    """The Safe ES problem a VOCS poses (see the module docstring for every formula).

    Attributes
    ----------
    variables : tuple of str
        Knob names, in VOCS order.
    lower, upper : ndarray (n,)
        Bounds ℓ, u [the variables' units].
    mid, span : ndarray (n,)
        m = (u + ℓ)/2 and d = u − ℓ.
    objective : str
        Name of the VOCS objective.
    sense : float
        +1 (MINIMIZE: J = y) or −1 (MAXIMIZE: J = −y).
    rows : tuple of SafetyRow
        The rows of h (m = len(rows), possibly 0).
    """

    variables: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    mid: np.ndarray
    span: np.ndarray
    objective: str
    sense: float
    rows: tuple[SafetyRow, ...]

    @property
    def n(self) -> int:
        return len(self.variables)

    @property
    def m(self) -> int:
        return len(self.rows)

    def to_normalized(self, x: Any) -> np.ndarray:
        """θ = 2(x − m)/d (Xopt's ``p_normalize``)."""
        return 2.0 * (np.asarray(x, dtype=float) - self.mid) / self.span

    def from_normalized(self, theta: Any) -> np.ndarray:
        """x = θ·d/2 + m (Xopt's ``p_un_normalize``)."""
        return np.asarray(theta, dtype=float) * self.span / 2.0 + self.mid

    def measurement(self, row: Mapping[str, Any]) -> tuple[float, np.ndarray]:
        """J and h (shape (m,)) from one evaluated row (a dict or a pandas Series).

        Raises
        ------
        MeasurementError
            A needed output is missing or is not a finite number.
        """
        y = _value(row, self.objective, "objective")
        J = y if self.sense > 0 else -y
        h = np.empty(len(self.rows))
        for j, r in enumerate(self.rows):
            v = _value(row, r.name, "constraint")
            h[j] = r.sign * (v - r.bound) / r.scale
        return J, h


def _value(row: Mapping[str, Any], name: str, what: str) -> float:
    keep = "The controller's state is unchanged; the next candidate repeats this point."
    try:
        raw = row[name]
    except (KeyError, IndexError):
        raise MeasurementError(
            f"the evaluated data has no {what} {name!r} (columns: "
            f"{', '.join(map(str, getattr(row, 'keys', list)()))}); the evaluator must return "
            f"it. {keep}"
        ) from None
    try:
        v = float(raw)
    except (TypeError, ValueError):
        raise MeasurementError(
            f"{what} {name!r} must be a number, the evaluator returned {raw!r}. {keep}"
        ) from None
    if not math.isfinite(v):
        raise MeasurementError(f"{what} {name!r} is {v} (NaN or inf). {keep}")
    return v


# ------------------------------------------------------------------ checks
def _type_name(spec: Any) -> str | None:
    """The constraint type a raw spec names: ``["EQUAL", 0]`` or ``{"type": ...}``."""
    if isinstance(spec, list | tuple) and spec and isinstance(spec[0], str):
        return spec[0]
    if isinstance(spec, Mapping) and isinstance(spec.get("type"), str):
        return spec["type"]
    return None


def check_raw_vocs(raw: Mapping[str, Any]) -> None:
    """Checks of a VOCS given as a dict, before Xopt parses it (clearer errors).

    Catches what the VOCS parser would reject with a generic message or what it cannot
    express: an equality constraint, a variable given without its two bounds.
    """
    cons = raw.get("constraints") or {}
    if isinstance(cons, Mapping):
        for name, spec in cons.items():
            t = _type_name(spec)
            if t is not None and t.upper().replace("-", "_") in _EQUALITY:
                raise VOCSConfigError(
                    f"constraint {name!r} is an equality ({t}); a safety filter keeps h ≥ 0 "
                    f"and cannot hold h = 0 from both sides while it dithers. Give it as "
                    f'GREATER_THAN or LESS_THAN, or as a range ["BOUNDS", low, high]'
                )
    variables = raw.get("variables") or {}
    if isinstance(variables, Mapping):
        for name, spec in variables.items():
            if isinstance(spec, Mapping) and spec.get("type") in (None, "ContinuousVariable"):
                if "domain" not in spec:
                    raise VOCSConfigError(_no_bounds(name, "it has no domain"))
            elif isinstance(spec, list | tuple) and len(spec) != 2:
                raise VOCSConfigError(_no_bounds(name, f"got {list(spec)!r}"))


def _no_bounds(name: str, why: str) -> str:
    return (
        f"variable {name!r} needs finite bounds [low, high] ({why}): Safe ES works in "
        f"Xopt's normalized coordinates 2(x − mid)/(high − low), so the bounds set the "
        f"knob's scale. Give e.g. variables={{{name!r}: [-1.0, 1.0]}}"
    )


def problem_from_vocs(vocs: Any, constraint_scales: Mapping[str, Any] | None = None) -> Problem:
    """Translate a parsed VOCS into a :class:`Problem`, rejecting what Safe ES cannot pose.

    Parameters
    ----------
    vocs : xopt.VOCS
    constraint_scales : mapping, optional
        Constraint name → scale s > 0 [the output's unit] (default 1 for each).

    Raises
    ------
    VOCSConfigError
        See the module docstring.
    """
    lo, hi = _bounds(vocs)
    obj_name, sense = _objective(vocs)
    rows = _safety_rows(vocs, constraint_scales)
    names = list(vocs.variables)
    lower, upper = np.array(lo), np.array(hi)
    return Problem(
        variables=tuple(names),
        lower=lower,
        upper=upper,
        mid=(upper + lower) / 2,
        span=upper - lower,
        objective=obj_name,
        sense=sense,
        rows=tuple(rows),
    )


def _bounds(vocs: Any) -> tuple[list[float], list[float]]:
    """Every variable's finite domain [lower, upper]."""
    from gest_api.vocs import ContinuousVariable

    names = list(vocs.variables)
    if not names:
        raise VOCSConfigError("the VOCS has no variables; give at least one knob with bounds")
    lo, hi = [], []
    for name in names:
        var = vocs.variables[name]
        kind = type(var).__name__
        if kind == "ContextualVariable" or not isinstance(var, ContinuousVariable):
            raise VOCSConfigError(_no_bounds(name, f"it is a {kind}"))
        a, b = (float(v) for v in var.domain)
        if not (math.isfinite(a) and math.isfinite(b)):
            raise VOCSConfigError(_no_bounds(name, f"its domain is [{a}, {b}]"))
        lo.append(a)
        hi.append(b)
    return lo, hi


def _objective(vocs: Any) -> tuple[str, float]:
    """The one objective's name and sense (+1 minimize, −1 maximize)."""
    from gest_api.vocs import MaximizeObjective, MinimizeObjective

    objectives = dict(vocs.objectives)
    if len(objectives) != 1:
        what = "no objective" if not objectives else f"{len(objectives)} objectives"
        raise VOCSConfigError(
            f"Safe ES descends one cost J; the VOCS has {what}"
            + (f" ({', '.join(objectives)})" if objectives else "")
            + ". Give exactly one, e.g. objectives={'I_b': 'MINIMIZE'}; a second "
            "quantity to keep in range is a constraint, one only to record is an observable"
        )
    ((obj_name, obj),) = objectives.items()
    if isinstance(obj, MinimizeObjective):
        return obj_name, 1.0
    if isinstance(obj, MaximizeObjective):
        return obj_name, -1.0
    raise VOCSConfigError(
        f"objective {obj_name!r} is {type(obj).__name__}; Safe ES needs MINIMIZE or MAXIMIZE"
    )


def _safety_rows(vocs: Any, constraint_scales: Mapping[str, Any] | None) -> list[SafetyRow]:
    """One row of h per GREATER_THAN/LESS_THAN constraint, two per BOUNDS."""
    from gest_api.vocs import BoundsConstraint, GreaterThanConstraint, LessThanConstraint

    constraints = dict(vocs.constraints)
    both = sorted(set(constraints) & set(vocs.observables))
    if both:
        raise VOCSConfigError(
            f"{', '.join(map(repr, both))} listed both as observable and as constraint: an "
            f"observable is only recorded, a constraint becomes a row of the safety metric h. "
            f"List each name once (under constraints to keep it safe)"
        )
    scales = dict(constraint_scales or {})
    reject_unknown("constraint scale", scales, constraints, error=VOCSConfigError)
    rows: list[SafetyRow] = []
    for name, con in constraints.items():
        s = positive(
            f"constraint_scales[{name!r}]",
            scales.get(name, 1.0),
            hint="The scale of h in the constraint's unit (h = ±(value − bound)/scale).",
        )
        if isinstance(con, GreaterThanConstraint):
            rows.append(SafetyRow(name, "GREATER_THAN", float(con.value), 1.0, s))
        elif isinstance(con, LessThanConstraint):
            rows.append(SafetyRow(name, "LESS_THAN", float(con.value), -1.0, s))
        elif isinstance(con, BoundsConstraint):
            b1, b2 = (float(v) for v in con.range)
            rows.append(SafetyRow(name, "BOUNDS lower", b1, 1.0, s))
            rows.append(SafetyRow(name, "BOUNDS upper", b2, -1.0, s))
        else:
            raise VOCSConfigError(
                f"constraint {name!r} is {type(con).__name__}; Safe ES takes GREATER_THAN, "
                f"LESS_THAN or BOUNDS (an equality cannot be kept by a barrier)"
            )
    for r in rows:
        if not math.isfinite(r.bound):
            raise VOCSConfigError(f"constraint {r.name!r} has a non-finite bound {r.bound}")
    return rows

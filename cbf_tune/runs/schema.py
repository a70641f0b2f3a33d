"""The schema of a run record, and the mapping of one completed step onto it.

:data:`SCHEMA` names every recorded variable, its dimensions and units. Both encodings
(:mod:`cbf_tune.runs.records`: NetCDF; :mod:`cbf_tune.runs.journal`: JSON lines) and both
producers (the simulated runner and the machine tuner) use it, and both producers turn a
step into schema variables with the one function :func:`step_row`.

Dimensions: ``step`` (i = 0 … N−1), ``episode`` (b = 0 … B−1), ``knob`` (the plant's
channel names), ``constraint`` (the safety metrics' names).
"""

from __future__ import annotations

import json
import math
import platform
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import metadata
from typing import Any

import numpy as np

from ..filters.base import FilterStatus

__all__ = [
    "FORMAT_VERSION",
    "H_EXACT",
    "H_MEASURED",
    "READABLE_VERSIONS",
    "SCHEMA",
    "SIGNAL_PREFIX",
    "STEP_ARRAYS",
    "VarSpec",
    "allocate",
    "dumps",
    "step_row",
    "versions",
]

#: Version of the record format written. 2: the ``nonfinite`` variable, and NetCDF records
#: carry a checksum of their content. Readers accept every version in
#: :data:`READABLE_VERSIONS` (a version-1 record loads without the checksum check and with
#: ``nonfinite`` all False).
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)


@dataclass(frozen=True)
class VarSpec:
    """One recorded variable: dimensions (after ``step`` if ``per_step``), units and meaning."""

    dims: tuple[str, ...]
    units: str
    description: str
    dtype: str = "float64"
    optional: bool = False
    per_step: bool = True
    fill: float = math.nan  # value of a step not (yet) recorded


#: The one vocabulary of "h" (records, the run summary, the teaching page): the safety
#: metric measured at the dithered setting θ the machine was given, or computed exactly
#: by the model at the estimate θ̂.
H_MEASURED = "measured at θ"
H_EXACT = "exact at θ̂"

#: Every variable of a run record. Per-step variables have a leading ``step`` axis before
#: ``dims``; ``theta_hat_final`` is the one per-run variable. Units: ``knob`` = the plant's
#: knob units, ``J``/``h`` = those of the cost and safety.
SCHEMA: dict[str, VarSpec] = {
    "t": VarSpec((), "s", "time t_i = i·dt"),
    "theta": VarSpec(("episode", "knob"), "knob", "measured setting θ_i = θ̂_i + S(t_i)"),
    "theta_hat": VarSpec(("episode", "knob"), "knob", "parameter estimate θ̂_i at step i"),
    "J": VarSpec(("episode",), "J", "measured cost J(θ_i)"),
    "h": VarSpec(("episode", "constraint"), "h", f"safety metric(s) h(θ_i), {H_MEASURED}"),
    "G_J": VarSpec(("episode", "knob"), "J/knob", "estimate G_J of ∇J at step i"),
    "eta_J": VarSpec(("episode",), "J", "estimate η_J of J at step i"),
    "G_h": VarSpec(("episode", "constraint", "knob"), "h/knob", "estimate G_h of ∇h at step i"),
    "eta_h": VarSpec(("episode", "constraint"), "h", "estimate η_h of h at step i"),
    "correction": VarSpec(
        ("episode", "knob"), "J/knob", "safety correction v added to −G_J", fill=0.0
    ),
    "safety_active": VarSpec(
        ("episode",), "1", "the filter changed the nominal step", "bool", fill=0
    ),
    "filter_status": VarSpec(
        ("episode",), "1", "FilterStatus: 0 OK, 1 RELAXED, 2 HELD, 3 WARMUP", "int8", fill=3
    ),
    "nonfinite": VarSpec(
        ("episode",),
        "1",
        "J or h was NaN/inf: the episode was held (θ̂ and estimators kept, measurement unused)",
        "bool",
        fill=0,
    ),
    "capped": VarSpec(
        ("episode",),
        "1",
        "the step hit the trust radius (ESParams.trust_radius) and was shortened",
        "bool",
        fill=0,
    ),
    "J_exact": VarSpec(("episode",), "J", "exact J(θ̂_i) from the model", optional=True),
    "h_exact": VarSpec(
        ("episode", "constraint"), "h", f"h(θ̂_i), {H_EXACT} (the model)", optional=True
    ),
    "grad_J": VarSpec(("episode", "knob"), "J/knob", "exact ∇J(θ̂_i)", optional=True),
    "grad_h": VarSpec(("episode", "constraint", "knob"), "h/knob", "exact ∇h(θ̂_i)", optional=True),
    "theta_hat_final": VarSpec(
        ("episode", "knob"), "knob", "θ̂ after the last completed step", per_step=False
    ),
}
#: The per-step arrays of a record besides ``t`` (the fields of RunResult with a step axis).
STEP_ARRAYS: tuple[str, ...] = tuple(k for k, v in SCHEMA.items() if v.per_step and k != "t")

#: Plant diagnostics are recorded as ``signal_<name>`` with dims (episode,).
SIGNAL_PREFIX = "signal_"


def versions() -> dict[str, str]:
    """Versions of Python, the platform, cbf_tune and its numerical dependencies."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for dist in (
        "cbf-tune",
        "numpy",
        "scipy",
        "casadi",
        "qpsolvers",
        "osqp",
        "daqp",
        "cvxpy",
        "xarray",
        "h5netcdf",
        "caproto",
        "p4p",
    ):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else ("nan" if math.isnan(x) else ("inf" if x > 0 else "-inf"))
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _unjson(x: Any) -> Any:
    if isinstance(x, str) and x in ("nan", "inf", "-inf"):
        return float(x)
    if isinstance(x, list):
        return [_unjson(v) for v in x]
    if isinstance(x, dict):
        return {k: _unjson(v) for k, v in x.items()}
    return x


def dumps(obj: Any) -> str:
    """JSON with NaN/inf encoded as strings (strict JSON, readable anywhere)."""
    return json.dumps(_jsonable(obj), separators=(",", ":"), allow_nan=False)


def allocate(steps: int, B: int, n: int, m: int, *, exact: bool) -> dict[str, np.ndarray]:
    """Empty per-step arrays of a run (each filled with its :attr:`VarSpec.fill`).

    Shapes are ``(steps, B, ...)`` with ``knob`` = n and ``constraint`` = m; the model's
    ``*_exact``/``grad_*`` arrays are included only with ``exact``.
    """
    sizes = {"episode": B, "knob": n, "constraint": m}
    out = {}
    for name in STEP_ARRAYS:
        spec = SCHEMA[name]
        if spec.optional and not exact:
            continue
        shape = (steps, *(sizes[d] for d in spec.dims))
        out[name] = np.full(shape, spec.fill, dtype=spec.dtype)
    return out


def step_row(
    theta: np.ndarray,
    J: np.ndarray,
    h: np.ndarray,
    state: Any = None,
    info: Any = None,
) -> dict[str, np.ndarray]:
    """The schema variables of one completed step of B episodes (batched shapes).

    Parameters
    ----------
    theta : ndarray (B, n)
        The measured setting θ_i.
    J : ndarray (B,)
        The cost measured at θ_i.
    h : ndarray (B, m)
        The safety metric(s) measured at θ_i.
    state : ESState, optional
        The controller's state *before* ``tell`` (θ̂_i, G_J, η_J, G_h, η_h); None for a
        controller without ``get_state`` (the estimator variables are then NaN). Before
        the first ``tell`` (of an episode: ``state.pending``) η_J, η_h are recorded as the
        measurement they start at.
    info : StepInfo, optional
        What ``tell`` did; None if it was not called (the step is recorded as WARMUP
        with no correction). ``info.nonfinite`` marks the episodes held for a NaN/inf.

    Returns
    -------
    dict
        ``theta, theta_hat, J, h, G_J, eta_J, G_h, eta_h, correction, safety_active,
        filter_status, nonfinite, capped``, each with a leading episode axis.
    """
    B, n = theta.shape
    m = h.shape[1]
    nan = np.nan
    row: dict[str, np.ndarray] = {"theta": theta, "J": J, "h": h}
    if state is None:
        row.update(
            theta_hat=np.full((B, n), nan),
            G_J=np.full((B, n), nan),
            eta_J=np.full(B, nan),
            G_h=np.full((B, m, n), nan),
            eta_h=np.full((B, m), nan),
        )
    else:
        row["theta_hat"] = state.theta_hat
        row["G_J"] = state.G_J
        pending = getattr(state, "pending", None)
        if not state.initialized:
            row["eta_J"] = J
        elif pending is None:
            row["eta_J"] = state.eta_J
        else:  # episodes whose estimators start at this measurement
            row["eta_J"] = np.where(pending, J, state.eta_J)
        if state.G_h.shape[1] == m:  # Classical ES keeps no (or other) h estimators
            row["G_h"] = state.G_h
            if not state.initialized:
                row["eta_h"] = h
            elif pending is None:
                row["eta_h"] = state.eta_h
            else:
                row["eta_h"] = np.where(pending[:, None], h, state.eta_h)
        else:
            row["G_h"] = np.full((B, m, n), nan)
            row["eta_h"] = np.full((B, m), nan)
    if info is None:
        row["correction"] = np.zeros((B, n))
        row["safety_active"] = np.zeros(B, dtype=bool)
        row["filter_status"] = np.full(B, FilterStatus.WARMUP, dtype=np.int8)
        row["nonfinite"] = np.zeros(B, dtype=bool)
        row["capped"] = np.zeros(B, dtype=bool)
    else:
        row["correction"] = np.asarray(info.correction, dtype=float).reshape(B, n)
        row["safety_active"] = np.asarray(info.safety_active, dtype=bool).reshape(B)
        row["filter_status"] = np.asarray(info.status, dtype=np.int8).reshape(B)
        held = getattr(info, "nonfinite", False)
        row["nonfinite"] = np.broadcast_to(np.asarray(held, dtype=bool), (B,))
        capped = getattr(info, "capped", False)
        row["capped"] = np.broadcast_to(np.asarray(capped, dtype=bool), (B,))
    return row

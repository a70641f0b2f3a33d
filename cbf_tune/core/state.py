"""The controllers' step report and saved state, and the checks of what goes into them.

:class:`StepInfo` is what ``tell`` returns; :class:`ESState` is what ``get_state``
returns and ``set_state`` takes (checked by :func:`check_state`); :func:`measurement`
turns a measured J or h into a float array, refusing what is not a number.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ParameterError, ShapeError
from ..filters.base import FilterResult
from ..validation import finite_array, integer

__all__ = ["KEEP", "ESState", "StepInfo", "check_state", "measurement"]

#: The end of every message about a refused measurement.
KEEP = "The state is unchanged; skip or repeat this measurement."


@dataclass(slots=True)
class StepInfo:
    """What :meth:`SafeES.tell` did at one step.

    Attributes
    ----------
    step : int
        Index i of the step just completed.
    t : float
        t_i = i·dt [s].
    adapting : bool
        k > 0 at this step (False during warm-up).
    correction : ndarray, shape (n,) or (B, n)
        Filter correction v applied (zeros when not adapting or for Classical ES).
    safety_active : ndarray of bool, shape () or (B,)
        The filter changed the nominal step.
    status : ndarray of int8, shape () or (B,)
        :class:`~cbf_tune.filters.FilterStatus` per episode.
    filter_result : FilterResult or None
        The filter's full output (slack, iterations, solver).
    nonfinite : bool or ndarray of bool, shape (B,)
        The episode's J or h was NaN/inf, so it was held (:mod:`cbf_tune.core.es`,
        "Bad measurements"); always False for one episode (a NaN raises).
    capped : bool or ndarray of bool, shape (B,)
        The step hit the trust radius ``ESParams.trust_radius`` and was shortened
        (:mod:`cbf_tune.core.trust`).
    """

    step: int
    t: float
    adapting: bool
    correction: np.ndarray
    safety_active: np.ndarray
    status: np.ndarray
    filter_result: FilterResult | None = None
    nonfinite: np.ndarray | bool = False
    capped: np.ndarray | bool = False


@dataclass(frozen=True)
class ESState:
    """A copy of a controller's state (always batched shapes) to save or restore.

    ``initialized``: the first ``tell`` has happened. ``pending`` (B,) bool, or None when
    there are none: episodes whose estimators have not started yet (every measurement
    they were told so far was NaN/inf, so η was never set).
    """

    step: int
    theta_hat: np.ndarray  # (B, n)
    G_J: np.ndarray  # (B, n)
    eta_J: np.ndarray  # (B,)
    G_h: np.ndarray  # (B, m, n)
    eta_h: np.ndarray  # (B, m)
    initialized: bool
    pending: np.ndarray | None = None  # (B,)


def measurement(name: str, value: Any) -> np.ndarray:
    """``value`` as a float64 array; bools, strings, None and objects are refused."""
    if isinstance(value, np.ndarray) and value.dtype.kind in "fiu":
        return np.asarray(value, dtype=np.float64)
    raw = value if isinstance(value, np.ndarray) else None
    if raw is None:
        try:
            raw = np.asarray(value)
        except (TypeError, ValueError) as exc:  # ragged nested sequences
            raise ShapeError(f"{name} must be numeric, got {value!r:.80}. {KEEP}") from exc
    if raw.dtype.kind not in "fiu":
        raise ShapeError(
            f"{name} must be a real number or an array of them, got {value!r:.80} "
            f"({raw.dtype.name}). {KEEP}"
        )
    return np.asarray(raw, dtype=np.float64)


def check_state(state: ESState, B: int, n: int) -> int:
    """Check every field of ``state`` for a controller of B episodes and n parameters.

    Returns m, the state's number of safety metrics. Raises
    :class:`~cbf_tune.errors.ParameterError` (not an ESState, a bad step or flag) or
    :class:`~cbf_tune.errors.ShapeError`/:class:`~cbf_tune.errors.NonFiniteError`
    (an array of the wrong shape, or holding NaN/inf).
    """
    if not isinstance(state, ESState):
        raise ParameterError(
            f"state must be an ESState (from get_state()), got {type(state).__name__}"
        )
    integer("state.step", state.step, minimum=0)
    if not isinstance(state.initialized, bool | np.bool_):
        raise ParameterError(f"state.initialized must be a bool, got {state.initialized!r}")
    fix = "restore a state taken from get_state() of a controller of the same shape"
    arrays = {}
    for name in ("theta_hat", "G_J", "eta_J", "G_h", "eta_h"):
        arrays[name] = finite_array(f"state.{name}", getattr(state, name), hint=fix)
    gh = arrays["G_h"]
    if gh.ndim != 3 or gh.shape[1] < 1:
        raise ShapeError(f"state.G_h must have shape (B, m, n) with m >= 1, got {gh.shape}; {fix}")
    m = gh.shape[1]
    want = {
        "theta_hat": (B, n),
        "G_J": (B, n),
        "eta_J": (B,),
        "G_h": (B, m, n),
        "eta_h": (B, m),
    }
    for name, shape in want.items():
        if arrays[name].shape != shape:
            raise ShapeError(
                f"state.{name} has shape {arrays[name].shape}, this controller needs "
                f"{shape} (B = {B} episodes, n = {n} parameters, m = {m} constraints); {fix}"
            )
    if state.pending is not None:
        pend = np.asarray(state.pending)
        if pend.dtype != bool or pend.shape != (B,):
            raise ShapeError(
                f"state.pending must be None or a bool array of shape ({B},), got "
                f"{state.pending!r:.80}"
            )
    return m

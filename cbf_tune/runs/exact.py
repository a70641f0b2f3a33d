"""The model's exact J, h, ∇J, ∇h at every recorded θ̂_i, in a few batched calls.

A run with ``record_exact`` records, beside what was measured, the noise-free model at the
estimate θ̂_i of every step and episode (``J_exact``, ``h_exact``, ``grad_J``, ``grad_h``).
Nothing in the loop reads them, so they are filled in after it, from the recorded θ̂_i and
t_i. A time-invariant :class:`~cbf_tune.plant_api.base.CasadiPlant` (no drift) evaluates
all ``steps × episodes`` points through its :meth:`~cbf_tune.plant_api.base.CasadiPlant.exact`
in chunks of :data:`CHUNK` points (one mapped call of its compiled Jacobian function per
chunk); any other model plant (``has_exact``: drifting, or not a CasADi plant, where t_i
matters) once per step over the episodes, at that step's t_i. The values are those of
``plant.exact`` at each θ̂_i (the same compiled function: equal to rounding); a
time-invariant model is evaluated once per distinct θ̂ of an episode (the warm-up keeps θ̂).

A step whose θ̂_i the model cannot evaluate (e.g. outside the knob bounds) keeps NaN, and
the failure is logged: the run itself has already completed. A SIGINT/SIGTERM during the
evaluation is remembered, not raised (:class:`~cbf_tune.signals.SignalGuard`), so the
record is still returned whole.
"""

from __future__ import annotations

import logging

import numpy as np

from ..plant_api.base import CasadiPlant, Plant
from ..signals import SignalGuard

__all__ = ["CHUNK", "fill_exact"]

log = logging.getLogger(__name__)

#: Points (step × episode) per mapped call: large enough that the per-call cost (about
#: tens of µs) is negligible, small enough to bound the memory of the cached buffers.
CHUNK = 16384


def fill_exact(plant: Plant, arr: dict[str, np.ndarray], t: np.ndarray, done: int) -> int | None:
    """Fill ``J_exact, h_exact, grad_J, grad_h`` of ``arr`` for the first ``done`` steps.

    Parameters
    ----------
    plant : Plant
        A model plant (``plant.has_exact``).
    arr : dict of ndarray
        The run's per-step arrays (:func:`~cbf_tune.runs.schema.allocate` with
        ``exact=True``); ``arr["theta_hat"][:done]`` (steps, B, n) are the points.
    t : ndarray, shape (steps,)
        The time t_i [s] of each step (drifting plants).
    done : int
        Completed steps.

    Returns
    -------
    int or None
        A signal received during the evaluation (else None).
    """
    with SignalGuard(armed=False) as guard:
        if done > 0:
            if isinstance(plant, CasadiPlant) and plant.drift is None:
                _fill_chunked(plant, arr, done)
            else:
                _fill_per_step(plant, arr, t[:done], range(done))
    return guard.received


def _fill_per_step(plant: Plant, arr: dict[str, np.ndarray], t: np.ndarray, steps) -> None:
    for i in steps:
        try:
            ex = plant.exact(arr["theta_hat"][i], t=float(t[i]))
        except Exception as exc:  # the run is complete: keep NaN for this step, say why
            log.warning("exact model at θ̂ of step %d not evaluated: %s", i, exc)
            continue
        arr["J_exact"][i] = ex.J
        arr["h_exact"][i] = ex.h
        arr["grad_J"][i] = ex.grad_J
        arr["grad_h"][i] = ex.grad_h


def _fill_chunked(plant: CasadiPlant, arr: dict[str, np.ndarray], done: int) -> None:
    """A time-invariant model (no drift): each distinct θ̂ once, in chunks of points.

    A θ̂_i equal to the episode's θ̂_{i−1} (the warm-up, where θ̂ stays at the start) has
    the same exact values, so only the points where θ̂ changed are evaluated and the others
    are copied from the last evaluated step of their episode.
    """
    th = arr["theta_hat"][:done]
    steps, B = th.shape[:2]
    new = np.ones((steps, B), dtype=bool)
    new[1:] = (th[1:] != th[:-1]).any(axis=-1)
    pts = th[new]  # (points, n), row-major (step, episode) order
    vals = {k: np.empty((pts.shape[0], *arr[k].shape[2:])) for k in _KEYS}
    for a in range(0, pts.shape[0], CHUNK):
        b = min(a + CHUNK, pts.shape[0])
        try:
            ex = plant.exact(pts[a:b])
        except Exception as exc:  # e.g. a θ̂ outside the bounds: find it step by step
            log.debug("exact model on %d points: %s; evaluating step by step", b - a, exc)
            _fill_per_step(plant, arr, np.zeros(done), range(done))
            return
        for k, v in zip(_KEYS, (ex.J, ex.h, ex.grad_J, ex.grad_h)):
            vals[k][a:b] = v
    # for each (step, episode): the last step at or before it where θ̂ changed
    last = np.maximum.accumulate(np.where(new, np.arange(steps)[:, None], 0), axis=0)
    for k in _KEYS:
        full = np.empty(arr[k][:done].shape)
        full[new] = vals[k]
        arr[k][:done] = full[last, np.arange(B)]


_KEYS = ("J_exact", "h_exact", "grad_J", "grad_h")

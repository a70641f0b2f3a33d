"""One run of the teaching page: the library's controller and plant, recorded lean.

:func:`trace` builds the plant and the controller with the runner's own
:func:`cbf_tune.runs.runner.build` (so the ES parameters, the filter and its solver, the
start are exactly those of ``cbf-tune run --config``) and then steps them as
:func:`cbf_tune.tune` does: θ_i = ``ask()``, measure at θ_i and t_i, ``tell(J_i, h_i)``,
recording each step with the runner's :func:`~cbf_tune.runs.schema.step_row` (the state
*before* the step: θ̂_i, G_J, G_h, η_h; the step's correction v_i).
It records only what the page draws (no exact model per step, no record metadata such as
the dependency versions), which makes a 2,000-step re-run shorter than :func:`cbf_tune.run`
(measured 270 against 318 ms, median of 5, quadratic plant, closed form, load average 15).
``tests/test_teach.py`` checks that every array equals the runner's, bit for bit.

A :class:`~cbf_tune.errors.CBFTuneError` mid-run (a setting out of the knob bounds)
ends the trace at the last completed step, with the reason in :attr:`Trace.error`, as the
runner's ``on_error="stop"`` does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.params import ESParams
from ..errors import CBFTuneError
from ..runs.runner import RunConfig, build
from ..runs.schema import step_row

__all__ = ["Trace", "trace"]


@dataclass(frozen=True)
class Trace:
    """A run as the page draws it (one episode: no episode axis).

    Attributes
    ----------
    config : RunConfig
        What produced it (``cbf-tune run`` with this config gives the same arrays).
    params : ESParams
    t : ndarray (N,)
        t_i [s].
    theta, theta_hat : ndarray (N, n)
        The measured setting θ_i = θ̂_i + a·sin(ω t_i) and θ̂_i.
    J : ndarray (N,)
    h : ndarray (N, m)
        Measured at θ_i.
    G_J : ndarray (N, n)
    G_h : ndarray (N, m, n)
    eta_h : ndarray (N, m)
        The estimates at step i, before its update.
    correction : ndarray (N, n)
        The filter's v_i (zeros for Classical ES and during the warm-up).
    constraint_names : list of str
    error : str or None
        Why the run stopped before ``config.steps`` (None if it did not).
    """

    config: RunConfig
    params: ESParams
    t: np.ndarray
    theta: np.ndarray
    theta_hat: np.ndarray
    J: np.ndarray
    h: np.ndarray
    G_J: np.ndarray
    G_h: np.ndarray
    eta_h: np.ndarray
    correction: np.ndarray
    constraint_names: list[str]
    error: str | None = None

    @property
    def n_steps(self) -> int:
        return int(self.t.shape[0])


def trace(config: RunConfig) -> Trace:
    """Run ``config`` (one episode) and record what the page draws."""
    plant, ctrl, steps = build(config)
    if ctrl.B != 1:
        raise CBFTuneError("the teaching page traces one episode (episodes = 1)")
    n, m = plant.n, plant.m
    t = np.empty(steps)
    theta, theta_hat, G_J, corr = (np.empty((steps, n)) for _ in range(4))
    J = np.empty(steps)
    h = np.empty((steps, m))
    G_h = np.empty((steps, m, n))
    eta_h = np.empty((steps, m))
    error = None
    done = 0
    try:
        for i in range(steps):
            ti = ctrl.t
            st = ctrl.get_state()
            x = np.asarray(ctrl.ask()).reshape(1, n)
            meas = plant.measure(x, t=ti)  # batched, as the runner measures
            Ji = np.asarray(meas.J, dtype=float).reshape(1)
            hi = np.asarray(meas.h, dtype=float).reshape(1, m)
            info = ctrl.tell(float(Ji[0]), hi[0])
            row = step_row(x, Ji, hi, st, info)
            t[i] = ti
            theta[i], J[i], h[i] = x[0], Ji[0], hi[0]
            theta_hat[i], G_J[i] = row["theta_hat"][0], row["G_J"][0]
            G_h[i], eta_h[i] = row["G_h"][0], row["eta_h"][0]
            corr[i] = row["correction"][0]
            done = i + 1
    except CBFTuneError as exc:
        error = f"{type(exc).__name__}: {exc}"
    cut = slice(0, done)
    return Trace(
        config=config,
        params=ctrl.params,
        t=t[cut],
        theta=theta[cut],
        theta_hat=theta_hat[cut],
        J=J[cut],
        h=h[cut],
        G_J=G_J[cut],
        G_h=G_h[cut],
        eta_h=eta_h[cut],
        correction=corr[cut],
        constraint_names=[s.name for s in plant.safety],
        error=error,
    )

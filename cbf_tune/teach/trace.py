"""One run of the teaching page: the library's controller, plant and run loop.

:func:`trace` builds the plant and the controller with the runner's own
:func:`cbf_tune.runs.runner.build` (so the ES parameters, the filter and its solver, the
start are exactly those of ``cbf-tune run --config``) and runs them with
:func:`cbf_tune.tune` (no exact model per step): the arrays are the runner's own, with
the episode axis of the one episode dropped (:class:`Trace`). A 2,000-step run of the
quadratic plant takes about 95 ms (median of 5, closed form; 75 ms with the copy of the
loop the page had before).

An error mid-run (a setting out of the knob bounds) ends the trace at the last completed
step, with the reason in :attr:`Trace.error`, as the runner's ``on_error="stop"`` does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.params import ESParams
from ..errors import CBFTuneError
from ..runs.records import RunResult
from ..runs.runner import RunConfig, build, tune

__all__ = ["Trace", "trace"]


@dataclass(frozen=True)
class Trace:
    """A run as the page draws it (one episode: no episode axis).

    Attributes
    ----------
    config : RunConfig
        What produced it (``cbf-tune run`` with this config gives the same arrays).
    params : ESParams
    result : RunResult
        The run (episode axis of length 1).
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
    result: RunResult

    #: The run's arrays read as its one episode's, ``result.<name>[:, 0]``.
    EPISODE_ARRAYS = frozenset(
        {"theta", "theta_hat", "J", "h", "G_J", "G_h", "eta_h", "correction"}
    )

    def __getattr__(self, name: str) -> Any:  # only called for names not found otherwise
        if name in Trace.EPISODE_ARRAYS:
            return getattr(self.result, name)[:, 0]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def t(self) -> np.ndarray:
        return self.result.t

    @property
    def constraint_names(self) -> list[str]:
        return self.result.constraint_names

    @property
    def error(self) -> str | None:
        return self.result.error

    @property
    def n_steps(self) -> int:
        return self.result.n_steps


def trace(config: RunConfig) -> Trace:
    """Run ``config`` (one episode) with :func:`cbf_tune.tune` and keep what the page draws."""
    plant, ctrl, steps = build(config)
    if ctrl.B != 1:
        raise CBFTuneError("the teaching page traces one episode (episodes = 1)")
    res = tune(plant, ctrl, steps, record_exact=False, progress=False, on_error="stop")
    return Trace(config=config, params=ctrl.params, result=res)

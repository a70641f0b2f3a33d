"""A signal whose raise Python swallows still stops the loop (cbf_tune.signals).

A handler's exception that lands in a ``__del__`` or a weakref callback is printed as
"Exception ignored in ..." and dropped. It happened in CI: a SIGINT to ``cbf-tune sweep``
landed in a ``WeakValueDictionary`` callback and the sweep ran on to exit 0. The loops call
``SignalGuard.check()`` at their safe points, which raises it again.
"""

import signal

import numpy as np
import pytest

import cbf_tune
from cbf_tune.core.es import SafeES
from cbf_tune.core.params import ESParams
from cbf_tune.runs.runner import tune
from cbf_tune.signals import RunInterrupted, SignalGuard
from cbf_tune.sweep import Sweep, run_sweep

# the dropped raise is what these tests make happen; pytest reports it as a warning
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


class _SignalOnDelete:
    """Raises SIGINT from its ``__del__``: the handler runs there and its raise is dropped
    (CPython runs Python signal handlers at the next bytecode boundary, i.e. inside
    ``__del__``, where exceptions are reported as "Exception ignored")."""

    def __del__(self) -> None:
        signal.raise_signal(signal.SIGINT)
        _ = sum(range(10))  # a few bytecodes for the handler to run in


def _swallowed_sigint() -> None:
    obj = _SignalOnDelete()
    del obj


def test_check_raises_a_swallowed_signal_once():
    with SignalGuard() as guard:
        _swallowed_sigint()  # does not raise here: the handler's raise was dropped
        assert guard.received == signal.SIGINT
        with pytest.raises(RunInterrupted) as exc:
            guard.check()
        assert exc.value.signum == signal.SIGINT
        guard.check()  # taken: no second raise


def test_check_does_not_raise_a_signal_received_while_disarmed():
    with SignalGuard(armed=False) as guard:
        _swallowed_sigint()
        guard.check()  # remembered in received, never raised (the record is being written)
        assert guard.received == signal.SIGINT


def test_a_swallowed_signal_stops_the_run_at_that_step():
    p = ESParams(dt=0.01, a=0.05, k=1.0, omega_f=4.0, omegas=[7.0, 11.0])

    def callback(i, meas, info):
        if i == 40:
            _swallowed_sigint()

    res = tune(cbf_tune.make_plant("quadratic"), SafeES(p, np.array([1.0, 0.5])), 300,
               progress=False, callback=callback)  # fmt: skip
    # before the fix the run went on to step 300 and said "after the last step"
    assert res.n_steps == 41 and res.stop_reason == "interrupted"
    assert res.meta["signal"] == "SIGINT" and res.stop_detail == "SIGINT at step 41"


def test_a_check_that_raises_ends_the_sweep_keeping_finished_cells(tmp_path):
    sweep = Sweep(
        base={"plant": "quadratic", "steps": 60, "episodes": 1, "start": "random"},
        grid={"seed": [0, 1, 2]},
    )
    calls = []

    def check():
        calls.append(1)
        raise RunInterrupted(signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        run_sweep(sweep, tmp_path / "s", processes=1, check=check)
    assert len(calls) == 1 and len(list((tmp_path / "s" / "cells").glob("*.nc"))) == 1
    assert run_sweep(sweep, tmp_path / "s", processes=1).ran == 2  # the rest, on a rerun


def test_the_loop_takes_a_swallowed_signal_after_the_step_of_any_source():
    """The machine tuner's steps are the loop's (no wrapper around ``tuner.step``): a
    signal swallowed during step 2 ends the run after that step is recorded."""
    from cbf_tune.runs.loop import Loop, Sample

    class Source:
        def measure(self, theta, t, index):
            if index == 2:
                _swallowed_sigint()
            return Sample(np.array([float(theta[0] @ theta[0])]), np.array([[1.0]]))

    class Sink:
        wants_state = True

        def __init__(self):
            self.steps = []

        def record(self, step):
            self.steps.append(step.index)

    p = ESParams(dt=0.01, a=0.05, k=1.0, omega_f=4.0, omegas=[7.0, 11.0])
    sink = Sink()
    with SignalGuard(once=False):  # the CLI's own guard around the run, as cbf-tune tune
        out = Loop(SafeES(p, np.array([1.0, 0.5])), Source(), sink).run(10)
    assert out.stop.reason == "interrupted" and out.stop.signum == signal.SIGINT
    assert out.done == 3 and sink.steps == [0, 1, 2]

"""Helpers of the crash-safety tests: a plant that tells the test when a run is under way,
and the running of ``cbf-tune`` in a child process that is always killed at the end.

``python tests/run_helpers.py ARGS...`` runs ``cbf-tune ARGS`` with the ``marked`` plant
registered. Environment:

* ``CBF_TUNE_TEST_MARKER``: the ``marked`` plant writes this file at its measurement
  ``MARKER_AT + 1``, i.e. once the run has completed ``MARKER_AT`` steps (the runner
  measures once per step, at the step's start); the test waits for it, then signals the
  run, so how many steps the record keeps never depends on how fast the machine is;
* ``CBF_TUNE_TEST_KILL_ON_SAVE``: the process SIGKILLs itself while it saves the record
  (after ``record.nc.part`` is written, before it is renamed), as a power cut would.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from cbf_tune.plants.quadratic import QuadraticPlant

#: Completed steps when the marker appears.
MARKER_AT = 50


class MarkedQuadratic(QuadraticPlant):
    """The quadratic teaching plant, writing ``$CBF_TUNE_TEST_MARKER`` after ``MARKER_AT``
    completed steps (at measurement ``MARKER_AT + 1``)."""

    name = "marked"

    def __init__(self, **kw):
        super().__init__(**kw)
        self.calls = 0

    def measure(self, theta, *, t=0.0):
        self.calls += 1
        marker = os.environ.get("CBF_TUNE_TEST_MARKER")
        if marker and self.calls == MARKER_AT + 1:
            Path(marker).write_text("running\n", encoding="utf-8")
        return super().measure(theta, t=t)


def register() -> None:
    from cbf_tune import register_plant

    register_plant("marked", MarkedQuadratic, overwrite=True)


def wait_for(condition, timeout: float, what: str) -> None:
    """Poll ``condition()`` until true (a busy machine may be slow: generous timeouts)."""
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


@contextlib.contextmanager
def cli_process(args: list[str], *, env: dict[str, str], sigint_ignored: bool = False):
    """``cbf-tune ARGS`` in a child process (SIGINT ignored, as in a background job, if
    asked); the child is killed whatever happens in the test."""

    def preexec() -> None:
        if sigint_ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)

    proc = subprocess.Popen(
        [sys.executable, __file__, *args],
        env={**os.environ, **env},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=preexec,
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=60)


def _main() -> int:
    register()
    if os.environ.get("CBF_TUNE_TEST_KILL_ON_SAVE"):
        real_replace = os.replace

        def replace(src, dst):
            if str(src).endswith("record.nc.part"):
                os.kill(os.getpid(), signal.SIGKILL)
            return real_replace(src, dst)

        os.replace = replace
    from cbf_tune.cli.main import main

    return main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(_main())

"""SIGINT and SIGTERM during a run (simulated or on a machine): stop, keep the record, say why.

:class:`SignalGuard` installs its own handler for SIGINT and SIGTERM (also when the
process started with SIGINT ignored, as a background job of a non-interactive shell
does, where Python installs no KeyboardInterrupt handler). While the guard is
``armed`` a signal raises :class:`RunInterrupted` (a ``KeyboardInterrupt``) at once, so
the run loop stops after the last completed step; while it is not armed (building the
result, writing the record) the signal is only remembered, so the record is still
written whole. ``received`` holds the first signal number; ``128 + received`` is the
conventional exit status. The previous handlers are restored on exit. Outside the
main thread (where Python allows no handlers) the guard does nothing.

By default (``once=True``) only the first signal raises: a second one while the run stops
(writing the record) is remembered, not raised. The machine tuner uses ``once=False``:
every signal raises, so a second Ctrl-C also stops a rollback in progress (the journal
says so, and ``cbf-tune restore`` finishes it).

A raise from a signal handler can land where Python swallows exceptions (a weakref
callback or a ``__del__`` that ran between two bytecodes: "Exception ignored in ...").
Loops therefore also call :meth:`SignalGuard.check` at their safe points: it raises the
signal's :class:`RunInterrupted` again if it was received while armed and not yet taken.

Nested guards hand a signal on, so one that arrives at any moment is honoured: ``cbf-tune``
holds a guard from the first line of ``main`` to the last, a command holds its own inside it,
and a run loop its own inside that. A signal remembered by a disarmed guard (the run was
still being built or allocated), or raised by an armed one and swallowed by Python, is
taken over by the next guard entered inside it, and a
guard raises it as soon as it is armed (on entering it armed, or on setting ``armed =
True``): the run stops before its first step instead of running to its end.
"""

from __future__ import annotations

import signal
import subprocess
import threading
from types import FrameType
from typing import Any

__all__ = ["RunInterrupted", "SignalGuard", "signal_name", "terminate"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def signal_name(signum: int) -> str:
    """``"SIGTERM"`` for 15, etc."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class RunInterrupted(KeyboardInterrupt):
    """Raised in the run loop by SIGINT or SIGTERM; ``signum`` is the signal."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = signum


class SignalGuard:
    """Context manager: SIGINT/SIGTERM raise :class:`RunInterrupted` while ``armed``,
    and are remembered in ``received`` otherwise (module docstring)."""

    def __init__(self, *, armed: bool = True, once: bool = True) -> None:
        self._armed = armed
        self.once = once
        self.received: int | None = None
        self._pending: int | None = None
        self._waiting: int | None = None  # received while disarmed, not yet raised anywhere
        self._old: dict[int, Any] = {}

    @property
    def armed(self) -> bool:
        """Whether a signal raises now. Setting it True raises :class:`RunInterrupted` at
        once if a signal arrived while disarmed (or was handed on by an outer guard) and has
        not been raised yet (module docstring)."""
        return self._armed

    @armed.setter
    def armed(self, value: bool) -> None:
        self._armed = bool(value)
        if self._armed and self._waiting is not None:
            signum, self._waiting = self._waiting, None
            if self.once:
                self._armed = False
            raise RunInterrupted(signum)

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signum
        if self._armed:
            if self.once:
                self._armed = False  # a second signal while stopping must not cut the save
            self._pending = signum
            raise RunInterrupted(signum)
        if self._waiting is None:
            self._waiting = signum

    def check(self) -> None:
        """Raise :class:`RunInterrupted` if a signal arrived while armed and its raise has
        not been taken here yet (it may have been swallowed; module docstring).

        Call it at a loop's safe points (after a completed step). Where the handler's own
        raise already ended the loop, it is never reached; calling it again after it raised
        does nothing.
        """
        signum, self._pending = self._pending, None
        if signum is not None:
            raise RunInterrupted(signum)

    def __enter__(self) -> SignalGuard:
        if threading.current_thread() is threading.main_thread():
            for s in _SIGNALS:
                self._old[s] = old = signal.signal(s, self._handler)
                outer = getattr(old, "__self__", None)
                sig = None if not isinstance(outer, SignalGuard) else (
                    outer._waiting if outer._waiting is not None else outer._pending
                )  # fmt: skip
                if sig is not None and isinstance(outer, SignalGuard):
                    # an outer guard remembered a signal nobody has raised, or raised one
                    # that Python swallowed (a __del__): take it over
                    if self.received is None:
                        self.received = sig
                    self._waiting, outer._waiting, outer._pending = sig, None, None
        if self._armed and self._waiting is not None:
            self.__exit__()
            self.armed = True  # raises the signal handed on
        return self

    def __exit__(self, *exc: Any) -> None:
        self._armed = False
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old.clear()


def terminate(proc: subprocess.Popen, *, timeout: float) -> None:
    """End a child process: SIGTERM, then SIGKILL if it has not exited after ``timeout``
    seconds (it is always reaped). Nothing happens if it has already exited."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout)

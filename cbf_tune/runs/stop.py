"""Why a run ended: one vocabulary for records, journals, summaries, sweeps and exit codes.

A run's end is a :class:`StopReason` (a ``str`` enum, so ``record.stop_reason ==
"steps"`` still reads naturally) and a free-text detail (``meta["stop_detail"]``: the
step, the floor, the signal, the error). :func:`StopReason.parse` reads the reasons that
records and journals written before this vocabulary carry ("interrupted (SIGTERM)",
"h below floor 0 at step 12", "goal J <= 0.1 reached at step 40", ...).

:func:`reason_for` maps an exception that stopped a run to its reason (the first
matching class of :data:`ERROR_REASONS`), and :attr:`StopReason.exit_code` is what
``cbf-tune`` returns for it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from ..errors import (
    BadReadingError,
    CBFTuneError,
    EPICSError,
    HardFloorError,
    MachineSafetyError,
    ReadbackError,
    SafetyViolationError,
)

__all__ = ["ERROR_REASONS", "EXIT_ERROR", "EXIT_OK", "Stop", "StopReason", "reason_for"]

#: ``cbf-tune``'s exit status of a run that ended as asked (all steps, or the goal).
EXIT_OK = 0
#: ... and of one that stopped on anything else but a signal (128 + signal number).
EXIT_ERROR = 1


class StopReason(enum.StrEnum):
    """Why a run ended (the value is what records and journals store)."""

    #: every requested step was done
    STEPS = "steps"
    #: every episode's measured J reached the goal
    GOAL = "goal"
    #: a measured h fell below the hard floor (the paper's higher-level shutdown)
    H_FLOOR = "h_floor"
    #: SIGINT or SIGTERM (Ctrl-C); the detail names the signal
    INTERRUPTED = "interrupted"
    #: a cbf_tune error or an exception of the plant or a hook (``on_error="stop"``)
    ERROR = "error"
    #: machine: MAJOR severity on a safety measurement
    SAFETY_VIOLATION = "safety_violation"
    #: machine: readings stayed bad after every retry
    BAD_READINGS = "bad_readings"
    #: machine: a readback did not reach its setpoint
    READBACK = "readback"
    #: machine: the checker refused a proposal (nothing written)
    REFUSED = "refused"
    #: machine: Channel Access / pvAccess failed
    EPICS_ERROR = "epics_error"
    #: machine: an unexpected exception (a bug); the run stopped safely and re-raised it
    EXCEPTION = "exception"
    #: machine: closed by its owner before or between steps
    CLOSED = "closed"
    #: a journal without a footer: the process ended without closing it (killed)
    UNFINISHED = "unfinished"
    #: a record that names no reason (or one this version does not know)
    UNKNOWN = "unknown"

    @property
    def finished(self) -> bool:
        """The run ended as asked (all steps or the goal), not on a stop condition."""
        return self in (StopReason.STEPS, StopReason.GOAL)

    @property
    def exit_code(self) -> int:
        """``cbf-tune``'s exit status (an interrupted run: 128 + signal, see :class:`Stop`)."""
        return EXIT_OK if self.finished else EXIT_ERROR

    @classmethod
    def parse(cls, text: object) -> StopReason:
        """The reason stored as ``text``, also in the free-text forms of older records."""
        if isinstance(text, StopReason):
            return text
        s = str(text or "").strip()
        try:
            return cls(s)
        except ValueError:
            pass
        for prefix, reason in _OLD_PREFIXES:
            if s.startswith(prefix):
                return reason
        return cls.UNKNOWN


#: How records written before :class:`StopReason` spelled some reasons (prefixes).
_OLD_PREFIXES: tuple[tuple[str, StopReason], ...] = (
    ("interrupted (no footer", StopReason.UNFINISHED),
    ("interrupted", StopReason.INTERRUPTED),
    ("h below floor", StopReason.H_FLOOR),
    ("goal", StopReason.GOAL),
)

#: The reason for each error that stops a run (the first class that matches).
ERROR_REASONS: tuple[tuple[type[BaseException], StopReason], ...] = (
    (HardFloorError, StopReason.H_FLOOR),
    (SafetyViolationError, StopReason.SAFETY_VIOLATION),
    (BadReadingError, StopReason.BAD_READINGS),
    (ReadbackError, StopReason.READBACK),
    (MachineSafetyError, StopReason.REFUSED),
    (EPICSError, StopReason.EPICS_ERROR),
    (CBFTuneError, StopReason.ERROR),
)


def reason_for(exc: BaseException, *, default: StopReason = StopReason.ERROR) -> StopReason:
    """The :class:`StopReason` of an exception that stopped a run (:data:`ERROR_REASONS`)."""
    for kind, reason in ERROR_REASONS:
        if isinstance(exc, kind):
            return reason
    return default


@dataclass(frozen=True)
class Stop:
    """A run's end: the reason, its detail, and the signal if one ended it.

    Attributes
    ----------
    reason : StopReason
    detail : str
        Human-readable: where and why ("h = [-0.01] below the hard floor 0 at step 12",
        "SIGTERM at step 40", the error message).
    signum : int or None
        The signal that interrupted the run.
    step : int or None
        The step it stopped at: the one recorded last (the hard floor, the goal) or the
        one in flight (an error, a signal); None when every step was done.
    """

    reason: StopReason
    detail: str = ""
    signum: int | None = None
    step: int | None = None

    @property
    def exit_code(self) -> int:
        """``cbf-tune``'s exit status: 128 + the signal number, else the reason's."""
        return 128 + self.signum if self.signum is not None else self.reason.exit_code

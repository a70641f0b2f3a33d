"""One exception hierarchy for cbf_tune.

Every error raised by the library derives from :class:`CBFTuneError`, and each
subclass also derives from the built-in exception a Python user would expect
(``ValueError`` for a bad value, ``TypeError`` for a wrong type or keyword,
``LookupError`` for an unknown name, ``RuntimeError`` for a solver or machine
failure), so both ``except CBFTuneError`` and ``except ValueError`` work.

Messages name the offending value, the expected form, and the fix.
"""

from __future__ import annotations

__all__ = [
    "BadReadingError",
    "BoundsError",
    "CBFTuneError",
    "CBFTuneWarning",
    "ConfigError",
    "EPICSError",
    "HardFloorError",
    "InfeasibleError",
    "MachineSafetyError",
    "NonFiniteError",
    "ParameterError",
    "PlantError",
    "ReadbackError",
    "RecordError",
    "SafetyViolationError",
    "ShapeError",
    "SolverError",
    "SolverNotFoundError",
    "UnknownNameError",
    "UnknownOptionError",
    "UnknownPVError",
]


class CBFTuneError(Exception):
    """Base class of every error raised by cbf_tune."""


class CBFTuneWarning(UserWarning):
    """Base class of cbf_tune's warnings (never the only signal of a failure)."""


class ParameterError(CBFTuneError, ValueError):
    """A hyper-parameter or option has a bad value (non-positive, wrong length, ...)."""


class UnknownOptionError(CBFTuneError, TypeError):
    """An unknown keyword, option or ``--set`` key; the message lists the valid ones."""


class ShapeError(CBFTuneError, ValueError):
    """An array has the wrong shape."""


class NonFiniteError(CBFTuneError, ValueError):
    """An input contains NaN or inf."""


class BoundsError(CBFTuneError, ValueError):
    """A parameter setting lies outside its allowed bounds."""


class UnknownNameError(CBFTuneError, LookupError):
    """An unknown plant, solver, study or channel name; the message lists the valid ones."""

    def __str__(self) -> str:  # LookupError/KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class ConfigError(CBFTuneError, ValueError):
    """A configuration file or mapping is invalid."""


class PlantError(CBFTuneError, RuntimeError):
    """A plant could not be built or evaluated."""


class SolverError(CBFTuneError, RuntimeError):
    """A QP/NLP solver failed; the original backend exception is chained."""


class SolverNotFoundError(CBFTuneError, ImportError):
    """A requested solver backend is not installed; the message says what to install."""


class InfeasibleError(SolverError):
    """A safety QP has no feasible point and the policy says to raise."""


class RecordError(CBFTuneError, OSError):
    """A run record could not be written or read."""


class EPICSError(CBFTuneError, RuntimeError):
    """Channel Access failed (connection, timeout, put rejected)."""


class ReadbackError(EPICSError):
    """A setpoint readback did not match the written value within tolerance and timeout."""


class BadReadingError(EPICSError):
    """A measurement was NaN, INVALID, stale or disconnected too many times in a row."""


class MachineSafetyError(EPICSError):
    """A proposed setting failed a safety check (bounds, step limit) before any write."""


class UnknownPVError(ConfigError, EPICSError):
    """A PV of the config did not connect (wrong name, or its IOC is not reachable)."""


class SafetyViolationError(MachineSafetyError):
    """A safety measurement reported MAJOR severity: counted as a violation, the run stops.

    ``measured`` holds the readings of the attempt (a :class:`cbf_tune.epics.Measured`).
    """

    def __init__(self, message: str, measured: object = None) -> None:
        super().__init__(message)
        self.measured = measured


class HardFloorError(MachineSafetyError):
    """A measured h fell below the config's hard floor: the run stops."""

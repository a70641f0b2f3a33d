"""Tune a real machine over EPICS Channel Access or PVAccess, and a soft IOC to test it against.

>>> from cbf_tune.epics import load_config, MachineTuner          # doctest: +SKIP
>>> cfg = load_config("steering.toml")                           # doctest: +SKIP
>>> with MachineTuner(cfg, "runs/lebt.jsonl") as tuner:          # doctest: +SKIP
...     result = tuner.run(steps=100)                            # rolls back at the end

* :mod:`cbf_tune.epics.config` — the TOML run description (PVs, bounds, step limits,
  J and h, ES and filter parameters), validated before any PV is touched;
* :mod:`cbf_tune.epics.expression` — J and h as safe arithmetic expressions (no ``eval``);
* :mod:`cbf_tune.epics.readings` — readings, measurements and rollback reports;
* :mod:`cbf_tune.epics.client` — :class:`Machine`: the checked, verified machine side
  (CA or PVA per PV), usable by any optimizer;
* :mod:`cbf_tune.epics.channels` — the protocol factory under it;
  :mod:`cbf_tune.epics.pva_client` — PVAccess channels (p4p);
* :mod:`cbf_tune.epics.tuner` — :class:`MachineTuner`: Safe ES on a :class:`Machine`,
  journaled (every write as an intent before it is sent), with rollback;
* :mod:`cbf_tune.epics.report` — :func:`summarize`: the summary of a machine run;
* :mod:`cbf_tune.epics.restore` — ``cbf-tune restore``: back to a run's start values from
  its journal, after a ``kill -9``;
* :class:`cbf_tune.signals.SignalGuard` (``once=False``): SIGINT and SIGTERM stop a run
  (with its rollback) however the process was started;
* :mod:`cbf_tune.epics.testing` — :class:`~cbf_tune.epics.testing.SoftIOC`: the soft IOC
  in a subprocess on a free loopback port;
* :mod:`cbf_tune.epics.ioc` — ``cbf-tune ioc PLANT``: any registered plant as a caproto
  soft IOC with fault injection; :mod:`cbf_tune.epics.pva_ioc` — the same over PVAccess
  (``--protocol pva``);
* :mod:`cbf_tune.epics.cli` — the ``ioc``, ``tune`` and ``restore`` commands.
"""

from typing import TYPE_CHECKING

from .._lazy import attach
from ..errors import HardFloorError, SafetyViolationError, UnknownPVError

if TYPE_CHECKING:  # the names, for type checkers and linters; imported lazily below
    from .client import Machine
    from .config import (
        MachineConfig,
        MachineSettings,
        MeasurementSpec,
        ParameterSpec,
        load_config,
        parse_config,
    )
    from .expression import Expression
    from .readings import Measured, Reading, RollbackReport
    from .report import summarize
    from .restore import RestoreResult, restore_from_journal
    from .tuner import MachineTuner, StepOutcome

__getattr__, __dir__ = attach(
    __name__,
    {
        ".client": ("Machine",),
        ".config": (
            "MachineConfig",
            "MachineSettings",
            "MeasurementSpec",
            "ParameterSpec",
            "load_config",
            "parse_config",
        ),
        ".expression": ("Expression",),
        ".readings": (
            "Measured",
            "Reading",
            "RollbackReport",
        ),
        ".report": ("summarize",),
        ".restore": (
            "RestoreResult",
            "restore_from_journal",
        ),
        ".tuner": (
            "MachineTuner",
            "StepOutcome",
        ),
    },
)

__all__ = [
    "Expression",
    "HardFloorError",
    "Machine",
    "MachineConfig",
    "MachineSettings",
    "MachineTuner",
    "Measured",
    "MeasurementSpec",
    "ParameterSpec",
    "Reading",
    "RestoreResult",
    "RollbackReport",
    "SafetyViolationError",
    "StepOutcome",
    "UnknownPVError",
    "load_config",
    "parse_config",
    "restore_from_journal",
    "summarize",
]

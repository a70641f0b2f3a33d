"""The plant contract: the interface a plant implements, the registry, the conformance checker.

* :mod:`cbf_tune.plant_api.base` — :class:`Plant` (the small Gymnasium-like protocol:
  ``reset(*, seed)``, ``measure``, optional ``exact``/``envelope``/``optimum``, and a
  model ``version``) and :class:`CasadiPlant` (a plant written as one CasADi graph: exact
  gradients by AD, batching, compiled graphs, IPOPT optima, drift and noise).
* :mod:`cbf_tune.plant_api.datatypes` — the value types (:class:`Knob`,
  :class:`SignalInfo`, :class:`Measurement`, :class:`Exact`, ...).
* :mod:`cbf_tune.plant_api.registry` — plants by name (the ``cbf_tune.plants`` entry-point
  group, or :func:`register_plant`).
* :mod:`cbf_tune.plant_api.conformance` — :func:`check_plant`: run any plant, yours too,
  through the named checks every plant must pass (:data:`CHECKS`).

A plant of your own imports only from here (and :mod:`cbf_tune.validation`,
:mod:`cbf_tune.errors`), as the built-in plants in :mod:`cbf_tune.plants` do.
"""

from ..core.codegen import compile_function, jit_enabled
from .base import CasadiPlant, Plant
from .conformance import (
    CHECKS,
    CheckFailed,
    CheckOptions,
    CheckResult,
    ConformanceReport,
    PlantCheck,
    check_plant,
)
from .datatypes import (
    DriftFn,
    Envelope,
    Exact,
    Knob,
    LinearDrift,
    Measurement,
    Optimum,
    SignalInfo,
    SineDrift,
)
from .drift import MovingOptimum, OUDrift, StepDrift, SumDrift, moving_optimum, parse_drift
from .registry import get_plant_class, make_plant, plant_names, register_plant

__all__ = [
    "CHECKS",
    "CasadiPlant",
    "CheckFailed",
    "CheckOptions",
    "CheckResult",
    "ConformanceReport",
    "DriftFn",
    "Envelope",
    "Exact",
    "Knob",
    "LinearDrift",
    "Measurement",
    "MovingOptimum",
    "OUDrift",
    "Optimum",
    "Plant",
    "PlantCheck",
    "SignalInfo",
    "SineDrift",
    "StepDrift",
    "SumDrift",
    "check_plant",
    "compile_function",
    "get_plant_class",
    "jit_enabled",
    "make_plant",
    "moving_optimum",
    "parse_drift",
    "plant_names",
    "register_plant",
]

"""cbf_tune: Safe Extremum Seeking with a control-barrier-function safety filter.

Model-free, real-time tuning of a machine's parameters θ that minimizes a
measured cost J(θ) while a CBF safety filter keeps a measured safety metric
h(θ) practically non-negative (Williams, Scheinker, Huang, Taylor, Krstic,
"Experimental Safe Extremum Seeking for Accelerators").

>>> from cbf_tune import ESParams, SafeES
>>> p = ESParams(dt=0.012, a=0.005, k=0.04, omega_f=10.0, omegas=[5, 7, 11, 13])
>>> es = SafeES(p, [1.0, 1.0, 1.0, 1.0])
>>> theta = es.ask()            # measure J, h at theta, then:
>>> info = es.tell(0.1, 0.2)
"""

from typing import TYPE_CHECKING

from ._lazy import attach
from ._version import __version__
from .errors import CBFTuneError, CBFTuneWarning

if TYPE_CHECKING:  # the names, for type checkers and linters; imported lazily below
    from .core.es import ClassicalES, ESState, SafeES, StepInfo
    from .core.params import ESParams
    from .plant_api import (
        CasadiPlant,
        Envelope,
        Exact,
        Knob,
        LinearDrift,
        Measurement,
        Optimum,
        Plant,
        SignalInfo,
        SineDrift,
        check_plant,
        make_plant,
        plant_names,
        register_plant,
    )
    from .runs.records import RunResult, load_record
    from .runs.runner import RunConfig, default_params, replay, run, tune
    from .runs.summary import RunSummary

__getattr__, __dir__ = attach(
    __name__,
    {
        ".core.es": (
            "ClassicalES",
            "ESState",
            "SafeES",
            "StepInfo",
        ),
        ".core.params": ("ESParams",),
        ".plant_api": (
            "CasadiPlant",
            "Envelope",
            "Exact",
            "Knob",
            "LinearDrift",
            "Measurement",
            "Optimum",
            "Plant",
            "SignalInfo",
            "SineDrift",
            "check_plant",
            "make_plant",
            "plant_names",
            "register_plant",
        ),
        ".runs.records": (
            "RunResult",
            "load_record",
        ),
        ".runs.runner": (
            "RunConfig",
            "default_params",
            "replay",
            "run",
            "tune",
        ),
        ".runs.summary": ("RunSummary",),
    },
)

__all__ = [
    "CBFTuneError",
    "CBFTuneWarning",
    "CasadiPlant",
    "ClassicalES",
    "ESParams",
    "ESState",
    "Envelope",
    "Exact",
    "Knob",
    "LinearDrift",
    "Measurement",
    "Optimum",
    "Plant",
    "RunConfig",
    "RunResult",
    "RunSummary",
    "SafeES",
    "SignalInfo",
    "SineDrift",
    "StepInfo",
    "__version__",
    "check_plant",
    "default_params",
    "load_record",
    "make_plant",
    "plant_names",
    "register_plant",
    "replay",
    "run",
    "tune",
]

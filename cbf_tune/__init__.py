"""cbf_tune: Safe Extremum Seeking with a control-barrier-function safety filter."""

from .conformance import check_plant
from .errors import CBFTuneError
from .plant import CasadiPlant, Knob, Plant, SignalInfo
from .registry import make_plant, plant_names, register_plant

__version__ = "0.1.0"

__all__ = [
    "CBFTuneError",
    "CasadiPlant",
    "Knob",
    "Plant",
    "SignalInfo",
    "__version__",
    "check_plant",
    "make_plant",
    "plant_names",
    "register_plant",
]

"""Safe ES for Xopt (and Badger): :class:`SafeESGenerator`, an Xopt ``SequentialGenerator``.

Needs the ``[xopt]`` extra. Xopt pulls in torch; where no torch is installed, pip picks
a CUDA build of several GB, so install a CPU torch first::

    pip install torch==2.13.0 && pip install "cbf-tune[xopt]"

Importing this module registers the generator under the name ``cbf_tune_safe_es`` in
Xopt's generator registry (``xopt.generators.generators``), which is where
``Xopt(yaml_text)`` looks up a dumped generator's class and where Badger lists its
algorithms; :func:`register` does the same explicitly.
"""

from __future__ import annotations

try:
    import xopt as _xopt  # noqa: F401
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    from ..errors import SolverNotFoundError

    raise SolverNotFoundError(
        "cbf_tune.xopt needs Xopt: pip install torch==2.13.0 && pip install 'cbf-tune[xopt]' "
        "(the CPU torch first, else pip takes a CUDA build of several GB)"
    ) from exc

from .generator import CandidateMismatchError, ESStateModel, SafeESGenerator, SafeESParams
from .problem import MeasurementError, Problem, SafetyRow, VOCSConfigError, problem_from_vocs

__all__ = [
    "CandidateMismatchError",
    "ESStateModel",
    "MeasurementError",
    "Problem",
    "SafeESGenerator",
    "SafeESParams",
    "SafetyRow",
    "VOCSConfigError",
    "problem_from_vocs",
    "register",
]


def register() -> None:
    """Put :class:`SafeESGenerator` into Xopt's generator registry (idempotent).

    Xopt resolves a dumped generator's ``name`` through ``xopt.generators.get_generator``,
    which reads the dict ``xopt.generators.generators``; Badger's list of algorithms is
    the keys of the same dict.
    """
    from xopt.generators import generators

    generators[SafeESGenerator.name] = SafeESGenerator


register()

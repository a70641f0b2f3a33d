"""The algorithm: hyper-parameters, the Safe ES and Classical ES controllers, the compiled step.

* :mod:`cbf_tune.core.params` — :class:`ESParams`, validated design constants;
* :mod:`cbf_tune.core.es` — :class:`SafeES`, :class:`ClassicalES` (``ask``/``tell``), with the
  paper's update equations and their exact discretization;
* :mod:`cbf_tune.core.kernel` — the Euler step as one CasADi function over B episodes;
* :mod:`cbf_tune.core.codegen` — compile CasADi functions to C once, into a disk cache.

The core imports no plant, run, CLI or EPICS module.
"""

from typing import TYPE_CHECKING

from .._lazy import attach

if TYPE_CHECKING:  # the names, for type checkers and linters; imported lazily below
    from .es import ClassicalES, ESState, SafeES, StepInfo
    from .params import ESParams

__getattr__, __dir__ = attach(
    __name__, {".es": ("ClassicalES", "ESState", "SafeES", "StepInfo"), ".params": ("ESParams",)}
)

__all__ = ["ClassicalES", "ESParams", "ESState", "SafeES", "StepInfo"]

"""Lazy package attributes (PEP 562): a package's public names are imported on first use.

``import cbf_tune`` (and ``cbf-tune --help``) then costs only what is used: the numerical
modules, and through them numpy, CasADi, xarray, matplotlib, cvxpy, load when a name that
needs them is first touched. ``from cbf_tune import SafeES`` works as before.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["attach"]


def attach(
    package: str, exports: Mapping[str, tuple[str, ...]]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package`` with lazily imported names.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    exports : mapping
        Module (relative to the package, e.g. ``".core.es"``) -> the names it provides.

    Returns
    -------
    (__getattr__, __dir__)
        To assign at module level of the package.
    """
    where = {name: mod for mod, names in exports.items() for name in names}

    def __getattr__(name: str) -> Any:
        mod = where.get(name)
        if mod is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(mod, package), name)
        setattr(importlib.import_module(package), name, value)  # next access: no call
        return value

    def __dir__() -> list[str]:
        return sorted({*where, *vars(importlib.import_module(package))})

    return __getattr__, __dir__

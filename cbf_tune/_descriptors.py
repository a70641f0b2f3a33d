"""A read-only attribute computed from its owner: one descriptor for the pass-through
attributes of wrappers and views (:class:`~cbf_tune.core.scaling.ScaledController`, the
numpy controllers' estimator read-outs, the teaching page's :class:`~cbf_tune.teach.Trace`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["ReadOnly"]


class ReadOnly:
    """``obj.<name>`` is ``get(obj, name)``, where ``name`` is the attribute's own name.

    Assignment raises AttributeError (as for a property without a setter).

    Examples
    --------
    >>> class View:
    ...     size = ReadOnly(lambda obj, name: len(obj.data))
    ...     def __init__(self, data):
    ...         self.data = data
    >>> View([1, 2]).size
    2
    """

    def __init__(self, get: Callable[[Any, str], Any], doc: str | None = None) -> None:
        self._get = get
        self.__doc__ = doc
        self.name = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        return self if obj is None else self._get(obj, self.name)

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(f"{self.name!r} is read-only")

"""Kept for code written against this path: the compiler cache is :mod:`cbf_tune.codegen`
(a bottom-layer utility that filters, core and plants share)."""

from ..codegen import compile_function, jit_enabled

__all__ = ["compile_function", "jit_enabled"]

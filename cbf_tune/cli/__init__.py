"""The ``cbf-tune`` command line (:func:`main`); ``cbf-tune --help`` lists the commands."""

from .main import build_parser, main

__all__ = ["build_parser", "main"]

"""The algorithm names (light to import: the CLI's choices, ``cbf-tune --help``)."""

from __future__ import annotations

__all__ = ["ALGORITHMS", "SAFE_ALGORITHMS"]

#: Every algorithm name (``--algo``, ``RunConfig.algo``, ``[es] algo``).
ALGORITHMS = ("safe", "classical", "penalty", "compensated", "newton")
#: The algorithms with a CBF safety filter.
SAFE_ALGORITHMS = ("safe", "compensated", "newton")

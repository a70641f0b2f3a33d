"""The teaching page's vocabulary: names, units and the two meanings of h.

``H_MEASURED`` and ``H_EXACT`` are the records' own words
(:mod:`cbf_tune.runs.schema`), so the page, the run summary and the records name each
value of h the same way: *measured at θ* (the dithered setting the plant was given) or
*exact at θ̂* (the model at the estimate).
"""

from __future__ import annotations

import re

from ..runs.schema import H_EXACT, H_MEASURED

__all__ = ["H_EXACT", "H_MEASURED", "pretty", "unit_label"]

_SUB = str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉")


def pretty(name: str) -> str:
    """A plant's channel name as the page writes it: ``theta1`` → ``θ₁``, ``h2`` → ``h₂``."""
    m = re.fullmatch(r"(theta|h)(\d+)", name)
    if not m:
        return name
    return ("θ" if m.group(1) == "theta" else "h") + m.group(2).translate(_SUB)


def unit_label(unit: str) -> str:
    """`` [unit]`` for an axis label, or `` (dimensionless)`` for the unit ``1``."""
    return " (dimensionless)" if unit.strip() in ("", "1") else f" [{unit}]"

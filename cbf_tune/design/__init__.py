"""Gain design for Safe ES: rules with stated margins, from a model or from probe data.

* :func:`design_from_model` — any plant with ``exact`` (CasADi Hessians for CasadiPlant):
  margins at the starts and along the averaged loop's path to IPOPT's constrained optimum,
  predicted steps, a recommended gain set (:class:`GainDesign`: table, ``[es]`` TOML).
* :func:`design_from_probe` — no model: a probe (dithering with k = 0 around the current
  setting) gives ∇J, ∇h, the Hessian by second-harmonic demodulation and the noise, and the
  same rules run on the local quadratic model (:mod:`cbf_tune.design.probe`).
* :mod:`cbf_tune.design.rules` — the rules and :class:`DesignLimits` (the stated margins).
* :func:`averaged_run` — the averaged ES loop on a model (what predictions come from).
"""

from typing import TYPE_CHECKING

from .._lazy import attach

if TYPE_CHECKING:  # the names, for type checkers and linters; imported lazily below
    from .averaged import ALGOS, AveragedRun, averaged_run, es_run
    from .designer import design_from_model, design_gains
    from .quantities import LocalData, casadi_hessians, evaluate, fd_hessians, hessians
    from .report import GainDesign
    from .rules import DesignLimits, Margin

__getattr__, __dir__ = attach(
    __name__,
    {
        ".averaged": (
            "ALGOS",
            "AveragedRun",
            "averaged_run",
            "es_run",
        ),
        ".designer": (
            "design_from_model",
            "design_gains",
        ),
        ".quantities": (
            "LocalData",
            "casadi_hessians",
            "evaluate",
            "fd_hessians",
            "hessians",
        ),
        ".report": ("GainDesign",),
        ".rules": (
            "DesignLimits",
            "Margin",
        ),
    },
)

__all__ = [
    "ALGOS",
    "AveragedRun",
    "DesignLimits",
    "GainDesign",
    "LocalData",
    "Margin",
    "averaged_run",
    "casadi_hessians",
    "design_from_model",
    "design_gains",
    "es_run",
    "evaluate",
    "fd_hessians",
    "hessians",
]

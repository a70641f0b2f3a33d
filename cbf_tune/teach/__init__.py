"""Teaching CBF safety: the interactive page of ``cbf-tune teach --serve``.

:mod:`cbf_tune.teach.lesson` computes everything the page shows (no web code, so it is
tested and benchmarked on its own); :mod:`cbf_tune.teach.draw` and
:mod:`cbf_tune.teach.page` are the Bokeh figures and the Panel page;
:func:`cbf_tune.teach.serve` serves it. The page needs the ``teach`` extra
(``pip install 'cbf-tune[teach]'``: Panel, which brings Bokeh, and tomli-w).

>>> from cbf_tune.teach import Settings, compute, step_view
>>> lesson = compute(Settings.for_plant("quadratic", c=2.0))      # doctest: +SKIP
>>> step_view(lesson, 1500).v                                     # doctest: +SKIP
"""

from .lesson import PAGE_STEPS, SLIDERS, TEACHING_PLANTS, Lesson, Settings, compute
from .server import TeachExtraMissingError, serve
from .step import StepView, step_view
from .trace import Trace, trace

__all__ = [
    "PAGE_STEPS",
    "SLIDERS",
    "TEACHING_PLANTS",
    "Lesson",
    "Settings",
    "StepView",
    "TeachExtraMissingError",
    "Trace",
    "compute",
    "serve",
    "step_view",
    "trace",
]

"""The studies of :mod:`comparisons`: one module per study, run by ``cbf-tune reproduce NAME``.

Each module defines ``NAME``, ``TITLE`` and ``run(out, *, reduced=False, seed=0)``, writes its
figures (PNG and PDF) and ``report.md`` into ``out`` and returns a
:class:`cbf_tune.comparisons.study.StudyResult` (see :mod:`cbf_tune.comparisons.study`).
"""

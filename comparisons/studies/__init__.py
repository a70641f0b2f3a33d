"""The studies, one module (or package) each, run by ``cbf-tune reproduce NAME``.

Each provides the four parts of :mod:`cbf_tune.comparisons.study` (``compute``, ``checks``,
``sections``, ``figures``, with ``NAME`` and ``TITLE``);
:func:`cbf_tune.comparisons.study.run_study` runs them and writes the figures (PNG and PDF) and
``report.md`` into the study's folder.

* ``prad_episodes``, ``prad_trajectory``: the paper's simulated pRad tuning.
* ``lebt_c``, ``lebt_w``, ``lebt_envelope``: the paper's HPSim LEBT figures, on the surrogate.
* ``steering`` (package): the paper's in-hardware LEBT steering experiment, on the surrogate.
* ``tuning`` (package): designed gains, Newton Safe ES, COBYLA and Γ compensation (issue 11).
* ``gradients`` (package): accuracy of the gradient estimate.
* ``filters`` (package): the closed form against every QP backend; several constraints.
* ``peers``: Safe ES against cernml-ES, Xopt's ES, Nelder–Mead and COBYLA (not in ``all``).
* ``common``: pieces several studies share (the pRad episode runs, the LEBT start and runs,
  the steering knob units); a study imports these, never another study.
"""

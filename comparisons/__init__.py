"""Studies, baselines and benchmarks of cbf_tune.

* :mod:`cbf_tune.comparisons.studies` — the paper's results reproduced, gradient-estimate
  accuracy, closed form vs QP; run with ``cbf-tune reproduce NAME`` (or ``all``).
* :mod:`cbf_tune.comparisons.baselines` — the plant models rewritten in plain numpy/scipy.
* ``comparisons/bench_*.py`` — benchmarks printing figures measured side by side.
"""

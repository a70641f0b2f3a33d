"""Every study at full size (``pytest -m slow``; the default run and CI deselect these).

The default run covers each study at its reduced size (tests/test_studies_*.py); this
module runs what ``cbf-tune reproduce all`` runs, and requires every report to be
written. A claim that does not hold at full size is a finding reported in the study's
report.md, not a test failure; the assertion lists those claims for the reader.
"""

import pytest
from cbf_tune.comparisons.study import STUDIES, run_study


@pytest.mark.slow
@pytest.mark.parametrize("name", list(STUDIES))
def test_study_full_size(name, tmp_path):
    res = run_study(name, tmp_path / name, reduced=False, seed=0)
    assert res.report.exists() and res.report.stat().st_size > 0
    assert res.figures and all(f.exists() for f in res.figures)
    assert res.checks, f"{name} checks no claim"

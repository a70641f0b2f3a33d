"""The ``drift`` study at reduced size (integration: it runs every method on three plants)."""

from __future__ import annotations

import pytest
from cbf_tune.comparisons.study import run_study

pytestmark = pytest.mark.integration


def test_drift_study_reduced(tmp_path):
    from study_checks import assert_study_outputs

    res = run_study("drift", tmp_path, reduced=True)
    assert_study_outputs(res)
    text = res.report.read_text()
    for name in ("prad", "lebt", "steering"):
        assert f"drift_{name}.png" in text
    rows = res.data["cases"]["prad"]["rows"]
    methods = {r["method"] for r in rows}
    assert {"safe-paper", "safe-designed", "classical", "cobyla"} <= methods
    # every row's metrics are finite numbers from the exact model
    for r in rows:
        assert 0.0 <= r["unsafe"] <= 1.0 and r["unsafe_deep"] <= r["unsafe"]

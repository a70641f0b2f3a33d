"""The tutorials (tutorials/*.ipynb) run clean: executed top to bottom in a fresh kernel.

Every number a notebook states is asserted in the notebook itself, next to the code that
computes it, so a notebook whose claim stops being true fails here (nbclient raises on the
first failing cell, with its traceback). The notebooks are committed without outputs.

Skips (with the reason) without the tutorials extra (``pip install -e '.[tutorials]'``);
``.ci/run`` installs it, so in CI they run.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

#: Slow tier (pytest -m integration, after the fast tier in .ci/run): the executed tutorials.
pytestmark = pytest.mark.integration

TUTORIALS = sorted((Path(__file__).resolve().parents[1] / "tutorials").glob("*.ipynb"))
#: Per cell, on a busy 2-core machine: the longest cell runs a few 12,000-step Safe ES runs
#: with the two-row QP (about 10 s when the machine is quiet).
CELL_TIMEOUT_S = 600


def test_the_series_is_there():
    names = [p.name for p in TUTORIALS]
    assert names == [
        "01_cbf_closed_form_vs_qp.ipynb",
        "02_what_the_dither_estimates.ipynb",
        "03_safe_vs_classical_vs_penalty.ipynb",
        "04_constraints_bounds_rate_limits.ipynb",
    ]
    for path in TUTORIALS:
        nb = json.loads(path.read_text(encoding="utf-8"))
        code = [c for c in nb["cells"] if c["cell_type"] == "code"]
        assert all(not c["outputs"] and c["execution_count"] is None for c in code), path.name
        assert sum("assert " in "".join(c["source"]) for c in code) >= 3, path.name


@pytest.mark.parametrize("path", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_notebook_runs_clean(path, tmp_path):
    nbformat = pytest.importorskip(
        "nbformat", reason="the tutorials extra is not installed: pip install -e '.[tutorials]'"
    )
    nbclient = pytest.importorskip(
        "nbclient", reason="the tutorials extra is not installed: pip install -e '.[tutorials]'"
    )
    pytest.importorskip(
        "ipykernel", reason="the tutorials extra is not installed: pip install -e '.[tutorials]'"
    )
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},  # the kernel's working directory
    )
    client.execute()  # raises CellExecutionError on the first failing cell
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.outputs
        if out.output_type == "error"
    ]
    assert errors == []
    assert any(
        out.output_type == "display_data" and "image/png" in out.get("data", {})
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.outputs
    ), f"{path.name} drew no figure"

"""A seeded slice of the fuzz of comparisons/fuzz_cli.py (issue 22): no internal error, no
hang, no lost step, no machine write from refused input."""

from __future__ import annotations

import pytest
from cbf_tune.comparisons.fuzz_cli import run_fuzz


def _clean(rep) -> None:
    c = rep.counts()
    bad = [(o.family, o.argv, o.rc, o.err[-400:], o.note) for o in rep.failures()]
    assert (c["internal_errors"], c["hangs"], c["lost_steps"], c["refused_input_writes"]) == (
        0, 0, 0, 0,
    ), bad  # fmt: skip


def test_a_slice_of_damaged_journals(tmp_path):
    # the fast tier's slice: journals only (no HDF5, few figures); the full mix is below
    rep = run_fuzz(seed=0, n=8, machine=0, workdir=tmp_path, families=("journal",))
    assert len(rep.outcomes) == 8
    _clean(rep)


@pytest.mark.integration
@pytest.mark.epics
def test_a_slice_of_every_family(tmp_path):
    pytest.importorskip("caproto")
    rep = run_fuzz(seed=3, n=40, machine=6, workdir=tmp_path)
    assert {o.family for o in rep.outcomes} >= {"run", "record", "journal", "machine"}
    _clean(rep)

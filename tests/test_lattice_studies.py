"""Lattice plants in the studies: pRad from its lattice file gives the paper studies'
numbers, and the ARES EA study at reduced size."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from cbf_tune.comparisons.studies.common.prad import episode_config, episode_stats
from cbf_tune.comparisons.study import run_study
from study_checks import assert_study_outputs

from cbf_tune import make_plant, run


def _compare_prad_episodes(algo: str, reduced: bool) -> None:
    """The prad-episodes runs (reduced: 12 episodes × 2500 steps; full, ``-m slow``: 100) on
    the lattice-file plant give that study's numbers: the same episodes end unsafe, the same
    steps are unsafe, and final J, h and the knob travel agree to 1e-4 of their largest value.
    The models differ by ~3e-13 relative (tests/test_lattice.py); 2500 steps of the ES loop
    carry that to at most 2e-7 of the largest final J and 1e-6 of the largest knob travel
    (measured at full size, 100 episodes: one Safe ES episode where the filter switches
    often; classical ES 1e-13), which leaves every number the study prints (counts, medians
    to 7 digits) unchanged."""
    stats = {}
    for name in ("prad", "prad_lattice"):
        cfg = dataclasses.replace(episode_config(algo, reduced=reduced), plant=name)
        stats[name] = episode_stats(make_plant(name), run(cfg, progress=False))
    a, b = stats["prad"], stats["prad_lattice"]
    np.testing.assert_array_equal(a.h_end < 0, b.h_end < 0)
    np.testing.assert_array_equal(a.steps_unsafe, b.steps_unsafe)
    for f in ("J_start", "J_end", "h_end", "h_min", "dtheta"):
        x, y = getattr(a, f), getattr(b, f)
        assert np.abs(x - y).max() <= 1e-4 * np.abs(x).max(), f


@pytest.mark.integration
@pytest.mark.parametrize("algo", ["safe", "classical"])
def test_prad_lattice_gives_the_prad_episodes_numbers(algo):
    """See :func:`_compare_prad_episodes` (reduced size)."""
    _compare_prad_episodes(algo, reduced=True)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["safe", "classical"])
def test_prad_lattice_gives_the_prad_episodes_numbers_full_size(algo):
    """See :func:`_compare_prad_episodes` (full size: 100 episodes)."""
    _compare_prad_episodes(algo, reduced=False)


@pytest.mark.integration
def test_ares_ea_study_reduced(tmp_path):
    res = run_study("ares-ea", tmp_path / "ares-ea", reduced=True, seed=0)
    text = assert_study_outputs(res)
    assert "episodes ending unsafe" in text and "applied settings unsafe" in text
    rows = res.data["rows"]
    assert {"Safe ES (plant's gains)", "designed SafeES", "designed NewtonSafeES"} <= set(rows)
    assert any(k.startswith("COBYLA") for k in rows)
    assert all(c.ok for c in res.checks), [c for c in res.checks if not c.ok]

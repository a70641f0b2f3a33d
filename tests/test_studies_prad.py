"""The pRad and safety-filter studies at reduced size: files written, key claims that hold there.

The three studies run once, in order, into one folder (as ``cbf-tune reproduce`` does), so the
trajectory and filter studies reuse the episode records. At the reduced size (12 episodes) some
of the paper's claims cannot be tested (e.g. a safe start that Classical ES takes into the
unsafe set is rare: 1 of 79 at full size, seed 0); only the claims that hold in every episode
or by construction are asserted here.
"""

from pathlib import Path

import numpy as np
import pytest
from cbf_tune.comparisons.studies import filters, prad_episodes, prad_trajectory
from cbf_tune.comparisons.studies.common.prad import (
    PRACTICAL_H,
    RECORD_FILES,
    REDUCED,
    EpisodeStats,
    episode_records,
    episode_stats,
)
from cbf_tune.comparisons.study import PARTS, run_study
from study_checks import assert_study_outputs

from cbf_tune import RunResult, replay

MODULES = (prad_episodes, prad_trajectory, filters)


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    root = tmp_path_factory.mktemp("studies")
    return {m.NAME: run_study(m, root / m.NAME, reduced=True, seed=0) for m in MODULES}


@pytest.mark.integration  # the studies at reduced size
@pytest.mark.parametrize("name", [m.NAME for m in MODULES])
def test_study_writes_report_and_figures(studies, name):
    assert_study_outputs(studies[name])


@pytest.mark.integration  # the studies at reduced size
def test_episodes_records_are_saved_and_replay(studies):
    res = studies[prad_episodes.NAME]
    size = REDUCED
    for algo, fname in RECORD_FILES.items():
        rec = RunResult.load(res.out / fname)
        assert rec.theta_hat.shape == (size.steps, size.episodes, 4)
        assert rec.config["algo"] == algo
    assert (res.out / "episodes.csv").read_text().count("\n") == 1 + 2 * size.episodes
    # the saved config rebuilds the run exactly (noise-free plant, same starts from the seed)
    _, diff = replay(res.out / "safe.nc")
    assert diff == 0.0


@pytest.mark.integration  # the studies at reduced size
def test_episodes_safe_es_is_practically_safe(studies):
    m = studies[prad_episodes.NAME].data
    n = m["episodes"]
    # the paper's central claim: every Safe ES episode ends with b ≥ ~0.8 (h ≥ −0.02)
    assert m["safe"]["end_practically_safe"] == n
    # every unsafe start ends with a higher h (the practical-safety theorem)
    assert m["safe"]["start_unsafe_improved"] == m["start_unsafe"]
    # where the filter never acts the two algorithms are the same run, and where it acts Safe ES
    # is the safer one: it can only end safe in at least as many episodes
    assert m["safe"]["end_safe"] >= m["classical"]["end_safe"]
    assert m["safe"]["worst_h_end"] >= PRACTICAL_H


@pytest.mark.integration  # the studies at reduced size
def test_trajectory_reuses_records_and_batching_is_exact(studies):
    res = studies[prad_trajectory.NAME]
    m = res.data
    assert set(res.sources) == set(RECORD_FILES.values())
    assert all(s.startswith("loaded") for s in res.sources.values()), res.sources
    # batched and single-episode runs do the same arithmetic per episode (see BATCH_TOL)
    assert m["batch_diff"] <= prad_trajectory.BATCH_TOL
    assert m["tier_counts"][-1] == REDUCED.episodes
    # the chosen episode is the one the rule gives on the saved records
    out = studies[prad_episodes.NAME].out
    recs, _ = episode_records(out, reduced=True, seed=0)
    from cbf_tune import make_plant

    plant = make_plant("prad")
    st = {a: episode_stats(plant, r) for a, r in recs.items()}
    b, tier, counts = prad_trajectory.choose_episode(st["safe"], st["classical"])
    assert (b, tier, counts) == (m["episode"], m["tier"], m["tier_counts"])


def _stats(h_start, h_min, h_end, J_end=None):
    n = len(h_start)
    z = np.zeros(n)
    return EpisodeStats(
        J_start=z + 1.0,
        h_start=np.asarray(h_start, float),
        J_end=z + 0.5 if J_end is None else np.asarray(J_end, float),
        h_end=np.asarray(h_end, float),
        h_min=np.asarray(h_min, float),
        steps_unsafe=z.astype(int),
        dtheta=z,
    )


def test_choose_episode_rule():
    safe = _stats([0.1, 0.1, 0.1, -0.2], [0.0, -0.01, -0.05, -0.2], [0.05, 0.05, 0.05, 0.01])
    # episodes 0 and 1: tier 1 (classical ends unsafe, Safe ES practically safe); 1 is deeper
    cl = _stats([0.1, 0.1, 0.1, -0.2], [-0.03, -0.1, -0.2, -0.3], [-0.01, -0.05, -0.3, -0.3])
    assert prad_trajectory.choose_episode(safe, cl) == (1, 1, [2, 2, 4, 4])
    # no classical ending unsafe from a safe start: tier 2 (went below −0.02 on the way)
    cl2 = _stats([0.1, 0.1, 0.1, -0.2], [-0.03, -0.01, -0.2, -0.3], [0.01, 0.02, 0.3, -0.3])
    assert prad_trajectory.choose_episode(safe, cl2) == (0, 2, [0, 1, 1, 4])
    # only the unsafe start differs: tier 3
    cl3 = _stats([0.1, 0.1, 0.1, -0.2], [0.0, 0.0, 0.0, -0.3], [0.01, 0.02, 0.3, -0.3])
    assert prad_trajectory.choose_episode(safe, cl3) == (3, 3, [0, 0, 1, 4])


@pytest.mark.integration  # the studies at reduced size
def test_episode_records_run_when_config_differs(studies):
    out = studies[prad_episodes.NAME].out
    _, src = episode_records(out, reduced=True, seed=1, algos=("classical",))
    assert src["classical.nc"].startswith("run here")  # seed 1 is not the saved seed-0 record


@pytest.mark.integration  # the studies at reduced size
def test_filters_every_backend_agrees_with_closed_form(studies):
    m = studies[filters.NAME].data
    assert studies[filters.NAME].sources["safe.nc"].startswith("loaded")
    # the in-loop closed form is ClosedFormFilter's formula: rounding only (|v| ≤ ~10)
    assert m["recorded_vs_closed_form"] <= 1e-12
    for key in ("rows_visited", "rows_random"):
        rows = m[key]
        capped = {k: r for k, r in rows.items() if "no M⁺ cap" not in k}
        assert len(capped) >= 4, rows.keys()
        for label, r in capped.items():
            # beyond 1e-8·(1+‖v‖∞) (1e-6 for Clarabel/HiGHS, see filters.LOOSE): none
            assert r["differ_regular"] == 0 and r["differ_tiny"] == 0, (key, label, r)
            assert r["max_diff_regular"] <= filters.IPM_FLOOR, (key, label)
            if "highs" not in label:  # HiGHS may fail on barely active rows (handled)
                assert r["relaxed_or_held"] == 0, (key, label, r)
            assert r["seen"] > 0 and r["solved"] > 0
    # QP1–QP2 verbatim departs only where ‖G_h‖² < 1/M⁺ (random states have such states)
    unc = next(r for k, r in m["rows_random"].items() if "no M⁺ cap" in k)
    assert unc["differ_regular"] == 0 and unc["differ_tiny"] > 0
    assert m["random"]["tiny_active"] > 0


@pytest.mark.integration  # the studies at reduced size
def test_filters_multi_constraint_cases_hold(studies):
    m = studies[filters.NAME].data
    # two walls: h at θ̂ above −a tenth of the dither's reach (0.15, 0.25), corner reached
    reach = np.array([0.15, 0.25])
    assert np.all(np.array(m["two_h_hat_min"]) >= -0.1 * reach)
    assert np.all(np.array(m["two_h_meas_min"]) >= -reach * (1 + 1e-6))
    assert m["two_dist_end"] < 0.01 and m["two_both_bind_tail"] > 0.5
    # pRad: the bounds and the rate limit are hard rows (solution verified to 1e-9 relative)
    lo, hi = m["bounds_theta_range"]
    assert filters.WINDOW[0] - 1e-9 <= lo and hi <= filters.WINDOW[1] + 1e-9
    assert m["bounds_rate_ratio_max"] <= 1 + 1e-6
    assert m["bounds_h_end_min"] >= PRACTICAL_H and m["bounds_held"] == 0


def test_cli_knows_the_studies():
    from cbf_tune.comparisons.study import STUDIES, load_study

    for mod in MODULES:
        assert STUDIES[mod.NAME] == mod.__name__
        assert load_study(mod.NAME) is mod
        assert isinstance(mod.TITLE, str) and mod.TITLE
        assert all(hasattr(mod, part) for part in PARTS)
    assert Path(prad_episodes.__file__).parent.joinpath("__init__.py").exists()

"""The LEBT studies (lebt-c, lebt-w, lebt-envelope) at reduced size: files, and the key claims.

The three studies run once, in order, into one folder (as ``cbf-tune reproduce all`` does), so
lebt-w and lebt-envelope reuse the records of lebt-c; lebt-envelope also runs once alone in an
empty folder (a study must work on its own). At the reduced size (5 000 steps) the runs are
the first quarter of the full ones (the plant has no noise, so the same start gives the same
trajectory): Safe ES with c ≥ 0.5 reaches the barrier, c = 0.1 and Classical ES with w = 0 do
not go as far as at full size (Classical ES ends at b ≈ 0.79 instead of 0.73, so the paper's
"about 30 % loss" is not asserted here). Only claims that hold at this size with margin are
asserted.
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import numpy as np
import pytest
from cbf_tune.comparisons.studies import lebt_c, lebt_envelope, lebt_w
from cbf_tune.comparisons.studies.common import lebt
from cbf_tune.comparisons.study import load_or_run, run_study
from study_checks import assert_study_outputs

from cbf_tune import make_plant, replay
from cbf_tune import run as run_config

MODULES = (lebt_c, lebt_w, lebt_envelope)


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    root = tmp_path_factory.mktemp("lebt_studies")
    return {m.NAME: run_study(m, root / m.NAME, reduced=True, seed=0) for m in MODULES}


@pytest.fixture(scope="module")
def plant():
    return make_plant(lebt.PLANT, **lebt.PLANT_OPTIONS)


@pytest.mark.integration  # the studies at reduced size
@pytest.mark.parametrize("name", [m.NAME for m in MODULES])
def test_study_writes_report_and_figures(studies, name):
    text = assert_study_outputs(studies[name])
    assert not re.search(r"\bnan\b", text, flags=re.IGNORECASE), "a number in the report is NaN"


def test_start_rule_is_deterministic_and_near_the_barrier(plant):
    a = lebt.choose_start(plant, 0)
    b = lebt.choose_start(plant, 0)
    assert np.array_equal(a.theta, b.theta)
    lo, hi = lebt.B_WINDOW
    assert lo <= a.b <= hi
    # the nominal descent moves into the barrier there (ḣ = −kω_f ∇J·∇h < 0)
    assert a.approach > 0
    _, _, sig = plant.values(a.theta)
    assert sig["b"] == pytest.approx(a.b, abs=1e-12)
    assert np.all((a.theta >= plant.lower) & (a.theta <= plant.upper))


@pytest.mark.integration  # the studies at reduced size
def test_c_sweep_all_practically_safe_and_smaller_c_slower(studies):
    m = studies[lebt_c.NAME].data
    cs = lebt_c.C_VALUES
    for c in cs:
        d = m[f"c={c:g}"]
        # practical safety: below 0.8 by no more than the dither's first-order reach (the study's
        # criterion; measured at seed 0 the worst violation is 0.96 % against a reach of 1.5 %)
        assert lebt.B_MIN - d["min_b_hat"] <= d["reach"], (c, d)
        assert d["worst_violation"] <= d["reach"], (c, d)
        assert d["b_end"] >= lebt.B_MIN - d["reach"]
    # the paper's claim: smaller c approaches the barrier more slowly (measured rates 0.010,
    # 0.050, 0.079, 0.108 /s: each step of c changes the rate by ≥ 35 %)
    rates = [m[f"c={c:g}"]["rate"] for c in cs]
    assert all(x < y for x, y in itertools.pairwise(rates)), rates
    mean_h = [m[f"c={c:g}"]["mean_h"] for c in cs]
    assert all(x > y for x, y in itertools.pairwise(mean_h)), mean_h
    # Classical ES from the same start crosses the barrier: the start does test the filter
    assert m["classical"]["min_b_hat"] < lebt.B_MIN


@pytest.mark.integration  # the studies at reduced size
def test_c_records_saved_and_replay_exactly(studies):
    out = studies[lebt_c.NAME].out
    for name in ("safe_c1.nc", "classical_w0.nc"):
        assert (out / name).exists()
    # the saved config rebuilds the run exactly (noise-free plant, explicit start)
    _, diff = replay(out / "safe_c1.nc")
    assert diff == 0.0


@pytest.mark.integration  # the studies at reduced size
def test_w_sweep_reuses_records_and_contrasts_with_safe_es(studies):
    m = studies[lebt_w.NAME].data
    sources = studies[lebt_w.NAME].sources
    assert sources["safe_c1.nc"].startswith("loaded"), sources
    assert sources["classical_w0.nc"].startswith("loaded"), sources
    assert sources["classical_w1.nc"].startswith("run here"), sources  # lebt-c has no w = 1
    by_w = {r["w"]: r for r in m["sweep"]}
    safe = m["safe"]
    # Classical ES with w = 0 ends with more loss than Safe ES, and below the barrier (at this
    # size b end 0.786 vs Safe ES 0.803: 1.7 % of the beam apart)
    assert by_w[0.0]["b_end"] < safe["b_end"]
    assert by_w[0.0]["b_end"] < lebt.B_MIN
    assert not by_w[0.0]["safe"]
    # a large weight stays safe but gives up performance: J ends above Safe ES's
    w_max = max(by_w)
    assert by_w[w_max]["safe"] and by_w[w_max]["J_end"] > safe["J_end"]
    # Safe ES is practically safe and lowers J
    assert lebt.B_MIN - safe["min_b_hat"] <= safe["reach"]
    assert safe["J_end"] < safe["J_start"]
    csv = (studies[lebt_w.NAME].out / "sweep.csv").read_text().splitlines()
    assert len(csv) == 1 + len(lebt_w.REDUCED_SWEEP) + 1


def test_penalty_runs_record_the_unpenalized_error(plant):
    # the w study shows J = w_J(σx² + σy²) without the penalty: the record's J is the plant's J
    start = lebt.choose_start(plant, 0)
    cfg = lebt.run_cfg("classical", start.theta, 40, w=2.0)
    assert cfg.algo == "penalty" and cfg.params["penalty"] == pytest.approx(2.0 / lebt.W_H)
    rec = run_config(cfg, progress=False)
    J, _, _ = plant.values(np.clip(rec.theta[:, 0], plant.lower, plant.upper))
    # same model evaluation: equal to rounding
    np.testing.assert_allclose(rec.J[:, 0], J, rtol=1e-12)


def test_load_or_run_does_not_reuse_another_config(tmp_path, plant):
    start = lebt.choose_start(plant, 0)
    cfg = lebt.run_cfg("safe", start.theta, 30, c=1.0)
    rec, src = load_or_run(cfg, "safe_c1.nc", [tmp_path], save_to=tmp_path)
    assert src.startswith("run here") and (tmp_path / "safe_c1.nc").exists()
    again, src = load_or_run(cfg, "safe_c1.nc", [tmp_path])
    assert src.startswith("loaded")
    np.testing.assert_array_equal(again.theta_hat, rec.theta_hat)
    other = lebt.run_cfg("safe", start.theta, 31, c=1.0)
    _, src = load_or_run(other, "safe_c1.nc", [tmp_path])
    assert src.startswith("run here")


@pytest.mark.integration  # the studies at reduced size
def test_envelope_safe_es_smaller_along_the_pipe(studies):
    m = studies[lebt_envelope.NAME].data
    sources = studies[lebt_envelope.NAME].sources
    assert all(s.startswith("loaded") for s in sources.values()), sources
    # the paper's claim: the Safe ES envelope is smaller along the pipe (at this size mean
    # √(σx² + σy²) 5.245 vs 5.354 mm, pipe loss 19.1 vs 20.8 %)
    assert m["safe_mean_r_mm"] < m["classical_mean_r_mm"]
    assert m["safe_loss_pipe"] < m["classical_loss_pipe"]
    # Classical ES (w = 0) ends with more loss than Safe ES
    assert m["b_end_classical"] < m["b_end_safe"]
    # the loss-model stations multiply to the plant's b (same formula and nodes: rounding only)
    assert 1 - m["classical_loss"] == pytest.approx(m["b_end_classical"], abs=1e-9)
    assert 1 - m["safe_loss"] == pytest.approx(m["b_end_safe"], abs=1e-9)


@pytest.mark.integration  # the studies at reduced size
def test_envelope_works_on_its_own(studies, tmp_path):
    alone = run_study(lebt_envelope, Path(tmp_path) / lebt_envelope.NAME, reduced=True, seed=0)
    assert all(s.startswith("run here") for s in alone.sources.values())
    assert alone.report.exists()
    shared = studies[lebt_envelope.NAME].data
    # the same noise-free runs in the same process: the same numbers (NetCDF keeps float64)
    for key in ("b_end_classical", "b_end_safe", "safe_mean_r_mm", "classical_mean_r_mm"):
        assert alone.data[key] == pytest.approx(shared[key], rel=1e-12), key

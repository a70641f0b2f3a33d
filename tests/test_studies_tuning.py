"""The ``tuning`` study (issue 11) at reduced size: it runs, writes its report and figures,
and its experiments measure what they claim to.

The reduced size runs every experiment with fewer seeds, episodes and steps (the same code
path); the claims it checks are the full study's, so only robust ones are asserted here.
"""

from __future__ import annotations

import numpy as np
import pytest
from cbf_tune.comparisons.studies import tuning
from cbf_tune.comparisons.studies.tuning.cases import decay_rate
from cbf_tune.comparisons.study import STUDIES, run_study
from study_checks import assert_study_outputs

from cbf_tune import ESParams, SafeES, make_plant, tune


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    return run_study(tuning, tmp_path_factory.mktemp("tuning"), reduced=True, seed=0)


def test_registered():
    assert STUDIES["tuning"] == "cbf_tune.comparisons.studies.tuning"


@pytest.mark.integration  # the tuning study at reduced size
def test_report_and_figures(result):
    text = assert_study_outputs(result)
    for heading in ("Steering", "pRad", "LEBT", "Conditioning", "Γ compensation"):
        assert f"## {heading}" in text
    for stem in ("tuning_steering", "tuning_prad", "tuning_conditioning", "tuning_gamma"):
        assert f"{stem}.png" in text


@pytest.mark.integration  # the tuning study at reduced size
def test_prad_rows_and_newton_beats_paper_gains(result):
    """Every method has a row, noise-free and noisy, and designed Newton Safe ES ends below
    the paper's gains' median J: far below without noise, below with it.

    The designed rows' gains are the CLI's (``cbf-tune design prad --algo newton --start
    random ...``, run as ``cbf-tune run --config`` runs the file: P₀ from the file's one
    Hessian for every episode). Measured at this size (3 episodes, 400 steps, designed on 2
    starts), with and without the trust region and dither margin of designed gains:
    noise-free 1.2e-9 and 8.2e-9 against the paper's gains' 5.6e-4 m² (a factor 10
    asserted); noisy 2.5e-4 and 1.5e-4 against 5.6e-4 (below asserted).

    The safety targets are not asserted at this size: gains designed on 2–3 starts for a
    400–600-step horizon are more aggressive than the full study's (10 starts, 2,500
    steps). The full study checks them."""
    for label, rows in result.data["prad"]["rows"].items():
        assert len(rows) == 5
        paper = rows["paper's gains, Safe ES"]["median_J"]
        factor = 10 if label == "noise-free" else 1
        assert rows["designed, NewtonSafeES"]["median_J"] < paper / factor, label
        # the designed rows say how they were made: the CLI command a user runs
        assert f"{label}, NewtonSafeES" in result.data["prad"]["commands"]
        assert 0.0 <= rows["designed, NewtonSafeES"]["safe_points_below"] <= 1.0


@pytest.mark.integration  # the tuning study at reduced size
def test_conditioning_gd_numbers(result):
    """Exact-gradient descent from the valley start: α = 1.9/λ_max needs fewer steps than
    α = 1/λ_max, and both reach the goal (deterministic, noise-free)."""
    gd = result.data["cond"]["gd_steps"]
    assert 0 < gd[1.9] < gd[1.0]


def test_decay_rate_measures_an_exponential():
    """decay_rate on a run of the paper's Safe ES with the exact gradients' rate known: on the
    quadratic teaching plant the fitted rate is positive and finite, and ln h is fitted over
    more than a handful of steps (the selection is not empty)."""
    plant = make_plant("quadratic")
    par = ESParams(dt=0.01, a=0.05, k=0.03, omega_f=2.0, omegas=(7.0, 11.0), c=1.0,
                   warmup_steps=250)  # fmt: skip
    res = tune(plant, SafeES(par, plant.default), 3000, progress=False)
    r, n = decay_rate(res)
    assert np.isfinite(r) and r > 0 and n > 20


@pytest.mark.integration  # the tuning study at reduced size
def test_gamma_section_at_reduced_size(result):
    """The Γ section's rows (2,000 steps): the averaged compensated loop decays at Euler's
    exact −ln(1 − c·g)/(c·g) (to 1e-6: only the least-squares fit's rounding), compensated
    Safe ES with both corrections is within 25 % of c·k·ω_f (measured 1.000–1.010) wherever
    it is accepted, and it is refused only for ω = 7, 11 with ω_f = 7 (σ_min(R_i) 0.014)."""
    refused = []
    for label, row in result.data["gamma"].items():
        assert row["averaged"]["compensated"] == pytest.approx(row["euler"], rel=1e-6)
        fixed = row["runs"]["+ both"]
        if "refused" in fixed:
            refused.append(label)
            assert row["sigma_min"] < 0.05
        else:
            assert abs(fixed["ratio"] - 1) <= 0.25
    assert refused == ["ω_f = ω₁ = 7, ω = 7, 11"]
    # with noise (σ = 3e-3) the corrected controller completes with the plant's defaults and
    # the designed gains (where ω_f is well below the ω_i); with ω_f = ω₁ it may diverge
    # (measured: at step 408), which the report states
    for label in ("plant defaults (ω_f = 2)", "designed"):
        noisy = result.data["gamma"][label]["noisy"]["+ both"]
        assert noisy["completed"] == noisy["steps"]

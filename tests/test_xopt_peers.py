"""The peer comparison: the gain matching checked on the packages, and a reduced run.

Skipped without the ``[peers]`` extra (xopt and cernml-extremum-seeking).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("xopt")
pytest.importorskip("cernml.extremum_seeking")

import pandas as pd
from cbf_tune.comparisons.peers import (
    METHODS,
    REDUCED,
    figure,
    markdown_table,
    prad_episodes,
    prad_starts,
    run_peers,
)
from cbf_tune.comparisons.peers.gains import (
    BOUNDED_DT,
    BOX_HALF,
    cernml_omegas,
    discrete_drift,
    match_gains,
    xopt_omegas,
)

from cbf_tune import default_params, make_plant
from cbf_tune.runs.runner import starts

#: Slow tier (pytest -m integration, after the fast tier in .ci/run): needs the peers extra.
pytestmark = pytest.mark.integration

#: A linear cost C = gᵀθ with pRad-sized gradients [m² per knob unit].
GRAD = np.array([3e-3, -5e-3, 1e-2, 2e-3])
#: Steps of the drift measurement, and the common period of the dithers in steps
#: (2π/1.75 and 2π/1 time units = 10 and 17.5 steps of Δt; cernml's 1.25 and 1.5 give 14 and
#: 11.67: 70 steps hold whole periods of 1, 1.75 and nearly of the others): the drift is the
#: change of the 70-step means between the first and the last window, which removes the
#: dither's own oscillation from the end points.
N_DRIFT = 2100
WINDOW = 70
#: Measured agreement with the discrete-time prediction: 4e-4 (both packages); the
#: remaining terms are higher order in g·s·|∇C| ≈ 0.02 and the windows' residual ripple.
TOL = 1e-2


def _gains():
    plant = make_plant("prad")
    return match_gains(default_params(plant), plant.n)


def _drift(traj: list[np.ndarray]) -> np.ndarray:
    tr = np.array(traj)
    return (tr[-WINDOW:].mean(axis=0) - tr[:WINDOW].mean(axis=0)) / (len(tr) - WINDOW)


def test_cernml_drift_matches_derived_rate():
    """cernml's ES on a linear cost drifts as derived in gains.py (discrete time)."""
    from cernml.extremum_seeking import ExtremumSeeker, Step

    g = _gains()
    seeker = ExtremumSeeker(gain=g.cernml_gain, oscillation_size=g.cernml_amplitude)
    assert pytest.approx(seeker.get_time_step(), rel=1e-15) == BOUNDED_DT
    np.testing.assert_array_equal(cernml_omegas(4), seeker.get_dithering_freqs(4))
    step = Step(np.ones(4))
    traj = []
    for _ in range(N_DRIFT):
        traj.append(step.params)
        step = seeker.calc_next_step(step, cost=float(GRAD @ step.params))
    want = discrete_drift(g.cernml_gain, g.cernml_amplitude, cernml_omegas(4), GRAD, pairs=False)
    np.testing.assert_allclose(_drift(traj), want, rtol=TOL)
    # the first-order rates, which set the gain, average to the paper's mean rate
    assert g.cernml_rate.mean() == pytest.approx(g.paper_rate.mean(), rel=1e-12)


def test_xopt_es_drift_matches_derived_rate():
    """The same for Xopt's ES (cos/sin pairs) on the [−3, 3]⁴ box (unit = 3 knob units)."""
    from xopt import VOCS
    from xopt.generators.sequential.extremumseeking import ExtremumSeekingGenerator

    g = _gains()
    names = [f"x{i}" for i in range(4)]
    gen = ExtremumSeekingGenerator(
        vocs=VOCS(
            variables={n: [-BOX_HALF, BOX_HALF] for n in names}, objectives={"f": "MINIMIZE"}
        ),
        k=g.xopt_k,
        oscillation_size=g.xopt_oscillation_size,
    )
    assert gen._dtES == pytest.approx(BOUNDED_DT, rel=1e-15)
    np.testing.assert_array_equal(xopt_omegas(4), [gen._wES[j // 2] for j in range(4)])
    x = np.ones(4)
    gen.add_data(pd.DataFrame([{**dict(zip(names, x)), "f": float(GRAD @ x)}]))
    traj = []
    for _ in range(N_DRIFT):
        traj.append(x)
        x = np.array([gen.generate()[0][k] for k in names])
        gen.add_data(pd.DataFrame([{**dict(zip(names, x)), "f": float(GRAD @ x)}]))
    amp = np.full(4, g.xopt_oscillation_size * BOX_HALF)  # in knob units
    want = discrete_drift(g.xopt_k, amp, xopt_omegas(4), GRAD, pairs=True)
    np.testing.assert_allclose(_drift(traj), want, rtol=TOL)
    assert g.xopt_rate.mean() == pytest.approx(g.paper_rate.mean(), rel=1e-12)


def test_starts_are_the_studys():
    cfg = prad_episodes.episode_config("safe", reduced=False, seed=0)
    np.testing.assert_array_equal(prad_starts(100), starts(make_plant("prad"), cfg))
    assert prad_starts(100).shape == (100, 4)


def test_reduced_run(tmp_path):
    run = run_peers(reduced=True, noise=(True,))
    assert not run.skipped
    assert {m for m, _ in run.results} == set(METHODS)
    for r in run.results.values():
        assert r.theta_end.shape == (REDUCED.episodes, 4)
        assert np.all(r.n_evals <= REDUCED.steps) and np.all(r.n_evals > 0)
        row = r.row()
        assert 0.0 <= row["end_unsafe"] <= 1.0
        assert row["us_per_eval"] > 0
    # SafeESGenerator through Xopt is cbf_tune's Safe ES with the equivalent parameters on
    # its box (a/3, k/9, c·9, M⁺/9): the same θ̂ up to rounding of those rescalings
    # (relative 1e-16 per operation over 320 steps; 1e-9 leaves a wide margin)
    a, b = run.results[("safe", True)], run.results[("xopt-safe", True)]
    np.testing.assert_allclose(a.theta_end, b.theta_end, rtol=0, atol=1e-9)
    # ES methods use the whole budget
    for m in ("safe", "classical", "cernml", "xopt-es", "xopt-safe"):
        assert np.all(run.results[(m, True)].n_evals == REDUCED.steps)
    text = markdown_table(run.rows())
    assert text.count("\n") == 2 + len(METHODS)
    figure(run.results, tmp_path / "peers.png")
    assert (tmp_path / "peers.png").stat().st_size > 10_000


def test_the_peers_study_at_reduced_size_and_its_rerun_reads_the_journals(tmp_path):
    from cbf_tune.comparisons.study import run_study
    from study_checks import assert_study_outputs

    res = run_study("peers", tmp_path / "peers", reduced=True)
    text = assert_study_outputs(res)
    assert res.ok, [c for c in res.checks if not c.ok]
    assert "| cbf_tune SafeESGenerator (Xopt.step) | off |" in text
    journals = sorted(p.name for p in (tmp_path / "peers").glob("*.jsonl"))
    assert journals == sorted(f"{m}_{n}.jsonl" for m in METHODS for n in ("clean", "noisy"))
    # a rerun runs no episode again: every one is in the journals, the numbers the same
    again = run_study("peers", tmp_path / "peers", reduced=True)
    assert again.data["rows"] == res.data["rows"]
    lines = (tmp_path / "peers" / "safe_clean.jsonl").read_text().splitlines()
    assert len(lines) == REDUCED.episodes


@pytest.mark.integration  # a CLI design (with its validation) and two reduced methods (~20 s)
def test_the_designed_row_is_the_clis_design_and_every_row_counts_applied_points(tmp_path):
    from cbf_tune.comparisons.peers import DESIGN_COMMAND, design_gain_file
    from cbf_tune.comparisons.peers.methods import designed_controller

    gains = tmp_path / "prad-gains.toml"
    cmd, code = design_gain_file(gains, seed=0, validate=10)
    assert cmd == DESIGN_COMMAND.format(seed=1, out=gains) + " --validate 10"
    assert code in (0, 1)  # 1: written, but its validation fails (the report says so)
    # the controller is the one cbf-tune run --config builds from the file
    ctrl = designed_controller(gains, prad_starts(1)[0], make_plant("prad"))
    assert type(ctrl).__name__ == "ScaledController"
    run = run_peers(reduced=True, methods=["safe", "designed"], noise=(True,), gain_file=gains)
    for r in run.results.values():
        row = r.row()
        # a share of the safe starts' evaluations, each one counted by the meter
        assert 0.0 <= row["safe_start_points_below_margin"] <= 1.0
        assert (r.n_below <= r.n_evals).all()
    assert "evaluated points with h < −0.02" in markdown_table(run.rows())

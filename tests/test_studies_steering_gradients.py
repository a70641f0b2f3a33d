"""The ``steering`` and ``gradients`` studies (issue #5) at reduced size, and their helpers.

Each study runs once per module (reduced size, into a temporary folder); the tests check the
files and the robust key claims. Tolerances are justified where they are used.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from cbf_tune.comparisons.studies import gradients, steering
from cbf_tune.comparisons.studies.common.steering import manual_optimum, steering_plant, to_units
from cbf_tune.comparisons.studies.steering.cases import I_B_RECOVERED, equivalent_params
from cbf_tune.comparisons.study import run_study
from cbf_tune.plants.steering import I_C_LIMIT, KICK_PER_UNIT, W_H, SteeringPlant

from cbf_tune import ESParams


@pytest.fixture(scope="module")
def steering_result(tmp_path_factory):
    return run_study(steering, tmp_path_factory.mktemp("steering"), reduced=True, seed=0)


@pytest.fixture(scope="module")
def gradients_result(tmp_path_factory):
    return run_study(gradients, tmp_path_factory.mktemp("gradients"), reduced=True, seed=0)


def _files_ok(res, stems: list[str]) -> None:
    assert res.report.is_file()
    text = res.report.read_text(encoding="utf-8")
    assert "reduced (CI) size" in text and "## What matched" in text
    for c in res.checks:
        assert c.claim in text
    names = {p.name for p in res.figures}
    for stem in stems:
        for ext in ("png", "pdf"):
            assert f"{stem}.{ext}" in names
            assert (res.out / f"{stem}.{ext}").stat().st_size > 0


# ---------------------------------------------------------------- helpers
@pytest.mark.parametrize("unit", [0.5, 1.0, 2.5])
def test_kick_per_unit_is_the_data_sheet_plant_in_other_units(unit):
    """The plant's kick_per_unit option is the data-sheet plant seen in other knob units.

    What the studies' former wrapper (KnobUnitPlant) computed: J, h and the signals of the
    data-sheet plant at θ·s/5, gradients (s/5)·∂/∂θ, bounds ±5/s, the same noise draws.
    """
    f = KICK_PER_UNIT / unit
    new = steering_plant(unit, noise=False, seed=0)
    sheet = SteeringPlant(noise=False, out_of_bounds="clip")
    np.testing.assert_allclose(new.upper, sheet.upper * f, rtol=1e-15)
    np.testing.assert_allclose(new.lower, sheet.lower * f, rtol=1e-15)
    th = np.random.default_rng(1).uniform(new.lower, new.upper, (20, 3))
    e, eb = new.exact(th), sheet.exact(th / f)
    # the kick is computed as unit·θ instead of 5·(θ/f): equal to an ulp or two, and J, h are
    # smooth (erf, exp) with condition numbers far below 1e3, so 1e-12 relative is rounding
    np.testing.assert_allclose(e.J, eb.J, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(e.h, eb.h, rtol=1e-12, atol=1e-14)
    for k in e.signals:
        np.testing.assert_allclose(e.signals[k], eb.signals[k], rtol=1e-12, atol=1e-14)
    # chain rule: ∂J/∂θ' = ∂J/∂θ / f (atol: components that vanish, relative to the largest)
    gJ, gh = eb.grad_J / f, eb.grad_h / f
    np.testing.assert_allclose(e.grad_J, gJ, rtol=1e-12, atol=1e-12 * np.abs(gJ).max())
    np.testing.assert_allclose(e.grad_h, gh, rtol=1e-12, atol=1e-12 * np.abs(gh).max())
    # noise: the same seed draws the same samples; a setting beyond the bounds is clipped to
    # the same physical kick (±5 mrad) in both units
    th_out = np.vstack([th[:3], [[6.0 / unit, -7.0 / unit, 0.1]]])
    m = steering_plant(unit, noise=True, seed=3).measure(th_out)
    mb = SteeringPlant(noise=True, seed=3, out_of_bounds="clip").measure(th_out / f)
    np.testing.assert_allclose(m.J, mb.J, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(m.h, mb.h, rtol=1e-12, atol=1e-13)


def test_to_units_and_manual_optimum():
    u, y = manual_optimum()
    th = to_units(u, 1.0)
    np.testing.assert_array_equal(th, u * KICK_PER_UNIT)
    # the 1 mrad plant puts the centroid where the data-sheet plant does (rounding only)
    _, _, s1 = steering_plant(1.0, noise=False, seed=0).values(th)
    _, _, s5 = SteeringPlant(noise=False).values(u)
    assert float(s1["y"]) == pytest.approx(y, abs=1e-12)
    assert float(s1["I_b"]) == pytest.approx(float(s5["I_b"]), abs=1e-13)


def test_equivalent_params_scale_like_a_change_of_units():
    p = ESParams(dt=0.359, a=0.1, k=0.03, omega_f=1.0, omegas=(1.0, 1.375, 1.75), c=1.0)
    q = equivalent_params(p, 5.0)
    assert (q.a, q.k, q.c, q.m_plus) == pytest.approx((0.02, 0.0012, 25.0, 400.0))
    # every rate in time is unchanged: c·k·ω_f, ω_f, ω
    assert q.c * q.k * q.omega_f == pytest.approx(p.c * p.k * p.omega_f)
    assert q.omegas == p.omegas and q.omega_f == p.omega_f


def test_demod_gain_continuous_limit_and_fundamental():
    # for dt → 0 the discrete gain tends to ω²/(ω² + ω_f²); the Euler filter's error is
    # O(ω·dt) ≈ 1e-5 here, so 1e-4 is a safe bound
    w = np.array([1.0, 5.0, 13.0])
    g = gradients.demod_gain(w, 10.0, 1e-6)
    np.testing.assert_allclose(g, w**2 / (w**2 + 100.0), atol=1e-4)
    assert gradients.fundamental((5, 7, 11, 13)) == pytest.approx(1.0)
    assert gradients.fundamental((1.0, 1.375, 1.75)) == pytest.approx(0.125)
    assert gradients.fundamental((10, 14, 22, 26)) == pytest.approx(2.0)


# ----------------------------------------------------------------- steering
@pytest.mark.integration  # a study at reduced size
def test_steering_writes_report_and_figures(steering_result):
    _files_ok(
        steering_result,
        ["recovery_unsafe_start", "recovery_safe_start", "knob_unit_scan", "drift"],
    )


@pytest.mark.integration  # a study at reduced size
def test_steering_stability_bound(steering_result):
    m = steering_result.data
    # the data sheet's unit is unstable by the Euler bound, 1 mrad is not (factor ≈ 5 either way)
    assert m["lambda_max_u_star"] > m["stability_bound"]
    assert m["lambda_max_u_star"] / KICK_PER_UNIT**2 < m["stability_bound"]


@pytest.mark.integration  # a study at reduced size
def test_steering_paper_units_do_not_recover(steering_result):
    m = steering_result.data["unsafe_paper"]
    # 5 mrad units: the loop oscillates (eigenvalue 5× over the bound): at step 100 no seed is
    # within 0.25 mA of the optimum (measured −0.1 to −1.1 mA; −1.55 mA leaves a wide margin)
    assert max(m["Ib_100"]) > -1.55


@pytest.mark.integration  # a study at reduced size
def test_steering_scaled_recovers_and_stays_practically_safe(steering_result):
    m = steering_result.data
    u = m["unsafe_scaled"]
    # |I_b| ≥ 1.75 mA: within 3 σ of one 10-point averaged reading (σ = 0.016 mA) of the
    # optimum's 1.80 mA; measured at reduced size −1.81 mA in every seed
    assert max(u["Ib_end"]) <= I_B_RECOVERED
    # from the unsafe start (h = −1.29) h rises (Theorem 2): by 300 steps h ≥ −0.6, i.e. I_c
    # within 0.06 mA of the limit (measured −0.2; the bound leaves room for noise seeds)
    h_end = [W_H * (I_C_LIMIT + ic) for ic in u["Ic_end"]]
    assert min(h_end) >= -0.6
    # the safe-side start never leaves h(θ̂) ≥ 0 (measured min 0.36 over 4 seeds)
    assert min(m["safe_scaled"]["h_hat_min"]) >= 0.0
    # the rescaled run is the data-sheet-unit run with a/5, k/25, c·25, M⁺/25 to rounding
    assert m["equivalence_max_diff"] < 1e-9


# ---------------------------------------------------------------- gradients
@pytest.mark.integration  # a study at reduced size
def test_gradients_writes_report_and_figures(gradients_result):
    _files_ok(gradients_result, ["along_runs", "bias_vs_a", "omega_f", "warmup"])


@pytest.mark.integration  # a study at reduced size
def test_gradient_bias_is_second_order_in_a(gradients_result):
    ex = gradients_result.data["exponents"]
    # the fit uses a ≤ a_paper, where the a² term dominates the next one by > 10× (see
    # gradients.BIAS_TOL): exponent within 2 ± 0.5 for pRad and steering
    for key in ("prad_paper", "steering"):
        assert abs(ex[key]["J"] - 2.0) <= gradients.BIAS_TOL, (key, ex[key])
    # a resonant set (12 = 5 + 7) is first order: within 1 ± 0.5 (measured 1.01)
    assert abs(ex["prad_resonant"]["J"] - 1.0) <= 0.5


@pytest.mark.integration  # a study at reduced size
def test_demodulation_gain_is_exact_on_the_quadratic(gradients_result):
    # no third derivatives: the averaged estimate is Γ⊙∇J up to the Hann-window floor
    # (measured 1.4e-7 with 5 periods)
    assert gradients_result.data["quadratic_gain_error"] < 1e-6


@pytest.mark.integration  # a study at reduced size
def test_estimate_lags_by_one_over_omega_f(gradients_result):
    m = gradients_result.data
    ratio = np.asarray(m["lag_ratio"])
    # a first-order filter lags a ramp by exactly its time constant; the Hann-weighted fit
    # over 20 s leaves a few % (measured 1.00 to 1.05): 25 % is generous
    assert np.all(np.abs(ratio - 1.0) <= 0.25), ratio
    assert len(ratio) >= 2 and all(math.isfinite(r) for r in ratio)


@pytest.mark.integration  # a study at reduced size
def test_estimate_is_a_descent_direction_along_the_runs(gradients_result):
    frac = gradients_result.data["descent_fraction"]
    # measured 94 % to 100 % of adapting steps with cos(G_J, ∇J) > 0
    assert min(frac.values()) >= 0.9, frac

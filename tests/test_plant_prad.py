"""Tests of the pRad Line C surrogate (plants/prad.py) and its numpy baseline.

Every tolerance is justified where it is used. Numbers quoted from the data sheet are marked so.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from cbf_tune.comparisons.baselines import numpy_prad
from cbf_tune.plants.prad import (
    BRHO,
    G0,
    K1,
    K2,
    K_SERIES_MAX,
    LINE_LENGTH,
    R_PIPE,
    SIGMA0,
    SIGMAP0,
    PRadPlant,
    quad_cs,
    rigidity,
    series_terms,
)
from scipy.optimize import minimize

from cbf_tune import check_plant
from cbf_tune.errors import BoundsError, NonFiniteError, ParameterError, ShapeError
from cbf_tune.plant_api import LinearDrift

#: Registered plants this module tests (tests/test_plants_registry.py checks every plant has one)
TESTED_PLANTS = ("prad",)

G0A = np.array(G0)
#: Data sheet: the unsafe and the safe exact-spot solutions [T/m] (rounded to 0.01 T/m).
G_UNSAFE = np.array([4.87, -5.48, 3.72, -2.84])
G_SAFE = np.array([-4.40, 2.91, -4.10, 7.02])

#: Regression values (measured with this code, CasADi 3.8.2's IPOPT at tol 1e-10, and quoted
#: in the module docstring; not independent): where IPOPT lands from the default. J's zero
#: set is 2-D, so these depend on IPOPT's path; the tests check independently what they can
#: (J, h with the numpy baseline, SLSQP on the baseline) and pin these only to see a change.
REGRESSION_THETA_CONSTRAINED = np.array([0.8796, 0.9845, 1.0043, 1.1322])
REGRESSION_B_CONSTRAINED = 0.983
REGRESSION_B_UNCONSTRAINED = 0.204

EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def plant() -> PRadPlant:
    return PRadPlant()


@pytest.fixture(scope="module")
def fine() -> PRadPlant:
    return PRadPlant(slice_length=0.01)


@pytest.fixture(scope="module")
def starts() -> np.ndarray:
    """The paper's ±20 % uniform random starts around the default (seed 0)."""
    return np.random.default_rng(0).uniform(0.8, 1.2, (2000, 4))


def _polish(plant: PRadPlant, theta: np.ndarray, iters: int = 8) -> np.ndarray:
    """Minimum-norm Gauss–Newton on (σx − 25 mm, σy − 25 mm): the exact spot nearest ``theta``.

    The residual Jacobian comes from central differences of the plant's end sizes (step 1e-7:
    round-off eps·σ/step ≈ 5e-11 against dσ/dθ ~ 1e-2, truncation ~step² ≈ 1e-14); Gauss–Newton
    only needs it approximately, the residual itself is exact.
    """

    def res(t: np.ndarray) -> np.ndarray:
        s = plant.values(t)[2]
        return np.array([s["sigma_x"], s["sigma_y"]]) - 0.025

    th = theta.copy()
    for _ in range(iters):
        e = np.eye(4) * 1e-7
        jac = np.array([(res(th + e[j]) - res(th - e[j])) / 2e-7 for j in range(4)]).T
        th = th - np.linalg.pinv(jac) @ res(th)
    return th


def _assert_sizes_close(a: np.ndarray, b: np.ndarray, peak2: np.ndarray | float) -> None:
    """σ from two computations agree to rounding.

    Σ11 at a waist is a difference of terms as large as the biggest Σ11 upstream (``peak2``,
    the squared envelope maximum), so its rounding error is a few hundred eps of that, not of
    σ²: compare σ² with an absolute tolerance of 1e-13·peak² (≈ 450 eps).
    """
    assert np.all(np.abs(np.square(a) - np.square(b)) <= 1e-13 * np.asarray(peak2))


# ------------------------------------------------------------------------------- interface
def test_conformance(plant: PRadPlant) -> None:
    report = check_plant(plant, raise_on_failure=False)
    assert report.ok, str(report)


def test_conformance_noisy_drifting() -> None:
    noisy = PRadPlant(noise_J=1e-6, noise_h=1e-3, drift=LinearDrift([0.01, 0, 0, 0, 0]), seed=2)
    report = check_plant(noisy, raise_on_failure=False)
    assert report.ok, str(report)


def test_metadata(plant: PRadPlant) -> None:
    assert plant.name == "prad"
    assert plant.knob_names == ["AQM1", "AQM2", "XQM3", "XQM4"]
    np.testing.assert_array_equal(plant.default, np.ones(4))
    # |G| ≤ 12 T/m in knob units θ = G/G₀
    np.testing.assert_array_equal(plant.upper, [3.0, 3.0, 4.0, 4.0])
    np.testing.assert_array_equal(plant.lower, [-3.0, -3.0, -4.0, -4.0])
    assert [k.scale for k in plant.knobs] == list(G0)
    assert all(k.physical_unit == "T/m" and k.unit == "1" for k in plant.knobs)
    assert [s.name for s in plant.signal_info][:3] == ["b", "sigma_x", "sigma_y"]
    assert [d.name for d in plant.drift_info] == [
        "dG_AQM1",
        "dG_AQM2",
        "dG_XQM3",
        "dG_XQM4",
        "beam_scale",
    ]


def test_es_defaults_are_the_papers() -> None:
    es = PRadPlant.es_defaults
    assert set(es) == {"dt", "a", "k", "omega_f", "omegas", "c", "m_plus", "warmup_steps", "steps"}
    assert (es["dt"], es["a"], es["k"], es["omega_f"], es["c"]) == (0.012, 0.005, 0.04, 10.0, 1.0)
    assert tuple(es["omegas"]) == (5.0, 7.0, 11.0, 13.0)
    assert es["m_plus"] == 1e4 and es["steps"] == 2500
    # warm-up within the paper's 1–3 periods of the slowest dither (2π/5 s = 104.7 steps)
    periods = es["warmup_steps"] * es["dt"] / (2 * math.pi / min(es["omegas"]))
    assert 1.0 <= periods <= 3.0


# --------------------------------------------------------------------------------- physics
def test_rigidity_from_constants() -> None:
    # data sheet gives Bρ = 4.8810 T·m (5 significant digits) and p = 1463.30 MeV/c
    assert abs(BRHO - 4.8810) < 5e-5
    assert abs(BRHO * 299.792458 - 1463.30) < 5e-3
    assert rigidity(800.0, 938.272) == BRHO


def test_series_terms_and_accuracy() -> None:
    assert series_terms(K_SERIES_MAX * 0.1**2) == 7
    assert series_terms(K_SERIES_MAX * 0.01**2) == 4
    with pytest.raises(ParameterError):
        series_terms(1.5)
    ell = 0.1
    n = series_terms(K_SERIES_MAX * ell**2)
    k = np.concatenate([np.linspace(-K_SERIES_MAX, K_SERIES_MAX, 401), [0.0, 1e-12, -1e-12]])
    c, s = quad_cs(k, ell, n)
    w = np.sqrt(np.abs(k))
    with np.errstate(invalid="ignore", divide="ignore"):
        c_ref = np.where(k > 0, np.cos(w * ell), np.cosh(w * ell))
        s_ref = np.where(k > 0, np.sin(w * ell) / w, np.sinh(w * ell) / w)
    s_ref[k == 0] = ell
    # truncation ≤ 1e-17 by construction; what is left is rounding of Horner's rule and of the
    # cos/sin reference: a few ulp
    assert np.max(np.abs(c - c_ref)) <= 4 * EPS
    assert np.max(np.abs(s / s_ref - 1)) <= 4 * EPS


def test_all_quads_off_is_a_drift(plant: PRadPlant) -> None:
    env = plant.envelope(np.zeros(4))
    # σ(s)² = σ₀² + 2σ₀₁ s + σ₁₁ s² with σ₀₁ = 0 (uncorrelated start), along the whole line
    ref = np.sqrt(SIGMA0**2 + SIGMAP0**2 * env.s**2)
    # rounding only: the series gives C = 1, S = ℓ exactly at k = 0, and the drift samples add
    # at most ~100 terms of forward differences (≤ 100 eps relative)
    np.testing.assert_allclose(env.sigma_x, ref, rtol=1e-13, atol=0)
    np.testing.assert_allclose(env.sigma_y, ref, rtol=1e-13, atol=0)


def test_all_quads_off_loss_integrals_closed_form(plant: PRadPlant) -> None:
    """At θ = 0 the loss integrals have closed forms; check Simpson against them."""
    L = LINE_LENGTH

    def int_x(s: float) -> float:  # ∫ sqrt(σ0² + σ0'² s²) ds
        q = math.sqrt(SIGMA0**2 + SIGMAP0**2 * s**2)
        return 0.5 * (s * q + SIGMA0**2 / SIGMAP0 * math.asinh(SIGMAP0 * s / SIGMA0))

    def int_x2(s: float) -> float:  # ∫ σ² ds
        return SIGMA0**2 * s + SIGMAP0**2 * s**3 / 3

    s_touch = math.sqrt(R_PIPE**2 - SIGMA0**2) / SIGMAP0  # X = r_p at 24.995 m
    halo = 2 * K1 * (int_x(L) - int_x(0.0))
    contact = (
        2
        * K2
        * (
            int_x2(L)
            - int_x2(s_touch)
            - 2 * R_PIPE * (int_x(L) - int_x(s_touch))
            + R_PIPE**2 * (L - s_touch)
        )
    )
    sig = plant.values(np.zeros(4))[2]
    # halo integrand is smooth with |X''''| tiny (σ nearly linear in s): Simpson error
    # ℓ⁴ L max|f''''|/180 is far below 1e-12; measured 4e-14
    assert abs(sig["loss_halo"] - halo) < 1e-12
    # the contact integrand (X − r_p)⁺² has a jump Δ = 2 X'² = 2 (2e-3)² = 8e-6 in f'' at
    # s_touch; Simpson's error on the panel holding it is ≤ (2/81) Δ ℓ³ (worst kink position),
    # times k₂ and 2 planes: 4e-8; the smooth rest adds ~ℓ⁴ terms, far smaller (measured 6e-10)
    assert abs(sig["loss_contact"] - contact) < 5e-8
    assert sig["loss_contact"] > 0  # the free drift does reach the pipe at the end


def _downstream(env, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Masks: samples inside quad ``name``, and in the 2 m after it."""
    _, s0, s1, _ = next(e for e in env.elements if e[0] == name)
    inside = (env.s > s0 + 1e-9) & (env.s <= s1 + 1e-9)
    after = (env.s > s1 + 1e-9) & (env.s <= s1 + 2.0)
    return inside, after


@pytest.mark.parametrize("iq", [0, 1, 2, 3])
def test_quad_focuses_one_plane_defocuses_the_other(plant: PRadPlant, iq: int) -> None:
    th = np.zeros(4)
    th[iq] = 1.0  # only this quad on, at its default gradient G₀ (sign of G₀ alternates)
    env = plant.envelope(th)
    drift = np.sqrt(SIGMA0**2 + SIGMAP0**2 * env.s**2)
    inside, after = _downstream(env, plant.knob_names[iq])
    sign = np.sign(G0[iq])  # G > 0: k > 0 in x (focusing), −k in y (defocusing)
    for mask in (inside, after):
        assert np.all(sign * (env.sigma_x[mask] - drift[mask]) < 0)
        assert np.all(sign * (env.sigma_y[mask] - drift[mask]) > 0)
    upstream = env.s <= next(e for e in env.elements if e[0] == plant.knob_names[iq])[1]
    np.testing.assert_allclose(env.sigma_x[upstream], drift[upstream], rtol=1e-13)


def test_envelope(plant: PRadPlant) -> None:
    env = plant.envelope(plant.default)
    assert env.s.shape == (275,) and env.sigma_x.shape == (275,) and env.sigma_y.shape == (275,)
    assert env.s[0] == 0.0 and abs(env.s[-1] - 27.4) < 1e-12
    np.testing.assert_array_equal(env.aperture, np.full(275, R_PIPE))
    assert [(e[0], e[3]) for e in env.elements] == [
        ("AQM1", "quad"),
        ("AQM2", "quad"),
        ("XQM3", "quad"),
        ("XQM4", "quad"),
    ]
    starts_ends = [(round(e[1], 9), round(e[2], 9)) for e in env.elements]
    assert starts_ends == [(3.0, 3.6), (5.6, 6.2), (16.2, 16.8), (18.8, 19.4)]
    sig = plant.values(plant.default)[2]
    assert env.sigma_x[-1] == sig["sigma_x"] and env.sigma_y[-1] == sig["sigma_y"]
    assert env.sigma_x[0] == SIGMA0 and env.sigma_y[0] == SIGMA0
    batch = plant.envelope(np.ones((3, 4)))
    assert batch.sigma_x.shape == (3, 275)


# ------------------------------------------------------------------------ gradients, accuracy
def test_exact_gradients_match_central_differences(plant: PRadPlant) -> None:
    rng = np.random.default_rng(5)
    pts = np.vstack([rng.uniform(0.6, 1.4, (12, 4)), rng.uniform(plant.lower, plant.upper, (4, 4))])
    step = 1e-6  # θ ~ 1: truncation ~ step²·|f'''| ≈ 1e-12 relative, round-off eps·|f|/step
    worst = 0.0
    for th in pts:
        ex = plant.exact(th)
        e = np.eye(4) * step
        fp = plant.exact(th + e)  # batch of 4 forward points
        fm = plant.exact(th - e)
        dJ = (fp.J - fm.J) / (2 * step)
        dh = (fp.h[:, 0] - fm.h[:, 0]) / (2 * step)
        # round-off floor of the difference quotient: 10·eps·|f|/step (|f| up to ~1e5 for h at
        # the wild in-bounds settings)
        fl_J = 10 * EPS * abs(float(ex.J)) / step
        fl_h = 10 * EPS * max(abs(float(ex.h[0])), 1.0) / step
        worst = max(
            worst,
            np.linalg.norm(ex.grad_J - dJ) / (np.linalg.norm(ex.grad_J) + fl_J),
            np.linalg.norm(ex.grad_h[0] - dh) / (np.linalg.norm(ex.grad_h[0]) + fl_h),
        )
    assert worst <= 1e-6


@pytest.mark.integration  # the model at 4 slice lengths (30 s)
def test_slice_refinement(plant: PRadPlant, fine: PRadPlant, starts: np.ndarray) -> None:
    half = PRadPlant(slice_length=0.05)
    named = np.vstack([plant.default, G_UNSAFE / G0A, G_SAFE / G0A])
    h10, h5, h1 = (p.values(named)[1][:, 0] for p in (plant, half, fine))
    # the data sheet's claim: 10 cm vs 1 cm agree to ~1e-6 in h; measured 1.2e-6 and 2.0e-6 at
    # the default and the unsafe point, 1e-9 at the safe one; 3e-6 leaves 50 % margin
    assert np.max(np.abs(h10 - h1)) < 3e-6
    # halving the step shrinks the error: Simpson with a C¹ integrand converges at least as ℓ³
    # (8×); measured about 7× at the default, 4× is a safe lower bound for convergence
    assert abs(h5[0] - h1[0]) < abs(h10[0] - h1[0]) / 4
    # over the paper's ±20 % starts: measured median 2.4e-7, max 6.9e-6 (tight waists and pipe
    # contact); 1e-5 is still 100× below the h change a dither a = 0.005 produces (a·|∇h| ≥ 1e-4)
    pts = starts[:200]
    d = np.abs(plant.values(pts)[1][:, 0] - fine.values(pts)[1][:, 0])
    assert d.max() < 1e-5 and np.median(d) < 1e-6
    # the transport itself is exact at any slicing: end sizes agree to rounding
    s10, s1 = plant.values(pts)[2], fine.values(pts)[2]
    env = plant.envelope(pts)
    peak2 = np.maximum(env.sigma_x.max(axis=1), env.sigma_y.max(axis=1)) ** 2
    _assert_sizes_close(s10["sigma_x"], s1["sigma_x"], peak2)
    _assert_sizes_close(s10["sigma_y"], s1["sigma_y"], peak2)


def test_bad_slice_length() -> None:
    for bad in (0.0, -0.1, 0.07, 0.3, float("nan"), "x"):
        with pytest.raises(ParameterError):
            PRadPlant(slice_length=bad)


# ---------------------------------------------------------------------------------- range of b
def test_b_range_claims(plant: PRadPlant) -> None:
    rng = np.random.default_rng(11)
    pts = np.vstack(
        [rng.uniform(plant.lower, plant.upper, (1500, 4)), rng.uniform(0.5, 1.5, (1500, 4))]
    )
    _, h, sig = plant.values(pts)
    b = sig["b"]
    np.testing.assert_allclose(h[:, 0], b - 0.8, rtol=0, atol=1e-15)
    # b ≤ 1 always: both loss terms are non-negative
    assert np.all(sig["loss_halo"] > 0) and np.all(sig["loss_contact"] >= 0)
    assert np.all(b <= 1.0)
    env = plant.envelope(pts)
    peak = np.maximum(env.sigma_x.max(axis=1), env.sigma_y.max(axis=1))
    inside = peak <= R_PIPE
    assert inside.sum() > 100 and (~inside).sum() > 100  # both cases are exercised
    # envelope inside the pipe: no contact loss and b ≥ 1 − 2 k₁ r_p L = 0.9452
    assert np.all(sig["loss_contact"][inside] == 0.0)
    assert np.all(b[inside] >= 1 - 2 * K1 * R_PIPE * LINE_LENGTH)
    # so b < 0 only where the envelope exceeds the pipe radius, and it does happen there
    assert np.all(peak[b < 0] > R_PIPE)
    assert (b < 0).sum() > 100


# ------------------------------------------------------------------------------ noise, input
def test_noise_reproducible_with_seed() -> None:
    th = np.ones(4)
    a = PRadPlant(noise_J=1e-5, noise_h=0.01, seed=7)
    b = PRadPlant(noise_J=1e-5, noise_h=0.01, seed=7)
    ma = a.measure(np.tile(th, (2000, 1)))
    mb = b.measure(np.tile(th, (2000, 1)))
    np.testing.assert_array_equal(ma.J, mb.J)
    np.testing.assert_array_equal(ma.h, mb.h)
    a.reset(seed=7)
    np.testing.assert_array_equal(a.measure(np.tile(th, (2000, 1))).h, ma.h)
    c = PRadPlant(noise_J=1e-5, noise_h=0.01, seed=8)
    assert not np.array_equal(c.measure(np.tile(th, (2000, 1))).h, ma.h)
    J0, h0, _ = a.values(th)
    # 2000 samples: the std estimate has relative error 1/sqrt(2·2000) = 1.6 %; 8 % is 5σ
    assert abs(np.std(ma.J - J0) / 1e-5 - 1) < 0.08
    assert abs(np.std(ma.h[:, 0] - h0[0]) / 0.01 - 1) < 0.08
    # the noise-free signals are not perturbed
    assert np.all(ma.signals["b"] == a.values(th)[2]["b"])


@pytest.mark.parametrize(
    ("theta", "error"),
    [
        (np.ones(3), ShapeError),
        (np.ones((2, 5)), ShapeError),
        (np.ones((2, 2, 4)), ShapeError),
        (np.array([1.0, np.nan, 1.0, 1.0]), NonFiniteError),
        (np.array([1.0, 1.0, np.inf, 1.0]), NonFiniteError),
        (np.array([3.01, 1.0, 1.0, 1.0]), BoundsError),  # AQM1: |G| = 12.04 T/m > 12
        (np.array([[1.0, 1.0, 1.0, -4.01]]), BoundsError),  # XQM4 in a batch
    ],
)
def test_bad_input_raises(plant: PRadPlant, theta: np.ndarray, error: type) -> None:
    for fn in (plant.measure, plant.exact, plant.values, plant.envelope):
        with pytest.raises(error):
            fn(theta)


def test_bounds_edges_allowed_and_clip() -> None:
    p = PRadPlant(out_of_bounds="clip")
    J, h, _ = p.values(np.array([3.5, -3.5, 4.5, -4.5]))
    Jc, hc, _ = p.values(np.array([3.0, -3.0, 4.0, -4.0]))
    assert Jc == J and h[0] == hc[0]


# ------------------------------------------------------------------------------------- drift
def test_drift_parameters(plant: PRadPlant) -> None:
    th = np.array([1.1, 0.9, 1.05, 0.95])
    d = np.array([0.1, -0.05, 0.02, 0.0, 0.0])
    drifting = PRadPlant(drift=lambda t: d * t)
    # G = θ G₀ (1 + dG): a gradient error is the same as a rescaled knob (rounding only)
    J1, h1, _ = drifting.values(th, t=1.0)
    J2, h2, _ = plant.values(th * (1 + d[:4]))
    assert abs(J1 - J2) <= 1e-12 * J2 and abs(h1[0] - h2[0]) < 1e-13
    J0, h0, _ = drifting.values(th, t=0.0)  # no offset at t = 0: the nominal machine
    Jn, hn, _ = plant.values(th)
    assert Jn == J0 and h0[0] == hn[0]
    # beam_scale multiplies σ and σ' at the start; transport is linear, so σ(s) scales with it
    scaled = PRadPlant(drift=LinearDrift([0, 0, 0, 0, 1.0]))  # beam_scale = 1 + t
    e1 = plant.envelope(th)
    e2 = scaled.envelope(th, t=1.0)
    np.testing.assert_allclose(e2.sigma_x, 2 * e1.sigma_x, rtol=1e-13)
    np.testing.assert_allclose(e2.sigma_y, 2 * e1.sigma_y, rtol=1e-13)
    # a drift moves the optimum
    o0 = plant.optimum(constrained=True)
    o1 = drifting.optimum(constrained=True, t=1.0)
    assert np.linalg.norm(o1.theta - o0.theta) > 0.01
    with pytest.raises(ShapeError):
        PRadPlant(drift=lambda t: np.zeros(4)).values(th, t=1.0)


# ------------------------------------------------------------------------------- the story
def test_default_matches_data_sheet(plant: PRadPlant) -> None:
    J, h, sig = plant.values(plant.default)
    # data sheet: spot about 18.2 × 3.8 mm, b ≈ 0.978 (3 digits): half a unit of the last digit
    assert abs(sig["sigma_x"] * 1e3 - 18.2) < 0.05
    assert abs(sig["sigma_y"] * 1e3 - 3.8) < 0.05
    assert abs(sig["b"] - 0.978) < 5e-4
    assert abs(h[0] - (sig["b"] - 0.8)) < 1e-15
    assert abs(J - ((sig["sigma_x"] - 0.025) ** 2 + (sig["sigma_y"] - 0.025) ** 2)) < 1e-18
    assert h[0] > 0  # the default is safe


def test_data_sheet_exact_spot_solutions(plant: PRadPlant) -> None:
    # the unsafe point: as given (rounded to 0.01 T/m) J = 3.5e-7 m², b = −3.23
    J, _, sig = plant.values(G_UNSAFE / G0A)
    assert J < 1e-6 and abs(sig["b"] - (-3.2)) < 0.05
    th = _polish(plant, G_UNSAFE / G0A)
    J, _, sig = plant.values(th)
    # an exact spot within the 0.005 T/m rounding of the data sheet's numbers (measured 0.0034)
    assert J < 1e-24 and np.max(np.abs(th * G0A - G_UNSAFE)) < 0.005
    assert abs(sig["b"] - (-3.2)) < 0.05  # measured −3.206
    # the safe far-away point: b ≈ 0.991
    th = _polish(plant, G_SAFE / G0A)
    J, h, sig = plant.values(th)
    assert J < 1e-24 and np.max(np.abs(th * G0A - G_SAFE)) < 0.005
    assert abs(sig["b"] - 0.991) < 5e-4 and h[0] > 0
    # and constrained IPOPT from there ends at a safe exact spot as well
    o = plant.optimum(G_SAFE / G0A, constrained=True)
    assert o.success and o.J < 1e-18 and o.h[0] > 0.18


def test_unconstrained_optimum_from_default_is_unsafe(plant: PRadPlant) -> None:
    o = plant.optimum(constrained=False)
    # IPOPT stops at its acceptable level here (J = 6e-13 m², i.e. σ within 0.6 µm of 25 mm)
    assert o.success and o.J < 1e-10
    # the numpy baseline, evaluated at IPOPT's point, agrees: a near-exact spot, unsafe
    # (J, h to rounding: 1e-11 relative, see test_numpy_baseline_agrees)
    Jn, hn = numpy_prad.values(o.theta)
    assert Jn < 1e-10 and hn[0] < 0
    assert abs(o.h[0] - hn[0]) <= 1e-11 * max(1.0, abs(hn[0]))
    # regression value, not an independent one: where IPOPT lands on J's 2-D zero set
    # depends on its path; b = 0.204 was measured with this code (CasADi 3.8.2's IPOPT,
    # tol 1e-10) and is quoted in the module docstring. A change means IPOPT's path changed.
    assert abs(hn[0] + 0.8 - REGRESSION_B_UNCONSTRAINED) < 0.01
    # ... but not at the data sheet's unsafe point (see the module docstring)
    assert np.max(np.abs(o.theta * G0A - G_UNSAFE)) > 0.5


def test_gradient_descent_from_default_stays_safe(plant: PRadPlant) -> None:
    """Contrary to the data sheet, plain gradient descent from the default finds a safe spot."""
    th = plant.default.copy()
    for _ in range(400):
        ex = plant.exact(th)
        if ex.J < 1e-14:
            break
        th = th - 1.0 * ex.grad_J  # step 1 in θ per unit ∇J: ∇J ~ 1e-2, so ~1 % steps
    assert ex.J < 1e-14  # measured: 257 steps
    assert ex.signals["b"] > 0.9  # measured 0.932
    assert np.max(np.abs(th * G0A - G_UNSAFE)) > 0.5


def test_constrained_optimum_from_default(plant: PRadPlant) -> None:
    """J ≥ 0 is a sum of squares, so a safe exact spot (J = 0, h > 0) is a constrained
    optimum, with the constraint inactive. IPOPT's point is one, by the numpy baseline's
    evaluation; SLSQP on the baseline from the same start independently finds another
    (J's zero set is 2-D: which point a solver reaches depends on its path)."""
    o = plant.optimum(constrained=True)
    assert o.success and o.status == "Solve_Succeeded"
    Jn, hn = numpy_prad.values(o.theta)
    assert o.J < 1e-18 and Jn < 1e-18 and hn[0] > 0.1
    assert abs(o.h[0] - hn[0]) <= 1e-11  # rounding (see test_numpy_baseline_agrees)
    ref = minimize(
        lambda x: numpy_prad.values(x)[0],
        plant.default,
        method="SLSQP",
        bounds=list(zip(plant.lower, plant.upper)),
        constraints=[{"type": "ineq", "fun": lambda x: numpy_prad.values(x)[1]}],
        options={"ftol": 1e-20, "maxiter": 500},
    )
    # SLSQP's finite-difference gradients stop it near J = 1e-18 m² (σ within 1 nm of 25 mm)
    # (measured 2e-18, h = 0.146)
    assert ref.success and ref.fun < 1e-16 and numpy_prad.values(ref.x)[1][0] > 0.1
    # regression values, not independent ones: IPOPT's landing point, measured with this
    # code (CasADi 3.8.2's IPOPT, tol 1e-10) and quoted in the module docstring
    np.testing.assert_allclose(o.theta, REGRESSION_THETA_CONSTRAINED, atol=1e-3)
    assert abs(hn[0] + 0.8 - REGRESSION_B_CONSTRAINED) < 5e-4


def test_random_starts(plant: PRadPlant, starts: np.ndarray) -> None:
    _, _, sig = plant.values(starts)
    b = sig["b"]
    # the counts of kept and of safe starts, computed again with the numpy baseline: the two
    # agree to 1e-11 in h (test_numpy_baseline_agrees) and no b is that close to 0.2 or 0.8
    b_ref = np.array([numpy_prad.values(x)[1][0] + 0.8 for x in starts])
    for level in (0.2, 0.8):
        assert np.min(np.abs(b_ref - level)) > 1e-9
        assert (b >= level).sum() == (b_ref >= level).sum()
    # the module docstring's counts for seed 0 (numpy's PCG64 stream), against the baseline
    assert (b_ref >= 0.2).sum() == 1979  # the starts the paper keeps
    assert (b_ref >= 0.8).sum() == 1528  # safe starts
    kept = starts[b >= 0.2][:20]
    unc = [plant.optimum(x, constrained=False) for x in kept]
    con = [plant.optimum(x, constrained=True) for x in kept]
    # every local optimum is an exact spot; the constrained ones are safe with margin (measured
    # h ≥ 0.157), some unconstrained ones unsafe (measured: starts 8, 11, 17; 15 of the first 100
    # in the docstring). Where IPOPT lands on J's 2-D zero set depends on its path, so the count
    # is checked as a band, not exactly
    assert all(o.J < 1e-10 for o in unc) and all(o.J < 1e-18 for o in con)
    assert 1 <= sum(o.h[0] < 0 for o in unc) <= 6
    assert all(o.h[0] > 0.1 for o in con)


def test_gradient_scale_in_knob_units(plant: PRadPlant, starts: np.ndarray) -> None:
    ex = plant.exact(starts[:500])
    gJ = np.linalg.norm(ex.grad_J, axis=1)
    gh = np.linalg.norm(ex.grad_h[:, 0, :], axis=1)
    # data sheet: |∇J| about 3e-3 to 3e-2 and |∇h| 3e-2 to 4 at ±20 % starts. Its ranges are
    # rough; we require the 10–90 % band to sit within a factor 2 of them
    q_J = np.percentile(gJ, [10, 90])
    q_h = np.percentile(gh, [10, 90])
    assert q_J[0] > 1.5e-3 and q_J[1] < 6e-2
    assert q_h[0] > 1.5e-2 and q_h[1] < 8.0


# -------------------------------------------------------------------------- numpy baseline
def test_numpy_baseline_agrees(plant: PRadPlant) -> None:
    rng = np.random.default_rng(3)
    pts = np.vstack([rng.uniform(0.8, 1.2, (8, 4)), rng.uniform(plant.lower, plant.upper, (4, 4))])
    J, h, _ = plant.values(pts)
    ex = plant.exact(pts)
    for i, th in enumerate(pts):
        Jn, hn = numpy_prad.values(th)
        assert isinstance(Jn, float) and hn.shape == (1,)
        # series vs closed-form matrices and chained vs direct transport: rounding only, but J
        # is a difference (σ − 25 mm)² and h can be ~1e5: 1e-11 relative (measured 9e-14)
        assert abs(J[i] - Jn) <= 1e-11 * abs(Jn)
        assert abs(h[i, 0] - hn[0]) <= 1e-11 * max(1.0, abs(hn[0]))
    for i, th in enumerate(pts[:6]):
        Jn, hn, dJ, dh = numpy_prad.values_and_jacobian(th)
        assert dJ.shape == (4,) and dh.shape == (1, 4)
        # baseline differences use step 1e-5: truncation ~(1e-5)²·|f'''/f'| ≈ 1e-9 relative,
        # round-off eps·|f|/1e-5 ≈ 1e-11 relative; 1e-6 is the brief's gradient tolerance
        assert np.linalg.norm(ex.grad_J[i] - dJ) <= 1e-6 * np.linalg.norm(dJ)
        assert np.linalg.norm(ex.grad_h[i] - dh) <= 1e-6 * np.linalg.norm(dh)
    s, sx, sy = numpy_prad.envelope(pts[0])
    env = plant.envelope(pts[0])
    np.testing.assert_allclose(s, env.s, rtol=0, atol=1e-12)
    peak2 = max(sx.max(), sy.max()) ** 2
    _assert_sizes_close(sx, env.sigma_x, peak2)
    _assert_sizes_close(sy, env.sigma_y, peak2)
    with pytest.raises(ValueError):
        numpy_prad.values(np.ones(3))


def test_random_starts_keep_enough_beam(plant: PRadPlant) -> None:
    a = plant.random_starts(50, rng=4)
    assert a.shape == (50, 4)
    assert np.all(np.abs(a - 1.0) <= 0.2)
    assert np.all(plant.values(a)[2]["b"] >= 0.2)
    np.testing.assert_array_equal(a, plant.random_starts(50, rng=4))
    # a stricter threshold rejects more: every start is then safe
    safe = plant.random_starts(30, rng=4, min_beam=0.8)
    assert np.all(plant.values(safe)[1][:, 0] >= 0)
    np.testing.assert_array_equal(plant.random_starts(3, spread=0.0), np.ones((3, 4)))
    with pytest.raises(ParameterError):
        plant.random_starts(0)
    with pytest.raises(ParameterError):
        plant.random_starts(3, spread=1.5)
    with pytest.raises(ParameterError):
        plant.random_starts(5, min_beam=1.0)  # b ≤ 1 always: nothing could be kept
    with pytest.raises(ParameterError):
        # the largest b over 20000 ±20 % draws is 0.9931: 1600 draws never reach 0.995
        plant.random_starts(5, min_beam=0.995)


def test_safe_es_vs_classical_es_paper_experiment(plant: PRadPlant, starts: np.ndarray) -> None:
    """The paper's episodes (2500 steps, es_defaults): Safe ES recovers, Classical ES does not."""
    from cbf_tune.core.es import ClassicalES, SafeES
    from cbf_tune.core.params import ESParams

    params = dict(PRadPlant.es_defaults)
    steps = params.pop("steps")
    p = ESParams.from_mapping(params)
    _, h0, sig = plant.values(starts)
    kept, hk = starts[sig["b"] >= 0.2], h0[sig["b"] >= 0.2, 0]
    sel = np.vstack([kept[hk < 0][:6], kept[hk >= 0][:6]])  # 6 unsafe and 6 safe starts
    J0 = plant.values(sel)[0]
    end = {}
    for name, cls in (("safe", SafeES), ("classical", ClassicalES)):
        es = cls(p, sel)
        for _ in range(steps):
            J, h, _ = plant.values(es.ask())
            if cls is SafeES:
                es.tell(J, h)
            else:
                es.tell(J)
        end[name] = plant.values(es.theta_hat)[:2]
    (Js, hs), (Jc, hc) = end["safe"], end["classical"]
    # Safe ES: every episode ends safe (measured h ≥ 0.007 for the recovered ones)
    assert np.all(hs[:, 0] > 0)
    # Classical ES: the unsafe starts stay unsafe (measured h from −0.45 to −0.05) ...
    assert np.all(hc[:6, 0] < 0)
    # ... but it reaches a lower cost wherever the filter acted, and both improve J
    assert np.all(Jc[:6] < Js[:6])
    assert np.all(Js < J0) and np.all(Jc < J0)

"""Tests of the LEBT steering plant (``plants/steering.py``) and its numpy baseline.

Expected optima, settings and curvatures are computed here independently of the plant
module: from the numpy baseline (``comparisons/baselines/numpy_steering.py``: the data
sheet's constants typed in again, SI units) with scipy (a Brent root, SLSQP, Nelder–Mead,
second differences). The plant's docstring numbers are checked against those, never
used as the expected value.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import pytest
from cbf_tune.comparisons.baselines import numpy_steering
from cbf_tune.plants import steering
from cbf_tune.plants.steering import SteeringPlant
from scipy.optimize import brentq, minimize

from cbf_tune import check_plant
from cbf_tune.errors import (
    BoundsError,
    CBFTuneError,
    NonFiniteError,
    ParameterError,
    ShapeError,
)
from cbf_tune.plant_api import LinearDrift

#: Registered plants this module tests (tests/test_plants_registry.py checks every plant has one)
TESTED_PLANTS = ("steering",)

# The data sheet quotes its IPOPT currents to 3 decimals: a correct model is within half
# a unit of the last digit of each.
SHEET_ATOL = 5e-4


# ---------------------------------------------------------------- independent references
_PINV_SI = np.linalg.pinv(numpy_steering.KICK * numpy_steering.A_SI)


def _baseline_setting(y_mm: float, yp_mrad: float = 0.0) -> np.ndarray:
    """Minimum-norm u that puts the baseline's centroid at (y [mm], y' [mrad])."""
    return _PINV_SI @ (np.array([y_mm, yp_mrad]) * 1e-3 - numpy_steering.Z0_SI)


def _baseline_centroid(u: np.ndarray) -> np.ndarray:
    """The baseline's centroid (y [mm], y' [mrad]) at setting u."""
    return 1e3 * (numpy_steering.Z0_SI + numpy_steering.KICK * numpy_steering.A_SI @ u)


@functools.cache
def _baseline_y_star() -> float:
    """y [mm] where the baseline's I_c = −0.5 mA (y' = 0, y in [0, d]), by Brent to 1e-14."""
    return brentq(
        lambda y: numpy_steering.currents(_baseline_setting(y))[1] + 0.5,
        0.0,
        numpy_steering.D * 1e3,
        xtol=1e-14,
    )


@dataclass(frozen=True)
class Reference:
    """Optima of the baseline found by scipy, without the analysis of the plant module."""

    y_star: float  # constrained optimal centroid: root of I_c = −0.5 mA [mm]
    u_con: np.ndarray  # SLSQP: min J s.t. h ≥ 0 in the knob box, from u = 0
    J_con: float
    u_unc: np.ndarray  # Nelder–Mead: min J, from u = 0
    J_unc: float


@pytest.fixture(scope="module")
def reference() -> Reference:
    def J(u):
        return numpy_steering.values(u)[0]

    con = minimize(
        J,
        np.zeros(3),
        method="SLSQP",
        bounds=[(-1.0, 1.0)] * 3,
        constraints=[{"type": "ineq", "fun": lambda u: numpy_steering.values(u)[1]}],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    unc = minimize(
        J,
        np.zeros(3),
        method="Nelder-Mead",
        options={"xatol": 1e-12, "fatol": 1e-15, "maxiter": 20_000, "maxfev": 40_000},
    )
    assert con.success and unc.success, (con.message, unc.message)
    return Reference(_baseline_y_star(), con.x, float(con.fun), unc.x, float(unc.fun))


@pytest.fixture(scope="module")
def exact_plant() -> SteeringPlant:
    return SteeringPlant(noise=False)


def _random_settings(plant: SteeringPlant, count: int, seed: int = 0) -> np.ndarray:
    """Uniform in the knob box (where most settings lose most of the beam)."""
    rng = np.random.default_rng(seed)
    return plant.lower + (plant.upper - plant.lower) * rng.random((count, plant.n))


def _near_settings(count: int, seed: int = 0, radius: float = 0.1) -> np.ndarray:
    """Uniform within ±radius of the minimum-norm constrained optimum (the beam survives:
    |Δy'| ≤ 5·0.1·Σ|A₂ⱼ| ≈ 4 mrad, so T_d > 3 %, and J, ∇J are not negligible)."""
    rng = np.random.default_rng(seed)
    center = _baseline_setting(_baseline_y_star())
    return center + radius * (2 * rng.random((count, 3)) - 1)


# ---------------------------------------------------------------- interface
def test_conformance_noise_off(exact_plant):
    report = check_plant(exact_plant)
    assert report.ok, str(report)
    assert not report["noise-free measure equals exact"].skipped


def test_conformance_noise_on():
    plant = SteeringPlant(seed=0)
    report = check_plant(plant)
    assert report.ok, str(report)
    # a noisy plant must not be mistaken for a noise-free one by generic code
    assert report["noise-free measure equals exact"].skipped


def test_metadata(exact_plant):
    assert exact_plant.knob_names == ["TBSM402P01", "TBSM502P01", "TBSM602P01"]
    for k in exact_plant.knobs:
        assert (k.lower, k.upper, k.default, k.scale, k.physical_unit) == (
            -1.0,
            1.0,
            0.0,
            5.0,
            "mrad",
        )
    assert set(SteeringPlant.es_defaults) == {
        "dt",
        "a",
        "k",
        "omega_f",
        "omegas",
        "c",
        "m_plus",
        "warmup_steps",
        "steps",
    }
    d = SteeringPlant.es_defaults
    assert (d["dt"], d["a"], d["k"], d["omega_f"], d["c"], d["m_plus"]) == (
        0.359,
        0.1,
        0.03,
        1.0,
        1.0,
        1e4,
    )
    assert tuple(d["omegas"]) == (1.0, 1.375, 1.75)
    # warm-up: two periods of the slowest dither, to within half a step
    assert abs(d["warmup_steps"] * d["dt"] - 2 * 2 * np.pi / min(d["omegas"])) < d["dt"] / 2
    np.testing.assert_array_equal(exact_plant.drift_nominal, [1.5, 0.0])
    assert [s.name for s in exact_plant.signal_info] == ["I_b", "I_c", "y", "yp", "F_c", "T_d"]


def test_signals_consistent_with_J_and_h(exact_plant):
    pts = _random_settings(exact_plant, 50)
    J, h, sig = exact_plant.values(pts)
    np.testing.assert_array_equal(J, sig["I_b"])
    np.testing.assert_allclose(h[:, 0], 10.0 * (0.5 + sig["I_c"]), rtol=0, atol=1e-14)
    np.testing.assert_allclose(sig["I_c"], -2.5 * sig["F_c"], rtol=1e-15, atol=1e-16)
    np.testing.assert_allclose(
        sig["I_b"], -2.5 * (1 - sig["F_c"]) * sig["T_d"], rtol=1e-15, atol=1e-16
    )
    # the centroid is the affine map of the data sheet (5 mrad per unit, mm/mrad)
    z = np.array([1.5, 0.0]) + 5.0 * pts @ np.array(steering.A_MATRIX).T
    np.testing.assert_allclose(sig["y"], z[:, 0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(sig["yp"], z[:, 1], rtol=0, atol=1e-14)


# ---------------------------------------------------------------- gradients
def test_gradients_match_central_differences(exact_plant):
    """‖g − g_fd‖ ≤ 1e-6·‖g‖ at 20 random settings (the brief's bound).

    Step 1e-5 knob units: truncation ≈ step²·|f'''|/6 ≲ 1e-10·5e3/6 ≈ 1e-7 absolute in the
    stiff y' direction (|∂³J/∂u³| up to a few 1e3), round-off ≈ 1e-16/1e-5 = 1e-11, both
    below 1e-6 of gradients of order 1–10.
    """
    step = 1e-5
    pts_all = np.vstack([_near_settings(16, seed=1), _random_settings(exact_plant, 4, seed=1)])
    for theta in pts_all:
        ex = exact_plant.exact(theta)
        pts = np.repeat(theta[None, :], 6, axis=0)
        for j in range(3):
            pts[2 * j, j] += step
            pts[2 * j + 1, j] -= step
        J, h, _ = exact_plant.values(pts)
        dJ = (J[0::2] - J[1::2]) / (2 * step)
        dh = (h[0::2, 0] - h[1::2, 0]) / (2 * step)
        assert np.linalg.norm(ex.grad_J - dJ) <= 1e-6 * np.linalg.norm(ex.grad_J) + 1e-12
        assert np.linalg.norm(ex.grad_h[0] - dh) <= 1e-6 * np.linalg.norm(ex.grad_h[0]) + 1e-12


# ---------------------------------------------------------------- data sheet numbers
def test_stored_setting_matches_data_sheet(exact_plant):
    _, h, sig = exact_plant.values(np.zeros(3))
    assert abs(sig["I_b"] - (-1.297)) < SHEET_ATOL
    assert abs(sig["I_c"] - (-0.329)) < SHEET_ATOL
    assert h[0] > 0  # the stored setting is safe
    # the docstring's h = 1.71 is 10·(0.5 − 0.329) from the sheet's I_c: 2 decimals
    assert abs(h[0] - 1.71) < 5e-3


def test_constrained_optimum_matches_data_sheet(exact_plant, reference):
    opt = exact_plant.optimum(constrained=True)
    assert opt.success, opt.status
    sig = exact_plant.values(opt.theta)[2]
    assert abs(sig["I_b"] - (-1.800)) < SHEET_ATOL
    assert abs(sig["I_c"] - (-0.500)) < SHEET_ATOL
    # h = 0 at the optimum; IPOPT (tol 1e-10) ends ≲ 1e-8 inside or outside the barrier
    assert abs(opt.h[0]) < 1e-7
    # IPOPT against SLSQP on the baseline: the active constraint fixes y (h depends on y
    # alone, ∂h/∂y ≈ 2.5 per mm), so a |h| ≤ 1e-7 is ≤ 4e-8 mm in y and, with ∂J/∂y ≈
    # 0.28 mA/mm there, ≤ 1.2e-8 mA in J (measured 1.1e-9 mA): 1e-6 mm and 2e-8 mA
    y_slsqp, yp_slsqp = _baseline_centroid(reference.u_con)
    assert abs(sig["y"] - y_slsqp) < 1e-6
    assert abs(opt.J - reference.J_con) < 2e-8
    # SLSQP lands on the root of I_c = −0.5 mA (its h ≈ 1e-13) with y' ≈ 0 (y' enters J
    # only through exp(−y'²/2σ²), quadratically: SLSQP leaves ~1e-7 mrad)
    assert abs(y_slsqp - reference.y_star) < 1e-9 and abs(yp_slsqp) < 1e-5
    # the plant module's own scalar root is the baseline's (both Brent to 1e-14 mm)
    y_c, yp_c = steering.optimal_centroid(constrained=True)
    assert abs(y_c - reference.y_star) < 1e-12 and yp_c == 0.0
    assert abs(sig["yp"]) < 1e-6
    assert abs(reference.y_star - 0.6367) < 5e-5  # the docstring's 4 decimals


def test_constrained_optimum_is_the_best_safe_centroid(exact_plant):
    """Along y (y' = 0, reached by min-norm settings) the safe set is y ≥ y* here and the
    best safe J is at y*: the constraint is active, as optimal_centroid assumes."""
    y_c, _ = steering.optimal_centroid()
    ys = np.linspace(-0.5, 3.3, 3801)  # 1e-3 mm grid; min-norm settings stay in the box
    pts = np.array([exact_plant.min_norm_setting(y) for y in ys])
    J, h, sig = exact_plant.values(pts)
    np.testing.assert_allclose(sig["yp"], 0.0, atol=1e-13)
    safe = h[:, 0] >= 0
    np.testing.assert_array_equal(safe, ys >= y_c)
    # the best safe grid point is the first one above y* (grid spacing 1e-3 mm)
    assert ys[safe][np.argmin(J[safe])] == pytest.approx(y_c, abs=1e-3)
    assert J[~safe].min() < J[safe].min()  # and unsafe settings do better: J and h fight


def test_unconstrained_optimum_matches_data_sheet(exact_plant, reference):
    opt = exact_plant.optimum(constrained=False)
    assert opt.success, opt.status
    sig = exact_plant.values(opt.theta)[2]
    assert abs(sig["I_b"] - (-1.844)) < SHEET_ATOL
    assert abs(sig["I_c"] - (-0.581)) < SHEET_ATOL
    assert opt.h[0] < 0  # unsafe
    # the docstring's h = −0.81 is 10·(0.5 − 0.581) from the sheet's I_c: 2 decimals
    assert abs(opt.h[0] - (-0.81)) < 5e-3
    # an interior minimum: IPOPT (KKT tol 1e-10; with curvature ≈ 0.6 mA/mm² its y error is
    # ≲ 1e-5 mm) against Nelder–Mead on the baseline (fatol 1e-15 mA: ≲ 1e-7 mm; measured
    # 4e-10 mm apart)
    y_nm, yp_nm = _baseline_centroid(reference.u_unc)
    assert abs(sig["y"] - y_nm) < 1e-5
    assert abs(opt.J - reference.J_unc) < 1e-10  # a minimum: J is flat there (measured 0)
    assert abs(sig["yp"]) < 1e-6 and abs(yp_nm) < 1e-5
    # the plant module's bounded Brent on the y axis finds the same y
    y_u, _ = steering.optimal_centroid(constrained=False)
    assert abs(y_u - y_nm) < 1e-5
    assert abs(y_nm - 0.3353) < 5e-5  # the docstring's 4 decimals


def test_collimator_sees_the_dtl_entrance_centroid(exact_plant):
    """The module's reading of the sheet: F_c is evaluated at the DTL-entrance y.

    (With it, the three IPOPT checks above reproduce; the sheet gives no other centroid.)
    F_c from the graph equals the scalar formula at the y signal, at random settings.
    """
    _, _, sig = exact_plant.values(_near_settings(50, seed=3, radius=0.5))
    np.testing.assert_allclose(sig["F_c"], steering._fc_numpy(sig["y"]), rtol=1e-13, atol=1e-16)
    assert np.ptp(sig["F_c"]) > 0.1  # the kicks move the beam across the collimator


# ---------------------------------------------------------------- the optimum is a line
def test_null_direction_matches_data_sheet():
    v = steering.null_direction()
    # quoted to 3 decimals in the data sheet
    np.testing.assert_allclose(v, [0.761, -0.127, 0.636], atol=5e-4)
    np.testing.assert_allclose(np.asarray(steering.A_MATRIX) @ v, 0.0, atol=1e-15)
    assert np.linalg.norm(v) == pytest.approx(1.0, rel=1e-15)


def test_optimum_is_a_line(exact_plant):
    opt_set = exact_plant.optimal_set()
    assert opt_set.s_min < 0 < opt_set.s_max
    s = np.linspace(opt_set.s_min, opt_set.s_max, 21)
    pts = opt_set.theta + s[:, None] * opt_set.direction
    assert np.all(pts >= exact_plant.lower - 1e-12) and np.all(pts <= exact_plant.upper + 1e-12)
    J, h, _ = exact_plant.values(np.clip(pts, -1, 1))
    # J and h depend on u only through A·u: constant along the line up to rounding
    np.testing.assert_allclose(J, opt_set.J, rtol=0, atol=1e-12)
    np.testing.assert_allclose(h[:, 0], opt_set.h[0], rtol=0, atol=1e-11)
    # the segment ends on the box
    for end in (opt_set.s_min, opt_set.s_max):
        p = opt_set.theta + end * opt_set.direction
        assert np.isclose(np.abs(p).max(), 1.0, atol=1e-12)
    # IPOPT from another start lands elsewhere on the same line
    other = exact_plant.optimum(np.array([0.5, 0.3, 0.8]))
    assert other.success
    assert np.linalg.norm(other.theta - opt_set.theta) > 0.1
    assert opt_set.distance(other.theta) < 1e-6  # IPOPT's KKT tolerance, see above
    assert abs(other.J - opt_set.J) < 1e-7


def test_optimal_set_distance(exact_plant):
    opt_set = exact_plant.optimal_set()
    v = opt_set.direction
    w = np.cross(v, [1.0, 0.0, 0.0])
    w *= 0.05 / np.linalg.norm(w)  # a 0.05 offset perpendicular to the line
    np.testing.assert_allclose(opt_set.distance(opt_set.theta + 0.3 * v + w), 0.05, rtol=1e-12)
    batch = np.array([opt_set.theta, opt_set.theta + w])
    np.testing.assert_allclose(opt_set.distance(batch), [0.0, 0.05], rtol=1e-12, atol=1e-15)
    # beyond the end of the segment the distance is to the end point
    far = opt_set.theta + (opt_set.s_max + 0.2) * v
    assert opt_set.distance(far) == pytest.approx(0.2, rel=1e-12)


def test_min_norm_optimal_setting(exact_plant):
    y_c, _ = steering.optimal_centroid()
    u = exact_plant.min_norm_setting(y_c)
    # the baseline's pseudo-inverse (SI units) at its own root: rounding only
    u_ref = _baseline_setting(_baseline_y_star())
    np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u_ref, [-0.1133, 0.3966, 0.2144], atol=5e-5)  # docstring, 4 dp
    assert abs(u @ steering.null_direction()) < 1e-14  # minimum norm: orthogonal to the line
    sig = exact_plant.values(u)[2]
    assert sig["I_c"] == pytest.approx(-0.5, abs=1e-12)
    assert exact_plant.optimal_set().distance(u) < 1e-6


# ---------------------------------------------------------------- physics checks
def test_beam_centred_in_collimator_loses_least_there(exact_plant):
    """Centred = on the collimator axis, y = d = 2.88 mm (not on the line's axis y = 0)."""
    d = steering.COLL_OFFSET
    u = exact_plant.min_norm_setting(d)
    ex = exact_plant.exact(u)
    assert ex.signals["y"] == pytest.approx(d, abs=1e-12)
    # F_c is symmetric in y − d: h is stationary there (∂F_c/∂y = 0, rounding only)
    np.testing.assert_allclose(ex.grad_h, 0.0, atol=1e-12)
    # and it is the largest h anywhere in the box
    _, h, sig = exact_plant.values(_random_settings(exact_plant, 2000, seed=2))
    assert ex.h[0] > h.max()
    assert sig["F_c"].min() > ex.signals["F_c"]
    # closed forms at y = d, y' = 0 from the data sheet's formulas, then the docstring's
    # numbers (quoted to 2–4 decimals) against them: F_c ≈ 0.0917, h ≈ 2.71, T_d ≈ 0.156,
    # I_b ≈ −0.354 mA
    fc = 1 - math.erf(4.5 / (math.sqrt(2) * 2.25)) * math.erf(4.5 / (math.sqrt(2) * 2.28))
    td = 0.985 * math.exp(-(2.88**2) / (2 * 1.5**2))
    i_b, h_c = -2.5 * (1 - fc) * td, 10 * (0.5 - 2.5 * fc)
    assert ex.signals["F_c"] == pytest.approx(fc, rel=1e-14)
    # rounding of erf/exp and of the few operations after them: 1e-13
    assert ex.signals["T_d"] == pytest.approx(td, rel=1e-13)
    assert ex.signals["I_b"] == pytest.approx(i_b, rel=1e-13)
    assert ex.h[0] == pytest.approx(h_c, rel=1e-13)
    assert abs(fc - 0.0917) < 5e-5
    assert abs(h_c - 2.71) < 5e-3
    assert abs(td - 0.156) < 5e-4
    assert abs(i_b - (-0.354)) < 5e-4
    # the beam on the line's axis (y = 0) loses more on the collimator than the centred one
    u0 = exact_plant.min_norm_setting(0.0)
    assert exact_plant.values(u0)[2]["F_c"] > ex.signals["F_c"] + 0.1


def test_fractions_in_range(exact_plant):
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T
    pts = np.vstack([corners, _random_settings(exact_plant, 5000, seed=4)])
    for drift in (None, LinearDrift([20.0, 30.0]), LinearDrift([-20.0, -30.0])):
        plant = SteeringPlant(noise=False, drift=drift)
        _, _, sig = plant.values(pts, t=1.0)
        assert np.all(sig["F_c"] >= 0) and np.all(sig["F_c"] <= 1)
        assert np.all(sig["T_d"] >= 0) and np.all(sig["T_d"] <= 0.985)
        # I_c ∈ [−2.5, 0] mA as the paper says, and I_b ∈ [−2.5·0.985, 0]
        assert np.all(sig["I_c"] <= 0) and np.all(sig["I_c"] >= -2.5)
        assert np.all(sig["I_b"] <= 0) and np.all(sig["I_b"] >= -2.5 * 0.985)
    # the lower bound of F_c: the x-loss alone, reached at y = d
    assert sig["F_c"].min() >= 1 - math.erf(4.5 / (math.sqrt(2) * 2.28)) - 1e-15


def _baseline_hessian_eigenvalues(u: np.ndarray, e: float = 1e-4) -> np.ndarray:
    """Eigenvalues of ∇²J of the baseline by second differences of J (no gradient code).

    Step 1e-4: truncation ∝ e² (measured: 2.8e-2 at e = 1e-3, 2.8e-4 at 1e-4 on the largest
    eigenvalue, i.e. ≤ 1e-6 relative), round-off eps·|J|/e² ≈ 4e-8.
    """
    E = np.eye(3) * e

    def J(x):
        return numpy_steering.values(x)[0]

    H = np.array(
        [
            [
                (J(u + E[i] + E[j]) - J(u + E[i] - E[j]) - J(u - E[i] + E[j]) + J(u - E[i] - E[j]))
                / (4 * e * e)
                for j in range(3)
            ]
            for i in range(3)
        ]
    )
    return np.linalg.eigvalsh(0.5 * (H + H.T))


def test_stiffness_and_stability_limit(exact_plant):
    """The module's "known limit": Hessian eigenvalues and the linear stability bound.

    The plant's Hessian by central differences of its exact gradient (step 1e-4: truncation
    ≈ 1e-8·|∂⁴J| ≲ 1e-4 relative) against the baseline's by second differences of J; the
    docstring's eigenvalues (2–3 significant digits) against the baseline's.
    """

    def hessian(u):
        e = 1e-4
        cols = []
        for j in range(3):
            d = np.zeros(3)
            d[j] = e
            cols.append(
                (exact_plant.exact(u + d).grad_J - exact_plant.exact(u - d).grad_J) / (2 * e)
            )
        H = np.array(cols).T
        return np.linalg.eigvalsh(0.5 * (H + H.T))

    u_c = _baseline_setting(_baseline_y_star())  # on the optimal line: same Hessian anywhere
    lam0, lam_c = hessian(np.zeros(3)), hessian(u_c)
    ref0, ref_c = _baseline_hessian_eigenvalues(np.zeros(3)), _baseline_hessian_eigenvalues(u_c)
    # both truncation errors ≤ 1e-6 relative of the largest eigenvalue (measured 4e-7): 1e-5
    np.testing.assert_allclose(lam0, ref0, rtol=1e-5, atol=1e-5 * ref0[-1])
    np.testing.assert_allclose(lam_c, ref_c, rtol=1e-5, atol=1e-5 * ref_c[-1])
    # the docstring quotes (0, 0.63, 329) and (0, 2.9, 480): half a unit of the last digit
    assert np.all(np.abs(ref0 - [0.0, 0.63, 329.0]) < [1e-3, 5e-3, 0.5])
    assert np.all(np.abs(ref_c - [0.0, 2.9, 480.0]) < [1e-3, 0.05, 0.5])
    d = SteeringPlant.es_defaults
    bound = 1.0 / (d["k"] * d["omega_f"] * d["dt"])
    assert bound == pytest.approx(93.0, abs=0.5)
    assert lam0[-1] / bound > 3.5 and lam_c[-1] / bound < 5.2  # "a factor 3.5–5"
    rows = np.asarray(steering.A_MATRIX)
    cos = rows[0] @ rows[1] / np.linalg.norm(rows[0]) / np.linalg.norm(rows[1])
    assert abs(cos - (-0.956)) < 5e-4
    assert lam_c[-1] / lam_c[1] == pytest.approx(170, rel=0.05)  # "about 170"


# ---------------------------------------------------------------- drift
def test_orbit_drift_moves_setting_not_currents():
    shift = np.array([0.4, 0.2])  # mm, mrad per second
    plant = SteeringPlant(noise=False, drift=LinearDrift(shift))
    nominal = plant.optimum(t=0.0)
    drifted = plant.optimum(t=1.0)
    assert nominal.success and drifted.success
    # the optimal currents do not depend on z₀ (IPOPT tolerance, see above)
    assert abs(drifted.J - nominal.J) < 1e-7
    # the line of optimal settings moves by the min-norm preimage of −Δz₀
    du = np.linalg.pinv(5.0 * np.asarray(steering.A_MATRIX)) @ (-shift)
    line = plant.optimal_set(t=0.0)
    moved = steering.SteeringOptimalSet(
        line.theta + du, line.direction, -10.0, 10.0, line.J, line.h, True
    )
    assert moved.distance(drifted.theta) < 1e-6
    assert line.distance(drifted.theta) > 0.01
    # the centroid signal sees the drift directly
    y_t = plant.values(np.zeros(3), t=1.0)[2]["y"]
    assert y_t == pytest.approx(1.5 + 0.4, abs=1e-14)


# ---------------------------------------------------------------- noise
def test_noise_off_gives_exact_model():
    for plant in (SteeringPlant(noise=False), SteeringPlant(noise_Ib=0.0, noise_Ic=0.0)):
        pts = _random_settings(plant, 7)
        m, ex = plant.measure(pts), plant.exact(pts)
        np.testing.assert_array_equal(m.J, ex.J)
        np.testing.assert_array_equal(m.h, ex.h)
        assert plant.noise_J == 0 and not plant.noise_h.any()


def test_noise_reproducible_with_seed():
    pts = _random_settings(SteeringPlant(), 5)
    a = SteeringPlant(seed=7).measure(pts)
    b = SteeringPlant(seed=7).measure(pts)
    c = SteeringPlant(seed=8).measure(pts)
    np.testing.assert_array_equal(a.J, b.J)
    np.testing.assert_array_equal(a.h, b.h)
    np.testing.assert_array_equal(a.signals["I_c"], b.signals["I_c"])
    assert not np.array_equal(a.J, c.J)
    plant = SteeringPlant(seed=7)
    first = plant.measure(pts)
    plant.reset(seed=7)
    np.testing.assert_array_equal(plant.measure(pts).J, first.J)


@pytest.mark.parametrize("n_average", [1, 10])
def test_noise_statistics(n_average):
    """Averaged noise has σ/√N on J and w_h·σ_c/√N on h, zero mean, no correlation.

    M = 40,000 measurements: the relative standard error of a sample standard deviation
    is 1/√(2(M − 1)) = 0.35 %, so 2 % is 5.7 standard errors; the mean is checked to 5
    standard errors σ/√(N·M), the correlation to 5/√M = 0.025.
    """
    M = 40_000
    plant = SteeringPlant(n_average=n_average, seed=11)
    u = np.zeros(3)
    J0, h0, sig0 = plant.values(u)
    m = plant.measure(np.repeat(u[None, :], M, axis=0))
    s_J = 0.05 / math.sqrt(n_average)
    s_h = 10 * 0.02 / math.sqrt(n_average)
    assert np.std(m.J, ddof=1) == pytest.approx(s_J, rel=0.02)
    assert np.std(m.h[:, 0], ddof=1) == pytest.approx(s_h, rel=0.02)
    assert abs(np.mean(m.J) - J0) < 5 * s_J / math.sqrt(M)
    assert abs(np.mean(m.h[:, 0]) - h0[0]) < 5 * s_h / math.sqrt(M)
    assert abs(np.corrcoef(m.J, m.h[:, 0])[0, 1]) < 5 / math.sqrt(M)
    # J and h are computed from the same noisy currents the signals report
    np.testing.assert_array_equal(m.J, m.signals["I_b"])
    np.testing.assert_allclose(m.h[:, 0], 10 * (0.5 + m.signals["I_c"]), rtol=0, atol=1e-14)
    # the model internals stay noise-free
    np.testing.assert_array_equal(m.signals["y"], np.full(M, sig0["y"]))
    # the base class sees the equivalent per-sample levels
    assert plant.noise_J == 0.05 and plant.noise_h[0] == pytest.approx(0.2, rel=1e-15)


def test_default_is_noisy_with_paper_average():
    plant = SteeringPlant()
    assert (plant.noise_Ib, plant.noise_Ic, plant.n_average) == (0.05, 0.02, 10)


# ---------------------------------------------------------------- bad input
def test_bad_input_raises(exact_plant):
    with pytest.raises(NonFiniteError):
        exact_plant.measure(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(NonFiniteError):
        exact_plant.exact(np.array([[0.0, 0.0, np.inf]]))
    with pytest.raises(ShapeError):
        exact_plant.values(np.zeros(2))
    with pytest.raises(ShapeError):
        exact_plant.measure(np.zeros((2, 2, 3)))
    with pytest.raises(BoundsError):
        exact_plant.measure(np.array([1.2, 0.0, 0.0]))
    clipped = SteeringPlant(noise=False, out_of_bounds="clip")
    np.testing.assert_array_equal(
        clipped.measure(np.array([1.2, 0.0, 0.0])).J, clipped.exact(np.array([1.0, 0, 0])).J
    )
    with pytest.raises(ShapeError):
        SteeringPlant(noise=False, drift=LinearDrift([1.0])).values(np.zeros(3), t=1.0)


@pytest.mark.parametrize(
    "options",
    [
        {"noise_Ib": -0.01},
        {"noise_Ic": float("nan")},
        {"noise_Ib": "loud"},
        {"n_average": 0},
        {"n_average": 2.5},
        {"noise": "yes"},
        {"drift": 3.0},
    ],
)
def test_bad_options_raise(options):
    with pytest.raises(ParameterError):
        SteeringPlant(**options)


def test_unknown_option_raises_type_error():
    with pytest.raises(TypeError):
        SteeringPlant(noise_J=0.1)  # the per-sample levels are set through the currents


def test_optimal_set_failure_raises():
    """A drift that puts the orbit out of reach: IPOPT fails and optimal_set says so."""
    plant = SteeringPlant(noise=False, drift=LinearDrift([1e3, 0.0]))
    with pytest.raises(CBFTuneError):
        plant.optimal_set(t=1.0)


# ---------------------------------------------------------------- numpy baseline
def test_numpy_baseline_agrees(exact_plant):
    pts_all = np.vstack([_near_settings(25, seed=5), _random_settings(exact_plant, 5, seed=5)])
    for theta in pts_all:
        J, h = numpy_steering.values(theta)
        Jc, hc, _ = exact_plant.values(theta)
        assert isinstance(J, float) and h.shape == (1,)
        # same formula, different units (SI vs mm/mA): rounding only
        np.testing.assert_allclose(J, Jc, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(h, hc, rtol=1e-13, atol=1e-13)
        J2, h2, dJ, dh = numpy_steering.values_and_jacobian(theta)
        np.testing.assert_allclose(J2, J, rtol=1e-14, atol=0)  # batch vs single rounding
        np.testing.assert_allclose(h2, h, rtol=0, atol=1e-13)  # h = 10·(0.5 + I_c): absolute
        assert dJ.shape == (3,) and dh.shape == (1, 3)
        ex = exact_plant.exact(theta)
        # central differences with step 1e-5 (see test_gradients_match_central_differences)
        assert np.linalg.norm(dJ - ex.grad_J) <= 1e-6 * np.linalg.norm(ex.grad_J) + 1e-12
        assert np.linalg.norm(dh - ex.grad_h) <= 1e-6 * np.linalg.norm(ex.grad_h) + 1e-12
    i_b, i_c = numpy_steering.currents(np.zeros(3))
    assert abs(i_b - (-1.297)) < SHEET_ATOL and abs(i_c - (-0.329)) < SHEET_ATOL
    with pytest.raises(ValueError):
        numpy_steering.values(np.zeros(4))


def test_kick_per_unit_is_a_change_of_units():
    """kick_per_unit = 1 is the data-sheet plant in 1-mrad knob units: same physics at the
    same kick, gradients scaled by the unit ratio (rounding only: 1e-12)."""
    five, one = SteeringPlant(noise=False), SteeringPlant(noise=False, kick_per_unit=1.0)
    np.testing.assert_allclose(one.upper, five.upper * 5.0)
    assert one.knobs[0].scale == 1.0 and five.knobs[0].scale == 5.0
    u5 = np.array([0.1, -0.2, 0.15])
    a, b = five.exact(u5), one.exact(u5 * 5.0)
    np.testing.assert_allclose(b.J, a.J, rtol=1e-12)
    np.testing.assert_allclose(b.grad_J, a.grad_J / 5.0, rtol=1e-12, atol=1e-15)
    check_plant(one)

"""Tests of the LEBT surrogate (plants/lebt.py).

Numbers quoted in the comments as "measured" were measured with this code (see the module
docstring of plants.lebt, "Checks") and justify tolerances only; expected values come from
the data sheet, closed forms, cvodes or the independent numpy baseline
(``comparisons/baselines/numpy_lebt.py``). Every tolerance says where it comes from. Variant
plants (other step, zero current, …) run in CasADi's virtual machine (built with
``CBF_TUNE_JIT=0``) so that a cold cache compiles only the default model; the compiled and
virtual-machine paths are checked to agree.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os

import casadi as ca
import cbf_tune.plants.lebt as lebt
import cbf_tune.plants.lebt_lattice as lattice
import numpy as np
import pytest
from cbf_tune.comparisons.baselines import numpy_lebt
from cbf_tune.plants.lebt import FIXED_QUADS, LEBTPlant

from cbf_tune.errors import (
    BoundsError,
    NonFiniteError,
    ParameterError,
    ShapeError,
    UnknownNameError,
)
from cbf_tune.plant_api.conformance import check_plant

TESTED_PLANTS = ("lebt",)  # claimed for tests/test_plants_registry.py

ZERO_FIXED = dict.fromkeys(FIXED_QUADS, 0.0)
N_P = 9  # drift parameters: current scale, f before/after TBEM04, six knob offsets


@pytest.fixture(scope="module")
def plant() -> LEBTPlant:
    return LEBTPlant()


@contextlib.contextmanager
def _jit_off():
    old = os.environ.get("CBF_TUNE_JIT")
    os.environ["CBF_TUNE_JIT"] = "0"
    try:
        yield
    finally:
        if old is None:
            del os.environ["CBF_TUNE_JIT"]
        else:
            os.environ["CBF_TUNE_JIT"] = old


def _vm_plant(**options) -> LEBTPlant:
    """A plant whose graphs run in the virtual machine (the model key records it)."""
    with _jit_off():
        p = LEBTPlant(**options)
        p._graphs()  # build now, while compiling is off
    return p


def _offsets(current_scale: float = 1.0, knob_offsets: np.ndarray | None = None):
    """A drift callable that sets the current scale and knob offsets (t-independent)."""
    off = np.zeros(N_P)
    off[0] = current_scale - 1.0
    if knob_offsets is not None:
        off[3:] = knob_offsets
    return lambda t: off


def _random_settings(plant: LEBTPlant, count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return plant.lower + (plant.upper - plant.lower) * rng.random((count, plant.n))


# --------------------------------------------------------------------------- constants
def test_constants_match_the_data_sheet():
    # data sheet: Bρ = 0.12523 T·m, βγ = 0.039970, K ≈ 1.50e-5, total length 6.69 m; the
    # data sheet rounds to the digits compared here
    assert pytest.approx(0.12523, abs=5e-6) == lebt.BRHO
    assert pytest.approx(0.039970, abs=5e-7) == lattice.BETA_GAMMA
    assert pytest.approx(1.50e-5, rel=5e-3) == lebt.PERVEANCE
    assert pytest.approx(6.69, abs=5e-3) == lattice.LINE_LENGTH
    # knob scale converts the default setting back to the stored gradient exactly
    for k, g in zip(LEBTPlant.knobs, lattice.TUNED_GRADIENTS):
        assert k.default * k.scale == pytest.approx(g, rel=1e-14)
        assert k.lower == pytest.approx(k.default - 0.15 * abs(k.default), rel=1e-14)
        assert k.upper == pytest.approx(k.default + 0.15 * abs(k.default), rel=1e-14)


def test_es_defaults_keys_and_warmup():
    keys = {"dt", "a", "k", "omega_f", "omegas", "c", "m_plus", "warmup_steps", "steps"}
    d = LEBTPlant.es_defaults
    assert set(d) == keys
    assert (d["dt"], d["a"], d["k"], d["omega_f"], d["c"], d["m_plus"]) == (
        0.005,
        0.1,
        0.05,
        10.0,
        1.0,
        1e4,
    )
    assert tuple(d["omegas"]) == (5.0, 7.0, 11.0, 13.0, 17.0, 19.0)
    slowest_period_steps = 2 * np.pi / 5.0 / d["dt"]  # 251.3 steps
    assert 1 <= d["warmup_steps"] / slowest_period_steps <= 3


# --------------------------------------------------------------------------- interface
def test_conformance(plant):
    # check_plant's own tolerances: gradients within rtol 1e-6 of central differences
    report = check_plant(plant)
    assert report.ok, str(report)


def test_compiled_equals_uncompiled(plant):
    if not plant.is_compiled:
        pytest.skip("no C compiler (or CBF_TUNE_JIT=0): only the virtual machine runs here")
    vm = _vm_plant()
    X = _random_settings(plant, 4, seed=11)
    a, b = plant.exact(X), vm.exact(X)
    # same graph, same IEEE operations (compiled with -ffp-contract=off): agreement to a few
    # ulp of the ~700-step recursion; 1e-12 leaves room for libm's exp/log differences
    np.testing.assert_allclose(a.J, b.J, rtol=1e-12)
    np.testing.assert_allclose(a.h, b.h, rtol=1e-12)
    np.testing.assert_allclose(a.grad_J, b.grad_J, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(a.grad_h, b.grad_h, rtol=1e-10, atol=1e-13)
    ea, eb = plant.envelope(X[0]), vm.envelope(X[0])
    np.testing.assert_allclose(ea.sigma_x, eb.sigma_x, rtol=1e-12)


def test_sensitivities_equal_casadi_ad(plant):
    # the forward-sensitivity Jacobian (the plant's _build_jacobian, used by exact) must be
    # CasADi's reverse-mode AD of the same discrete map (built here from the symbolic
    # graph); both are exact, so only rounding of the two operation orders separates
    # them: 1e-9 relative is generous
    import casadi as ca

    th, p, J, h = plant._graphs()["sym"]
    ad = ca.Function("lebt_ad", [th, p], [J, h, ca.jacobian(J, th), ca.jacobian(h, th), J])
    for theta in _random_settings(plant, 3, seed=5):
        ex = plant.exact(theta)
        _, _, dJ, dh, _ = ad(theta, plant.drift_nominal)
        np.testing.assert_allclose(ex.grad_J, np.array(dJ).ravel(), rtol=1e-9)
        np.testing.assert_allclose(ex.grad_h, np.array(dh), rtol=1e-9, atol=1e-12)


def test_gradients_match_central_differences(plant):
    # step δ = 1e-4 DVM: truncation ~ δ²·|J'''| ≲ 1e-10 and J's rounding noise (5e-15
    # relative, measured) over δ ≈ 1e-10, far below the 1e-6 relative error asked for
    # (measured ~5e-9)
    delta = 1e-4
    pts = _random_settings(plant, 6, seed=3)
    for theta in pts:
        ex = plant.exact(theta)
        stencil = np.repeat(theta[None, :], 2 * plant.n, axis=0)
        for j in range(plant.n):
            stencil[2 * j, j] += delta
            stencil[2 * j + 1, j] -= delta
        J, h, _ = plant.values(stencil)
        dJ = (J[0::2] - J[1::2]) / (2 * delta)
        dh = (h[0::2, 0] - h[1::2, 0]) / (2 * delta)
        assert np.linalg.norm(ex.grad_J - dJ) <= 1e-6 * np.linalg.norm(ex.grad_J)
        assert np.linalg.norm(ex.grad_h[0] - dh) <= 1e-6 * np.linalg.norm(ex.grad_h[0])


def test_bad_input_raises_library_errors(plant):
    bad = plant.default
    bad[2] = np.nan
    with pytest.raises(NonFiniteError):
        plant.values(bad)
    with pytest.raises(ShapeError):
        plant.exact(np.zeros(5))
    far = plant.default
    far[4] = plant.upper[4] + 1.0
    with pytest.raises(BoundsError):
        plant.measure(far)
    clipped = LEBTPlant(out_of_bounds="clip")
    np.testing.assert_array_equal(
        clipped.values(far)[1], plant.values(np.minimum(far, plant.upper))[1]
    )
    with pytest.raises(ParameterError):
        LEBTPlant(current=-1.0)
    with pytest.raises(ParameterError):
        LEBTPlant(step=0.0)
    with pytest.raises(ParameterError):
        LEBTPlant(station_spacing=-0.2)
    with pytest.raises(UnknownNameError):
        LEBTPlant(fixed_gradients={"TBQL005V01": 0.0})  # a knob, not a fixed quad
    with pytest.raises(ParameterError):
        LEBTPlant(noise_J=-1.0)


def test_noise_reproducible_with_seed():
    noisy = LEBTPlant(noise_J=0.01, noise_h=0.2, seed=42)
    x = noisy.default
    a = [noisy.measure(x) for _ in range(3)]
    noisy.reset(seed=42)
    b = [noisy.measure(x) for _ in range(3)]
    for m1, m2 in zip(a, b):
        assert m1.J == m2.J and np.array_equal(m1.h, m2.h)
    assert a[0].J != a[1].J  # fresh noise on every call
    other = LEBTPlant(noise_J=0.01, noise_h=0.2, seed=43).measure(x)
    assert other.J != a[0].J
    # the noise is zero-mean: 4000 samples of σ = 0.01 average to within 5σ/√4000 = 8e-4
    many = noisy.measure(np.repeat(x[None, :], 4000, axis=0))
    J0 = noisy.exact(x).J
    assert abs(many.J.mean() - J0) < 5 * 0.01 / np.sqrt(4000)


# --------------------------------------------------------------------------- physics
def test_transmission_between_zero_and_one(plant):
    X = np.vstack([_random_settings(plant, 200, seed=9), plant.lower, plant.upper])
    _, _, sig = plant.values(X)
    for key in ("b", "b_pipe", "b_TDBA01", "b_DTL"):
        assert np.all(sig[key] > 0.0) and np.all(sig[key] <= 1.0), key
    np.testing.assert_allclose(sig["b"], sig["b_pipe"] * sig["b_TDBA01"] * sig["b_DTL"], rtol=1e-13)
    # the formula itself: T → 1 for a tiny beam, → 0 for a huge one, monotone in between
    assert lebt.transmission(1e-4, 1e-4, 0.01) == pytest.approx(1.0, abs=1e-15)
    sizes = np.geomspace(1e-4, 1.0, 50)
    T = lebt.transmission(sizes, sizes, 0.01)
    assert np.all(np.diff(T) <= 0) and T[-1] < 1e-3


def test_zero_current_no_quads_follows_drift_formula():
    th0 = LEBTPlant.knobs
    default = np.array([k.default for k in th0])
    p = _vm_plant(current=0.0, fixed_gradients=ZERO_FIXED, drift=_offsets(1.0, -default))
    env = p.envelope(p.default)
    s = env.s
    for sig, (a, b, e) in (
        (env.sigma_x, (lattice.ALPHA_X, lattice.BETA_X, lattice.EMIT_X)),
        (env.sigma_y, (lattice.ALPHA_Y, lattice.BETA_Y, lattice.EMIT_Y)),
    ):
        # σ(s)² = σ₀₀ + 2σ₀₁ s + σ₁₁ s² with σ₀₀ = βε, σ₀₁ = −αε, σ₁₁ = γε
        exact = b * e - 2 * a * e * s + (1 + a * a) / b * e * s * s
        # without space charge the integrating-factor RK4 step is the exact drift map, so only
        # rounding over ~700 steps remains (measured 1.6e-14): 1e-12
        np.testing.assert_allclose(sig**2, exact, rtol=1e-12)


def _thick_quad(k: float, L: float) -> np.ndarray:
    """Data sheet's thick-quad matrix, smooth through k = 0 (series in u = k L²)."""
    u = k * L * L
    # |u| ≤ 0.5 here: 12 terms reach machine precision
    C = sum((-u) ** n / math.factorial(2 * n) for n in range(12))
    S = L * sum((-u) ** n / math.factorial(2 * n + 1) for n in range(12))
    return np.array([[C, S], [-k * S, C]])


def test_zero_current_matches_beam_matrix_transport():
    # without space charge the rms envelope equation is exactly linear beam-matrix transport
    # Σ₁ = R Σ₀ Rᵀ, which the model's step reproduces exactly (per 1 cm step instead of per
    # element here): rounding only, 1e-11
    p = _vm_plant(current=0.0)
    env = p.envelope(p.default)
    grads = dict(FIXED_QUADS)
    grads.update(zip(lebt.CHANNELS, lattice.TUNED_GRADIENTS))
    out = []
    for a, b, e in (
        (lattice.ALPHA_X, lattice.BETA_X, lattice.EMIT_X),
        (lattice.ALPHA_Y, lattice.BETA_Y, lattice.EMIT_Y),
    ):
        out.append(e * np.array([[b, -a], [-a, (1 + a * a) / b]]))
    Sx, Sy = out
    for el in lebt.LATTICE:
        if el.length == 0.0:
            continue
        kx = -grads[el.name] / lebt.BRHO if el.kind == "quad" else 0.0
        Rx, Ry = _thick_quad(kx, el.length), _thick_quad(-kx, el.length)
        Sx, Sy = Rx @ Sx @ Rx.T, Ry @ Sy @ Ry.T
    assert env.sigma_x[-1] ** 2 == pytest.approx(Sx[0, 0], rel=1e-11)
    assert env.sigma_y[-1] ** 2 == pytest.approx(Sy[0, 0], rel=1e-11)


def test_focusing_in_x_defocuses_y_and_sign_for_negative_ions():
    default = np.array([k.default for k in LEBTPlant.knobs])
    j = lebt.CHANNELS.index("TBQL005V03")
    base_off = -default.copy()

    def env_with(gradient: float):
        off = base_off.copy()
        off[j] += gradient / lebt.DVM_TO_T_PER_M
        p = _vm_plant(current=0.0, fixed_gradients=ZERO_FIXED, drift=_offsets(1.0, off))
        return p.envelope(p.default)

    # ±1 T/m: |k| = 8 m⁻², focal length 1/(|k| L) = 1.2 m, so over the first 0.3 m after the
    # quad the focused plane is still shrinking relative to the drift
    drift, neg, pos = env_with(0.0), env_with(-1.0), env_with(+1.0)
    exit_s = next(e[2] for e in drift.elements if e[0] == "TBQL005V03")
    after = (drift.s > exit_s + 1e-9) & (drift.s < exit_s + 0.3)
    # for H⁻, k_x = −G/Bρ: a negative magnet gradient focuses x and defocuses y …
    assert np.all(neg.sigma_x[after] < drift.sigma_x[after])
    assert np.all(neg.sigma_y[after] > drift.sigma_y[after])
    # … and the stored positive polarity does the opposite
    assert np.all(pos.sigma_x[after] > drift.sigma_x[after])
    assert np.all(pos.sigma_y[after] < drift.sigma_y[after])
    # upstream of the quad nothing changes
    before = drift.s < exit_s - 0.1034 - 1e-9
    np.testing.assert_array_equal(neg.sigma_x[before], drift.sigma_x[before])


def test_more_current_gives_larger_envelope():
    default = np.array([k.default for k in LEBTPlant.knobs])
    envs = []
    for scale in (0.0, 1.0, 1.5):
        p = _vm_plant(fixed_gradients=ZERO_FIXED, drift=_offsets(scale, -default))
        envs.append(p.envelope(p.default))
    # space charge only defocuses: with the quads off, every point downstream is larger
    for lo, hi in itertools.pairwise(envs):
        assert np.all(hi.sigma_x[1:] > lo.sigma_x[1:])
        assert np.all(hi.sigma_y[1:] > lo.sigma_y[1:])
    # with the nominal optics, more current still widens the beam on average and lowers b
    nominal = LEBTPlant()
    hot = LEBTPlant(drift=_offsets(1.5))
    e0, e1 = nominal.envelope(nominal.default), hot.envelope(hot.default)
    assert e1.sigma_x.mean() > e0.sigma_x.mean() and e1.sigma_y.mean() > e0.sigma_y.mean()
    assert hot.values(hot.default)[2]["b"] < nominal.values(nominal.default)[2]["b"]


def test_drift_offsets_shift_the_applied_setting(plant):
    delta = np.array([0.1, -0.2, 0.3, 0.0, -0.1, 0.05])
    shifted = LEBTPlant(drift=_offsets(1.0, delta))
    x = plant.default
    # the offset enters as θ + δ in one graph: equal to rounding
    np.testing.assert_allclose(shifted.values(x)[0], plant.values(x + delta)[0], rtol=1e-13)
    np.testing.assert_allclose(shifted.exact(x).grad_J, plant.exact(x + delta).grad_J, rtol=1e-12)


def test_envelope_and_elements(plant):
    env = plant.envelope(plant.default)
    assert env.s[0] == 0.0 and env.s[-1] == pytest.approx(lattice.LINE_LENGTH, abs=1e-12)
    assert np.all(np.diff(env.s) > 0) and np.max(np.diff(env.s)) <= 0.01 + 1e-12
    assert env.sigma_x.shape == env.s.shape == env.aperture.shape
    # 10 mm at TDBA01 and at the DTL entrance, 25.4 mm elsewhere
    assert env.aperture[-1] == 0.010 and np.sum(env.aperture == 0.010) == 2
    assert set(np.unique(env.aperture)) == {0.010, 0.0254}
    quads = [e for e in env.elements if e[3] == "quad"]
    assert len(quads) == 12 and all(e[2] > e[1] for e in quads)
    # the envelope ends where J is read
    _, _, sig = plant.values(plant.default)
    assert env.sigma_x[-1] * 1e3 == pytest.approx(sig["sigma_x"], rel=1e-13)
    # batched envelopes
    eb = plant.envelope(_random_settings(plant, 3, seed=1))
    assert eb.sigma_y.shape == (3, env.s.shape[0])


def test_stations(plant):
    st = plant.stations
    names = [s[0] for s in st]
    assert names[-1] == "DTL" and "TDBA01" in names
    pipe = [s for s in st if s[0].startswith("pipe")]
    assert len(pipe) == 33  # 0.2, 0.4, …, 6.6 m
    np.testing.assert_allclose([s[1] for s in pipe], 0.2 * np.arange(1, 34), atol=1e-12)
    # TDBA01 at the exit of TDDR01: the sum of the element lengths up to there in the numpy
    # baseline's own copy of the HPSim lattice (typed in independently); the same additions
    # in a possibly different order: 1e-12 m
    s_tdba01 = sum(L for L, _, _ in numpy_lebt._LINE[: numpy_lebt._TDBA01_AFTER + 1])
    assert dict((s[0], s[1]) for s in st)["TDBA01"] == pytest.approx(s_tdba01, abs=1e-12)
    assert abs(s_tdba01 - 4.5738) < 5e-5  # the module docstring's 4 decimals


# --------------------------------------------------------------------------- accuracy
def test_step_halving():
    # fourth order: halving the step cuts the error ~16×. Measured at the default: J changes
    # by 1.0e-8 (2 cm → 1 cm) and 5.2e-10 (1 cm → 5 mm) relative, order 4.3, so the 1 cm
    # model is within ~6e-10 of the converged J; h alike (6e-10)
    vals = []
    for step in (0.02, 0.01, 0.005):
        p = _vm_plant(step=step)
        J, h, _ = p.values(p.default)
        vals.append((J, h[0]))
    (J1, _), (J2, h2), (J3, h3) = vals
    assert abs(J2 - J3) / J3 < 1e-8 and abs(h2 - h3) < 1e-8
    order = np.log2(abs(J1 - J2) / abs(J2 - J3))
    assert 3.5 < order < 5.0


def test_tight_waists_stay_accurate(plant):
    # why the integrating-factor form: some in-bounds settings make waists of ~0.1 mm, whose
    # length β* = σ*²/ε ≈ 2 mm is not resolved by 1 cm steps of σ'' = … + ε²/σ³. The
    # model stays finite and agrees with a 4× finer grid there (measured ≤ 7e-5 relative
    # over 400 random settings; 1e-3 here leaves margin for other seeds)
    X = _random_settings(plant, 64, seed=4)
    env = plant.envelope(X)
    tight = np.argmin(np.minimum(env.sigma_x.min(axis=1), env.sigma_y.min(axis=1)))
    assert min(env.sigma_x[tight].min(), env.sigma_y[tight].min()) < 0.2e-3
    fine = _vm_plant(step=0.0025)
    J, _, _ = plant.values(X[tight])
    Jf, _, _ = fine.values(X[tight])
    assert np.isfinite(J) and pytest.approx(Jf, rel=1e-3) == J


def _cvodes_J_h(plant: LEBTPlant, theta: np.ndarray) -> tuple[float, float]:
    """J, h by CasADi's cvodes at tight tolerance, restarted where k, c change or at stations."""
    g = plant.grid
    x = ca.SX.sym("x", 4)
    q = ca.SX.sym("q", 3)  # k_x, c, length
    sc = q[1] / (x[0] + x[2])
    ode = q[2] * ca.vertcat(
        x[1],
        -q[0] * x[0] + sc + lattice.EMIT_X**2 / x[0] ** 3,
        x[3],
        q[0] * x[2] + sc + lattice.EMIT_Y**2 / x[2] ** 3,
    )
    integ = ca.integrator(
        "lebt_cvodes",
        "cvodes",
        {"x": x, "p": q, "ode": ode},
        0.0,
        1.0,
        {"abstol": 1e-16, "reltol": 1e-12},
    )
    k = np.where(
        g.quad >= 0, -lebt.DVM_TO_T_PER_M * theta[np.maximum(g.quad, 0)] / lebt.BRHO, g.kfix
    )
    c = (
        np.where(g.region == 0, lattice.F_BEFORE_TBEM04, lattice.F_AFTER_TBEM04)
        * plant.perveance
        / 2
    )
    station_nodes = {i: r for _, i, r in g.stations}
    state = lebt.initial_envelope()
    b, i, N = 1.0, 0, g.h.shape[0]
    while i < N:
        j = i + 1
        while j < N and k[j] == k[i] and c[j] == c[i] and j not in station_nodes:
            j += 1
        state = np.array(integ(x0=state, p=[k[i], c[i], g.h[i:j].sum()])["xf"]).ravel()
        if j in station_nodes:
            b *= lebt.transmission(state[0], state[2], station_nodes[j])
        i = j
    J = lattice.W_J * ((100 * state[0]) ** 2 + (100 * state[2]) ** 2)
    return J, lattice.W_H * (b - lattice.B_MIN)


def test_agrees_with_cvodes(plant):
    for theta in (plant.default, _random_settings(plant, 1, seed=21)[0]):
        Jc, hc = _cvodes_J_h(plant, theta)
        J, h, _ = plant.values(theta)
        # cvodes (reltol 1e-12) integrates the envelope form; the model the moment form with
        # 1 cm integrating-factor RK4 steps: measured ≤ 4e-9 relative in J and ≤ 1.2e-8 in
        # h, about the 1 cm truncation error (test_step_halving); 5e-8 / 5e-8 leave 4–10×
        assert pytest.approx(Jc, rel=5e-8) == J
        assert h[0] == pytest.approx(hc, abs=5e-8)


def test_agrees_with_numpy_baseline(plant):
    np.testing.assert_allclose(numpy_lebt.DEFAULT, plant.default, rtol=1e-15)
    for theta in (plant.default, *_random_settings(plant, 2, seed=8)):
        Jb, hb = numpy_lebt.values(theta)
        J, h, _ = plant.values(theta)
        # independent code, adaptive DOP853 (rtol 1e-11) on the envelope form: measured
        # ≤ 4e-9 relative in J and ≤ 8.4e-9 in h (truncation of both integrators)
        assert pytest.approx(Jb, rel=5e-8) == J
        assert h[0] == pytest.approx(hb[0], abs=1e-7)
    Jb, hb, dJb, dhb = numpy_lebt.values_and_jacobian(plant.default)
    ex = plant.exact(plant.default)
    # central differences (step 1e-3 DVM) of a 1e-11-accurate integration carry ~1e-8
    # relative noise; measured 4.5e-9 (∇J) and 9.3e-9 (∇h): 1e-6
    assert np.linalg.norm(ex.grad_J - dJb) <= 1e-6 * np.linalg.norm(dJb)
    assert np.linalg.norm(ex.grad_h - dhb) <= 1e-6 * np.linalg.norm(dhb)


# --------------------------------------------------------------------------- the story
def test_story_nominal_transmission(plant):
    # data sheet: nominal b ≈ 0.93; this surrogate gives 0.92128 with 0.2 m pipe stations
    _, h, sig = plant.values(plant.default)
    assert 0.91 < sig["b"] < 0.94
    assert h[0] > 0
    # the DTL-entrance spot against the numpy baseline's DOP853 envelope (rtol 1e-11):
    # both integrators' truncation, measured 1.1e-9 relative (J ∝ σ² agrees to 4e-9): 5e-8
    _, sx, sy = numpy_lebt.envelope(plant.default)
    assert sig["sigma_x"] == pytest.approx(1e3 * sx[-1], rel=5e-8)
    assert sig["sigma_y"] == pytest.approx(1e3 * sy[-1], rel=5e-8)
    # the module docstring's 1.435 × 0.683 mm rms (3 decimals), checked against the baseline
    assert abs(1e3 * sx[-1] - 1.435) < 5e-4 and abs(1e3 * sy[-1] - 0.683) < 5e-4


def test_story_random_detuning_quarter_unsafe(plant):
    # data sheet: with ±10 % random detuning about a quarter of the starts are unsafe;
    # measured 24.1 % of 2000 (24.1–26.1 % over four draws, binomial σ ≈ 1 %): the band
    # is "about a quarter"
    X = plant.random_starts(2000, rng=0, spread=0.1)
    assert np.all(np.abs(X / plant.default - 1) <= 0.1 + 1e-12)
    _, h, _ = plant.values(X)
    assert 0.2 < np.mean(h[:, 0] < 0) < 0.32


def test_story_minimizing_J_alone_loses_beam(plant):
    J0, _, _ = plant.values(plant.default)
    unc = plant.optimum(constrained=False)
    assert unc.success
    _, _, sig = plant.values(np.clip(unc.theta, plant.lower, plant.upper))
    # measured: J 1.263 → 0.5083 with b = 0.7277 (27 % lost), four knobs on their bounds
    assert unc.J < 0.5 * J0
    assert sig["b"] < 0.80
    con = plant.optimum(constrained=True)
    assert con.success
    # measured: J = 0.5259 with b = 0.8000 on the barrier (IPOPT tol 1e-10 → |h| ≲ 1e-6)
    assert con.h[0] > -1e-5
    assert unc.J < con.J < J0
    assert abs(con.h[0]) < 1e-4  # the optimum lies on the barrier, not inside

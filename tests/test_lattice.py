"""The lattice → plant builder (cbf_tune.lattice), without Cheetah.

The Cheetah cross-check is tests/test_lattice_cheetah.py (the cheetah extra, in .ci/run).
"""

from __future__ import annotations

import math
import shutil
import sys

import numpy as np
import pytest
from cbf_tune.plants.ares_ea import LATTICE_FILE as EA_FILE
from cbf_tune.plants.prad import PRadPlant
from cbf_tune.plants.prad_lattice import PRadLatticePlant
from lattice_cases import random_plant
from scipy.integrate import solve_ivp

from cbf_tune import LinearDrift, check_plant, make_plant
from cbf_tune.errors import ConfigError, ParameterError, PlantError
from cbf_tune.lattice import (
    Beam,
    Dipole,
    Drift,
    HorizontalCorrector,
    Lattice,
    Quadrupole,
    VerticalCorrector,
    load_spec,
    track,
)
from cbf_tune.lattice.elements import focusing_series, series_terms
from cbf_tune.lattice.expressions import evaluate

#: Plants this module tests (tests/test_plants_registry.py checks every plant has one).
TESTED_PLANTS = ["prad_lattice", "ares_ea", "lattice"]


# ------------------------------------------------------------------ pRad equality
@pytest.fixture(scope="module")
def prad_pair():
    return PRadLatticePlant(), PRadPlant()


def test_prad_lattice_equals_the_prad_plant(prad_pair):
    """The pRad line rebuilt from its lattice file is today's pRad plant.

    Tolerance: the two graphs apply the same products over 275 slices in another order (a
    6×6 sparse R Σ Rᵀ here, three hand-expanded recurrences there); the 2.5 cm spot is a
    small difference of much larger intermediate sizes, so rounding grows to ~3e-13 of J's
    scale (measured: J 3.0e-13, ∇J 1.5e-11 relative to the batch's largest, h 5e-15). 1e-9
    relative leaves room for other compilers and fails any physics difference (a 1e-6
    relative change of one gradient moves J by ≥ 1e-7 relative).
    """
    a, b = prad_pair
    th = b.random_starts(300, rng=0)
    ea, eb = a.exact(th), b.exact(th)
    assert np.abs(ea.J - eb.J).max() <= 1e-9 * np.abs(eb.J).max()
    assert np.abs(ea.h - eb.h).max() <= 1e-9
    assert np.abs(ea.grad_J - eb.grad_J).max() <= 1e-9 * np.abs(eb.grad_J).max()
    assert np.abs(ea.grad_h - eb.grad_h).max() <= 1e-9 * np.abs(eb.grad_h).max()
    for k, v in eb.signals.items():
        assert np.abs(ea.signals[k] - v).max() <= 1e-9 * max(np.abs(v).max(), 1e-3), k
    assert a.knobs == b.knobs and a.es_defaults == b.es_defaults
    assert a.cost.unit == b.cost.unit and a.safety[0].name == b.safety[0].name
    # the paper's starts are the same draws, bit for bit
    np.testing.assert_array_equal(a.random_starts(64, rng=5), b.random_starts(64, rng=5))
    # and the envelope (same 275 samples and the pipe radius)
    x = th[3]
    va, vb = a.envelope(x), b.envelope(x)
    np.testing.assert_allclose(va.s, vb.s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(va.sigma_x, vb.sigma_x, rtol=1e-10)
    np.testing.assert_allclose(va.aperture, vb.aperture)


def test_prad_lattice_drift_parameters_are_the_prad_plants():
    """d_<knob> and beam_scale drift J and h exactly as PRadPlant's dG_<quad> and beam_scale."""
    rate = [0.02, -0.01, 0.005, 0.01, 0.03]
    a = PRadLatticePlant(drift=LinearDrift(rate))
    b = PRadPlant(drift=LinearDrift(rate))
    th = b.random_starts(20, rng=2)
    for t in (0.0, 3.0):
        ea, eb = a.exact(th, t=t), b.exact(th, t=t)
        assert np.abs(ea.J - eb.J).max() <= 1e-9 * np.abs(eb.J).max()  # as above
        assert np.abs(ea.h - eb.h).max() <= 1e-9
    assert [d.name for d in a.drift_info][-1] == "beam_scale"


# ------------------------------------------------------------------ the elements
def test_focusing_series_is_cos_and_cosh():
    """C, S, D equal cos, sin/√K, (1 − cos)/K (and the cosh forms) to rounding, through K = 0."""
    ell = 0.3
    for K in (-20.0, -1.0, -1e-12, 0.0, 1e-12, 2.0, 11.0):
        C, S, D = focusing_series(K, ell, series_terms(abs(K) * ell**2))
        r = math.sqrt(abs(K))
        if K > 0:
            c, s, d = math.cos(r * ell), math.sin(r * ell) / r, 2 * math.sin(r * ell / 2) ** 2 / K
        elif K < 0:
            c, s, d = (
                math.cosh(r * ell),
                math.sinh(r * ell) / r,
                2 * math.sinh(r * ell / 2) ** 2 / -K,
            )
        else:
            c, s, d = 1.0, ell, ell**2 / 2
        # a few ulp (the references are the stable forms, D = 2 sin²(√K ℓ/2)/K)
        assert pytest.approx(c, rel=1e-15, abs=0) == C
        assert pytest.approx(s, rel=1e-15, abs=0) == S
        assert pytest.approx(d, rel=1e-14, abs=0) == D


def _transfer(lattice, beam_mu):
    """Track a unit beam's centroid through a lattice (numbers, no knobs)."""
    import casadi as ca

    beam = Beam(energy=1e9, species="electron", mu=beam_mu, cov=np.eye(5) * 1e-12)
    tr = track(lattice, beam, {}, slice_length=0.05)
    mu, cov = tr.at["end"]
    return np.array(ca.DM(mu)).ravel(), np.array(ca.DM(cov))


def test_sector_bend_dispersion_and_correctors():
    """A sector bend's closed form (R₁₁ = cos θ, R₁₂ = ρ sin θ, R₁₆ = ρ(1 − cos θ)/β) and the
    correctors' kicks at the exit."""
    rho, theta = 2.0, 0.2
    mu, _ = _transfer(Lattice((Dipole("B", rho * theta, angle=theta),)), [1e-3, 0, 0, 0, 0])
    assert mu[0] == pytest.approx(1e-3 * math.cos(theta), rel=1e-13)
    assert mu[1] == pytest.approx(-1e-3 * math.sin(theta) / rho, rel=1e-13)
    beta = Beam(energy=1e9).optics.beta
    mu, _ = _transfer(Lattice((Dipole("B", rho * theta, angle=theta),)), [0, 0, 0, 0, 1e-3])
    assert mu[0] == pytest.approx(1e-3 * rho * (1 - math.cos(theta)) / beta, rel=1e-12)
    assert mu[1] == pytest.approx(1e-3 * math.sin(theta) / beta, rel=1e-12)
    # kick at the exit, then a drift: x = L·angle; y untouched
    lat = Lattice((HorizontalCorrector("H", 0.1, angle=1e-3), Drift("D", 2.0)))
    mu, _ = _transfer(lat, np.zeros(5))
    assert mu[0] == pytest.approx(2e-3, rel=1e-14) and mu[2] == 0
    lat = Lattice((VerticalCorrector("V", 0.1, angle=-1e-3), Drift("D", 1.0)))
    mu, _ = _transfer(lat, np.zeros(5))
    assert mu[2] == pytest.approx(-1e-3, rel=1e-14) and mu[0] == 0


def test_misaligned_quadrupole_steers_the_centroid():
    """A quad offset by dx kicks a centred beam by k1·L·dx (thin-lens limit of T R T⁻¹)."""
    k1, L, dx = 2.0, 0.01, 1e-4
    mu, _ = _transfer(Lattice((Quadrupole("Q", L, k1=k1, misalignment=(dx, 0.0)),)), np.zeros(5))
    # thick: px = dx·√k sin(√k L) → k L dx (1 − k L²/6); exact to the series
    r = math.sqrt(k1)
    assert mu[1] == pytest.approx(dx * r * math.sin(r * L), rel=1e-12)


def test_space_charge_matches_the_rms_envelope_equation():
    """A drift with current: σ'' = K/(2(σx+σy)) + ε²/σ³ (the LEBT plant's equation, k = 0)."""
    beam = Beam.from_parameters(
        energy=939.294e6 + 0.75e6,
        species="h-",
        sigma_x=2e-3,
        sigma_px=1e-3,
        sigma_y=1.5e-3,
        sigma_py=2e-3,
        cov_xpx=-1e-6,
        current=0.015,
    )
    L = 1.0
    lat = Lattice((Drift("D", L),))
    tr = track(lat, beam, {}, slice_length=0.005)
    import casadi as ca

    _, cov = tr.at["end"]
    cov = np.array(ca.DM(cov))
    from cbf_tune.lattice.transport import _perveance

    K = _perveance(beam)
    c0 = beam.cov
    ex2 = c0[0, 0] * c0[1, 1] - c0[0, 1] ** 2
    ey2 = c0[2, 2] * c0[3, 3] - c0[2, 3] ** 2

    def rhs(s, z):
        sx, dsx, sy, dsy = z
        return [
            dsx,
            K / (2 * (sx + sy)) + ex2 / sx**3,
            dsy,
            K / (2 * (sx + sy)) + ey2 / sy**3,
        ]

    z0 = [
        math.sqrt(c0[0, 0]),
        c0[0, 1] / math.sqrt(c0[0, 0]),
        math.sqrt(c0[2, 2]),
        c0[2, 3] / math.sqrt(c0[2, 2]),
    ]
    sol = solve_ivp(rhs, (0, L), z0, rtol=1e-12, atol=1e-15)
    sx, sy = math.sqrt(cov[0, 0]), math.sqrt(cov[2, 2])
    # Strang splitting, second order in the slice: 5 mm slices leave 1.4e-7 (x) and 1.3e-6 (y)
    # relative (measured; 5.4e-7 and 5.1e-6 at 1 cm, 3.4e-8 and 3.2e-7 at 2.5 mm: ×4 per
    # halving). 5e-6 holds 4× that; a wrong perveance (K is 1.4995e-5 here, the LEBT
    # plant's value at 15 mA) or a first-order kick (error ~1e-3) fails it.
    assert sx == pytest.approx(sol.y[0, -1], rel=5e-6)
    assert sy == pytest.approx(sol.y[2, -1], rel=5e-6)
    # and space charge is visible: without it the beam is smaller
    tr0 = track(lat, Beam(energy=beam.energy, species="h-", mu=beam.mu, cov=beam.cov), {},
                slice_length=0.005)  # fmt: skip
    assert float(ca.DM(tr0.at["end"][1][0, 0])) < cov[0, 0] * (1 - 1e-3)


# ------------------------------------------------------------------ the plants
def test_ares_ea_plant_model_tools():
    """IPOPT reaches the target with the beam on the screen; Hessians match the gradient's
    differences; moments at the screen are the signals."""
    p = make_plant("ares_ea")
    o = p.optimum(p.default)
    assert o.success and o.J < 1e-12 and o.h[0] >= -1e-9
    sig = p.values(o.theta)[2]
    assert sig["mu_x"] == pytest.approx(0.5e-3, abs=1e-9)  # the target, to √J·1 mm
    mu, cov = p.moments(o.theta, "AREABSCR1")
    assert mu[0] == pytest.approx(sig["mu_x"], rel=1e-12)
    assert math.sqrt(cov[2, 2]) == pytest.approx(sig["sigma_y"], rel=1e-12)
    x = p.default
    H, _ = p.hessians(x)
    eps = 1e-5  # central differences of the exact gradient: error ~eps² |∇³J| ≪ 1e-5
    fd = np.array(
        [(p.exact(x + eps * e).grad_J - p.exact(x - eps * e).grad_J) / (2 * eps) for e in np.eye(5)]
    )
    assert np.abs(H - fd).max() <= 1e-5 * np.abs(H).max()


def test_random_line_plant_is_smooth_and_batched():
    p = random_plant(1)
    th = p.random_starts(7, rng=0)
    ex = p.exact(th)
    for i in (0, 4):
        one = p.exact(th[i])
        assert pytest.approx(ex.J[i], rel=1e-14) == one.J
    assert len(p.spec.lattice.elements) >= 20


def test_lattice_file_plant_and_its_version(tmp_path):
    """Any TOML file is a plant; its version changes with its contents."""
    f = tmp_path / "mine.toml"
    shutil.copy(str(EA_FILE), f)
    p1 = make_plant("lattice", file=str(f))
    text = f.read_text().replace("target_mu_x = 0.5e-3", "target_mu_x = 0.4e-3")
    f.write_text(text)
    p2 = make_plant("lattice", file=str(f))
    assert type(p1).version != type(p2).version
    assert type(p1).version.startswith("1+")
    assert p2.optimum(p2.default).J < 1e-12
    assert make_plant("lattice").name == "ares_ea"  # the example without a file


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("length = 0.428", "lenght = 0.428"), "unknown key"),
        (('type = "drift"', 'type = "drfit"'), "not one of"),
        (('target = "AREAMQZM1.k1"', 'target = "AREAMQZM1.angle"'), "no tunable attribute"),
        (("AREABSCR1.mu_x - target_mu_x", "AREABSCR1.mu_q - target_mu_x"), "unknown name"),
        (("[constants]", "[constantz]"), "unknown key"),
    ],
)
def test_lattice_file_errors_name_the_problem(tmp_path, edit, message):
    text = EA_FILE.read_text()
    assert edit[0] in text
    f = tmp_path / "bad.toml"
    f.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(ConfigError, match=message):
        load_spec(f)


def test_missing_lattice_file():
    with pytest.raises(ConfigError, match="does not exist"):
        load_spec("no/such/file.toml")


def test_expressions_cannot_run_code():
    lookup = {"a": 2.0}.__getitem__
    assert evaluate("a**2 + 1", lookup) == 5.0
    for bad in ("__import__('os').system('true')", "a.__class__", "[a][0]", "a if a else 1"):
        with pytest.raises((ParameterError, KeyError)):
            evaluate(bad, lookup)


def test_cheetah_reader_without_the_extra(monkeypatch):
    """Without Cheetah the reader says how to install it."""
    monkeypatch.setitem(sys.modules, "cheetah", None)
    from cbf_tune.lattice.cheetah import lattice_from_cheetah

    with pytest.raises(PlantError, match=r"cbf-tune\[cheetah\]"):
        lattice_from_cheetah(object())


@pytest.mark.integration
@pytest.mark.parametrize("name", TESTED_PLANTS)
def test_cbf_tune_check_plant_passes_for_every_lattice_plant(name, capsys):
    """``cbf-tune check-plant NAME`` (in process) passes with every check at full size."""
    from cbf_tune.cli.main import main

    assert main(["check-plant", name]) == 0
    assert "conformance of plant" in capsys.readouterr().out


@pytest.mark.integration
def test_check_plant_passes_for_a_random_line():
    report = check_plant(random_plant(2), raise_on_failure=False)
    assert report.ok, str(report)


def test_a_knob_on_k1_replaces_a_quadrupole_given_by_gradient():
    """The tuned attribute wins over the element's own strength in either form."""
    import casadi as ca

    beam = Beam(energy=1e9, cov=np.eye(5) * 1e-8)
    brho = beam.optics.brho
    for own, knob in (({"gradient": 2.0}, ("k1", 3.0)), ({"k1": 3.0}, ("gradient", 3.0 * brho))):
        lat = Lattice((Quadrupole("Q", 0.3, **own), Drift("D", 1.0)))
        tr = track(lat, beam, {"Q": {knob[0]: knob[1]}}, slice_length=0.1)
        ref = track(Lattice((Quadrupole("Q", 0.3, k1=3.0), Drift("D", 1.0))), beam, {},
                    slice_length=0.1)  # fmt: skip
        a, b = (float(ca.DM(t.at["end"][1][0, 0])) for t in (tr, ref))
        assert a == pytest.approx(b, rel=1e-14)

"""The lattice plants against Cheetah: moments and exact gradients (``.ci/run``, cheetah extra).

For the same lattice and beam, the CasADi plant's moments equal Cheetah's ``ParameterBeam``
tracking, and its exact (CasADi AD) derivatives equal Cheetah's autograd through the same
element attributes, at random knob settings, on three lattices: pRad Line C rebuilt from its
elements, the ARES experimental area, and a random line of 31 elements (quads of both signs
misaligned, sector bends with edges and fringe fields, both correctors, screens and BPMs).

Tolerances. Both codes work in float64 and apply the same linear maps; they differ in how
they compute them (here the smooth series in k ℓ², there cos/sinc of a complex square root)
and in the order of the products, so agreement is to rounding amplified by the line's
conditioning. Errors are measured relative to the natural scale of each quantity: a centroid
entry to sqrt(Σᵢᵢ) + |μᵢ|, a σ-matrix entry Σᵢⱼ to sqrt(Σᵢᵢ Σⱼⱼ) (a correlation), a
derivative to the largest derivative of the same quantity over the knobs (plus the scale of
the quantity per unit knob for quantities that do not depend on a knob). Measured worst
cases: ~2e-13 on pRad (a 27 m line whose 2.5 cm spot is a small difference of large
terms; measured 2.0e-13 for moments and gradients), 9e-14 (moments) and 9e-15 (gradients)
on the EA, 5e-14 and 1.4e-14 on the random line; the tolerance 1e-9 leaves three orders
of magnitude for other BLAS/compilers while a wrong sign, a missing edge term or a slice error
(all ≥ 1e-4 here) fails it.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from cbf_tune.plants.ares_ea import LATTICE_FILE as EA_FILE
from cbf_tune.plants.prad_lattice import LATTICE_FILE as PRAD_FILE
from lattice_cases import random_spec

from cbf_tune.lattice import load_spec, plant_class
from cbf_tune.lattice.expressions import evaluate

cheetah = pytest.importorskip("cheetah", reason="the Cheetah cross-check needs the cheetah extra")
torch = pytest.importorskip("torch", reason="the Cheetah cross-check needs torch")

from cbf_tune.lattice.cheetah import (  # noqa: E402
    beam_from_cheetah,
    beam_to_cheetah,
    cheetah_moments,
    lattice_from_cheetah,
    plant_from_cheetah,
    to_cheetah,
)

#: The slow tier (each lattice takes seconds of autograd through Cheetah); .ci/run runs this
#: file with the cheetah extra after the rest of that tier.
pytestmark = pytest.mark.integration

#: See the module docstring.
TOL = 1e-9
SPECS = {
    "prad": lambda: load_spec(str(PRAD_FILE)),
    "ares_ea": lambda: load_spec(str(EA_FILE)),
    "random": lambda: random_spec(0),
}


IU = np.triu_indices(5)  # the σ-matrix is symmetric: its upper triangle (15 entries)


def _grad_points(spec) -> list[str]:
    """Where gradients are compared: the middle observation point and the end."""
    pts = spec.lattice.observation_points
    return sorted({pts[len(pts) // 2], "end"}, key=pts.index)


def _cheetah_track(spec, theta, points, grad_points):
    """Cheetah's moments at ``points`` and autograd Jacobians wrt θ at ``grad_points``.

    Jacobian rows per point: μ (5) then the upper triangle of Σ (15), as :data:`IU`."""
    th = torch.tensor(theta, dtype=torch.float64, requires_grad=True)

    def moments(t, pts):
        vals: dict = {}
        for i, ks in enumerate(spec.knobs):
            vals.setdefault(ks.element, {})[ks.attribute] = t[i] * ks.knob.scale
        seg = to_cheetah(spec.lattice, spec.beam, vals)
        return cheetah_moments(seg, beam_to_cheetah(spec.beam), pts)

    def rows(t):
        m = moments(t, grad_points)
        return torch.cat([torch.cat([m[p][0], m[p][1][IU]]) for p in grad_points])

    with warnings.catch_warnings():  # Cheetah: apertures act on particle beams only (expected)
        warnings.filterwarnings("ignore", message="Aperture tracking")
        with torch.no_grad():
            val = {p: (mu.numpy(), cov.numpy()) for p, (mu, cov) in moments(th, points).items()}
        jac = torch.autograd.functional.jacobian(rows, th).numpy()
    return val, {p: jac[20 * k : 20 * k + 20] for k, p in enumerate(grad_points)}


def _scales(mu, cov):
    d = np.sqrt(np.diag(cov))
    return d + np.abs(mu), np.outer(d, d)


@pytest.mark.parametrize("name", list(SPECS))
def test_moments_and_gradients_equal_cheetah(name):
    """Moments at every observation point; gradients at the middle one and the end."""
    spec = SPECS[name]()
    plant = plant_class(spec)()
    points, gpoints = spec.lattice.observation_points, _grad_points(spec)
    starts = plant.random_starts(3, rng=np.random.default_rng(11), spread=0.3)
    worst_m, worst_g = 0.0, 0.0
    for theta in starts:
        val, jac = _cheetah_track(spec, theta, points, gpoints)
        for pt in points:
            mu, cov, dmu, dcov = plant.moments(theta, pt, jacobian=True)
            cmu, ccov = val[pt]
            s_mu, s_cov = _scales(mu, cov)
            ok = s_cov > 0
            worst_m = max(
                worst_m,
                (np.abs(cmu - mu) / np.where(s_mu > 0, s_mu, 1)).max(),
                (np.abs(ccov - cov)[ok] / s_cov[ok]).max(),
            )
            if pt not in jac:
                continue
            cdmu, cdcov = jac[pt][:5], jac[pt][5:]
            g_mu = np.abs(dmu).max(axis=1, keepdims=True) + s_mu[:, None]
            g_cov = (np.abs(dcov).max(axis=2, keepdims=True) + s_cov[:, :, None])[IU]
            worst_g = max(
                worst_g,
                (np.abs(cdmu - dmu) / np.where(g_mu > 0, g_mu, 1)).max(),
                (np.abs(cdcov - dcov[IU]) / np.where(g_cov > 0, g_cov, 1)).max(),
            )
    print(f"{name}: worst scaled moment error {worst_m:.2e}, gradient error {worst_g:.2e}")
    assert worst_m < TOL, f"{name}: moments differ from Cheetah's by {worst_m:.2e} (scaled)"
    assert worst_g < TOL, f"{name}: gradients differ from Cheetah's by {worst_g:.2e} (scaled)"


def _torch_functions():
    return {
        "sqrt": torch.sqrt,
        "exp": torch.exp,
        "log": torch.log,
        "abs": torch.abs,
        "tanh": torch.tanh,
        "min": torch.minimum,
        "max": torch.maximum,
    }


@pytest.mark.parametrize("name", ["ares_ea", "random"])
def test_J_and_h_gradients_equal_cheetah_autograd(name):
    """∇J and ∇h of ``exact`` equal autograd of the same expressions on Cheetah's moments."""
    spec = SPECS[name]()
    plant = plant_class(spec)()
    names = ["mu_x", "mu_px", "mu_y", "mu_py", "mu_p"]
    coords = ["x", "px", "y", "py", "p"]
    for theta in plant.random_starts(3, rng=np.random.default_rng(5), spread=0.3):
        th = torch.tensor(theta, dtype=torch.float64, requires_grad=True)
        vals: dict = {}
        for i, ks in enumerate(spec.knobs):
            vals.setdefault(ks.element, {})[ks.attribute] = th[i] * ks.knob.scale
        seg = to_cheetah(spec.lattice, spec.beam, vals)
        m = cheetah_moments(seg, beam_to_cheetah(spec.beam), spec.lattice.observation_points)

        def lookup(nm, m=m):
            if nm in spec.constants:
                return float(spec.constants[nm])
            pt, _, q = nm.partition(".")
            mu, cov = m[pt]
            if q in ("half_width", "half_height"):
                return float(getattr(spec.lattice[pt], q))
            if q in names:
                return mu[names.index(q)]
            i = coords.index(q.split("_")[1])
            return torch.sqrt(cov[i, i])

        fns = _torch_functions()
        outs = [evaluate(q.expr, lookup, q.name, functions=fns) for q in (spec.cost, *spec.safety)]
        grads = [torch.autograd.grad(o, th, retain_graph=True)[0].numpy() for o in outs]
        ex = plant.exact(theta)
        mine = [ex.grad_J, *ex.grad_h]
        for q, a, b in zip((spec.cost, *spec.safety), mine, grads):
            scale = np.abs(b).max()
            assert np.abs(a - b).max() <= TOL * scale, (name, q.name, a, b)
        assert float(outs[0].detach()) == pytest.approx(float(ex.J), rel=TOL)


def _readme_segment():
    """The ARES EA segment as the Cheetah README builds it (lengths [m])."""
    f64 = {"dtype": torch.float64}
    L = lambda v: torch.tensor(v, **f64)  # noqa: E731
    return cheetah.Segment(
        [
            cheetah.Marker(name="AREASOLA1", **f64),
            cheetah.Drift(L(0.175), name="Drift_AREASOLA1", **f64),
            cheetah.Quadrupole(L(0.122), name="AREAMQZM1", **f64),
            cheetah.Drift(L(0.428), name="Drift_AREAMQZM1", **f64),
            cheetah.Quadrupole(L(0.122), name="AREAMQZM2", **f64),
            cheetah.Drift(L(0.204), name="Drift_AREAMQZM2", **f64),
            cheetah.VerticalCorrector(L(0.02), name="AREAMCVM1", **f64),
            cheetah.Drift(L(0.204), name="Drift_AREAMCVM1", **f64),
            cheetah.Quadrupole(L(0.122), name="AREAMQZM3", **f64),
            cheetah.Drift(L(0.179), name="Drift_AREAMQZM3", **f64),
            cheetah.HorizontalCorrector(L(0.02), name="AREAMCHM1", **f64),
            cheetah.Drift(L(0.45), name="Drift_AREAMCHM1", **f64),
            cheetah.Screen(
                name="AREABSCR1",
                resolution=(2448, 2040),
                pixel_size=torch.tensor([3.3198e-6, 2.4469e-6], **f64),
                **f64,
            ),
        ]
    )


def test_plant_from_cheetah_segment_equals_the_ares_ea_plant():
    """A Cheetah Segment becomes a plant in one call, and it is the shipped EA plant."""
    spec = load_spec(str(EA_FILE))
    seg = _readme_segment()
    beam = beam_to_cheetah(spec.beam)
    assert np.allclose(beam_from_cheetah(beam).cov, spec.beam.cov, rtol=1e-15, atol=0)
    lat = lattice_from_cheetah(seg)
    assert lat.names == spec.lattice.names
    # half extents: 2448 px × 3.3198 µm / 2 (the file gives them to 8 digits)
    assert lat["AREABSCR1"].half_width == pytest.approx(4.0634352e-3, rel=1e-7)
    knobs = [
        {**k.knob.__dict__, "target": k.target}
        for k in spec.knobs  # the same knobs, as dicts
    ]
    plant = plant_from_cheetah(
        seg,
        beam,
        knobs=knobs,
        cost=spec.cost,
        safety=spec.safety,
        constants=spec.constants,
        es_defaults=spec.es_defaults,
        name="ea_from_cheetah",
    )
    ref = plant_class(spec)()
    th = ref.random_starts(20, rng=3, spread=0.5)
    a, b = plant.exact(th), ref.exact(th)
    # the screen extents come from pixels here and 8-digit decimals in the file: 1e-7 relative
    assert np.allclose(a.J, b.J, rtol=1e-12, atol=0)
    assert np.allclose(a.h, b.h, rtol=0, atol=1e-6)
    assert np.allclose(a.grad_J, b.grad_J, rtol=1e-12, atol=1e-12 * np.abs(b.grad_J).max())

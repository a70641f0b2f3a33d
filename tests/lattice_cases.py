"""Lattices the lattice tests share: a random line of ≥ 20 elements with knobs."""

from __future__ import annotations

import numpy as np

from cbf_tune.lattice import (
    BPM,
    Beam,
    Dipole,
    Drift,
    HorizontalCorrector,
    KnobSpec,
    Lattice,
    Marker,
    PlantSpec,
    Quadrupole,
    Quantity,
    Screen,
    VerticalCorrector,
    plant_class,
)
from cbf_tune.plant_api import Knob

#: 18 distinct dither frequencies [rad/s] below the Nyquist limit of dt = 0.01 s.
OMEGAS = tuple(20.0 + 3.0 * i for i in range(18))


def random_spec(seed: int = 0, n_cells: int = 6) -> PlantSpec:
    """A random line: per cell a drift, a quad (either sign, misaligned), a bend with edges,
    a corrector and a screen or BPM (5 elements per cell, ≥ 30 for the default 6 cells), with
    knobs on every quad's k1, every bend's angle and every corrector's kick."""
    g = np.random.default_rng(seed)
    els: list = [Marker("START")]
    knobs: list[KnobSpec] = []
    for c in range(n_cells):
        els.append(Drift(f"D{c}", float(g.uniform(0.2, 1.5))))
        q = Quadrupole(
            f"Q{c}",
            float(g.uniform(0.1, 0.4)),
            k1=float(g.choice([-1, 1]) * g.uniform(1, 8)),
            misalignment=(float(g.uniform(-2e-4, 2e-4)), float(g.uniform(-2e-4, 2e-4))),
        )
        els.append(q)
        knobs.append(KnobSpec(Knob(f"k_{q.name}", "1/m^2", q.k1, -12.0, 12.0), f"{q.name}.k1"))
        b = Dipole(
            f"B{c}",
            float(g.uniform(0.3, 1.0)),
            angle=float(g.uniform(-0.15, 0.15)),
            k1=float(g.uniform(-0.5, 0.5)),
            e1=float(g.uniform(-0.1, 0.1)),
            e2=float(g.uniform(-0.1, 0.1)),
            gap=0.03,
            fint=0.5,
        )
        els.append(b)
        knobs.append(KnobSpec(Knob(f"a_{b.name}", "rad", b.angle, -0.3, 0.3), f"{b.name}.angle"))
        cls = HorizontalCorrector if c % 2 == 0 else VerticalCorrector
        cor = cls(f"C{c}", 0.05)
        els.append(cor)
        knobs.append(
            KnobSpec(Knob(f"c_{cor.name}", "mrad", 0.0, -3.0, 3.0, scale=1e-3), f"{cor.name}.angle")
        )
        els.append(Screen(f"S{c}") if c % 2 == 0 else BPM(f"M{c}"))
    beam = Beam.from_parameters(
        energy=150e6,
        mu_x=1e-4,
        mu_px=-2e-5,
        mu_y=-5e-5,
        mu_py=1e-5,
        mu_p=1e-3,
        sigma_x=3e-4,
        sigma_px=2e-5,
        sigma_y=2e-4,
        sigma_py=3e-5,
        sigma_p=2e-3,
        cov_xpx=-2e-9,
        cov_xp=1e-8,
    )
    return PlantSpec(
        name="random_line",
        title="random line",
        version="1",
        lattice=Lattice(tuple(els)),
        beam=beam,
        knobs=tuple(knobs),
        cost=Quantity("J", "(end.sigma_x**2 + end.sigma_y**2) / 1e-6 + end.mu_x**2 / 1e-6", "mm^2"),
        safety=(Quantity("h", "3e-3 - end.sigma_x - abs(end.mu_y)", "m"),),
        slice_length=0.25,
        es_defaults={"dt": 0.01, "a": 0.01, "k": 0.01, "omega_f": 2.0, "omegas": OMEGAS},
    )


def random_plant(seed: int = 0):
    return plant_class(random_spec(seed))()

"""Teaching problem: a quadratic cost with one linear barrier (2 knobs).

The smallest problem on which Safe ES shows what its safety filter does, with
everything known in closed form:

    J(θ) = (θ₁ − g₁)² + (θ₂ − g₂)²          with goal g = (2, 2)
    h(θ) = d − nᵀθ                          with n = (1, 1)/√2, d = 1/√2

so the safe set h ≥ 0 is the half-plane θ₁ + θ₂ ≤ 1. The unconstrained
minimizer g = (2, 2) is unsafe (h = −3/√2 ≈ −2.12); the constrained minimizer is
the projection of g onto the line θ₁ + θ₂ = 1:

    θ*_c = g − (nᵀg − d) n = (0.5, 0.5),  J* = 4.5,  h* = 0.

Units: θ, J and h are dimensionless. Knob bounds [−5, 5] are arbitrary (wide).
Default start (−1.5, −1.0): safe (h ≈ 2.47) and far from the barrier, so a
run shows the approach to the barrier, the filter switching on, and the slide
along the barrier to θ*_c.

This is a teaching model, not a machine surrogate.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from cbf_tune.plant_api import CasadiPlant, Knob, SignalInfo

GOAL = (2.0, 2.0)
NORMAL = (1 / np.sqrt(2), 1 / np.sqrt(2))
OFFSET = 1 / np.sqrt(2)


def constrained_optimum() -> tuple[np.ndarray, float]:
    """θ*_c and J* of this problem, in closed form."""
    g, nrm = np.array(GOAL), np.array(NORMAL)
    theta = g - (nrm @ g - OFFSET) * nrm
    return theta, float(np.sum((theta - g) ** 2))


class QuadraticPlant(CasadiPlant):
    """Quadratic cost, linear barrier; constrained optimum (0.5, 0.5) in closed form."""

    name: ClassVar[str] = "quadratic"
    #: Model version (see :attr:`cbf_tune.Plant.version`): change it when the model changes.
    version: ClassVar[str] = "1"
    title: ClassVar[str] = "teaching: quadratic cost, linear barrier θ₁ + θ₂ ≤ 1"
    #: Teaching parameters (no paper values exist for this problem): a = 0.05 dither on a
    #: problem of unit scale; ω = 7, 11 rad/s with dt = 0.01 s (ω·dt ≤ 0.11, ≥ 57 samples
    #: per period); ω_f = 2 rad/s smooths the demodulated gradient, and 250 warm-up steps
    #: (5/ω_f) let its start-up transient decay; k = 0.03 gives a
    #: descent time constant 1/(2kω_f) ≈ 8 s and keeps Classical ES stable from the default
    #: start (k = 0.05 with ω_f = 4 already runs Classical ES out of the box). Measured
    #: (``cbf-tune run quadratic``, 8000 steps): Safe ES ends 0.011 from θ*_c, min measured
    #: h −0.054 (the dither alone moves h by up to √2·a = 0.07); Classical ES
    #: (``--algo classical``) ends at J = 0.0013, next to the unsafe goal (2, 2).
    es_defaults: ClassVar[dict] = {
        "dt": 0.01,
        "a": 0.05,
        "k": 0.03,
        "omega_f": 2.0,
        "omegas": (7.0, 11.0),
        "c": 1.0,
        "m_plus": 1e4,
        "warmup_steps": 250,
        "steps": 8000,
    }

    knobs = (
        Knob("theta1", "1", -1.5, -5.0, 5.0, "first knob"),
        Knob("theta2", "1", -1.0, -5.0, 5.0, "second knob"),
    )
    cost = SignalInfo("J", "1", "squared distance to the goal (2, 2)")
    safety = (SignalInfo("h", "1", "signed distance to the line θ₁ + θ₂ = 1 (safe side ≥ 0)"),)

    @property
    def signal_info(self) -> tuple[SignalInfo, ...]:
        return ()

    def _build_model(self):
        import casadi as ca

        th = ca.SX.sym("theta", 2)
        p = ca.SX.sym("p", 0)
        g = ca.DM(GOAL)
        J = ca.sumsqr(th - g)
        h = OFFSET - ca.dot(ca.DM(NORMAL), th)
        return ca.Function(
            "quadratic", [th, p], [J, h, ca.SX(0, 1)], ["theta", "p"], ["J", "h", "signals"]
        )

r"""Teaching problem: a disc obstacle that the cost pulls through (2 knobs, non-convex safe set).

The goal lies inside a forbidden disc, so the safe set, the plane minus the disc, is not
convex and the constrained optimum is on the far side of the disc from the start:

.. math::

    J(θ) = \lVert θ - g \rVert^2 \quad\text{with goal } g = (0.5, 0),\qquad
    h(θ) = \lVert θ - c \rVert^2 - r^2 \quad\text{with } c = (0, 0),\ r = 1,

safe where h ≥ 0 (outside the unit disc). h is the squared-distance form, smooth
everywhere; ∇h = 2(θ − c) vanishes only at the centre, deep in the unsafe set.

Optima
------
* Unconstrained: θ = g, J = 0, h(g) = |g − c|² − r² = −0.75: **unsafe**.
* Constrained, in closed form: the point of the circle nearest to g,

  .. math:: θ^*_c = c + r\,\frac{g - c}{\lVert g - c\rVert} = (1, 0),\qquad
            J^* = (r - \lVert g - c\rVert)^2 = 0.25,\qquad h^* = 0.

  On the circle θ = (cos φ, sin φ), J = 1.25 − cos φ, so θ*_c (φ = 0) is the only local
  minimum on the boundary; the antipode (−1, 0) (φ = π, J = 2.25) is a KKT point too
  (∇J = 1.5·∇h there), the *maximum* of J along the boundary.

Default start and why it is interesting
---------------------------------------
θ₀ = (−2, 1.5): safe (h = 5.25), on the other side of the disc from θ*_c. J is an
isotropic quadratic, so plain gradient descent (the gradient flow, and Euler steps with
step < 1/2) moves on the straight segment from θ₀ to g, which enters the disc: it ends
unsafe at g. A CBF-filtered descent (the paper's closed form, which Safe ES
approximates: θ̇ = −∇J + v, v the least change with ḣ ≥ −c·h) has to go around: with the
paper's c = 1 the filter is active from the first step and bends the path away from the
disc long before its edge, over the top (θ₁ = 0 at θ₂ ≈ 1.33), to settle at θ*_c from
above; with c = 5 it hugs the circle (θ₂ ≈ 1.004 at the top). Started on the negative θ₁
axis (θ₂ = 0) the filtered flow instead stalls in front of the obstacle at the KKT point
(−1, 0), where −∇J points straight into the disc and has no tangential part: the known
deadlock of CBF filters on non-convex safe sets. Off-axis starts, ES's dither or noise
break it. A local solver is fooled the same way: IPOPT started on the axis, at
(−2.5, 0), returns (−1, 0) and reports success (a KKT point is all it checks); from θ₀ it
returns θ*_c.

Units: θ, J and h are dimensionless. Knob bounds [−3, 3] (all of the above inside).
This is a teaching model, not a machine surrogate.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from cbf_tune.plant_api import CasadiPlant, Knob, SignalInfo

__all__ = ["CENTER", "DEADLOCK", "GOAL", "RADIUS", "NonconvexPlant", "constrained_optimum"]

GOAL = (0.5, 0.0)
CENTER = (0.0, 0.0)
RADIUS = 1.0
#: The KKT point where the filtered flow from an on-axis start stalls (max of J on the circle).
DEADLOCK = (-1.0, 0.0)


def constrained_optimum() -> tuple[np.ndarray, float]:
    """θ*_c and J* of this problem, in closed form (projection of g onto the circle)."""
    g, c = np.array(GOAL), np.array(CENTER)
    theta = c + RADIUS * (g - c) / np.linalg.norm(g - c)
    return theta, float(np.sum((theta - g) ** 2))


class NonconvexPlant(CasadiPlant):
    """Quadratic cost, disc obstacle ‖θ‖ ≥ 1 around the goal; optimum (1, 0) in closed form."""

    name: ClassVar[str] = "nonconvex"
    #: Model version (see :attr:`cbf_tune.Plant.version`): change it when the model changes.
    version: ClassVar[str] = "1"
    title: ClassVar[str] = "teaching: quadratic cost, goal inside a forbidden disc (non-convex)"
    #: Teaching parameters (chosen by the lead; the paper has none for this problem): as for
    #: the quadratic plant, a = 0.05, ω = (7, 11) rad/s, dt = 0.01 s, ω_f = 2 rad/s,
    #: k = 0.03. Measured (``cbf-tune run nonconvex``, 12000 steps): Safe ES ends at (0.998,
    #: 0.040), within 0.04 of θ*_c, min measured h −0.107 (the dither alone moves h by up to
    #: |∇h|₁·a ≈ 0.14 on the circle); Classical ES ends at the unsafe goal (0.5, 0).
    es_defaults: ClassVar[dict[str, Any]] = {
        "dt": 0.01,
        "a": 0.05,
        "k": 0.03,
        "omega_f": 2.0,
        "omegas": (7.0, 11.0),
        "c": 1.0,
        "m_plus": 1e4,
        "warmup_steps": 100,
        "steps": 12000,
    }

    knobs = (
        Knob("theta1", "1", -2.0, -3.0, 3.0, "first knob"),
        Knob("theta2", "1", 1.5, -3.0, 3.0, "second knob"),
    )
    cost = SignalInfo("J", "1", "squared distance to the goal (0.5, 0)")
    safety = (SignalInfo("h", "1", "‖θ‖² − 1: outside the unit disc around the origin (safe ≥ 0)"),)

    @property
    def signal_info(self) -> tuple[SignalInfo, ...]:
        return ()

    def _build_model(self) -> Any:
        import casadi as ca

        th = ca.SX.sym("theta", 2)
        p = ca.SX.sym("p", 0)
        J = ca.sumsqr(th - ca.DM(GOAL))
        h = ca.sumsqr(th - ca.DM(CENTER)) - RADIUS**2
        return ca.Function(
            "nonconvex", [th, p], [J, h, ca.SX(0, 1)], ["theta", "p"], ["J", "h", "signals"]
        )

r"""Teaching problem: two linear barriers whose corner is the constrained optimum (m = 2).

The showcase of a safety filter that handles several constraints at once (a QP):

.. math::

    J(θ) = \lVert θ - g \rVert^2 \quad\text{with goal } g = (2, 3.5),

    h_1(θ) = 3 - 2θ_1 - θ_2, \qquad h_2(θ) = 1 + 2θ_1 - 3θ_2,

hᵢ = dᵢ − nᵢᵀθ with outward normals n₁ = (2, 1), n₂ = (−2, 3) (not unit: h is not a
distance), so the safe set h₁ ≥ 0, h₂ ≥ 0 is a wedge of opening angle about 83° with
corner (1, 1). Neither normal is axis-aligned (every ∂hᵢ/∂θⱼ ≠ 0).

Optima (closed form)
--------------------
* Unconstrained: θ = g, J = 0, with h = (−4.5, −5.5): unsafe for both constraints.
* Constrained: the corner θ*_c = (1, 1), J* = 7.25, h = (0, 0). It is the optimum
  because ∇J(θ*_c) = Σ μᵢ ∇hᵢ(θ*_c), i.e. 2(g − θ*_c) = (2, 5) = μ₁ n₁ + μ₂ n₂, with
  both KKT multipliers positive: μ = (2, 1).
* With one constraint only, the optimum violates the other:
  h₁ alone gives (0.2, 2.6) with h₂ = −6.4; h₂ alone gives (37/13, 29/13) ≈ (2.846, 2.231)
  with h₁ ≈ −4.92. So a filter that watches one constraint, or handles them one at a
  time, cannot stop at the corner; the two-constraint QP can.

Default start and why it is interesting
---------------------------------------
θ₀ = (−2, −3): safe (h = (10, 6)). Plain gradient descent moves on the straight segment
to g, leaving the wedge through wall 2 at parameter 12/23 ≈ 0.52 (at about (0.09, 0.39))
and crossing wall 1 at 20/29 ≈ 0.69. The filtered descent (θ̇ = −∇J + v, v the least
change with ḣᵢ ≥ −c·hᵢ for both i, a QP) goes into the corner. With the paper's c = 1
both QP rows bind from the first step, so ḣ = −c·h for both and, the map θ ↦ h being
affine and invertible, θ(t) = θ*_c + (θ₀ − θ*_c)·e^{−ct}: a straight run into the
corner, where a filter that watches one wall ends elsewhere (above). With c = 5 the
filter switches on for wall 2 alone first, at about (−1.19, −1.68), and for both at
about (0.03, −0.07), where the unfiltered step alone would break wall 1 too: one
constraint, then both. (Row 1 of the QP binds a little earlier, from about (−0.02, −0.13):
there the correction for wall 2 alone would push through wall 1. Points of the
continuous-time flow, to 2 decimals.)

Units: θ, J and h are dimensionless. Knob bounds [−4, 4] (all of the above inside).
This is a teaching model, not a machine surrogate.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from cbf_tune.plant_api import CasadiPlant, Knob, SignalInfo

__all__ = [
    "GOAL",
    "NORMALS",
    "OFFSETS",
    "TwoConstraintsPlant",
    "constrained_optimum",
    "kkt_multipliers",
    "single_constraint_optimum",
]

GOAL = (2.0, 3.5)
#: Outward normals nᵢ (hᵢ decreases along nᵢ) and offsets dᵢ: hᵢ(θ) = dᵢ − nᵢᵀθ.
NORMALS = ((2.0, 1.0), (-2.0, 3.0))
OFFSETS = (3.0, 1.0)


def constrained_optimum() -> tuple[np.ndarray, float]:
    """θ*_c (the corner: both hᵢ = 0) and J*, in closed form."""
    theta = np.linalg.solve(np.array(NORMALS), np.array(OFFSETS))
    return theta, float(np.sum((theta - np.array(GOAL)) ** 2))


def kkt_multipliers() -> np.ndarray:
    """μ ≥ 0 with ∇J(θ*_c) = Σ μᵢ ∇hᵢ(θ*_c), i.e. 2(g − θ*_c) = Σ μᵢ nᵢ; shape (2,)."""
    theta, _ = constrained_optimum()
    return np.linalg.solve(np.array(NORMALS).T, 2.0 * (np.array(GOAL) - theta))


def single_constraint_optimum(i: int) -> np.ndarray:
    """Minimizer of J subject to hᵢ ≥ 0 alone (i = 0 or 1): g projected onto that half-plane."""
    g, n = np.array(GOAL), np.array(NORMALS[i])
    viol = n @ g - OFFSETS[i]
    return g - max(viol, 0.0) / (n @ n) * n


class TwoConstraintsPlant(CasadiPlant):
    """Quadratic cost, two linear barriers; the corner (1, 1) is the constrained optimum."""

    name: ClassVar[str] = "two_constraints"
    #: Model version (see :attr:`cbf_tune.Plant.version`): change it when the model changes.
    version: ClassVar[str] = "1"
    title: ClassVar[str] = "teaching: quadratic cost, two linear barriers meeting at the optimum"
    #: Teaching parameters (chosen by the lead; the paper has none for this problem): as for
    #: the quadratic plant, a = 0.05, ω = (7, 11) rad/s, dt = 0.01 s, ω_f = 2 rad/s,
    #: k = 0.02. Measured (``cbf-tune run two_constraints``, 12000 steps): Safe ES with
    #: QPFilter('daqp') ends at (0.989, 0.982), min measured h −0.21 (the dither moves h₂ by up to
    #: ‖n₂‖₁·a = 0.25); Classical ES ends at the unsafe goal (2, 3.5).
    es_defaults: ClassVar[dict[str, Any]] = {
        "dt": 0.01,
        "a": 0.05,
        "k": 0.02,
        "omega_f": 2.0,
        "omegas": (7.0, 11.0),
        "c": 1.0,
        "m_plus": 1e4,
        "warmup_steps": 100,
        "steps": 12000,
    }

    knobs = (
        Knob("theta1", "1", -2.0, -4.0, 4.0, "first knob"),
        Knob("theta2", "1", -3.0, -4.0, 4.0, "second knob"),
    )
    cost = SignalInfo("J", "1", "squared distance to the goal (2, 3.5)")
    safety = (
        SignalInfo("h1", "1", "3 − 2θ₁ − θ₂: wall 1 through the corner (1, 1) (safe ≥ 0)"),
        SignalInfo("h2", "1", "1 + 2θ₁ − 3θ₂: wall 2 through the corner (1, 1) (safe ≥ 0)"),
    )

    @property
    def signal_info(self) -> tuple[SignalInfo, ...]:
        return ()

    def _build_model(self) -> Any:
        import casadi as ca

        th = ca.SX.sym("theta", 2)
        p = ca.SX.sym("p", 0)
        J = ca.sumsqr(th - ca.DM(GOAL))
        h = ca.DM(OFFSETS) - ca.mtimes(ca.DM(NORMALS), th)
        return ca.Function(
            "two_constraints", [th, p], [J, h, ca.SX(0, 1)], ["theta", "p"], ["J", "h", "signals"]
        )

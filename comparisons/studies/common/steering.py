"""Steering pieces shared by the ``steering`` and ``gradients`` studies: knob units, starts.

The data sheet's knob unit is 5 mrad of kick (:data:`cbf_tune.plants.steering.KICK_PER_UNIT`);
the plant's ``kick_per_unit`` option sets another one (same ±5 mrad range, bounds ±5/s for a
unit of s mrad). A setting θ in a unit of s mrad is the data-sheet setting θ·s/5:
:func:`to_units` converts, and :func:`steering_plant` builds the plant in that unit. With the
paper's gains the surrogate is stable only in units below about 2.2 mrad (the ``steering``
study), so :data:`SCALED_UNIT_MRAD` = 1 mrad is the unit the ``gradients`` study tunes in;
the ``steering`` study tunes in 0.5 mrad (its ``cases.UNIT_MRAD``), where the paper's gains
recover within 100 steps in every noise seed.

Starts: :func:`manual_optimum` (u*, the minimum-norm setting of the constrained optimal
centroid) and :func:`detuned_start` (u* with TBSM502P01 moved by ±0.5 mrad), both in
data-sheet units.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from cbf_tune.plants.steering import KICK_PER_UNIT, SteeringPlant, optimal_centroid

__all__ = [
    "DETUNED_KNOB",
    "DETUNE_MRAD",
    "SCALED_UNIT_MRAD",
    "detuned_start",
    "manual_optimum",
    "steering_plant",
    "to_units",
]

#: The knob unit the studies tune in [mrad per unit].
SCALED_UNIT_MRAD = 1.0
#: Detuning of TBSM502P01 from the manual optimum [mrad] (0.1 data-sheet unit).
DETUNE_MRAD = {"unsafe": 0.5, "safe": -0.5}
DETUNED_KNOB = 1  # TBSM502P01


def steering_plant(
    kick_per_unit: float, *, noise: bool, seed: int, drift: Any = None
) -> SteeringPlant:
    """The steering plant in a knob unit of ``kick_per_unit`` mrad, clipped at its bounds.

    The setting beyond the power supplies' ±5 mrad is applied at the limit
    (``out_of_bounds="clip"``), so a run that overshoots keeps running and the studies count
    the clipped steps.
    """
    return SteeringPlant(
        noise=noise, seed=seed, drift=drift, out_of_bounds="clip", kick_per_unit=kick_per_unit
    )


def to_units(theta: Any, kick_per_unit: float) -> np.ndarray:
    """A data-sheet setting (5 mrad per unit) in units of ``kick_per_unit`` mrad."""
    return np.asarray(theta, dtype=float) * (KICK_PER_UNIT / kick_per_unit)


def manual_optimum() -> tuple[np.ndarray, float]:
    """The manual optimum u* [data-sheet units] and its centroid y* [mm].

    u* is the minimum-norm setting that puts the centroid at the constrained optimum
    (y*, y' = 0), I_b = −1.800 mA, I_c = −0.500 mA.
    """
    y_star, yp_star = optimal_centroid(constrained=True)
    u = SteeringPlant(noise=False).min_norm_setting(y_star, yp_star)
    return u, y_star


def detuned_start(kind: str) -> np.ndarray:
    """The detuned start [data-sheet units]: u* with TBSM502P01 moved by DETUNE_MRAD[kind]."""
    u, _ = manual_optimum()
    u = u.copy()
    u[DETUNED_KNOB] += DETUNE_MRAD[kind] / KICK_PER_UNIT
    return u

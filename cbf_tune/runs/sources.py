"""Sources of the run loop (:mod:`cbf_tune.runs.loop`): a plant, and a model without noise.

:class:`PlantSource` measures a :class:`~cbf_tune.Plant` (noise and all) and checks
what it returns; :class:`ModelSource` evaluates a model plant's noise-free values at
the proposal mapped to raw units and clipped to the bounds — the designer's
simulations of the real controller (:func:`cbf_tune.design.averaged.es_run`). A
machine's source is :class:`cbf_tune.epics.source.MachineSource`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import NonFiniteError, PlantError
from ..plant_api.base import Plant
from .build import _measured_array
from .loop import Sample

__all__ = ["ModelSource", "PlantSource"]


class PlantSource:
    """``plant.measure(θ, t=t)``, checked: J (B,), h (B, m), finite or NaN (held)."""

    def __init__(self, plant: Plant, B: int) -> None:
        self.plant, self.B, self.m = plant, B, plant.m

    def measure(self, theta: np.ndarray, t: float, index: int) -> Sample:
        meas = self.plant.measure(theta, t=t)
        J, h = checked_measurement(self.plant, meas, self.B, self.m)
        return Sample(J, h, meas.signals, meas)


def checked_measurement(plant: Plant, meas: Any, B: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """J (B,) and h (B, m) of a plant's measurement, or a PlantError naming what is wrong."""
    where = f"plant {plant.name!r}: measure()"
    if not (hasattr(meas, "J") and hasattr(meas, "h") and hasattr(meas, "signals")):
        raise PlantError(
            f"{where} returned {meas!r:.80}, not a Measurement (with J, h and signals)"
        )
    J = _measured_array(f"{where}.J", meas.J)
    h = _measured_array(f"{where}.h", meas.h)
    if J.size != B or h.size != B * m:
        raise PlantError(
            f"{where} returned J of shape {J.shape} and h of shape {h.shape}; expected "
            f"{B} value(s) of J and {B}×{m} of h for {B} episode(s) and {m} safety metric(s)"
        )
    return J.reshape(B), h.reshape(B, m)


class ModelSource:
    """A model plant's noise-free values at the proposal, in the controller's units.

    The controller works in ``scaling``'s coordinates: its θ is mapped to raw units and
    clipped to the plant's bounds, ``plant.values`` gives J, h without noise, and the
    sample's J, h are scaled back (``extra``: the raw (J, h)). A NaN/inf value raises
    :class:`~cbf_tune.errors.NonFiniteError` (the simulation has failed).
    """

    def __init__(self, plant: Plant, scaling: Any) -> None:
        self.plant, self.scaling = plant, scaling
        self.lower, self.upper = plant.lower, plant.upper

    def raw(self, u: np.ndarray) -> np.ndarray:
        """Raw, clipped setting of the scaled ``u``."""
        return np.clip(self.scaling.to_raw(u), self.lower, self.upper)

    def measure(self, theta: np.ndarray, t: float, index: int) -> Sample:
        B = theta.shape[0]
        J, h, _ = self.plant.values(self.raw(theta))
        Jv = np.asarray(J, dtype=float).reshape(B)
        hv = np.asarray(h, dtype=float).reshape(B, -1)
        if not (np.isfinite(Jv).all() and np.isfinite(hv).all()):
            raise NonFiniteError(f"step {index}: the model's J or h is NaN/inf")
        sc = self.scaling
        Js = np.asarray(sc.J_to_scaled(Jv), dtype=float).reshape(B)
        hs = np.asarray(sc.h_to_scaled(hv), dtype=float).reshape(B, -1)
        return Sample(Js, hs, {}, (Jv, hv))

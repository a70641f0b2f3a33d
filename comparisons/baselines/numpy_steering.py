"""Plain-numpy reference of the LEBT steering model (``plants/steering.py``), written
independently.

Same physics and numbers as :class:`cbf_tune.plants.steering.SteeringPlant` (data sheet,
section "LEBT steering"; see that module's docstring), computed differently so that an
agreement checks both:

* SI units throughout (m, rad, A) where the plant works in mm, mrad and mA;
* the constants are typed in again here from the data sheet, not imported from the plant;
* the 2n + 1 settings of a central-difference Jacobian are evaluated as one vectorized batch.

Model: kick ϑ = 5 mrad·u; centroid at the DTL entrance z = (y, y') = z₀ + A ϑ with
A = [[−0.638, −0.930, 0.578], [2.841, 2.391, −2.922]] (m/rad; rad/rad), z₀ = (1.5 mm, 0);
collimator loss F_c = 1 − ½[erf((w − (y − d))/(√2σ_y)) + erf((w + (y − d))/(√2σ_y))]·erf(w/(√2σ_x))
with w = 4.5 mm, d = 2.88 mm, σ_y = 2.25 mm, σ_x = 2.28 mm (y the DTL-entrance centroid, the
only one the data sheet defines); T_d = 0.985·exp(−y²/(2(1.5 mm)²) − y'²/(2(1.5 mrad)²));
I_c = −2.5 mA·F_c, I_b = −2.5 mA·(1 − F_c)·T_d. J = I_b [mA], h = 10/mA·(0.5 mA + I_c).

Public functions
----------------
``values(theta) -> (J, h)``
    J [mA] as a float, h (dimensionless) of shape (1,), at one setting θ = u of shape (3,).
``values_and_jacobian(theta) -> (J, h, dJ, dh)``
    plus ∂J/∂u of shape (3,) [mA per knob unit] and ∂h/∂u of shape (1, 3) by central
    differences with step :data:`FD_STEP`.
``currents(theta) -> (I_b, I_c)``
    the two currents [mA].

No noise, no drift (nominal orbit error only), no bounds check beyond shape and finiteness.
"""

from __future__ import annotations

import numpy as np
from scipy.special import erf

__all__ = ["FD_STEP", "currents", "values", "values_and_jacobian"]

KICK = 5.0e-3  # rad per knob unit
A_SI = np.array([[-0.638, -0.930, 0.578], [2.841, 2.391, -2.922]])  # m/rad; rad/rad
Z0_SI = np.array([1.5e-3, 0.0])  # m, rad
W = 4.5e-3  # collimator half-width [m]
D = 2.88e-3  # collimator axis offset [m]
SIG_Y = 2.25e-3  # beam rms in y at the collimator [m]
SIG_X = 2.28e-3  # beam rms in x at the collimator [m]
T0 = 0.985  # peak downstream transmission
ACC_Y = 1.5e-3  # downstream rms acceptance in y [m]
ACC_YP = 1.5e-3  # downstream rms acceptance in y' [rad]
I0 = 2.5e-3  # source current [A] (H⁻: readings are negative)
IC_MAX = 0.5e-3  # allowed collimator current [A]
W_H = 10.0  # weight of h [1/mA]

#: Central-difference step in knob units (u ~ 1): balances truncation (∝ step²) against
#: round-off (∝ eps/step); about eps^(1/3) ≈ 6e-6.
FD_STEP = 1e-5


def _check(theta: np.ndarray) -> np.ndarray:
    th = np.asarray(theta, dtype=float)
    if th.shape != (3,) or not np.all(np.isfinite(th)):
        raise ValueError(
            f"theta must be 3 finite values (TBSM402P01, TBSM502P01, TBSM602P01), got {theta!r}"
        )
    return th


def _currents_batch(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """I_b, I_c [A] for settings ``u`` of shape (B, 3)."""
    z = Z0_SI[None, :] + (KICK * u) @ A_SI.T
    y, yp = z[:, 0], z[:, 1]
    r2y = np.sqrt(2.0) * SIG_Y
    passed = 0.5 * (erf((W - (y - D)) / r2y) + erf((W + (y - D)) / r2y))
    passed *= erf(W / (np.sqrt(2.0) * SIG_X))
    f_c = 1.0 - passed
    t_d = T0 * np.exp(-0.5 * (y / ACC_Y) ** 2 - 0.5 * (yp / ACC_YP) ** 2)
    return -I0 * (1.0 - f_c) * t_d, -I0 * f_c


def _values_batch(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    i_b, i_c = _currents_batch(u)
    return 1e3 * i_b, W_H * 1e3 * (IC_MAX + i_c)


def currents(theta: np.ndarray) -> tuple[float, float]:
    """I_b and I_c [mA] at one setting θ (shape (3,))."""
    i_b, i_c = _currents_batch(_check(theta)[None, :])
    return float(1e3 * i_b[0]), float(1e3 * i_c[0])


def values(theta: np.ndarray) -> tuple[float, np.ndarray]:
    """J [mA] and h (shape (1,)) at one setting θ (shape (3,))."""
    J, h = _values_batch(_check(theta)[None, :])
    return float(J[0]), h[:1].copy()


def values_and_jacobian(
    theta: np.ndarray,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """J, h, ∂J/∂θ (3,) and ∂h/∂θ (1, 3) by central differences with step :data:`FD_STEP`."""
    th = _check(theta)
    pts = np.repeat(th[None, :], 7, axis=0)
    for j in range(3):
        pts[1 + 2 * j, j] += FD_STEP
        pts[2 + 2 * j, j] -= FD_STEP
    J, h = _values_batch(pts)
    dJ = (J[1::2] - J[2::2]) / (2.0 * FD_STEP)
    dh = ((h[1::2] - h[2::2]) / (2.0 * FD_STEP))[None, :]
    return float(J[0]), h[:1].copy(), dJ, dh

"""Plain numpy/scipy baseline of the LEBT surrogate (:mod:`cbf_tune.plants.lebt`), written
independently.

The same model — 750 keV H⁻, 15 mA, rms envelope equations with space charge from TBDB02 to
the DTL entrance, the HPSim lattice, the Gaussian-core-plus-halo transmission at the
aperture stations — coded again from the data sheet without CasADi and without importing
:mod:`cbf_tune.plants.lebt`, for cross-checking and for timing. Differences in method, on purpose:

* integration by :func:`scipy.integrate.solve_ivp` (adaptive Dormand–Prince 8(5,3),
  ``rtol = 1e-11``, ``atol = 1e-15`` m) restarted at every element edge and aperture
  station, instead of fixed-step RK4 at 1 cm;
* the Jacobian by central differences (step ``1e-3`` DVM) instead of forward sensitivities.

Model (see :mod:`cbf_tune.plants.lebt` for the sources of every number):

    σ'' + k σ − f K / (2(σx + σy)) − ε² / σ³ = 0   per plane, k_y = −k_x = G/Bρ in a quad
    b = Π_stations [1 − 0.9 exp(−r²/s²) − 0.1 exp(−r²/(6.25 s²))],  s² = σx² + σy²
    J = 50 (σx² + σy²) [σ in cm at the DTL entrance],  h = 100 (b − 0.8)

with stations every 0.2 m of 25.4 mm pipe, plus TDBA01 and the DTL entrance at 10 mm.
Knobs θ are the six tuned quads in DVM units, G = 0.089151 T/m · θ.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

__all__ = ["DEFAULT", "envelope", "values", "values_and_jacobian"]

# 750 keV H⁻: p = √(T² + 2 T mc²), Bρ = p / 299.792458
_MC2 = 939.294
_T = 0.750
_P = math.sqrt(_T * _T + 2.0 * _T * _MC2)
_BRHO = _P / 299.792458
_BG = _P / _MC2
_I0 = 4.0 * math.pi * 8.8541878128e-12 * 299_792_458.0 * _MC2 * 1e6
_K = 2.0 * 0.015 / (_I0 * _BG**3)

_EX, _EY = 5.45e-6, 4.19e-6
_SIGMA0 = (
    math.sqrt(0.47 * _EX),
    -0.095 * math.sqrt(_EX / 0.47),
    math.sqrt(0.60 * _EY),
    0.102 * math.sqrt(_EY / 0.60),
)

_DVM = 0.089151  # T/m per DVM unit
_SPACING = 0.2  # pipe stations [m]

# (length [m], gradient [T/m] or knob index as str, space-charge fraction), HPSim tbtd.sql
_LINE = [
    (0.20557, 0.0, 0.26),
    (0.15208, 0.0, 0.26),
    (0.07395, 0.0, 0.26),
    (0.05286, 0.0, 0.26),
    (0.1034, "0", 0.26),  # TBQL005V01
    (0.07273, 0.0, 0.26),
    (0.1034, "1", 0.26),  # TBQL005V02
    (0.07679, 0.0, 0.26),
    (0.1034, "2", 0.26),  # TBQL005V03
    (0.07679, 0.0, 0.26),
    (0.1034, "3", 0.26),  # TBQL005V04
    (0.06018, 0.0, 0.26),
    (0.79308, 0.0, 0.26),
    (0.79308, 0.0, 0.26),
    (0.14283, 0.0, 0.26),  # TBEM04 at its exit: 0.40 from here on
    (0.04748, 0.0, 0.40),
    (0.1034, 0.878745552096, 0.40),  # TBQL006V01
    (0.07679, 0.0, 0.40),
    (0.1034, -2.98868619386496, 0.40),  # TBQL006V02
    (0.0421, 0.0, 0.40),
    (0.08793, 0.0, 0.40),
    (0.06018, 0.0, 0.40),
    (0.1034, "4", 0.40),  # TBQL006V03
    (0.07273, 0.0, 0.40),
    (0.1034, "5", 0.40),  # TBQL006V04
    (0.14425, 0.0, 0.40),
    (0.29965, 0.0, 0.40),
    (1.6372 * 0.15707963267949, 0.0, 0.40),  # TDBM01 as a drift
    (0.15835, 0.0, 0.40),  # TDBA01 (10 mm) at its exit
    (0.30645, 0.0, 0.40),
    (0.02, 0.0, 0.40),
    (0.02, 0.0, 0.40),
    (0.02, 0.0, 0.40),
    (0.02, 0.0, 0.40),
    (0.36877, 0.0, 0.40),
    (0.11462, 0.0, 0.40),
    (0.08405, 0.0, 0.40),
    (0.1028, -2.50565511698528, 0.40),  # TDQL001V01
    (0.07717, 0.0, 0.40),
    (0.10278, 4.65965900699259, 0.40),  # TDQL001V02
    (0.19756, 0.0, 0.40),
    (0.1028, -5.94156896619775, 0.40),  # TDQL001V03
    (0.07846, 0.0, 0.40),
    (0.1028, 5.27735624624285, 0.40),  # TDQL001V04
    (0.04219, 0.0, 0.40),
    (0.35632, 0.0, 0.40),  # DTL entrance (10 mm) at its exit
]
_TDBA01_AFTER = 28  # index of TDDR01 in _LINE
_STORED = np.array(
    [
        0.208002709716,
        -2.92456430035584,
        4.85421897275136,
        -2.45354012550864,
        3.79220538715536,
        -1.833786641556,
    ]
)
#: Default setting [DVM]: the stored gradients over the calibration.
DEFAULT = _STORED / _DVM


def _transmission(sx: float, sy: float, r: float) -> float:
    s2 = sx * sx + sy * sy
    return 1.0 - 0.9 * math.exp(-r * r / s2) - 0.1 * math.exp(-r * r / (6.25 * s2))


def _run(theta: np.ndarray, dense: bool = False) -> tuple[float, float, list[np.ndarray]]:
    """Integrate the line; return (σx, σy at the end, b, pieces of the solution if dense)."""
    total = sum(L for L, _, _ in _LINE)
    stations = [i * _SPACING for i in range(1, int(total / _SPACING) + 2)]
    stations = [x for x in stations if x < total - 1e-9]
    y = np.array(_SIGMA0)
    b = 1.0
    s = 0.0
    pieces: list[np.ndarray] = []
    for idx, (length, g, f) in enumerate(_LINE):
        grad = _DVM * float(theta[int(g)]) if isinstance(g, str) else g
        k = -grad / _BRHO  # H⁻: the magnet's positive gradient defocuses in x
        c = 0.5 * f * _K

        def rhs(_s: float, z: np.ndarray, k: float = k, c: float = c) -> list[float]:
            sx, dsx, sy, dsy = z
            sc = c / (sx + sy)
            return [dsx, -k * sx + sc + _EX * _EX / sx**3, dsy, k * sy + sc + _EY * _EY / sy**3]

        end = s + length
        cuts = [x for x in stations if s + 1e-9 < x < end - 1e-9] + [end]
        a = s
        for cut in cuts:
            sol = solve_ivp(
                rhs, (a, cut), y, method="DOP853", rtol=1e-11, atol=1e-15, dense_output=False
            )
            if dense:
                pieces.append(np.vstack([sol.t, sol.y[0], sol.y[2]]))
            y = sol.y[:, -1]
            if any(abs(cut - x) <= 1e-9 for x in stations):
                b *= _transmission(y[0], y[2], 0.0254)
            a = cut
        if idx == _TDBA01_AFTER:
            b *= _transmission(y[0], y[2], 0.010)
        s = end
    b *= _transmission(y[0], y[2], 0.010)  # DTL entrance
    return float(y[0]), float(y[2]), b, pieces


def values(theta: np.ndarray) -> tuple[float, np.ndarray]:
    """J and h (shape (1,)) at one setting θ [DVM] of the six tuned quads."""
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (6,):
        raise ValueError(f"theta must have shape (6,), got {theta.shape}")
    sx, sy, b, _ = _run(theta)
    J = 50.0 * ((100.0 * sx) ** 2 + (100.0 * sy) ** 2)
    return J, np.array([100.0 * (b - 0.8)])


def values_and_jacobian(
    theta: np.ndarray, step: float = 1e-3
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """J, h, ∂J/∂θ (n,) and ∂h/∂θ (1, n) by central differences with ``step`` [DVM]."""
    theta = np.asarray(theta, dtype=float)
    J, h = values(theta)
    n = theta.shape[0]
    dJ = np.empty(n)
    dh = np.empty((1, n))
    for j in range(n):
        tp, tm = theta.copy(), theta.copy()
        tp[j] += step
        tm[j] -= step
        Jp, hp = values(tp)
        Jm, hm = values(tm)
        dJ[j] = (Jp - Jm) / (2 * step)
        dh[0, j] = (hp[0] - hm[0]) / (2 * step)
    return J, h, dJ, dh


def envelope(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s [m], σx [m], σy [m]) at the integrator's own steps along the line."""
    *_, pieces = _run(np.asarray(theta, dtype=float), dense=True)
    arr = np.hstack(pieces)
    return arr[0], arr[1], arr[2]

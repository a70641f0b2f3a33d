"""Plain-numpy reference of the pRad Line C surrogate (``plants/prad.py``), written independently.

Same physics, units and numbers as :class:`cbf_tune.plants.prad.PRadPlant` (see that module's
docstring for the sources), but computed differently, so that an agreement of the two
checks both:

* quadrupole matrices in closed form, ``cos``/``sin`` for k > 0 and ``cosh``/``sinh`` for
  k < 0 (the plant uses the power series of the data sheet, smooth through k = 0);
* the beam matrix at every sample point inside an element is transported *directly* from the
  element entrance with R(l) for the distance l travelled in it (the plant chains one-slice
  matrices);
* the loss integrals use :func:`scipy.integrate.simpson` element by element.

Knob units: θᵢ = Gᵢ/G₀ᵢ with G₀ = [4, −4, 3, −3] T/m (channels AQM1, AQM2, XQM3, XQM4).
J [m²] = (σx − 0.025)² + (σy − 0.025)² at the end of the line, h = b − 0.80 (b dimensionless).

Public functions
----------------
``values(theta) -> (J, h)``
    J as a float, h of shape (1,).
``values_and_jacobian(theta) -> (J, h, dJ, dh)``
    plus ∂J/∂θ of shape (4,) and ∂h/∂θ of shape (1, 4) by central differences.
``envelope(theta) -> (s, sigma_x, sigma_y)``
    rms sizes [m] along s [m].

Drift parameters of the plant are not modelled here (nominal machine only).
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import simpson

__all__ = ["BRHO", "G0", "envelope", "loss", "values", "values_and_jacobian"]

#: Proton rest energy [MeV] and kinetic energy [MeV] (data sheet, "Constants").
MC2 = 938.272
T_KIN = 800.0
#: Magnetic rigidity [T·m] = p [MeV/c] / 299.792458, p = sqrt(T² + 2 T mc²).
BRHO = np.sqrt(T_KIN**2 + 2.0 * T_KIN * MC2) / 299.792458

#: Default gradients [T/m] of AQM1, AQM2, XQM3, XQM4.
G0 = np.array([4.0, -4.0, 3.0, -3.0])

#: Lattice: (kind, length [m], index of the quad's knob or -1 for a drift).
LATTICE = (
    (3.0, -1),
    (0.6, 0),
    (2.0, -1),
    (0.6, 1),
    (10.0, -1),
    (0.6, 2),
    (2.0, -1),
    (0.6, 3),
    (8.0, -1),
)

SIGMA0 = 1.0e-3  # initial rms size [m], both planes
SIGMAP0 = 2.0e-3  # initial rms divergence [rad], both planes
K1 = 0.02  # linear (halo) loss coefficient [1/m²]
K2 = 100.0  # pipe-contact loss coefficient [1/m³]
R_PIPE = 0.05  # beam pipe radius [m]
TARGET = 0.025  # target rms spot size at the end [m]
B_MIN = 0.80  # safety threshold on the beam remaining

#: Sample spacing [m] along s (every element length is an even multiple of it).
SLICE = 0.1
#: Central-difference step in knob units (θ ~ 1): balances truncation (∝ step²) against
#: round-off (∝ eps/step); about eps^(1/3) ≈ 6e-6.
FD_STEP = 1e-5


def _cs(k: float, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form C(l), S(l) of a quad of strength ``k`` [1/m²] for distances ``length`` [m]."""
    if k > 0.0:
        w = np.sqrt(k)
        return np.cos(w * length), np.sin(w * length) / w
    if k < 0.0:
        w = np.sqrt(-k)
        return np.cosh(w * length), np.sinh(w * length) / w
    return np.ones_like(length), length.copy()


def _plane(ks: np.ndarray) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """σ along the line for one plane with quad strengths ``ks`` [1/m²].

    Returns the sizes at all sample points (element ends shared) and, per element, the
    local coordinate and σ samples used for its Simpson integral.
    """
    sig = np.array([[SIGMA0**2, 0.0], [0.0, SIGMAP0**2]])
    pieces: list[tuple[np.ndarray, np.ndarray]] = []
    for length, iq in LATTICE:
        n = round(length / SLICE)
        loc = np.linspace(0.0, length, n + 1)
        k = ks[iq] if iq >= 0 else 0.0
        c, s = _cs(k, loc)
        # σ11(l) = C² Σ11 + 2 C S Σ12 + S² Σ22
        s11 = c * c * sig[0, 0] + 2.0 * c * s * sig[0, 1] + s * s * sig[1, 1]
        pieces.append((loc, np.sqrt(s11)))
        r = np.array([[c[-1], s[-1]], [-k * s[-1], c[-1]]])
        sig = r @ sig @ r.T
    sizes = np.concatenate([pieces[0][1]] + [p[1][1:] for p in pieces[1:]])
    return sizes, pieces


def _check(theta: np.ndarray) -> np.ndarray:
    th = np.asarray(theta, dtype=float)
    if th.shape != (4,) or not np.all(np.isfinite(th)):
        raise ValueError(f"theta must be 4 finite values (G/G0 of AQM1..XQM4), got {theta!r}")
    return th


def _strengths(theta: np.ndarray) -> np.ndarray:
    """k [1/m²] of the four quads in x (y has −k)."""
    return theta * G0 / BRHO


def envelope(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """s [m], σx [m], σy [m] at every sample point of the line."""
    th = _check(theta)
    ks = _strengths(th)
    sx, _ = _plane(ks)
    sy, _ = _plane(-ks)
    s = np.linspace(0.0, sum(length for length, _ in LATTICE), sx.shape[0])
    return s, sx, sy


def loss(theta: np.ndarray) -> tuple[float, float, float, float]:
    """(halo loss k₁∫(X+Y)ds, contact loss k₂∫[(X−r_p)⁺² + (Y−r_p)⁺²]ds, σx end, σy end)."""
    th = _check(theta)
    ks = _strengths(th)
    _, px = _plane(ks)
    _, py = _plane(-ks)
    halo = 0.0
    contact = 0.0
    for (loc, x), (_, y) in zip(px, py):
        halo += simpson(x + y, x=loc)
        contact += simpson(
            np.maximum(x - R_PIPE, 0.0) ** 2 + np.maximum(y - R_PIPE, 0.0) ** 2, x=loc
        )
    return K1 * halo, K2 * contact, float(px[-1][1][-1]), float(py[-1][1][-1])


def values(theta: np.ndarray) -> tuple[float, np.ndarray]:
    """J [m²] and h (shape (1,)) at one setting θ (shape (4,), θᵢ = Gᵢ/G₀ᵢ)."""
    halo, contact, sx, sy = loss(theta)
    b = 1.0 - halo - contact
    J = (sx - TARGET) ** 2 + (sy - TARGET) ** 2
    return float(J), np.array([b - B_MIN])


def values_and_jacobian(
    theta: np.ndarray,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """J, h, ∂J/∂θ (4,) and ∂h/∂θ (1, 4) by central differences with step :data:`FD_STEP`."""
    th = _check(theta)
    J, h = values(th)
    dJ = np.empty(4)
    dh = np.empty((1, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = FD_STEP
        jp, hp = values(th + e)
        jm, hm = values(th - e)
        dJ[j] = (jp - jm) / (2.0 * FD_STEP)
        dh[0, j] = (hp[0] - hm[0]) / (2.0 * FD_STEP)
    return J, h, dJ, dh

r"""LEBT steering: three steerers, collimator current as safety, downstream current as cost.

Model of the paper's in-hardware demonstration (section "Experimental LEBT Tuning"):
Safe ES moves three LEBT steering magnets so that the beam current reaching the end
of the line, :math:`I_b`, is maximized in magnitude while the current intercepted at a
collimator, :math:`I_c`, stays within −0.5 mA. Every number is from the data sheet
(``plants-datasheet.md``, section "LEBT steering"); the paper itself gives the cost and
safety functions, the channel names and the Safe ES parameters, not the beamline.
This is a surrogate of the machine, not a measurement of it.

Knobs
-----
``TBSM402P01``, ``TBSM502P01``, ``TBSM602P01`` (steerers TBSM04/05/06, at about 0,
1.115 and 3.528 m along the modelled line): normalized settings
:math:`u_i \in [-1, 1]`, kick :math:`\vartheta_i = 5\ \text{mrad} \cdot u_i`
(``Knob.scale = 5``, ``physical_unit = "mrad"``). Default u = 0, the stored setting.

Model
-----
Centroid at the DTL entrance, in mm and mrad (m/rad = mm/mrad, so A keeps its numbers):

.. math::

    z = \begin{pmatrix} y \\ y' \end{pmatrix} = z_0 + A\,\vartheta, \qquad
    A = \begin{pmatrix} -0.638 & -0.930 & 0.578 \\ 2.841 & 2.391 & -2.922 \end{pmatrix},
    \qquad z_0 = (1.5\ \text{mm},\ 0),

with A [mm/mrad; mrad/mrad] from the LEBT lattice at nominal quads and z₀ the orbit
error (the drift parameters ``p = (y0 [mm], yp0 [mrad])``, nominal (1.5, 0)).

Collimator (half-width w = 4.5 mm, axis offset d = 2.88 mm from the line's axis, beam
rms σ_y = 2.25 mm, σ_x = 2.28 mm there), intercepted fraction of a Gaussian beam:

.. math::

    F_c = 1 - \tfrac12\Big[\operatorname{erf}\frac{w - (y - d)}{\sqrt2\,σ_y}
          + \operatorname{erf}\frac{w + (y - d)}{\sqrt2\,σ_y}\Big]
          \operatorname{erf}\frac{w}{\sqrt2\,σ_x}.

*Which y.* The data sheet defines a single centroid, the one at the DTL entrance, and
gives no transfer matrix to the collimator; with that y in :math:`F_c` its three IPOPT
checks below are reproduced to the quoted three decimals (the tests assert it), so this
module reads the sheet that way: the collimator (TDBA01, in the TD section just before
the DTL) sees the DTL-entrance centroid. A collimator-plane centroid would need a
second matrix the sheet does not have.

Downstream transmission and currents (negative: H⁻ beam of 2.5 mA):

.. math::

    T_d = 0.985\,\exp\!\Big(-\frac{y^2}{2 (1.5\ \text{mm})^2}
          - \frac{y'^2}{2 (1.5\ \text{mrad})^2}\Big),\quad
    I_c = -2.5\ \text{mA}\cdot F_c,\quad
    I_b = -2.5\ \text{mA}\cdot (1 - F_c)\,T_d,

``I_c`` is channel TDBA001101, ``I_b`` is TDCM001102. Cost and safety (paper):

.. math::

    J = I_b\ [\text{mA}], \qquad h = w_h\,(0.5\ \text{mA} + I_c),\quad w_h = 10\ \text{mA}^{-1},

so h ≥ 0 is −0.5 mA ≤ I_c ≤ 0 (h is dimensionless). Why J and h fight: the collimator
is centred at y = d = 2.88 mm, so a beam *centred in the collimator* (y = d) loses least
there (:math:`F_c = 1 - \operatorname{erf}(w/\sqrt2σ_y)\operatorname{erf}(w/\sqrt2σ_x)
\approx 0.0917`, I_c ≈ −0.229 mA, h ≈ 2.71, the largest h can be) but sits 2.88 mm off the
downstream axis (:math:`T_d` ≈ 0.156 at y' = 0, I_b ≈ −0.354 mA); the downstream current
wants y → 0 and y' → 0 instead.

Optima
------
J and h depend on u only through z, an affine map of rank 2 from three knobs: **the set
of optimal settings is a line in u** (all three steerers act in the same plane), along
the null direction of A,

    v = (0.7610, −0.1266, 0.6363)  (unit; the data sheet's [0.761, −0.127, 0.636]).

This is the honest physics of one-plane steering, and it is kept: the data sheet gives no
number for a coupling to the other plane, and one invented to make the optimum a point
would be a placeholder. Use :meth:`SteeringPlant.optimal_set` (the segment of optimal
settings inside the knob box) and its ``distance`` to score a result, not the distance
to the single point IPOPT happens to return (which depends on its start). Along v the
true gradient is zero, so noise in the estimated gradient can move an ES run slowly
along the line; that moves u but not J or h.

In z the optimum is unique, with y' = 0 exactly (y' only enters T_d):

* constrained: the root of F_c(y) = 0.2 below d, y* = 0.6367 mm:
  I_b = −1.800 mA, I_c = −0.500 mA, h = 0 (the paper: −1.8 mA and about −0.5 mA);
  the smallest change from u = 0 that reaches it is
  u = (−0.1133, 0.3966, 0.2144) + s·v (the minimum-norm point, s = 0);
* unconstrained: y = 0.3353 mm, I_b = −1.844 mA with I_c = −0.581 mA (h = −0.81, unsafe);
* stored setting u = 0: I_b = −1.297 mA, I_c = −0.329 mA (h = 1.71, safe).

The operators' "manual optimum" in the paper corresponds to the model's constrained
optimum; u = 0, with the 1.5 mm orbit error, plays the detuned start the paper recovers
from. :func:`optimal_centroid` gives y* by a scalar root/minimization, independently of
IPOPT. An orbit drift (a change of z₀) moves the line of optimal settings but not the
optimal currents (as long as the line stays inside the knob box).

Noise
-----
White Gaussian noise per sample, σ = 0.05 mA on I_b and 0.02 mA on I_c (the data
sheet's choice; the paper gives none), averaged over N = 10 samples per measurement
(the paper's 10-point average); J and h are computed from the averaged currents, so
their noise is σ_J = 0.05/√10 ≈ 0.0158 mA and σ_h = 10·0.02/√10 ≈ 0.0632. Noise is on by
default, as on the machine; ``noise=False`` (or zero levels) gives the exact model. The
noisy currents are not clipped at 0 (a clipped reading would be biased). The base
class's ``noise_J``, ``noise_h`` hold the equivalent per-sample levels on J and h
(σ_b and w_h·σ_c), so generic code sees that the plant is noisy.

Signals
-------
``I_b``, ``I_c`` [mA] (noisy in :meth:`measure`), and the noise-free model internals
``y`` [mm], ``yp`` [mrad], ``F_c``, ``T_d``.

Safe ES parameters (``es_defaults``)
-------------------------------------
The paper's: dt = 0.359 s, a = 0.1 (0.5 mrad), k = 0.03, ω_f = 1 rad/s,
ω = (1, 1.375, 1.75) rad/s, c = 1, M⁺ = 1e4. Warm-up 35 steps = 12.6 s: two periods of
the slowest dither (2π/1 s = 17.5 steps each; the paper uses 1–3), i.e. 12.6 estimator
time constants 1/ω_f, so the start-up transient of the estimators (e^{-12.6} ≈ 3e-6) has
decayed and the demodulated gradients span whole dither periods before θ moves.
Episode 300 steps (108 s): near the barrier the filter lets h fall no faster than
ḣ = −c·k·ω_f·h, a time constant 1/(c·k·ω_f) = 33 s = 93 steps, so the paper's 100
steps are about one time constant; 300 steps (3.2 of them, h within e^{-3.2} ≈ 4 % of
its start value above the barrier) leave room for the study's detuning and recovery.

Known limit: the paper's gains are too large for this surrogate in these knob units
-----------------------------------------------------------------------------------
The rows of A are nearly anti-parallel (cosine −0.956) and y' (2.4–2.9 mrad per mrad of
kick) has a downstream acceptance of only 1.5 mrad rms, so the Hessian of J in u is
stiff along y' and soft along y: eigenvalues ≈ (0, 0.63, 329) mA per unit² at u = 0 and
(0, 2.9, 480) at the constrained optimum. For gradient descent through ES's first-order
estimator filter, integrated by Euler at step dt, the linearized loop (θ ← θ −
dt·k·ω_f·G, G ← G − dt·ω_f·(G − λθ)) is stable only for λ < 1/(k·ω_f·dt) = 93 per unit²
with the paper's numbers: the stiff direction exceeds that by a factor 3.5–5 (the
demodulated gradient's gain below 1, about 0.5–0.75 for ω ≈ ω_f, lifts the bound to
roughly 120–190, still short). The dither is also large on this scale: 0.5 mrad of kick
moves y' by up to 1.5 mrad, one acceptance rms. Measured while writing this module: Safe
ES with ``es_defaults`` (``cbf_tune.SafeES``, and an independent Euler loop, which
agree) from u = 0 lost the beam (I_b ≈ 0 at step 200), with and without noise; in a scan
of 16 pairs with k ∈ [0.001, 0.02] and a ∈ [0.01, 0.1] (up to 2000 steps) the best got
to −1.67 mA (noise off, k = 0.01, a = 0.01), none to −1.8 mA; nor did a y' acceptance
raised to 8 mrad (−1.67 mA after 300 steps; y' = 0 at the optima and at u = 0, so that
change would leave the sheet's IPOPT numbers as they are). A smaller k reduces the
problem but, with a Hessian condition number of about 170 (stiff/soft), the soft
direction then converges over thousands of steps. The Hessian and stability numbers are
asserted in the tests; the kept values are the paper's, so a study shows this limit
rather than hides it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from cbf_tune.errors import ParameterError
from cbf_tune.plant_api import CasadiPlant, DriftFn, Knob, SignalInfo
from cbf_tune.validation import finite_array, positive

__all__ = [
    "A_MATRIX",
    "SteeringOptimalSet",
    "SteeringPlant",
    "null_direction",
    "optimal_centroid",
]

#: Kick per knob unit [mrad].
KICK_PER_UNIT = 5.0
#: Centroid response at the DTL entrance to the three kicks: rows y [mm/mrad], y' [mrad/mrad].
A_MATRIX = ((-0.638, -0.930, 0.578), (2.841, 2.391, -2.922))
#: Nominal orbit error at the DTL entrance with all steerers at 0: y [mm], y' [mrad].
Z0 = (1.5, 0.0)
#: Collimator half-width w [mm], axis offset d [mm], beam rms σ_y, σ_x there [mm].
COLL_HALF_WIDTH = 4.5
COLL_OFFSET = 2.88
COLL_SIGMA_Y = 2.25
COLL_SIGMA_X = 2.28
#: Downstream: peak transmission, and the rms acceptance in y [mm] and y' [mrad].
T_MAX = 0.985
ACC_Y = 1.5
ACC_YP = 1.5
#: Beam current out of the source [mA] (H⁻, so the readings are negative).
I_BEAM = 2.5
#: Safety: |I_c| ≤ 0.5 mA, weight w_h [1/mA].
I_C_LIMIT = 0.5
W_H = 10.0
#: Default noise: σ per sample on I_b and I_c [mA], samples averaged per measurement.
NOISE_IB = 0.05
NOISE_IC = 0.02
N_AVERAGE = 10

#: Fraction of the beam passing the collimator in x (a constant: nothing steers x).
_PASS_X = math.erf(COLL_HALF_WIDTH / (math.sqrt(2.0) * COLL_SIGMA_X))


#: Diagnostics returned as the model's third output (built once: read on every call).
_SIGNALS = (
    SignalInfo("I_b", "mA", "beam current at the end of the line (noisy in measure)"),
    SignalInfo("I_c", "mA", "current intercepted at the collimator (noisy in measure)"),
    SignalInfo("y", "mm", "centroid at the DTL entrance (model, noise-free)"),
    SignalInfo("yp", "mrad", "centroid angle at the DTL entrance (model, noise-free)"),
    SignalInfo("F_c", "1", "fraction intercepted at the collimator (model)"),
    SignalInfo("T_d", "1", "downstream transmission of what passes the collimator"),
)
_Z0_ARRAY = np.array(Z0, dtype=float)
_Z0_ARRAY.flags.writeable = False


def null_direction() -> np.ndarray:
    """Unit vector v with A·v = 0 (first component > 0): the line of optimal settings.

    Returns
    -------
    ndarray, shape (3,)
        v ≈ (0.7610, −0.1266, 0.6363), dimensionless (knob units).
    """
    a = np.asarray(A_MATRIX)
    v = np.cross(a[0], a[1])
    v /= np.linalg.norm(v)
    return v if v[0] > 0 else -v


def _fc_numpy(y: np.ndarray | float) -> np.ndarray:
    """Collimator intercepted fraction F_c(y) for centroid y [mm] (numpy)."""
    from scipy.special import erf

    s = math.sqrt(2.0) * COLL_SIGMA_Y
    off = np.asarray(y, dtype=float) - COLL_OFFSET
    passed_y = 0.5 * (erf((COLL_HALF_WIDTH - off) / s) + erf((COLL_HALF_WIDTH + off) / s))
    return 1.0 - passed_y * _PASS_X


def optimal_centroid(*, constrained: bool = True) -> tuple[float, float]:
    """Optimal centroid ``(y*, y'*)`` at the DTL entrance, by a scalar root or minimization.

    y' only enters T_d, which is largest at y' = 0, so y'* = 0 exactly. Then, with
    y < d (the side of the downstream axis):

    * constrained: J decreases towards the unconstrained y, which violates h ≥ 0, so
      the constraint is active: F_c(y*) = I_c,lim / I_beam = 0.2, solved by Brent's method
      on [0, d], where F_c decreases monotonically;
    * unconstrained: y* minimizes −(1 − F_c(y))·exp(−y²/(2·1.5²)) on [0, d] (bounded
      Brent to 1e-12 mm).

    Independent of the CasADi graph and IPOPT (used by the tests to check both).

    Returns
    -------
    (y, yp) : tuple of float
        Centroid [mm] and angle [mrad].
    """
    from scipy.optimize import brentq, minimize_scalar

    if constrained:
        target = I_C_LIMIT / I_BEAM
        y = brentq(lambda y: float(_fc_numpy(y)) - target, 0.0, COLL_OFFSET, xtol=1e-14)
    else:
        res = minimize_scalar(
            lambda y: -(1.0 - float(_fc_numpy(y))) * math.exp(-(y**2) / (2 * ACC_Y**2)),
            bounds=(0.0, COLL_OFFSET),
            method="bounded",
            options={"xatol": 1e-12},
        )
        y = float(res.x)
    return float(y), 0.0


@dataclass(frozen=True)
class SteeringOptimalSet:
    """The segment of optimal settings ``theta + s·direction``, s ∈ [s_min, s_max], in the box.

    Attributes
    ----------
    theta : ndarray, shape (3,)
        One optimal setting (IPOPT's) [knob units].
    direction : ndarray, shape (3,)
        Unit null direction of A (see :func:`null_direction`).
    s_min, s_max : float
        Range of s that keeps the setting inside the knob bounds.
    J : float
        Optimal cost I_b [mA] (the same along the segment).
    h : ndarray, shape (1,)
        Safety value there.
    constrained : bool
        Whether h ≥ 0 was imposed.
    """

    theta: np.ndarray
    direction: np.ndarray
    s_min: float
    s_max: float
    J: float
    h: np.ndarray
    constrained: bool

    def nearest(self, theta: Any) -> np.ndarray:
        """The optimal setting nearest to ``theta`` ((3,) or (B, 3)), same shape."""
        th = np.asarray(theta, dtype=float)
        s = np.clip((th - self.theta) @ self.direction, self.s_min, self.s_max)
        return self.theta + np.multiply.outer(s, self.direction)

    def distance(self, theta: Any) -> np.ndarray:
        """Euclidean distance [knob units] from ``theta`` ((3,) or (B, 3)) to the segment."""
        th = np.asarray(theta, dtype=float)
        return np.linalg.norm(th - self.nearest(th), axis=-1)


class SteeringPlant(CasadiPlant):
    """LEBT steering (3 steerers, one plane): J = I_b [mA], h = 10·(0.5 + I_c).

    Parameters
    ----------
    noise : bool
        Measurement noise on (default, as on the machine) or off (the exact model).
    noise_Ib, noise_Ic : float
        Standard deviation of one sample of I_b and of I_c [mA] (default 0.05, 0.02).
    n_average : int
        Samples averaged per measurement (default 10, the paper's 10-point average).
    drift : callable t -> array (2,), optional
        Offsets of the orbit error (y0 [mm], yp0 [mrad]) at time t [s].
    kick_per_unit : float
        Kick of one knob unit [mrad] (default 5, the data sheet's). The physical range
        stays ±5 mrad: the knob bounds become ±5/kick_per_unit. With the paper's ES gains
        this surrogate is stable only for kick_per_unit ≲ 2.2 mrad (module docstring,
        "Known limit"; ``cbf-tune reproduce steering`` shows 5 and 1 mrad side by side).
    out_of_bounds, seed
        See :class:`cbf_tune.plant_api.Plant`.
    """

    name: ClassVar[str] = "steering"
    #: Model version (see :attr:`cbf_tune.Plant.version`): change it when the model changes.
    version: ClassVar[str] = "1"
    title: ClassVar[str] = "LEBT steering: 3 steerers, collimator current ≤ 0.5 mA (experiment)"
    es_defaults: ClassVar[dict[str, Any]] = {
        "dt": 0.359,
        "a": 0.1,
        "k": 0.03,
        "omega_f": 1.0,
        "omegas": (1.0, 1.375, 1.75),
        "c": 1.0,
        "m_plus": 1e4,
        "warmup_steps": 35,
        "steps": 300,
    }

    knobs = tuple(
        Knob(
            ch,
            "1",
            0.0,
            -1.0,
            1.0,
            f"steerer {ch[:6]} at {s:g} m along the modelled line (kick in y)",
            scale=KICK_PER_UNIT,
            physical_unit="mrad",
        )
        for ch, s in (("TBSM402P01", 0.0), ("TBSM502P01", 1.115), ("TBSM602P01", 3.528))
    )
    cost = SignalInfo("I_b", "mA", "beam current at the end of the line (TDCM001102), negative")
    safety = (
        SignalInfo(
            "h",
            "1",
            "10/mA·(0.5 mA + I_c): collimator current I_c (TDBA001101) within −0.5 mA",
        ),
    )
    drift_info = (
        SignalInfo("y0", "mm", "orbit error: centroid y at the DTL entrance with u = 0"),
        SignalInfo("yp0", "mrad", "orbit error: centroid angle y' at the DTL entrance with u = 0"),
    )

    def __init__(
        self,
        *,
        noise: bool = True,
        noise_Ib: float = NOISE_IB,
        noise_Ic: float = NOISE_IC,
        n_average: int = N_AVERAGE,
        drift: DriftFn | str | None = None,
        kick_per_unit: float = KICK_PER_UNIT,
        out_of_bounds: Literal["raise", "clip"] = "raise",
        seed: int | np.random.Generator | None = None,
    ) -> None:
        self.kick_per_unit = positive(
            "kick_per_unit", kick_per_unit, hint="kick of one knob unit [mrad], e.g. 5 or 1."
        )
        if self.kick_per_unit != KICK_PER_UNIT:  # same ±5 mrad range in the new unit
            r = KICK_PER_UNIT / self.kick_per_unit
            self.knobs = tuple(
                dataclasses.replace(
                    k, lower=k.lower * r, upper=k.upper * r, scale=self.kick_per_unit
                )
                for k in type(self).knobs
            )
        s_b = positive("noise_Ib", noise_Ib, allow_zero=True, hint="σ of one I_b sample [mA].")
        s_c = positive("noise_Ic", noise_Ic, allow_zero=True, hint="σ of one I_c sample [mA].")
        if not isinstance(noise, bool | np.bool_):
            raise ParameterError(f"noise must be True or False, got {noise!r}")
        if not noise:
            s_b = s_c = 0.0
        self.noise_Ib = s_b
        self.noise_Ic = s_c
        # J = I_b and h = w_h·(0.5 + I_c) are affine in the currents: these are the
        # equivalent per-sample levels on J and h (read by generic code, e.g. check_plant).
        super().__init__(
            drift=drift,
            noise_J=s_b,
            noise_h=W_H * s_c,
            n_average=n_average,
            out_of_bounds=out_of_bounds,
            seed=seed,
        )

    def _model_key(self) -> tuple[Any, ...]:
        return (type(self).__qualname__, self.kick_per_unit)

    @property
    def signal_info(self) -> tuple[SignalInfo, ...]:
        return _SIGNALS

    @property
    def drift_nominal(self) -> np.ndarray:
        return _Z0_ARRAY

    def _build_model(self) -> Any:
        import casadi as ca

        th = ca.SX.sym("theta", 3)
        p = ca.SX.sym("p", 2)
        z = p + ca.mtimes(ca.DM(A_MATRIX), self.kick_per_unit * th)
        y, yp = z[0], z[1]
        s = math.sqrt(2.0) * COLL_SIGMA_Y
        off = y - COLL_OFFSET
        passed_y = 0.5 * (ca.erf((COLL_HALF_WIDTH - off) / s) + ca.erf((COLL_HALF_WIDTH + off) / s))
        fc = 1.0 - passed_y * _PASS_X
        td = T_MAX * ca.exp(-(y**2) / (2 * ACC_Y**2) - yp**2 / (2 * ACC_YP**2))
        i_c = -I_BEAM * fc
        i_b = -I_BEAM * (1.0 - fc) * td
        h = W_H * (I_C_LIMIT + i_c)
        sig = ca.vertcat(i_b, i_c, y, yp, fc, td)
        return ca.Function(
            "steering", [th, p], [i_b, h, sig], ["theta", "p"], ["J", "h", "signals"]
        )

    def _add_noise(
        self, J: np.ndarray, h: np.ndarray, signals: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Noise on the currents: N samples each, averaged; J and h from the averages.

        One draw of shape (N, B, 2) from the plant's generator per measurement (I_b in
        column 0, I_c in column 1), so a seed reproduces every measurement.
        """
        if self.noise_Ib == 0.0 and self.noise_Ic == 0.0:
            return J, h, signals
        B = J.shape[0]
        e = self.rng.standard_normal((self.n_average, B, 2)).mean(axis=0)
        i_b = signals["I_b"] + self.noise_Ib * e[:, 0]
        i_c = signals["I_c"] + self.noise_Ic * e[:, 1]
        out = dict(signals)
        out["I_b"], out["I_c"] = i_b, i_c
        return i_b.copy(), (W_H * (I_C_LIMIT + i_c))[:, None], out

    # ----------------------------------------------------------------- optima
    def optimal_set(
        self, *, constrained: bool = True, t: float = 0.0, start: Any = None
    ) -> SteeringOptimalSet:
        """The segment of optimal settings inside the knob box (see the module docstring).

        Parameters
        ----------
        constrained : bool
            Impose h ≥ 0.
        t : float
            Time [s], for a drifting orbit error.
        start : array_like, shape (3,), optional
            IPOPT's start (default: the default setting).

        Raises
        ------
        cbf_tune.errors.PlantError
            If IPOPT does not converge (e.g. the drifted line left the knob box).
        """
        from cbf_tune.errors import PlantError

        opt = self.optimum(start, constrained=constrained, t=t)
        if not opt.success:
            raise PlantError(f"IPOPT did not find the optimum of {self.name!r}: {opt.status}")
        v = null_direction()
        lo, hi = self.lower, self.upper
        with np.errstate(divide="ignore"):
            a = (lo - opt.theta) / v
            b = (hi - opt.theta) / v
        s_min = float(np.max(np.minimum(a, b)))
        s_max = float(np.min(np.maximum(a, b)))
        return SteeringOptimalSet(
            theta=opt.theta,
            direction=v,
            s_min=min(s_min, 0.0),
            s_max=max(s_max, 0.0),
            J=opt.J,
            h=opt.h,
            constrained=bool(constrained),
        )

    def min_norm_setting(self, y: float, yp: float = 0.0, *, t: float = 0.0) -> np.ndarray:
        """The smallest setting u (minimum ‖u‖) that puts the centroid at (y [mm], y' [mrad]).

        u = (5 mrad·A)⁺ (z − z₀(t)); it may lie outside the knob box for a large request.
        """
        z = finite_array("(y, yp)", [y, yp])
        return np.linalg.pinv(self.kick_per_unit * np.asarray(A_MATRIX)) @ (z - self._p_at(t))

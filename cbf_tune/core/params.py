"""Validated, typed hyper-parameters of Safe ES and Classical ES."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import CBFTuneWarning, ParameterError
from ..validation import integer, number, reject_unknown

__all__ = ["ESParams"]


def _real(name: str, value: Any, *, nonneg: bool = False, fix: str = "") -> float:
    """A real number > 0 (>= 0 with ``nonneg``); bools, strings and NaN/inf are refused."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    return number(name, value, positive=not nonneg, nonneg=nonneg, fix=fix)


def _sequence(name: str, value: Any, what: str) -> tuple[Any, ...]:
    """The elements of a 1-D list/tuple/array (a string or a nested list is refused)."""
    if isinstance(value, str | bytes) or np.ndim(value) != 1 or len(value) == 0:
        raise ParameterError(
            f"{name} must be a non-empty sequence of {what}, e.g. [5, 7, 11, 13], got {value!r}"
        )
    return tuple(value)


def _float_or_tuple(name: str, value: Any) -> float | tuple[float, ...]:
    if not isinstance(value, list | tuple | np.ndarray) or np.ndim(value) == 0:
        return _real(name, value)
    vals = _sequence(name, value, "positive amplitudes")
    return tuple(_real(f"{name}[{i}]", v) for i, v in enumerate(vals))


#: Smallest time step [s] and dither amplitude accepted (a nanosecond step, or an amplitude
#: of 10⁻¹² units, is a typo: the estimators' updates underflow against J and h).
MIN_DT, MIN_AMPLITUDE = 1e-9, 1e-12
#: Largest warm-up [steps] accepted (10⁹ steps of the fastest plant take days).
MAX_WARMUP = 10**9


def _radius(value: Any) -> float:
    """The trust radius: a real number > 0, or inf (no cap)."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    return number(
        "trust_radius", value, positive=True, allow_inf=True,
        fix="it caps ‖Δθ̂‖ per step in scaled units; use inf for no cap (the paper's law)",
    )  # fmt: skip


#: Two dither frequencies closer than this fraction of the larger one are refused.
MIN_FREQUENCY_SEPARATION = 0.01


def _check_resolvable(om: tuple[float, ...]) -> None:
    """Refuse dither frequencies that cannot be demodulated apart.

    Criterion: the product of the dithers at ωᵢ and ωⱼ, which the demodulation must
    average away, beats at |ωᵢ − ωⱼ|; it averages to zero only over a beat period
    2π/|ωᵢ − ωⱼ|. Frequencies closer than 1 % of the larger one
    (|ωᵢ − ωⱼ| < 0.01·max(ωᵢ, ωⱼ)) have a beat period longer than 100 periods of the
    faster dither, longer than any tuning run, so the two gradient components cannot be
    told apart. The paper's sets are 10–40 % apart (5, 7, 11, 13: 2/13 = 15 %).
    """
    for i in range(len(om)):
        for j in range(i + 1, len(om)):
            dw = abs(om[i] - om[j])
            if dw < MIN_FREQUENCY_SEPARATION * max(om[i], om[j]):
                beat = math.inf if dw == 0 else 2 * math.pi / dw
                raise ParameterError(
                    f"omegas must be distinct and resolvable: omegas[{i}] = {om[i]:.12g} and "
                    f"omegas[{j}] = {om[j]:.12g} rad/s differ by {dw:.3g} rad/s, less than 1 % "
                    f"of the larger, so their beat period 2π/|Δω| = {beat:.3g} s is too long "
                    f"for the demodulation to tell the two gradient components apart. Give "
                    f"each parameter its own frequency, at least 1 % apart (the paper uses "
                    f"5, 7, 11, 13 rad/s)"
                )


@dataclass(frozen=True, kw_only=True)
class ESParams:
    r"""Hyper-parameters of the ES controllers (the paper's design constants).

    Parameters
    ----------
    dt : float
        Euler step [s] (time between two measurements).
    a : float or sequence of float
        Dither amplitude, one value or one per parameter [knob units].
    k : float
        Adaptation gain (≥ 0; k = 0 only runs the estimators).
    omega_f : float
        Estimator filter rate ω_f [rad/s].
    omegas : sequence of float
        Dither frequencies ω₁ … ωₙ [rad/s], distinct, one per parameter.
    c : float
        CBF rate c > 0: the filter allows ḣ ≥ −c·h.
    m_plus : float
        M⁺ > 0, cap on ‖G_h‖⁻² in the closed-form filter (paper: 1e4).
    warmup_steps : int
        Number of initial steps with k = 0 (paper: 1–3 dither periods).
    penalty : float
        Classical ES with a penalty weight w ≥ 0 descends J − w·Σᵢhᵢ instead of J
        (ignored by Safe ES). For the paper's modified cost J − w·b with
        h = w_h·(b − b₀), use ``penalty = w / w_h``: the two costs differ by a
        constant, which ES cannot see.
    trust_radius : float
        ρ > 0, the trust region: a cap on ‖Δθ̂‖₂ per step, in the controller's units
        (scaled units under a scaling). Default inf: no cap, the paper's law exactly.
        Applies to every algorithm (:mod:`cbf_tune.core.trust`); steps that hit it are
        counted (``StepInfo.capped``, the run's record and summary).
    dither_margin : float
        κ ≥ 0: the law sees the barrier η_h − κ·Σᵢ aᵢ|G_h,ᵢ| instead of η_h, so the
        applied setting θ̂ + a⊙sin(ωt), not only θ̂, is kept safe to first order
        (:mod:`cbf_tune.core.trust`). Default 0: the paper's law; designed gains, the
        machine tuner and the Xopt generator use 1.
    dip_allowance : float
        δ ≥ 0 [h units]: the dip of the applied h below 0 the machine accepts; the margin
        is max{κ·Σᵢ aᵢ|G_h,ᵢ| − δ, 0} (default 0; ignored with κ = 0).

    Notes
    -----
    Validation (at construction): every value a real number (not a bool or a
    string) and finite; dt, a, ω_f, ωᵢ, c, M⁺ > 0; k, penalty ≥ 0; warmup_steps an
    integer ≥ 0. Frequencies must be resolvable: any two at least 1 % apart (see
    :func:`_check_resolvable`: closer ones beat too slowly to be demodulated apart).
    Sampling: with ω·dt > 1 (fewer than ~6 samples per dither period) a
    :class:`~cbf_tune.errors.CBFTuneWarning` is issued, and ω·dt ≥ π (the dither
    aliases) is an error. Estimators: each Euler step multiplies their error by
    1 − ω_f·dt, so ω_f·dt ≥ 2 (divergence) is an error and ω_f·dt > 1 (sign
    alternation) a warning. The number of frequencies (and of
    amplitudes, if a is a sequence) must equal the number of parameters; the
    controllers check that.
    """

    dt: float
    a: float | tuple[float, ...]
    k: float
    omega_f: float
    omegas: tuple[float, ...]
    c: float = 1.0
    m_plus: float = 1e4
    warmup_steps: int = 0
    penalty: float = 0.0
    trust_radius: float = math.inf
    dither_margin: float = 0.0
    dip_allowance: float = 0.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "dt", _real("dt", self.dt, fix="dt is the time step in seconds"))
        set_(self, "a", _float_or_tuple("a", self.a))
        set_(self, "k", _real("k", self.k, nonneg=True, fix="k = 0 runs only the estimators"))
        set_(self, "omega_f", _real("omega_f", self.omega_f))
        freqs = _sequence("omegas", self.omegas, "positive frequencies [rad/s], one per parameter")
        om = tuple(_real(f"omegas[{i}]", w) for i, w in enumerate(freqs))
        _check_resolvable(om)
        set_(self, "omegas", om)
        set_(self, "c", _real("c", self.c))
        set_(self, "m_plus", _real("m_plus", self.m_plus))
        set_(self, "warmup_steps", integer("warmup_steps", self.warmup_steps, minimum=0))
        set_(self, "penalty", _real("penalty", self.penalty, nonneg=True))
        set_(self, "trust_radius", _radius(self.trust_radius))
        set_(
            self,
            "dither_margin",
            _real(
                "dither_margin", self.dither_margin, nonneg=True,
                fix="0 is the paper's law, 1 keeps the dithered setting safe to first order",
            ),
        )  # fmt: skip
        set_(self, "dip_allowance", _real("dip_allowance", self.dip_allowance, nonneg=True))
        self._check_scale()
        wdt = max(om) * self.dt
        if wdt >= math.pi:
            raise ParameterError(
                f"dt = {self.dt:g} s is too coarse for the fastest dither ω = {max(om):g} rad/s: "
                f"ω·dt = {wdt:.6g} >= π, so the dither aliases. Use dt < "
                f"{math.pi / max(om):.6g} s (ideally dt <= {1 / max(om):.4g} s), or every ω "
                f"below π/dt = {math.pi / self.dt:.6g} rad/s"
            )
        if wdt > 1.0:
            warnings.warn(
                f"ω·dt = {wdt:.3g} > 1 for ω = {max(om):g} rad/s and dt = {self.dt:g} s: fewer "
                f"than ~6 samples per dither period; the gradient estimate will be poor. "
                f"Use dt <= {1 / max(om):.4g} s",
                CBFTuneWarning,
                stacklevel=3,
            )
        # each estimator step is x ← x − ω_f·dt·(x − input): the factor 1 − ω_f·dt must
        # lie in (−1, 1) for the explicit Euler estimators to be stable
        fdt = self.omega_f * self.dt
        if fdt >= 2.0:
            raise ParameterError(
                f"ω_f·dt = {self.omega_f:g} rad/s · {self.dt:g} s = {fdt:.3g} >= 2: the "
                f"explicit-Euler estimators (G_J, η_J, G_h, η_h) diverge, since each step "
                f"multiplies their error by 1 − ω_f·dt = {1 - fdt:.3g}. Use "
                f"omega_f < {2 / self.dt:.4g} rad/s (ideally <= {1 / self.dt:.4g}) or a "
                f"smaller dt"
            )
        if fdt > 1.0:
            warnings.warn(
                f"ω_f·dt = {fdt:.3g} > 1 for ω_f = {self.omega_f:g} rad/s and dt = "
                f"{self.dt:g} s: the estimators overshoot and alternate in sign every step "
                f"(factor 1 − ω_f·dt = {1 - fdt:.3g}). Use omega_f <= {1 / self.dt:.4g} rad/s",
                CBFTuneWarning,
                stacklevel=3,
            )

    def _check_scale(self) -> None:
        """dt, a and warm-up inside the ranges a real run has (:data:`MIN_DT` ...)."""
        if self.dt < MIN_DT:
            raise ParameterError(f"dt = {self.dt:g} s is below {MIN_DT:g} s; dt is the time "
                                 f"step in seconds (e.g. 0.01)")  # fmt: skip
        amps = self.a if isinstance(self.a, tuple) else (self.a,)
        if min(amps) < MIN_AMPLITUDE:
            raise ParameterError(f"a = {min(amps):g} is below {MIN_AMPLITUDE:g}: no dither to "
                                 f"measure a gradient with; give the amplitude in the knobs' "
                                 f"units (e.g. a = 0.05)")  # fmt: skip
        if self.warmup_steps > MAX_WARMUP:
            raise ParameterError(f"warmup_steps = {self.warmup_steps} is above {MAX_WARMUP}; "
                                 f"it counts steps of the run (e.g. 50)")  # fmt: skip

    # ------------------------------------------------------------ conveniences
    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], **overrides: Any) -> ESParams:
        """Build from a mapping (config file, plant defaults), rejecting unknown keys.

        Keys that are not fields (such as a plant table's ``steps``) must be
        removed by the caller; an unknown key raises
        :class:`~cbf_tune.errors.UnknownOptionError` naming the valid ones.
        """
        merged = {**values, **overrides}
        reject_unknown("ES parameter", merged, cls.field_names())
        kw = dict(merged)
        om = kw.get("omegas")
        if isinstance(om, int | float | np.integer | np.floating) and not isinstance(om, bool):
            kw["omegas"] = (om,)  # one parameter, one frequency
        elif isinstance(om, list | np.ndarray):
            kw["omegas"] = tuple(om)
        if isinstance(kw.get("a"), list | np.ndarray):
            kw["a"] = tuple(kw["a"])
        return cls(**kw)

    def replace(self, **changes: Any) -> ESParams:
        """A copy with some fields changed (validated again; unknown names rejected)."""
        reject_unknown("ES parameter", changes, self.field_names())
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python dict (lists for sequences), for records and config files."""
        d = dataclasses.asdict(self)
        d["omegas"] = list(self.omegas)
        if isinstance(self.a, tuple):
            d["a"] = list(self.a)
        return d

    def amplitudes(self, n: int) -> np.ndarray:
        """Dither amplitudes as an array of shape (n,), checking the length."""
        if isinstance(self.a, tuple):
            if len(self.a) != n:
                raise ParameterError(
                    f"a has {len(self.a)} amplitudes but there are {n} parameters; give one "
                    f"amplitude or exactly {n}"
                )
            return np.array(self.a, dtype=float)
        return np.full(n, float(self.a))

    def frequencies(self, n: int) -> np.ndarray:
        """Dither frequencies as an array of shape (n,), checking the length."""
        if len(self.omegas) != n:
            raise ParameterError(
                f"omegas has {len(self.omegas)} frequencies but there are {n} parameters; give "
                f"exactly {n} distinct frequencies [rad/s]"
            )
        return np.array(self.omegas, dtype=float)

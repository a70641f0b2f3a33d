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
from ..validation import integer, positive, reject_unknown

__all__ = ["ESParams"]


def _float_or_tuple(name: str, value: Any) -> float | tuple[float, ...]:
    if np.ndim(value) == 0:
        return positive(name, value)
    vals = tuple(positive(f"{name}[{i}]", v) for i, v in enumerate(np.asarray(value).ravel()))
    if not vals:
        raise ParameterError(f"{name} must be a positive float or a non-empty sequence of them")
    return vals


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

    Notes
    -----
    Validation (at construction): every value finite; dt, a, ω_f, ωᵢ, c, M⁺ > 0;
    k ≥ 0; distinct frequencies. Sampling: with ω·dt > 1 (fewer than ~6 samples
    per dither period) a :class:`~cbf_tune.errors.CBFTuneWarning` is issued, and
    ω·dt ≥ π (the dither aliases) is an error. The number of frequencies (and of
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

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "dt", positive("dt", self.dt, hint="dt is the time step in seconds."))
        set_(self, "a", _float_or_tuple("a", self.a))
        set_(
            self,
            "k",
            positive("k", self.k, allow_zero=True, hint="k = 0 runs only the estimators."),
        )
        set_(self, "omega_f", positive("omega_f", self.omega_f))
        if np.ndim(self.omegas) != 1 or len(self.omegas) == 0:
            raise ParameterError(
                f"omegas must be a sequence of positive frequencies [rad/s], one per parameter, "
                f"got {self.omegas!r}"
            )
        om = tuple(positive(f"omegas[{i}]", w) for i, w in enumerate(self.omegas))
        if len(set(om)) != len(om):
            dup = sorted({w for w in om if om.count(w) > 1})
            raise ParameterError(
                f"omegas must be distinct (each parameter needs its own dither frequency to be "
                f"demodulated), got repeated {dup} in {list(om)}"
            )
        set_(self, "omegas", om)
        set_(self, "c", positive("c", self.c))
        set_(self, "m_plus", positive("m_plus", self.m_plus))
        set_(self, "warmup_steps", integer("warmup_steps", self.warmup_steps, minimum=0))
        set_(self, "penalty", positive("penalty", self.penalty, allow_zero=True))
        wdt = max(om) * self.dt
        if wdt >= math.pi:
            raise ParameterError(
                f"dt = {self.dt:g} s is too coarse for the fastest dither ω = {max(om):g} rad/s: "
                f"ω·dt = {wdt:.3g} >= π, so the dither aliases. Use dt < {math.pi / max(om):.4g} s "
                f"(ideally dt <= {1 / max(om):.4g} s) or lower frequencies"
            )
        if wdt > 1.0:
            warnings.warn(
                f"ω·dt = {wdt:.3g} > 1 for ω = {max(om):g} rad/s and dt = {self.dt:g} s: fewer "
                f"than ~6 samples per dither period; the gradient estimate will be poor. "
                f"Use dt <= {1 / max(om):.4g} s",
                CBFTuneWarning,
                stacklevel=3,
            )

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
        if "omegas" in kw:
            kw["omegas"] = tuple(np.atleast_1d(np.asarray(kw["omegas"], dtype=float)).tolist())
        if "a" in kw and np.ndim(kw["a"]) > 0:
            kw["a"] = tuple(np.asarray(kw["a"], dtype=float).ravel().tolist())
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

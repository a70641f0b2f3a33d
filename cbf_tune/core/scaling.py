r"""Scaled coordinates: gains stated per unit of knob range, not per PV unit.

A :class:`Scaling` maps the machine's raw settings θ (PV units) to scaled ones u,

.. math::  \theta = \theta_\text{ref} + s \odot u, \qquad
           J_u = J / \sigma_J, \qquad h_{u,j} = h_j / \sigma_{h,j},

with a positive scale s_i per knob (default: half the bound range, so u ∈ [−1, 1] is the
box when θ_ref is its centre), a J scale σ_J > 0 and an h scale σ_h,j > 0 per safety
metric (default 1). ES runs on (u, J_u, h_u) (:class:`ScaledController`), so the same
gains mean the same thing on a machine whose steerer unit is 5 mrad and on one whose
unit is 1 mrad.

How every quantity transforms (chain rule, exact):

============  ==========================================  =========================
quantity      scaled from raw                             raw from scaled
============  ==========================================  =========================
setting       u = (θ − θ_ref) ⊘ s                         θ = θ_ref + s ⊙ u
∇J, G_J       ∇_u J_u = s ⊙ ∇_θ J / σ_J                   ∇_θ J = σ_J ∇_u J_u ⊘ s
∇h_j, G_h     s ⊙ ∇_θ h_j / σ_h,j                         σ_h,j ∇_u h_u ⊘ s
∇²J           diag(s) ∇²_θ J diag(s) / σ_J                inverse
bounds        (lower − θ_ref) ⊘ s, (upper − θ_ref) ⊘ s    θ_ref + s ⊙ bound
step limit    max_step ⊘ s                                s ⊙ step
============  ==========================================  =========================

The h scale changes neither the sign of h nor the CBF condition (it is homogeneous in
h), only the meaning of M⁺ (a cap on ‖G_h‖⁻²) and of noise levels. The J scale only
rescales k (the descent rate is k/σ_J in raw terms).

Measured scales (:func:`scales_from_estimates`): from the estimates at the end of a
warm-up (k = 0, so θ̂ is the start), in scaled knob units and Γ-compensated,
σ_J = ‖Ĝ_J‖ and σ_h,j = ‖Ĝ_h,j‖: the first-order change of J (h_j) per unit of scaled knob
along its own gradient at the start. Then the scaled gradients at the start are unit
vectors and k is a rate in u per unit time there.

Identity scaling (θ_ref = 0, s = 1, σ = 1) is detected and changes nothing, bit for bit:
every conversion returns its input unchanged (the paper's raw-unit parameters reproduce
the paper exactly).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from ..errors import ParameterError, ShapeError
from ..validation import finite_array, reject_unknown
from .es import ESState, StepInfo

__all__ = ["ScaledController", "Scaling", "scales_from_estimates"]


def _positive_vector(name: str, value: Any, n: int | None) -> tuple[float, ...]:
    arr = np.atleast_1d(finite_array(name, value)).astype(float)
    if arr.ndim != 1 or (n is not None and arr.shape[0] not in (1, n)):
        raise ShapeError(f"{name} must be a number or {n} numbers, got shape {arr.shape}")
    if n is not None:
        arr = np.broadcast_to(arr, (n,))
    if not (arr > 0).all():
        raise ParameterError(f"{name} must be > 0 (a scale), got {arr.tolist()}")
    return tuple(arr.tolist())


@dataclass(frozen=True)
class Scaling:
    """Per-knob scale and reference, J and h scales (module docstring).

    Parameters
    ----------
    ref : sequence of float
        θ_ref [raw knob units], shape (n,).
    scale : sequence of float
        s > 0 [raw units per scaled unit], shape (n,).
    J_scale : float
        σ_J > 0 [units of J].
    h_scale : float or sequence of float
        σ_h,j > 0, one per safety metric or one for all.
    source : str
        How the scales were set (``"identity"``, ``"bounds"``, ``"user"``, ``"measured"``),
        for records.
    """

    ref: tuple[float, ...]
    scale: tuple[float, ...]
    J_scale: float = 1.0
    h_scale: tuple[float, ...] = (1.0,)
    source: str = "user"
    _identity: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        ref = np.atleast_1d(finite_array("ref", self.ref)).astype(float)
        if ref.ndim != 1 or ref.size == 0:
            raise ShapeError(f"ref must have shape (n,), got {ref.shape}")
        set_(self, "ref", tuple(ref.tolist()))
        set_(self, "scale", _positive_vector("scale", self.scale, ref.size))
        set_(self, "J_scale", _positive_vector("J_scale", self.J_scale, 1)[0])
        set_(self, "h_scale", _positive_vector("h_scale", self.h_scale, None))
        ident = (
            all(r == 0.0 for r in self.ref)
            and all(s == 1.0 for s in self.scale)
            and self.J_scale == 1.0
            and all(s == 1.0 for s in self.h_scale)
        )
        set_(self, "_identity", ident)

    # ---------------------------------------------------------------- builders
    @classmethod
    def identity(cls, n: int) -> Scaling:
        """θ = u, J and h unscaled."""
        return cls(ref=(0.0,) * n, scale=(1.0,) * n, source="identity")

    @classmethod
    def from_bounds(
        cls,
        lower: Any,
        upper: Any,
        *,
        ref: Any = None,
        scale: Any = None,
        J_scale: float = 1.0,
        h_scale: Any = 1.0,
    ) -> Scaling:
        """Scale = half the bound range and ref = the box centre, unless given.

        ``scale`` may hold None entries (a list) to keep the default for those knobs.
        """
        lo = finite_array("lower", lower)
        hi = finite_array("upper", upper)
        if lo.shape != hi.shape or lo.ndim != 1 or not (hi > lo).all():
            raise ParameterError("lower and upper must be (n,) arrays with lower < upper")
        r = 0.5 * (lo + hi) if ref is None else finite_array("ref", ref)
        s = 0.5 * (hi - lo)
        source = "bounds"
        if scale is not None:
            given = list(scale) if isinstance(scale, Sequence | np.ndarray) else [scale] * lo.size
            if len(given) != lo.size:
                raise ShapeError(f"scale must have {lo.size} entries, got {len(given)}")
            s = np.array([d if g is None else g for d, g in zip(s, given)], dtype=float)
            source = "user"
        return cls(ref=r, scale=s, J_scale=J_scale, h_scale=h_scale, source=source)

    @classmethod
    def from_option(
        cls, option: Any, lower: Any, upper: Any, *, where: str = "scaling"
    ) -> Scaling | None:
        """The scaling a config asks for (a run's ``scaling``, a machine's ``[scaling]``).

        Parameters
        ----------
        option : None, "bounds" or mapping
            None: no scaling (raw units, the paper's). ``"bounds"``: the default scales
            (half the bound range, ref the box centre, σ_J = σ_h = 1). A mapping with any
            of ``scale`` (a number, or one per knob, None entries keeping the default),
            ``ref`` (likewise, default the box centre), ``J_scale``, ``h_scale`` (a number
            or one per safety metric) and ``source`` (a label, as written by
            ``cbf-tune design``).
        lower, upper : array_like (n,)
            The knob bounds [raw units].
        where : str
            The config key, for messages.

        Raises
        ------
        ConfigError
            Anything else, naming the key and the fix (unknown keys: did you mean).
        """
        from ..errors import CBFTuneError, ConfigError

        if option is None:
            return None
        if isinstance(option, str):
            if option != "bounds":
                raise ConfigError(
                    f'{where} = {option!r}: give "bounds" (half the bound range per knob) or a '
                    f"table of scale, ref, J_scale, h_scale"
                )
            option = {}
        if not isinstance(option, Mapping):
            raise ConfigError(
                f'{where} must be "bounds" or a table (scale, ref, J_scale, h_scale), got '
                f"{option!r:.60}"
            )
        d = dict(option)
        reject_unknown(f"{where} key", d, ("scale", "ref", "J_scale", "h_scale", "source"),
                       error=ConfigError)  # fmt: skip
        lo = np.asarray(lower, dtype=float)
        try:
            ref = d.get("ref")
            if ref is not None:
                half = 0.5 * (lo + np.asarray(upper, dtype=float))
                refs = list(ref) if isinstance(ref, Sequence | np.ndarray) else [ref] * lo.size
                if len(refs) != lo.size:
                    raise ShapeError(f"ref must have {lo.size} entries, got {len(refs)}")
                ref = [c if r is None else r for c, r in zip(half, refs)]
            sc = cls.from_bounds(
                lower, upper, ref=ref, scale=d.get("scale"),
                J_scale=d.get("J_scale", 1.0), h_scale=d.get("h_scale", 1.0),
            )  # fmt: skip
        except (CBFTuneError, TypeError) as exc:
            raise ConfigError(f"{where}: {exc}") from exc
        source = d.get("source", sc.source)
        if not isinstance(source, str):
            raise ConfigError(f"{where} source must be a string, got {source!r}")
        return cls(ref=sc.ref, scale=sc.scale, J_scale=sc.J_scale, h_scale=sc.h_scale,
                   source=source)  # fmt: skip

    def describe(self, names: Sequence[str] | None = None) -> str:
        """One line: each knob's scale and ref, J and h scales."""
        nm = list(names) if names is not None else [f"θ{i + 1}" for i in range(self.n)]
        knobs = ", ".join(f"{k} {s:.6g} (ref {r:.6g})" for k, s, r in zip(nm, self.scale, self.ref))
        hs = ", ".join(f"{x:.6g}" for x in self.h_scale)
        return f"{knobs}; J scale {self.J_scale:.6g}, h scale {hs} ({self.source})"

    @classmethod
    def for_plant(cls, plant: Any, **options: Any) -> Scaling:
        """:meth:`from_bounds` with the plant's knob bounds."""
        return cls.from_bounds(plant.lower, plant.upper, **options)

    def with_scales(self, *, J_scale: float | None = None, h_scale: Any = None) -> Scaling:
        """A copy with new J/h scales (e.g. measured by :func:`scales_from_estimates`)."""
        return Scaling(
            ref=self.ref,
            scale=self.scale,
            J_scale=self.J_scale if J_scale is None else J_scale,
            h_scale=self.h_scale if h_scale is None else h_scale,
            source="measured",
        )

    # ------------------------------------------------------------------ arrays
    @property
    def n(self) -> int:
        return len(self.scale)

    @property
    def is_identity(self) -> bool:
        """θ_ref = 0, s = 1, σ_J = σ_h = 1: every conversion is the identity."""
        return self._identity

    @property
    def s(self) -> np.ndarray:
        return np.array(self.scale)

    @property
    def r(self) -> np.ndarray:
        return np.array(self.ref)

    def _hs(self, m: int) -> np.ndarray:
        hs = np.array(self.h_scale)
        if hs.size not in (1, m):
            raise ShapeError(f"this scaling has {hs.size} h scales, the data has {m} metrics")
        return np.broadcast_to(hs, (m,))

    # -------------------------------------------------------------- transforms
    def to_scaled(self, theta: Any) -> np.ndarray:
        """u = (θ − θ_ref) ⊘ s, shape (..., n)."""
        th = np.asarray(theta, dtype=float)
        return th if self._identity else (th - self.r) / self.s

    def to_raw(self, u: Any) -> np.ndarray:
        """θ = θ_ref + s ⊙ u, shape (..., n)."""
        uu = np.asarray(u, dtype=float)
        return uu if self._identity else self.r + self.s * uu

    def J_to_scaled(self, J: Any) -> Any:
        return J if self._identity else np.asarray(J, dtype=float) / self.J_scale

    def J_to_raw(self, J: Any) -> Any:
        return J if self._identity else np.asarray(J, dtype=float) * self.J_scale

    def h_to_scaled(self, h: Any) -> Any:
        """h_u = h ⊘ σ_h (last axis = metrics, or a scalar for one metric)."""
        if self._identity:
            return h
        a = np.asarray(h, dtype=float)
        return a / (self._hs(1)[0] if a.ndim == 0 else self._hs(a.shape[-1]))

    def h_to_raw(self, h: Any) -> Any:
        if self._identity:
            return h
        a = np.asarray(h, dtype=float)
        return a * (self._hs(1)[0] if a.ndim == 0 else self._hs(a.shape[-1]))

    def grad_J_to_scaled(self, g: Any) -> np.ndarray:
        """∇_u J_u = s ⊙ ∇_θ J / σ_J, shape (..., n)."""
        a = np.asarray(g, dtype=float)
        return a if self._identity else a * self.s / self.J_scale

    def grad_J_to_raw(self, g: Any) -> np.ndarray:
        a = np.asarray(g, dtype=float)
        return a if self._identity else a * self.J_scale / self.s

    def grad_h_to_scaled(self, g: Any) -> np.ndarray:
        """∇_u h_u (..., m, n) = s ⊙ ∇_θ h_j / σ_h,j."""
        a = np.asarray(g, dtype=float)
        if self._identity:
            return a
        return a * self.s / self._hs(a.shape[-2])[:, None]

    def grad_h_to_raw(self, g: Any) -> np.ndarray:
        a = np.asarray(g, dtype=float)
        if self._identity:
            return a
        return a * self._hs(a.shape[-2])[:, None] / self.s

    def hessian_to_scaled(self, H: Any, value_scale: float | None = None) -> np.ndarray:
        """diag(s)·H·diag(s)/σ (σ = σ_J unless ``value_scale``), shape (..., n, n)."""
        a = np.asarray(H, dtype=float)
        if self._identity:
            return a
        sig = self.J_scale if value_scale is None else value_scale
        return a * np.outer(self.s, self.s) / sig

    def hessian_to_raw(self, H: Any, value_scale: float | None = None) -> np.ndarray:
        a = np.asarray(H, dtype=float)
        if self._identity:
            return a
        sig = self.J_scale if value_scale is None else value_scale
        return a * sig / np.outer(self.s, self.s)

    def bounds_to_scaled(self, lower: Any, upper: Any) -> tuple[np.ndarray, np.ndarray]:
        """Knob bounds in u (s > 0, so the order is kept)."""
        return self.to_scaled(lower), self.to_scaled(upper)

    def step_to_scaled(self, max_step: Any) -> np.ndarray:
        """A per-step limit on |Δθ_i| as a limit on |Δu_i|."""
        a = np.asarray(max_step, dtype=float)
        return a if self._identity else a / self.s

    # ---------------------------------------------------------------- records
    def to_dict(self) -> dict[str, Any]:
        """Plain lists and floats, for records and TOML."""
        return {
            "ref": list(self.ref),
            "scale": list(self.scale),
            "J_scale": self.J_scale,
            "h_scale": list(self.h_scale),
            "source": self.source,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Scaling:
        """Inverse of :meth:`to_dict` (unknown keys rejected)."""
        names = [f.name for f in fields(cls) if f.init]
        reject_unknown("scaling key", d, names)
        return cls(**dict(d))


def scales_from_estimates(G_J: Any, G_h: Any, gamma: Any) -> tuple[float, np.ndarray]:
    """Measured J and h scales from warm-up estimates in scaled knob units (module docstring).

    Parameters
    ----------
    G_J : array_like, (n,) or (B, n)
        The paper's estimator G_J at the end of a warm-up, in scaled knob units.
    G_h : array_like, (m, n) or (B, m, n)
        G_h likewise.
    gamma : array_like, (n,)
        Demodulation gains Γ (:func:`cbf_tune.core.demod.demod_gain`).

    Returns
    -------
    J_scale : float
        ‖G_J ⊘ Γ‖ (median over episodes).
    h_scale : ndarray (m,)
        ‖G_h,j ⊘ Γ‖ (median over episodes).

    Raises
    ------
    ParameterError
        If an estimate is zero (no dither response: the scale cannot be measured).
    """
    g = np.asarray(gamma, dtype=float)
    gj = np.atleast_2d(finite_array("G_J", G_J)) / g
    gh = finite_array("G_h", G_h)
    gh = (gh[None] if gh.ndim == 2 else gh) / g
    Js = float(np.median(np.linalg.norm(gj, axis=-1)))
    hs = np.median(np.linalg.norm(gh, axis=-1), axis=0)
    if not Js > 0 or not (hs > 0).all():
        raise ParameterError(
            "a warm-up estimate is zero: J or h shows no response to the dither, so its scale "
            "cannot be measured; raise the dither amplitude a or give the scales"
        )
    return Js, hs


class ScaledController:
    """Run a controller in scaled coordinates on a plant that speaks raw units.

    ``ask`` returns raw θ = θ_ref + s ⊙ u; ``tell`` takes raw J, h and passes J_u, h_u to
    the inner controller. The estimates, state and corrections it reports are converted
    to raw units (gradients as ∂/∂θ, so records read as without scaling); the inner
    controller's ``params`` (in scaled units) are exposed unchanged, with the scaling in
    :attr:`scaling`.

    Parameters
    ----------
    inner : controller
        Built on u (its θ̂₀ = :meth:`Scaling.to_scaled` of the raw start), e.g. ``SafeES``,
        ``CompensatedSafeES``, ``NewtonSafeES``. A QP filter's bounds and step limits must
        be given in u (:meth:`Scaling.bounds_to_scaled`, :meth:`Scaling.step_to_scaled`).
    scaling : Scaling
    """

    def __init__(self, inner: Any, scaling: Scaling) -> None:
        if not isinstance(scaling, Scaling):
            raise TypeError(f"scaling must be a Scaling, got {type(scaling).__name__}")
        if inner.n != scaling.n:
            raise ShapeError(f"controller has {inner.n} parameters, scaling {scaling.n}")
        self.inner = inner
        self.scaling = scaling

    #: The protocol attributes the runner reads once that are the inner controller's own
    #: (``t`` and ``batched``, read every step, are properties: a ``__getattr__`` costs ~1 µs).
    FROM_INNER = frozenset({"params", "B", "n", "step"})

    def __getattr__(self, name: str) -> Any:  # only called for names not found otherwise
        if name in ScaledController.FROM_INNER:
            return getattr(self.inner, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def t(self) -> float:
        return self.inner.t

    @property
    def batched(self) -> bool:
        return self.inner.batched

    @property
    def safety_filter(self) -> Any:
        return getattr(self.inner, "safety_filter", None)

    @property
    def theta_hat(self) -> np.ndarray:
        return self.scaling.to_raw(self.inner.theta_hat)

    @property
    def G_J(self) -> np.ndarray:
        return self.scaling.grad_J_to_raw(self.inner.G_J)

    def ask(self) -> np.ndarray:
        return self.scaling.to_raw(self.inner.ask())

    def tell(self, J: Any, h: Any) -> StepInfo:
        sc = self.scaling
        info = self.inner.tell(sc.J_to_scaled(J), sc.h_to_scaled(h))
        if sc.is_identity:
            return info
        # v is a gradient-like quantity (θ̂' = kω_f(−G + v)): report it in ∂J/∂θ units
        return dataclasses.replace(info, correction=sc.grad_J_to_raw(info.correction))

    def _converted(self, st: ESState, *, to_raw: bool) -> ESState:
        """``st`` with every unit-carrying field converted to raw units or to scaled ones."""
        sc = self.scaling
        table = {  # field: (to raw, to scaled)
            "theta_hat": (sc.to_raw, sc.to_scaled),
            "G_J": (sc.grad_J_to_raw, sc.grad_J_to_scaled),
            "eta_J": (sc.J_to_raw, sc.J_to_scaled),
            "G_h": (sc.grad_h_to_raw, sc.grad_h_to_scaled),
            "eta_h": (sc.h_to_raw, sc.h_to_scaled),
            "H_hat": (sc.hessian_to_raw, sc.hessian_to_scaled),
            # P ≈ H⁻¹ transforms inversely: P_θ = diag(s)·P_u·diag(s)/σ_J
            "P": (
                lambda P: sc.hessian_to_scaled(P, 1.0) / sc.J_scale,
                lambda P: sc.hessian_to_raw(P, 1.0) * sc.J_scale,
            ),
        }
        way = 0 if to_raw else 1
        vals = {
            f.name: table[f.name][way](v) if f.name in table else v
            for f in fields(st)
            for v in (getattr(st, f.name),)
        }
        return type(st)(**vals)

    def get_state(self) -> ESState:
        """The inner state in raw units (θ̂, ∂/∂θ gradients, J and h values; Newton: Ĥ, P)."""
        st = self.inner.get_state()
        return st if self.scaling.is_identity else self._converted(st, to_raw=True)

    def set_state(self, state: ESState) -> None:
        """Restore a state given in raw units (inverse of :meth:`get_state`)."""
        if not self.scaling.is_identity:
            state = self._converted(state, to_raw=False)
        self.inner.set_state(state)

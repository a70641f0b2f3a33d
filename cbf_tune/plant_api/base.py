"""The plant interface: what Safe ES tunes, and what a study checks it against.

A *plant* maps a setting θ ∈ Rⁿ of n knobs to a measured cost J (scalar) and
m measured safety metrics h ∈ Rᵐ (safe where every hᵢ ≥ 0). The interface is
small and Gymnasium-like:

``reset(*, seed)``
    re-seed the measurement noise.
``measure(theta, *, t)``
    J and h as a machine would report them (noise, averaging, drift).
``exact(theta, *, t)``  (model plants only)
    J, h, ∇J, ∇h without noise, for checking what ES estimates.
``envelope(theta, *, t)`` (beamline plants only)
    beam sizes along the line.
``optimum(start, *, constrained, t)`` (model plants only)
    the true (constrained) optimum near ``start`` found by IPOPT.

Shapes: one setting θ of shape ``(n,)`` gives J of shape ``()`` and h of shape
``(m,)``; a batch of shape ``(B, n)`` gives J ``(B,)`` and h ``(B, m)``;
gradients are ``(n,)``/``(B, n)`` for J and ``(m, n)``/``(B, m, n)`` for h.

:class:`CasadiPlant` implements ``exact``, batching and ``optimum`` once for
every plant written as a CasADi graph; a concrete plant only builds the graph.
Run any plant, built-in or your own, through :func:`cbf_tune.check_plant`.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, Literal

import numpy as np

from ..core.codegen import compile_function
from ..errors import BoundsError, ParameterError, PlantError, ShapeError
from ..validation import finite_array, integer, positive, rng_from_seed, theta_batch
from .datatypes import DriftFn, Envelope, Exact, Knob, Measurement, Optimum, SignalInfo

__all__ = ["CasadiPlant", "Plant"]  # the value types: cbf_tune.plant_api.datatypes

log = logging.getLogger(__name__)


class Plant(ABC):
    """Abstract base of every plant.

    Subclasses set :attr:`name`, :attr:`version`, :attr:`knobs`, :attr:`cost`,
    :attr:`safety` and implement :meth:`measure` (and, for model plants, :meth:`exact`).

    Parameters
    ----------
    out_of_bounds : {"raise", "clip"}
        What a setting outside the knob bounds does: raise :class:`BoundsError`
        (default) or evaluate at the setting clipped to the bounds (the
        clipped setting is what a power supply with hard limits would apply).
    seed : int or numpy.random.Generator, optional
        Seed of the measurement noise.
    """

    #: Registry name, e.g. ``"prad"``.
    name: ClassVar[str] = ""
    #: One-line title.
    title: ClassVar[str] = ""
    #: Version of the model, a non-empty str such as ``"1"``. Change it whenever what the
    #: plant returns for a setting changes (J, h, signals, knobs, bounds, noise model).
    #: Each run records it as ``meta["plant_version"]``; :func:`cbf_tune.replay` refuses a
    #: record made with another version, and the studies do not reuse one. Empty here:
    #: :func:`cbf_tune.check_plant` fails a plant that does not set it.
    version: ClassVar[str] = ""
    #: The paper's Safe ES parameters for this plant (keys of :class:`cbf_tune.ESParams`),
    #: plus ``"steps"`` (episode length). Documented in the plant's module docstring.
    es_defaults: ClassVar[Mapping[str, Any]] = {}

    knobs: tuple[Knob, ...]
    cost: SignalInfo
    safety: tuple[SignalInfo, ...]

    def __init__(
        self,
        *,
        out_of_bounds: Literal["raise", "clip"] = "raise",
        seed: int | np.random.Generator | None = None,
    ) -> None:
        if out_of_bounds not in ("raise", "clip"):
            raise ParameterError(f"out_of_bounds must be 'raise' or 'clip', got {out_of_bounds!r}")
        self.out_of_bounds = out_of_bounds
        self.rng = rng_from_seed("seed", seed)

    # ---------------------------------------------------------------- metadata
    @property
    def n(self) -> int:
        """Number of knobs."""
        return len(self.knobs)

    @property
    def m(self) -> int:
        """Number of safety metrics."""
        return len(self.safety)

    @property
    def knob_names(self) -> list[str]:
        return [k.name for k in self.knobs]

    def _knob_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(default, lower, upper), computed once per knob tuple (the hot path reuses them)."""
        cached = self.__dict__.get("_knob_cache")
        if cached is None or cached[0] is not self.knobs:
            arrs = tuple(
                np.array([getattr(k, a) for k in self.knobs], dtype=float)
                for a in ("default", "lower", "upper")
            )
            for a in arrs:
                a.flags.writeable = False
            cached = (self.knobs, arrs)
            self.__dict__["_knob_cache"] = cached
            self.__dict__["_bounds_lists"] = (arrs[1].tolist(), arrs[2].tolist())
        return cached[1]

    @property
    def default(self) -> np.ndarray:
        """Default setting, shape (n,)."""
        return self._knob_arrays()[0].copy()

    @property
    def lower(self) -> np.ndarray:
        """Lower knob bounds, shape (n,)."""
        return self._knob_arrays()[1].copy()

    @property
    def upper(self) -> np.ndarray:
        """Upper knob bounds, shape (n,)."""
        return self._knob_arrays()[2].copy()

    @property
    def signal_info(self) -> tuple[SignalInfo, ...]:
        """The raw signals :meth:`measure` reports in ``Measurement.signals``."""
        return ()

    @property
    def noisy(self) -> bool:
        """Whether :meth:`measure` adds noise (then it differs from :meth:`exact`)."""
        return False

    @property
    def has_exact(self) -> bool:
        """Whether :meth:`exact` is implemented (a model plant)."""
        return type(self).exact is not Plant.exact

    def describe(self) -> str:
        """A multi-line human description: knobs with units and bounds, J and h."""
        lines = [f"{self.name}: {self.title}"]
        for k in self.knobs:
            phys = f" (x {k.scale:g} {k.physical_unit})" if k.physical_unit else ""
            lines.append(
                f"  {k.name:<12} [{k.unit}]{phys}  default {k.default:g}  "
                f"bounds [{k.lower:g}, {k.upper:g}]  {k.description}"
            )
        lines.append(f"  J: {self.cost.name} [{self.cost.unit}] {self.cost.description}")
        for s in self.safety:
            lines.append(f"  h: {s.name} [{s.unit}] {s.description}")
        return "\n".join(lines)

    # ------------------------------------------------------------ the protocol
    def reset(self, *, seed: int | np.random.Generator | None = None) -> None:
        """Re-seed the measurement noise (``seed=None`` draws fresh entropy)."""
        self.rng = rng_from_seed("seed", seed)

    @abstractmethod
    def measure(self, theta: Any, *, t: float = 0.0) -> Measurement:
        """J and h as the machine reports them at setting ``theta`` and time ``t`` [s]."""

    def exact(self, theta: Any, *, t: float = 0.0) -> Exact:
        """Noise-free J, h and exact gradients (model plants only)."""
        raise NotImplementedError(f"plant {self.name!r} has no exact model")

    def envelope(self, theta: Any, *, t: float = 0.0) -> Envelope:
        """Beam sizes along the line (beamline plants only)."""
        raise NotImplementedError(f"plant {self.name!r} has no beam envelope")

    def optimum(self, start: Any = None, *, constrained: bool = True, t: float = 0.0) -> Optimum:
        """True optimum near ``start`` (model plants only)."""
        raise NotImplementedError(f"plant {self.name!r} has no model to optimize")

    def random_starts(
        self,
        count: int,
        *,
        rng: int | np.random.Generator | None = None,
        spread: float = 0.2,
    ) -> np.ndarray:
        """``count`` random starts, shape (count, n): the default perturbed by up to ±spread.

        Each knob is drawn uniformly in default·(1 ± spread) (or ± spread·half-range for a
        knob whose default is 0), clipped to the bounds. Plants override this to reject
        unrealistic starts (pRad keeps only starts with enough beam, as the paper does).
        """
        g = np.random.default_rng(rng)
        d, lo, hi = self._knob_arrays()
        half = np.where(d != 0, np.abs(d), 0.5 * (hi - lo))
        th = d + spread * half * g.uniform(-1.0, 1.0, (int(count), self.n))
        return np.clip(th, lo, hi)

    # ----------------------------------------------------------------- helpers
    def check_theta(self, theta: Any, *, name: str = "theta") -> tuple[np.ndarray, bool]:
        """Validate a setting; return it as ``(B, n)`` and whether it was batched.

        Raises :class:`ShapeError` for a wrong shape, :class:`NonFiniteError`
        for NaN/inf, and :class:`BoundsError` for a setting outside the knob
        bounds (unless ``out_of_bounds="clip"``).
        """
        arr = np.asarray(theta, dtype=np.float64) if not isinstance(theta, np.ndarray) else theta
        _, lo, hi = self._knob_arrays()
        n = lo.shape[0]
        if arr.dtype == np.float64 and arr.ndim == 1 and arr.shape[0] == n:
            # one setting: plain-float comparisons (NaN fails them, so this rejects NaN too)
            lo_l, hi_l = self.__dict__["_bounds_lists"]
            if all(a <= x <= b for a, x, b in zip(lo_l, arr.tolist(), hi_l)):
                return arr[None, :], False
        elif arr.dtype == np.float64 and arr.ndim == 2 and arr.shape[1] == n and arr.size:
            # fast path: NaN fails both comparisons, so this also rejects non-finite values
            if ((arr >= lo) & (arr <= hi)).all():
                return (arr if arr.ndim == 2 else arr[None, :]), arr.ndim == 2
        arr, batched = theta_batch(name, theta, n)
        outside = (arr < lo) | (arr > hi)
        if outside.any():
            if self.out_of_bounds == "clip":
                return np.clip(arr, lo, hi), batched
            b, j = (int(i) for i in np.argwhere(outside)[0])
            k = self.knobs[j]
            where = f"{name}[{b}, {j}]" if batched else f"{name}[{j}]"
            raise BoundsError(
                f"{where} = {arr[b, j]:.6g} ({k.name}) is outside its bounds "
                f"[{k.lower:g}, {k.upper:g}] {k.unit} ({int(outside.sum())} value(s) out of "
                f"bounds in all); keep settings within plant.lower/plant.upper, or create the "
                f"plant with out_of_bounds='clip'"
            )
        return arr, batched


def _unbatch(batched: bool, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    return arrays if batched else tuple(a[0] for a in arrays)


class _FastEval:
    """Evaluate a CasADi Function over a batch through zero-copy numpy buffers.

    ``f`` has inputs ``(theta[n], p[n_p])`` and dense column outputs. For a
    batch of B settings a ``map`` over theta (p shared) is built once per B and
    evaluated through ``Function.buffer()``, which avoids the ~100 µs cost of
    converting numpy arrays on every call.
    """

    def __init__(self, f: Any, n: int, n_p: int, max_cached: int = 8) -> None:
        self.f = f
        self.n = n
        self.n_p = n_p
        self.out_shapes = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
        for i, sh in enumerate(self.out_shapes):
            if f.nnz_out(i) != sh[0] * sh[1]:
                raise PlantError(f"output {i} of {f.name()} must be dense for batching")
        self._cache: dict[int, tuple[Any, ...]] = {}
        self._max = max_cached

    def _buffers(self, B: int) -> tuple[Any, ...]:
        hit = self._cache.get(B)
        if hit is not None:
            return hit
        fm = self.f if B == 1 else self.f.map(B, [False, True], [False] * self.f.n_out(), {})
        buf, ev = fm.buffer()
        x = np.zeros(B * self.n)
        p = np.zeros(max(self.n_p, 1))
        sizes = [B * r * c for (r, c) in self.out_shapes]
        block = np.zeros(sum(sizes))  # all outputs in one buffer: one copy per call
        offsets = np.cumsum([0, *sizes])
        buf.set_arg(0, memoryview(x))
        buf.set_arg(1, memoryview(p))
        for i in range(len(sizes)):
            buf.set_res(i, memoryview(block[offsets[i] : offsets[i + 1]]))
        entry = (ev, x.reshape(B, self.n), p, block, offsets, buf)
        if len(self._cache) >= self._max:
            self._cache.pop(next(iter(self._cache)))
        self._cache[B] = entry
        return entry

    def __call__(self, theta: np.ndarray, p: np.ndarray) -> list[np.ndarray]:
        """Evaluate at ``theta`` (B, n) and ``p`` (n_p,).

        A column output (r×1) comes back as (B, r), a matrix output (r×c) as (B, r, c).
        """
        B = theta.shape[0]
        ev, x, pbuf, block, off, _ = self._buffers(B)
        x[:] = theta
        if self.n_p:
            pbuf[:] = p
        ev()
        out = block.copy()
        # mapped output i is (r, c·B) column-major: column block b holds evaluation b
        return [
            out[off[i] : off[i + 1]].reshape(B, r)
            if c == 1
            else out[off[i] : off[i + 1]].reshape(B, c, r).transpose(0, 2, 1)
            for i, (r, c) in enumerate(self.out_shapes)
        ]


class CasadiPlant(Plant):
    """A plant whose J, h and diagnostics are one CasADi graph.

    A subclass implements :meth:`_build_model`, returning a CasADi ``Function``
    with inputs ``(theta[n], p[n_p])`` and outputs ``(J[1], h[m], signals[n_s])``
    where ``p`` are the drift parameters (nominal values :attr:`drift_nominal`)
    and the signals are the diagnostics named by :attr:`signal_info`. The base
    class derives the exact Jacobian by CasADi's algorithmic differentiation,
    compiles both to C once (disk-cached, :mod:`cbf_tune.core.codegen`; the virtual
    machine if no compiler), batches evaluations, adds measurement noise, and
    finds optima with IPOPT (on the symbolic graph).

    Parameters
    ----------
    drift : callable t -> array (n_p,) or str, optional
        Offsets added to the nominal drift parameters at time t [s]
        (see :class:`~cbf_tune.plant_api.datatypes.LinearDrift`,
        :class:`~cbf_tune.plant_api.datatypes.SineDrift` and the composable, seeded laws of
        :mod:`cbf_tune.plant_api.drift`), or their text form, e.g.
        ``"linear:y0=0.001;ou:yp0=0.02@tau=30,seed=1"`` (kept as :attr:`drift_spec`); the
        drift parameters of each plant, with their units, are listed in :attr:`drift_info`.
    noise_J, noise_h : float or array_like
        Standard deviation of white Gaussian noise on one sample of J and of
        each h row (units of J and h). Default 0 (noise-free).
    n_average : int
        Number of noisy samples averaged into one measurement (≥ 1).
    out_of_bounds, seed
        See :class:`Plant`.
    """

    #: Drift parameters: names, units, meaning (same order as the ``p`` input).
    drift_info: tuple[SignalInfo, ...] = ()

    # Built graphs are shared between instances with the same model key: CasADi
    # graphs are immutable, and building some (the LEBT) takes seconds.
    _graph_cache: ClassVar[dict[tuple[Any, ...], dict[str, Any]]] = {}

    def __init__(
        self,
        *,
        drift: DriftFn | str | None = None,
        noise_J: float = 0.0,
        noise_h: float | Sequence[float] = 0.0,
        n_average: int = 1,
        out_of_bounds: Literal["raise", "clip"] = "raise",
        seed: int | np.random.Generator | None = None,
    ) -> None:
        super().__init__(out_of_bounds=out_of_bounds, seed=seed)
        if isinstance(drift, str):  # the text form (cbf_tune.plant_api.drift), e.g. from a config
            from .drift import parse_drift

            self.drift_spec: str | None = drift
            drift = parse_drift(drift, [d.name for d in self.drift_info])
        else:
            self.drift_spec = None
        if drift is not None and not callable(drift):
            raise ParameterError(
                f"drift must be a callable t -> offsets or a drift spec such as "
                f"'linear:NAME=RATE', got {drift!r}"
            )
        self.drift = drift
        self.noise_J = positive("noise_J", noise_J, allow_zero=True)
        nh = finite_array("noise_h", noise_h)
        if nh.ndim > 1 or (nh.ndim == 1 and nh.shape[0] not in (1, self.m)) or np.any(nh < 0):
            raise ParameterError(
                f"noise_h must be a non-negative float or {self.m} values, got {noise_h!r}"
            )
        self.noise_h = np.broadcast_to(nh, (self.m,)).astype(float)
        self.n_average = integer("n_average", n_average, minimum=1)

    # -------------------------------------------------------------- subclasses
    @property
    def drift_nominal(self) -> np.ndarray:
        """Nominal values of the drift parameters, shape (n_p,)."""
        return np.zeros(0)

    def _model_key(self) -> tuple[Any, ...]:
        """Hashable key of everything the graph depends on (override if configurable)."""
        return (type(self).__qualname__,)

    @abstractmethod
    def _build_model(self) -> Any:
        """Return the CasADi Function (theta[n], p[n_p]) -> (J[1], h[m], signals[n_s])."""

    def _build_jacobian(self) -> Any | None:
        """Optionally return a Function (theta, p) -> (J, h, dJ[1×n], dh[m×n], signals).

        Default None: the base differentiates the model by one reverse sweep. A plant whose
        model has a cheaper derivative (e.g. forward sensitivities of an integrator) returns
        it here; it must agree with the model's AD Jacobian (the conformance checker and
        the plant's tests compare both with finite differences).
        """
        return None

    def _build_envelope(self) -> tuple[Any, np.ndarray, np.ndarray | None] | None:
        """Optionally return (Function (theta, p) -> (sigma_x[N], sigma_y[N]), s, aperture)."""
        return None

    def _envelope_elements(self) -> list[tuple[str, float, float, str]]:
        return []

    # ---------------------------------------------------------------- graphs
    def _graphs(self) -> dict[str, Any]:
        key = self._model_key()
        g = CasadiPlant._graph_cache.get(key)
        if g is None:
            import casadi as ca

            f = self._build_model()
            if f.n_in() != 2 or f.n_out() != 3:
                raise PlantError(
                    f"{type(self).__name__}._build_model must return a Function "
                    f"(theta, p) -> (J, h, signals), got {f}"
                )
            n_p = f.size1_in(1) * f.size2_in(1)
            sym = ca.SX if f.is_a("SXFunction") else ca.MX
            th = sym.sym("theta", self.n)
            p = sym.sym("p", f.size1_in(1), f.size2_in(1))
            J, h, sig = f(th, p)
            fj = self._build_jacobian()
            if fj is None:  # one AD sweep over the stacked outputs (J; h)
                jac = ca.densify(ca.jacobian(ca.vertcat(J, h), th))
                fj = ca.Function(
                    f"{f.name()}_jac",
                    [th, p],
                    [J, h, jac[0, :], jac[1:, :], sig],
                    ["theta", "p"],
                    ["J", "h", "dJ", "dh", "signals"],
                )
            elif fj.n_in() != 2 or fj.n_out() != 5:
                raise PlantError(
                    f"{type(self).__name__}._build_jacobian must return a Function (theta, p) -> "
                    f"(J, h, dJ[1×n], dh[m×n], signals), got {fj}"
                )
            fc, fjc = compile_function(f), compile_function(fj)
            g = {
                "f": f,
                "fj": fj,
                "sym": (th, p, J, h),
                "n_p": n_p,
                "eval": _FastEval(fc or f, self.n, n_p),
                "eval_jac": _FastEval(fjc or fj, self.n, n_p),
                "compiled": fc is not None and fjc is not None,
                "nlp": {},
            }
            env = self._build_envelope()
            if env is not None:
                fe, s, ap = env
                g["env"] = (_FastEval(compile_function(fe) or fe, self.n, n_p), np.asarray(s), ap)
            CasadiPlant._graph_cache[key] = g
        return g

    def _p_at(self, t: float) -> np.ndarray:
        p = self.__dict__.get("_p_nominal")
        if p is None:
            p = self.__dict__["_p_nominal"] = np.array(self.drift_nominal, dtype=float)
            p.flags.writeable = False
        if self.drift is not None:
            off = finite_array("drift(t)", self.drift(float(t)))
            if off.shape != p.shape:
                raise ShapeError(
                    f"drift(t) must return {p.shape[0]} offsets "
                    f"({', '.join(d.name for d in self.drift_info)}), got shape {off.shape}"
                )
            p = p + off
        return p

    def _signals_dict(self, sig: np.ndarray, batched: bool = True) -> dict[str, np.ndarray]:
        """Signals (B, n_s) as a dict of (B,) arrays (batched) or 0-d arrays (one setting)."""
        names = self.__dict__.get("_signal_names")
        if names is None:
            names = self.__dict__["_signal_names"] = [s.name for s in self.signal_info]
        if sig.shape[1] != len(names):
            raise PlantError(
                f"{type(self).__name__}: model returns {sig.shape[1]} signals but "
                f"signal_info names {len(names)}"
            )
        if batched:
            return {nm: sig[:, i] for i, nm in enumerate(names)}
        return dict(zip(names, sig[0].tolist()))

    # ------------------------------------------------------------- protocol
    def exact(self, theta: Any, *, t: float = 0.0) -> Exact:
        """Noise-free J, h, ∇J, ∇h and diagnostics at ``theta`` and time ``t`` [s]."""
        arr, batched = self.check_theta(theta)
        J, h, dJ, dh, sig = self._graphs()["eval_jac"](arr, self._p_at(t))
        J, dJ = J[:, 0], dJ[:, 0, :]
        signals = self._signals_dict(sig, batched)
        J, h, dJ, dh = _unbatch(batched, J, h, dJ, dh)
        return Exact(J=J, h=h, grad_J=dJ, grad_h=dh, signals=signals, t=float(t))

    def hessians(self, theta: Any, *, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Exact Hessians ∇²J and ∇²h at ``theta`` and time ``t`` [s], by CasADi.

        Second derivatives of the plant's own symbolic graph (forward-over-reverse
        algorithmic differentiation, ``casadi.hessian``), built once per model, compiled
        to C like the Jacobian (:mod:`cbf_tune.core.codegen`, disk-cached) and batched.

        Parameters
        ----------
        theta : array_like, shape (n,) or (B, n)
            Settings [knob units].
        t : float
            Time [s] (drifting plants).

        Returns
        -------
        H_J : ndarray, shape (n, n) or (B, n, n)
            ∇²J [units of J per knob unit²].
        H_h : ndarray, shape (m, n, n) or (B, m, n, n)
            ∇²h_j for each safety metric j.
        """
        arr, batched = self.check_theta(theta)
        g = self._graphs()
        f = g.get("hessians")
        if f is None:
            import casadi as ca

            th, p, J, h = g["sym"]
            outs = [ca.densify(ca.hessian(J, th)[0])]
            outs += [ca.densify(ca.hessian(h[j], th)[0]) for j in range(h.shape[0])]
            fun = ca.Function(f"{self.name}_hessians", [th, p], outs)
            f = g["hessians"] = _FastEval(compile_function(fun) or fun, self.n, g["n_p"])
        mats = f(np.ascontiguousarray(arr), self._p_at(t))
        H_J, H_h = mats[0], np.stack(mats[1:], axis=1)
        return _unbatch(batched, H_J, H_h)

    def values(self, theta: Any, *, t: float = 0.0) -> tuple[np.ndarray, np.ndarray, dict]:
        """Noise-free J, h and diagnostics without gradients (cheaper than :meth:`exact`)."""
        arr, batched = self.check_theta(theta)
        J, h, sig = self._graphs()["eval"](arr, self._p_at(t))
        signals = self._signals_dict(sig, batched)
        if not batched:
            return J[0, 0], h[0], signals
        return J[:, 0], h, signals

    @property
    def noisy(self) -> bool:
        return self.noise_J > 0 or bool(self.noise_h.any())

    def _add_noise(
        self, J: np.ndarray, h: np.ndarray, signals: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Average ``n_average`` noisy samples of J and h (override for signal-level noise)."""
        if self.noise_J == 0 and not self.noise_h.any():
            return J, h, signals
        N = self.n_average
        B = J.shape[0]
        eJ = self.rng.standard_normal((N, B)).mean(axis=0) * self.noise_J
        eh = self.rng.standard_normal((N, B, self.m)).mean(axis=0) * self.noise_h
        return J + eJ, h + eh, signals

    def measure(self, theta: Any, *, t: float = 0.0) -> Measurement:
        """J and h as measured: the model at the drifted parameters, plus averaged noise."""
        arr, batched = self.check_theta(theta)
        J, h, sig = self._graphs()["eval"](arr, self._p_at(t))
        J, h, signals = self._add_noise(J[:, 0], h, self._signals_dict(sig, True))
        if not batched:
            J, h = J[0], h[0]
            signals = {k: v[0] for k, v in signals.items()}
        return Measurement(J=J, h=h, signals=signals, t=float(t))

    def envelope(self, theta: Any, *, t: float = 0.0) -> Envelope:
        arr, batched = self.check_theta(theta)
        g = self._graphs()
        if "env" not in g:
            raise NotImplementedError(f"plant {self.name!r} has no beam envelope")
        fe, s, ap = g["env"]
        sx, sy = fe(arr, self._p_at(t))
        if not batched:
            sx, sy = sx[0], sy[0]
        return Envelope(
            s=s, sigma_x=sx, sigma_y=sy, aperture=ap, elements=self._envelope_elements()
        )

    def optimum(
        self,
        start: Any = None,
        *,
        constrained: bool = True,
        t: float = 0.0,
        margin: float = 0.0,
        tol: float = 1e-10,
        max_iter: int = 3000,
        ipopt_options: dict[str, Any] | None = None,
    ) -> Optimum:
        """Local optimum of J (s.t. h ≥ 0 if ``constrained``) within the knob bounds, by IPOPT.

        Parameters
        ----------
        start : array_like, shape (n,), optional
            Initial guess (default: the default setting). IPOPT finds a local
            optimum: the one this start leads to.
        constrained : bool
            Impose every hᵢ(θ) ≥ 0.
        t : float
            Time [s] for drifting plants.
        margin : float
            Impose hᵢ(θ) ≥ margin instead (a tightened barrier) when ``constrained``.
        tol : float
            IPOPT's convergence tolerance.
        ipopt_options : dict, optional
            Extra IPOPT options without the ``ipopt.`` prefix, e.g.
            ``{"hessian_approximation": "limited-memory"}`` for large graphs.
        """
        import casadi as ca

        x0 = self.default if start is None else self.check_theta(start, name="start")[0][0]
        g = self._graphs()
        extra = dict(ipopt_options or {})
        key = (bool(constrained), float(tol), int(max_iter), tuple(sorted(extra.items())))
        solver = g["nlp"].get(key)
        if solver is None:
            th, p, J, h = g["sym"]
            nlp = {"x": th, "p": p, "f": J}
            if constrained:
                nlp["g"] = h
            opts = {
                "ipopt.print_level": 0,
                "print_time": False,
                "ipopt.sb": "yes",
                "ipopt.tol": tol,
                "ipopt.max_iter": max_iter,
                **{f"ipopt.{k}": v for k, v in extra.items()},
            }
            solver = ca.nlpsol(f"{self.name}_opt", "ipopt", nlp, opts)
            g["nlp"][key] = solver
        args: dict[str, Any] = {
            "x0": x0,
            "p": self._p_at(t),
            "lbx": self.lower,
            "ubx": self.upper,
        }
        if constrained:
            args["lbg"] = float(margin)
            args["ubg"] = np.inf
        sol = solver(**args)
        stats = solver.stats()
        theta = np.array(sol["x"]).ravel()
        Jv, hv, _ = self.values(np.clip(theta, self.lower, self.upper), t=t)
        return Optimum(
            theta=theta,
            J=float(Jv),
            h=np.asarray(hv),
            constrained=bool(constrained),
            success=bool(stats.get("success", False)),
            status=str(stats.get("return_status", "")),
            iterations=int(stats.get("iter_count", 0)),
        )

r"""``SafeESGenerator``: Safe ES as an Xopt ``SequentialGenerator`` (Xopt 3.x).

Each ``Xopt.step()`` is one step of cbf_tune's :class:`~cbf_tune.SafeES` (or
:class:`~cbf_tune.ClassicalES`, or the Γ-compensated
:class:`~cbf_tune.core.fast_es.CompensatedSafeES`): ``generate`` returns the point
θ_i = θ̂_i + a⊙sin(ω t_i) of :meth:`~cbf_tune.SafeES.ask`, mapped from Xopt's normalized
coordinates to the variables' units, and the evaluated row is passed to
:meth:`~cbf_tune.SafeES.tell` as J and h (:mod:`cbf_tune.xopt.problem` gives every
formula). The algorithm is not re-implemented here: the discretization is that of
:mod:`cbf_tune.core.es` (and :mod:`cbf_tune.core.fast_es`).

State. The controller's full state (step i, θ̂, G_J, η_J, G_h, η_h) is the field
``state``, refreshed after every step, so Xopt's YAML/JSON dump carries it and a loaded
dump continues bit for bit (floats are written with their shortest round-trip repr). The
closed-form filter and DAQP, the default QP backend here, keep no state between steps;
OSQP warm-starts from its last solution, so with ``solver="osqp"`` a resumed run agrees
only to OSQP's tolerance (about 1e-9).

Contract of ``SequentialGenerator``: one candidate per call, ``validate_point`` (the
evaluated point must be the last candidate, to Xopt's relative tolerance 1e-6), and
``reset`` (forget the controller's state; the next step starts again from
``initial_point`` or, without one, from the last evaluated point).
"""

from __future__ import annotations

import copy
import inspect
import logging
import math
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import numpy as np
from gest_api.vocs import VOCS
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, model_validator
from xopt.errors import SeqGeneratorError
from xopt.generators.sequential.sequential_generator import SequentialGenerator

from ..core.controllers import make_controller
from ..core.es import ClassicalES, ESState, SafeES, StepInfo
from ..core.fast_es import CompensatedSafeES
from ..core.params import ESParams
from ..errors import BoundsError, CBFTuneError, ConfigError
from ..filters import ClosedFormFilter, CvxpyFilter, QPFilter, make_filter
from ..validation import reject_unknown
from .problem import Problem, check_raw_vocs, problem_from_vocs

__all__ = ["CandidateMismatchError", "ESStateModel", "SafeESGenerator", "SafeESParams"]

log = logging.getLogger(__name__)

_Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
_NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
_Finite = Annotated[float, Field(allow_inf_nan=False)]
_Radius = Annotated[float, Field(gt=0, allow_inf_nan=True)]  # inf: no cap (NaN: ESParams)
#: The controllers the generator runs (``algorithm``).
_Ctrl = SafeES | ClassicalES | CompensatedSafeES


class CandidateMismatchError(CBFTuneError, ValueError, SeqGeneratorError):
    """Data added while the generator is active is not its last candidate (or none is pending)."""


class SafeESParams(BaseModel):
    """The ES parameters of :class:`~cbf_tune.ESParams`, as validated pydantic fields.

    Every length is in Xopt's normalized coordinates (half the variable's range is 1).
    The defaults are the paper's LEBT steering parameters (its one in-hardware run,
    whose three steerers had the range [−1, 1]); ``omegas`` defaults to n frequencies
    evenly spaced in [1, 1.75] rad/s (for n = 3 the paper's 1, 1.375, 1.75).

    Two defaults differ from the paper: the barrier counts the dither (``dither_margin`` = 1,
    :mod:`cbf_tune.core.trust`: Xopt evaluates θ̂ + a·sin(ωt), so that point is kept
    feasible) and a step of θ̂ is capped at ``trust_radius`` = 0.05 (half a dither
    amplitude); ``dither_margin=0, trust_radius=inf`` is the paper's law.

    Accepts an :class:`~cbf_tune.ESParams` or any mapping of its fields.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    dt: _Pos = Field(0.359, description="Euler step [s]: the time between two measurements")
    a: _Pos | list[_Pos] = Field(
        0.1, description="dither amplitude, one or one per variable [normalized units]"
    )
    k: _NonNeg = Field(0.03, description="adaptation gain (0: estimators only)")
    omega_f: _Pos = Field(1.0, description="estimator filter rate ω_f [rad/s]")
    omegas: list[_Pos] | None = Field(
        None, description="dither frequencies [rad/s], distinct, one per variable"
    )
    c: _Pos = Field(1.0, description="CBF rate c: the filter allows ḣ ≥ −c·h")
    m_plus: _Pos = Field(1e4, description="M⁺, cap on ‖G_h‖⁻²")
    warmup_steps: int = Field(35, ge=0, description="first steps with k = 0")
    penalty: _NonNeg = Field(0.0, description="Classical ES only: descend J − penalty·Σh")
    trust_radius: _Radius = Field(
        0.05,
        description="cap on ‖Δθ̂‖ per step [normalized units] (inf: no cap, the paper's law)",
    )
    dither_margin: _NonNeg = Field(
        1.0,
        description="κ: the barrier is tightened by κ·Σ a|G_h| so that the evaluated point "
        "θ̂ + dither, not only θ̂, stays feasible (0: the paper's untightened law)",
    )
    dip_allowance: _NonNeg = Field(
        0.0, description="δ: the tightening is max(κ·Σ a|G_h| − δ, 0) [scaled h units]"
    )

    @model_validator(mode="before")
    @classmethod
    def _from_es_params(cls, data: Any) -> Any:
        return data.to_dict() if isinstance(data, ESParams) else data

    def es_params(self, n: int) -> ESParams:
        """The :class:`~cbf_tune.ESParams` for n variables (checked by ESParams itself)."""
        d = self.model_dump()
        if d["omegas"] is None:
            d["omegas"] = [1.0] if n == 1 else np.linspace(1.0, 1.75, n).tolist()
        return ESParams.from_mapping(d)


class ESStateModel(BaseModel):
    """The controller's state in normalized coordinates (:class:`~cbf_tune.ESState`, B = 1)."""

    model_config = ConfigDict(extra="forbid")

    step: int = Field(ge=0, description="index i of the next step")
    theta_hat: list[_Finite] = Field(description="θ̂ [normalized]")
    G_J: list[_Finite] = Field(description="estimate of ∇J [J per normalized unit]")
    eta_J: _Finite = Field(description="estimate of J")
    G_h: list[list[_Finite]] = Field(description="estimate of ∇h, one row per safety row")
    eta_h: list[_Finite] = Field(description="estimate of h, one per safety row")
    initialized: bool = Field(description="a measurement has been told (η set from it)")

    @classmethod
    def of(cls, st: ESState) -> ESStateModel:
        return cls.model_construct(
            step=int(st.step),
            theta_hat=st.theta_hat[0].tolist(),
            G_J=st.G_J[0].tolist(),
            eta_J=float(st.eta_J[0]),
            G_h=st.G_h[0].tolist(),
            eta_h=st.eta_h[0].tolist(),
            initialized=bool(st.initialized),
        )

    def es_state(self) -> ESState:
        return ESState(
            step=self.step,
            theta_hat=np.array([self.theta_hat], dtype=float),
            G_J=np.array([self.G_J], dtype=float),
            eta_J=np.array([self.eta_J], dtype=float),
            G_h=np.array([self.G_h], dtype=float),
            eta_h=np.array([self.eta_h], dtype=float),
            initialized=self.initialized,
        )


#: Fields whose change rebuilds the controller (its state is kept).
_CONFIG_FIELDS = frozenset(
    {
        "vocs",
        "algorithm",
        "params",
        "filter",
        "solver",
        "filter_options",
        "respect_bounds",
        "constraint_scales",
    }
)
_FILTER_CLASSES = {"closed-form": ClosedFormFilter, "qp": QPFilter, "cvxpy": CvxpyFilter}


class _Runtime:
    """What is rebuilt from the fields: the problem, ESParams, and the controller."""

    __slots__ = ("controller", "params", "pending", "problem")

    def __init__(self, problem: Problem, params: ESParams) -> None:
        self.problem = problem
        self.params = params
        self.controller: _Ctrl | None = None
        self.pending = False


class SafeESGenerator(SequentialGenerator):
    r"""Safe Extremum Seeking (cbf_tune) as an Xopt sequential generator.

    VOCS variables are the knobs (their bounds give the scales: Safe ES works in Xopt's
    normalized coordinates θ = 2(x − mid)/(high − low)), the one VOCS objective is J
    (MINIMIZE, or MAXIMIZE as J = −y), each VOCS constraint gives rows of the safety
    metric h = ±(value − bound)/scale (:mod:`cbf_tune.xopt.problem`). One constraint row
    uses the paper's closed-form filter; several go through the QP filter
    (:class:`~cbf_tune.filters.QPFilter`, DAQP by default).

    Parameters
    ----------
    vocs : VOCS
        Continuous variables with finite bounds, one objective, GREATER_THAN /
        LESS_THAN / BOUNDS constraints (observables are recorded only).
    algorithm : {"safe", "classical", "compensated"}
        Safe ES, Classical ES (constraints ignored unless ``params.penalty`` > 0), or
        Γ-compensated Safe ES (:mod:`cbf_tune.core.controllers`). Newton-based Safe ES is
        not offered here: its Hessian and Riccati state have no field in ``state``.
    params : SafeESParams or ESParams or dict
        ES parameters in normalized coordinates (default: the paper's steering set).
        Xopt's normalized coordinates are the ``"bounds"`` scaling of
        :class:`~cbf_tune.core.scaling.Scaling` (u = (x − mid)/(half range)), so the
        ``[es]`` table of ``cbf-tune design`` (default scaling, J and h scales 1) is
        given here as it is: ``algorithm = es.pop("algo"), params = es``.
    filter : {"auto", "closed-form", "qp", "cvxpy"}
        "auto": closed form for one row without bounds, else QP.
    solver : str, optional
        QP backend (qpsolvers name; default "daqp") or cvxpy solver (default CLARABEL).
    filter_options : dict
        Options of the filter (``max_step``, ``on_infeasible``, ``slack_weight``, ...),
        lengths in normalized units.
    respect_bounds : bool
        Keep θ̂ in [−1 + a, 1 − a] with bound rows in the QP, so the dithered point stays
        inside the VOCS box. Without it a candidate outside the box raises BoundsError.
    constraint_scales : dict
        Constraint name → scale s of its rows of h (default 1, in the output's unit).
    initial_point : dict, optional
        θ̂₀ in the variables' units; default the last evaluated point.
    state : ESStateModel, optional
        The controller's state (written by the generator; pass it back to resume).

    Examples
    --------
    >>> gen = SafeESGenerator(vocs=vocs, params={"k": 0.0012, "a": 0.02},
    ...                       constraint_scales={"I_c": 0.1})     # doctest: +SKIP
    >>> X = Xopt(generator=gen, evaluator=Evaluator(function=f))  # doctest: +SKIP
    >>> for _ in range(300):
    ...     X.step()                                              # doctest: +SKIP
    """

    name = "cbf_tune_safe_es"
    supports_single_objective: bool = True
    supports_constraints: bool = True

    algorithm: Literal["safe", "classical", "compensated"] = Field(
        "safe",
        description="safe: Safe ES (CBF filter); classical: Classical ES; compensated: "
        "Γ-compensated Safe ES",
    )
    # plain defaults (not factories): Badger reads them through get_generator_defaults;
    # pydantic copies a mutable default for every instance
    params: SafeESParams = Field(
        SafeESParams(), description="ES parameters [normalized coordinates]"
    )
    filter: Literal["auto", "closed-form", "qp", "cvxpy"] = Field(
        "auto", description="safety filter; auto: closed form for one row, QP otherwise"
    )
    solver: str | None = Field(None, description="QP backend (default daqp) or cvxpy solver")
    filter_options: dict[str, Any] = Field(
        {}, description="safety filter options [normalized units]"
    )
    respect_bounds: bool = Field(
        False, description="keep the dithered point inside the VOCS bounds (QP bound rows)"
    )
    constraint_scales: dict[str, _Pos] = Field(
        {}, description="scale of h per constraint [output unit]"
    )
    initial_point: dict[str, _Finite] | None = Field(
        None, description="start θ̂₀ [variable units]; default: the last evaluated point"
    )
    state: ESStateModel | None = Field(None, description="controller state (for resuming)")

    _rt: _Runtime | None = PrivateAttr(None)
    _last_info: StepInfo | None = PrivateAttr(None)

    # ------------------------------------------------------------ construction
    def __init__(self, **kwargs: Any) -> None:
        vocs = kwargs.get("vocs")
        if isinstance(vocs, Mapping):
            check_raw_vocs(vocs)
            vocs = VOCS(**copy.deepcopy(dict(vocs)))  # VOCS pops keys of the dicts it parses
        if isinstance(vocs, VOCS):  # clear errors before Xopt's generic "not supported"
            problem_from_vocs(vocs, kwargs.get("constraint_scales"))
        super().__init__(**kwargs)
        self._runtime()  # every other check (ESParams, filter, start) raises here

    def __setattr__(self, name: str, value: Any) -> None:
        if name not in _CONFIG_FIELDS:
            super().__setattr__(name, value)
            return
        old = getattr(self, name)
        rt = self._rt
        if name in ("vocs", "constraint_scales"):
            vocs = value if name == "vocs" else self.vocs
            scales = value if name == "constraint_scales" else self.constraint_scales
            if isinstance(vocs, Mapping):
                check_raw_vocs(vocs)
                vocs = VOCS(**copy.deepcopy(dict(vocs)))
            if isinstance(vocs, VOCS):
                problem_from_vocs(vocs, scales)
        super().__setattr__(name, value)
        self._rt = None
        try:
            self._runtime()
        except Exception:
            super().__setattr__(name, old)
            self._rt = rt
            raise

    def __deepcopy__(self, memo: dict[int, Any] | None = None) -> SafeESGenerator:
        # The runtime (compiled kernel, solver objects) is rebuilt from the fields.
        rt = self._rt
        self._rt = None
        try:
            new = super().__deepcopy__(memo)
        finally:
            self._rt = rt
        return new

    def _runtime(self) -> _Runtime:
        rt = self._rt
        if rt is not None:
            return rt
        problem = problem_from_vocs(self.vocs, self.constraint_scales)
        params = self.params.es_params(problem.n)
        params.amplitudes(problem.n)
        params.frequencies(problem.n)
        rt = _Runtime(problem, params)
        self._check_config(problem, params)
        if self.state is not None:
            self._check_state(problem, self.state)
            rt.controller = self._make_controller(problem, params, self.state)
        self._rt = rt
        return rt

    def _check_config(self, problem: Problem, params: ESParams) -> None:
        if self.algorithm == "classical":
            if self.filter != "auto" or self.solver or self.filter_options:
                raise ConfigError(
                    "algorithm 'classical' has no safety filter: drop filter, solver and "
                    "filter_options (or use algorithm='safe')"
                )
            if self.respect_bounds:
                raise ConfigError(
                    "respect_bounds needs the QP filter of Safe ES; with algorithm "
                    "'classical' keep the dither inside the bounds by a smaller a"
                )
            if params.penalty > 0 and problem.m == 0:
                raise ConfigError(
                    f"Classical ES with penalty {params.penalty:g} descends J − w·Σh and "
                    f"needs at least one VOCS constraint"
                )
            return
        if problem.m == 0:
            raise ConfigError(
                "Safe ES keeps a safety metric h ≥ 0 and the VOCS has no constraint: add "
                "one (e.g. constraints={'I_c': ['GREATER_THAN', -0.5]}), or use "
                "algorithm='classical'"
            )
        if params.penalty > 0:
            raise ConfigError("params.penalty is for algorithm='classical'; Safe ES ignores it")
        self._make_filter(problem, params)  # validates kind, solver and options

    def _filter_kind(self, problem: Problem) -> str:
        if self.filter != "auto":
            return self.filter
        return "qp" if (problem.m > 1 or self.respect_bounds) else "closed-form"

    def _make_filter(self, problem: Problem, params: ESParams):
        kind = self._filter_kind(problem)
        if kind == "closed-form":
            if problem.m > 1:
                raise ConfigError(
                    f"the VOCS gives {problem.m} safety rows ("
                    + "; ".join(r.describe() for r in problem.rows)
                    + "); the closed-form filter handles one. Use filter='qp' (or 'auto')"
                )
            if self.respect_bounds:
                raise ConfigError("respect_bounds adds bound rows: use filter='qp' (or 'auto')")
            if self.solver:
                raise ConfigError("the closed-form filter takes no solver; use filter='qp'")
        cls = _FILTER_CLASSES[kind]
        valid = [
            p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "solver")
        ]
        opts = dict(self.filter_options)
        reject_unknown(f"{kind} filter option", opts, valid)
        if self.respect_bounds:
            for key in ("lower", "upper"):
                if key in opts:
                    raise ConfigError(
                        f"respect_bounds sets the filter's {key} (±(1 − a), normalized); "
                        f"drop filter_options[{key!r}]"
                    )
            a = params.amplitudes(problem.n)
            opts["lower"] = -1.0 + a
            opts["upper"] = 1.0 - a
        solver = self.solver
        if kind == "qp" and solver is None:
            solver = "daqp"
        try:
            return make_filter(kind, solver, **opts)
        except CBFTuneError:
            raise
        except (TypeError, ValueError) as exc:  # a filter option of the wrong type
            raise ConfigError(
                f"filter_options {opts!r} rejected by the {kind} filter: {exc}"
            ) from exc

    def _check_state(self, problem: Problem, st: ESStateModel) -> None:
        n, m = problem.n, max(problem.m, 1)
        # Classical ES keeps no h estimates: its G_h, η_h are zeros with 1 row, or m rows
        # once a penalty has told it h
        rows = {1, m} if self.algorithm == "classical" else {m}
        ok = (
            len(st.theta_hat) == n
            and len(st.G_J) == n
            and len(st.G_h) in rows
            and all(len(r) == n for r in st.G_h)
            and len(st.eta_h) == len(st.G_h)
        )
        if not ok:
            raise ConfigError(
                f"state does not fit the VOCS ({n} variables, {m} safety rows): theta_hat has "
                f"{len(st.theta_hat)}, G_h is {len(st.G_h)}×{len(st.G_h[0]) if st.G_h else 0}; "
                f"it belongs to another problem. Drop it (state=None) to start afresh"
            )

    def _new_controller(self, problem: Problem, params: ESParams, theta: np.ndarray) -> _Ctrl:
        """The controller of ``algorithm`` at θ̂ (normalized), as the runner builds it."""
        safe = self.algorithm != "classical"
        return make_controller(
            self.algorithm,
            params,
            theta,
            safety_filter=self._make_filter(problem, params) if safe else None,
            n_constraints=problem.m if safe else None,
        )

    def _make_controller(self, problem: Problem, params: ESParams, st: ESStateModel) -> _Ctrl:
        ctrl = self._new_controller(problem, params, np.array(st.theta_hat, dtype=float))
        ctrl.set_state(st.es_state())
        return ctrl

    # ---------------------------------------------------------------- state
    def _store_state(self, ctrl: _Ctrl) -> None:
        # Written to __dict__ (not validated again: the values come from the controller).
        self.__dict__["state"] = ESStateModel.of(ctrl.get_state())
        self.__pydantic_fields_set__.add("state")

    def _start(self, rt: _Runtime) -> None:
        """Start the controller at θ̂₀ (initial_point, else the last evaluated point)."""
        pr = rt.problem
        if self.initial_point is not None:
            reject_unknown("initial_point variable", self.initial_point, pr.variables)
            missing = [v for v in pr.variables if v not in self.initial_point]
            if missing:
                raise ConfigError(f"initial_point lacks {', '.join(missing)}; give every variable")
            x0 = np.array([self.initial_point[v] for v in pr.variables], dtype=float)
            where = "initial_point"
        elif self.data is not None and len(self.data) > 0:
            x0 = self.data.iloc[-1][list(pr.variables)].to_numpy(dtype=float)
            where = "the last evaluated point"
        else:
            raise ConfigError(
                "Safe ES needs a start: give initial_point={name: value, ...} or evaluate a "
                "point first (e.g. X.evaluate_data({...}))"
            )
        if not np.all(np.isfinite(x0)) or np.any(x0 < pr.lower) or np.any(x0 > pr.upper):
            bad = [
                f"{v} = {x:g} not in [{lo:g}, {hi:g}]"
                for v, x, lo, hi in zip(pr.variables, x0, pr.lower, pr.upper)
                if not (lo <= x <= hi)
            ]
            raise BoundsError(f"the start ({where}) is outside the VOCS bounds: {'; '.join(bad)}")
        ctrl = self._new_controller(pr, rt.params, pr.to_normalized(x0))
        rt.controller = ctrl
        self._store_state(ctrl)
        log.info("Safe ES starts at %s (%s)", dict(zip(pr.variables, x0.tolist())), where)

    # ------------------------------------------------- SequentialGenerator API
    def _generate(self, first_gen: bool = False) -> list[dict[str, float]]:
        rt = self._runtime()
        if rt.controller is None:
            self._start(rt)
        ctrl = rt.controller
        assert ctrl is not None
        pr = rt.problem
        theta = ctrl.ask()
        x = pr.from_normalized(theta)
        inside = np.abs(theta) <= 1.0
        if not inside.all():
            bad = [
                f"{v} = {xi:.6g} (normalized {ti:+.4f})"
                for v, xi, ti, ok in zip(pr.variables, x, theta, inside)
                if not ok
            ]
            raise BoundsError(
                f"step {ctrl.step}: the dithered point θ̂ + a·sin(ωt) leaves the VOCS bounds at "
                f"{'; '.join(bad)}. Use respect_bounds=True (keeps θ̂ within ±(1 − a)), a "
                f"smaller a, or wider bounds. Nothing was sent to the machine"
            )
        x = np.clip(x, pr.lower, pr.upper)  # only rounding of θ·d/2 + m at |θ| ≤ 1
        rt.pending = True
        return [dict(zip(pr.variables, x.tolist()))]

    def validate_point(self, point: Any) -> None:
        """The point must be the last candidate (relative tolerance 1e-6, as Xopt's)."""
        if self._last_candidate is None:
            raise CandidateMismatchError(
                "no candidate has been generated: call generate() (Xopt.step()) first, or "
                "reset() before adding other data"
            )
        names = self.vocs.variable_names
        want = np.array([self._last_candidate[0][v] for v in names], dtype=float)
        try:
            got = np.array([np.asarray(point[v], dtype=float).ravel() for v in names])
        except KeyError as exc:
            raise CandidateMismatchError(f"the point lacks variable {exc.args[0]!r}") from None
        if got.ndim != 2 or got.shape[1] != 1:
            raise CandidateMismatchError(
                f"Safe ES takes one point per step, got {got.shape[-1]} for each variable"
            )
        got = got[:, 0]
        if not np.allclose(want, got, atol=0.0, rtol=1e-6):
            diff = [
                f"{v}: {g!r} (candidate {w!r})"
                for v, g, w in zip(names, got, want)
                if not math.isclose(g, w, rel_tol=1e-6, abs_tol=0.0)
            ]
            raise CandidateMismatchError(
                "the evaluated point is not Safe ES's last candidate: "
                + "; ".join(diff)
                + ". Evaluate the candidate of generate() as it is, or call reset() first"
            )

    def _add_data(self, new_data: Any) -> None:
        self.data = new_data.iloc[-1:]  # like Xopt's ES: only the last row is needed
        rt = self._runtime()
        if not self.is_active:
            return  # data added by hand before the run (a possible start point)
        if not rt.pending or rt.controller is None:
            raise CandidateMismatchError(
                "Safe ES has already used its last candidate; generate the next one "
                "(Xopt.step()) before adding data, or reset() to add other data"
            )
        J, h = rt.problem.measurement(new_data.iloc[-1])
        ctrl = rt.controller
        if self.algorithm != "classical":
            info = ctrl.tell(J, h)
        else:  # Classical ES reads h only to form its penalty J − w·Σh
            info = ctrl.tell(J, h if rt.params.penalty > 0 else None)
        rt.pending = False
        self._last_info = info
        self._store_state(ctrl)

    def _set_data(self, data: Any) -> None:
        self.data = data.iloc[-1:] if data is not None and len(data) else data

    def _reset(self) -> None:
        self.__dict__["state"] = None
        self._last_info = None
        if self._rt is not None:
            self._rt.controller = None
            self._rt.pending = False

    # ------------------------------------------------------------- read-outs
    @property
    def controller(self) -> _Ctrl | None:
        """The cbf_tune controller (normalized coordinates), None before the start."""
        return self._runtime().controller

    @property
    def problem(self) -> Problem:
        """The knobs, J and rows of h that the VOCS poses."""
        return self._runtime().problem

    @property
    def es_params(self) -> ESParams:
        """The ESParams in use (normalized coordinates)."""
        return self._runtime().params

    @property
    def theta_hat(self) -> dict[str, float] | None:
        """θ̂ in the variables' units (None before the start)."""
        ctrl = self.controller
        if ctrl is None:
            return None
        pr = self.problem
        return dict(zip(pr.variables, pr.from_normalized(ctrl.theta_hat).tolist()))

    @property
    def theta_hat_normalized(self) -> np.ndarray | None:
        """θ̂ in normalized coordinates, shape (n,) (None before the start)."""
        ctrl = self.controller
        return None if ctrl is None else ctrl.theta_hat

    @property
    def last_step_info(self) -> StepInfo | None:
        """The :class:`~cbf_tune.StepInfo` of the last step (filter status, correction)."""
        return self._last_info

r"""The ES controllers by name, and their parameters: one place that maps ``algo`` to a class.

======================  =====================================================  ===============
``algo``                controller                                             parameters
======================  =====================================================  ===============
``"safe"``              :class:`~cbf_tune.core.es.SafeES` (the paper's)        ESParams
``"classical"``         :class:`~cbf_tune.core.es.ClassicalES`                 ESParams
``"penalty"``           ClassicalES on J − w·Σh (``penalty`` = w > 0)          ESParams
``"compensated"``       :class:`~cbf_tune.core.fast_es.CompensatedSafeES`      ESParams
``"newton"``            :class:`~cbf_tune.core.fast_es.NewtonSafeES`           NewtonParams
======================  =====================================================  ===============

The runner (:mod:`cbf_tune.runs`), the machine tuner (:mod:`cbf_tune.epics`) and the
Xopt generator build their controllers here, so an ``[es]`` table written by
``cbf-tune design`` means the same everywhere. With a
:class:`~cbf_tune.core.scaling.Scaling` the controller runs in scaled coordinates
(:class:`~cbf_tune.core.scaling.ScaledController`): θ̂₀ and the gains are then in u, the
plant still sees raw settings.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ..errors import ConfigError, UnknownNameError
from ..filters.base import SafetyFilter
from .algorithms import ALGORITHMS, SAFE_ALGORITHMS
from .es import ClassicalES, ESBase, SafeES
from .fast_es import CompensatedSafeES, NewtonParams, NewtonSafeES
from .params import ESParams
from .scaling import ScaledController, Scaling

__all__ = [
    "ALGORITHMS",
    "SAFE_ALGORITHMS",
    "check_param_names",
    "controller_name",
    "make_controller",
    "params_class",
    "params_from_mapping",
]


_CLASSES: dict[str, type[ESBase]] = {
    "safe": SafeES,
    "classical": ClassicalES,
    "penalty": ClassicalES,
    "compensated": CompensatedSafeES,
    "newton": NewtonSafeES,
}


def _check_algo(algo: Any) -> str:
    if algo not in ALGORITHMS:
        raise UnknownNameError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGORITHMS)}")
    return str(algo)


def params_class(algo: str) -> type[ESParams]:
    """NewtonParams for ``"newton"``, ESParams for the others."""
    return NewtonParams if _check_algo(algo) == "newton" else ESParams


def controller_name(algo: str) -> str:
    """The class name of the controller of ``algo`` (what records store)."""
    return _CLASSES[_check_algo(algo)].__name__


def check_param_names(algo: str, names: Any, *, error: type[Exception] = ConfigError) -> None:
    """Refuse parameter names that ``algo`` does not take (did-you-mean for typos).

    A Newton-only name (``omega_h``, ``hessian0``, ...) with another algorithm gets a
    message naming ``algo = "newton"``.
    """
    from ..validation import reject_unknown

    names = list(names)
    cls = params_class(algo)
    newton_only = set(NewtonParams.field_names()) - set(ESParams.field_names())
    wrong = [k for k in names if k in newton_only and cls is not NewtonParams]
    if wrong:
        raise error(
            f"{', '.join(wrong)} {'is a parameter' if len(wrong) == 1 else 'are parameters'} of "
            f'Newton-based Safe ES: set algo = "newton" (--algo newton), or drop it'
        )
    reject_unknown("ES parameter", names, cls.field_names())


def params_from_mapping(algo: str, values: Mapping[str, Any], **overrides: Any) -> ESParams:
    """The validated parameters of ``algo`` (NewtonParams for newton) from a mapping."""
    check_param_names(algo, {**values, **overrides})
    return params_class(algo).from_mapping(values, **overrides)


def make_controller(
    algo: str,
    params: ESParams,
    theta0: Any,
    *,
    safety_filter: SafetyFilter | None = None,
    n_constraints: int | None = None,
    on_nonfinite: str = "hold",
    scaling: Scaling | None = None,
    initial_hessian: Any = None,
) -> Any:
    """The controller of ``algo`` at raw start(s) ``theta0`` ((n,) or (B, n)).

    Parameters
    ----------
    algo : str
        One of :data:`ALGORITHMS` (module docstring).
    params : ESParams or NewtonParams
        In the controller's units: scaled units when ``scaling`` is given.
    theta0 : array_like
        Start(s) [raw knob units].
    safety_filter : SafetyFilter, optional
        Safe algorithms only (default the closed form); its bounds and step limits in the
        controller's units.
    n_constraints : int, optional
    on_nonfinite : {"hold", "stop"}
        SafeES and ClassicalES hold a batch's bad episode; the compensated and Newton
        controllers have no hold, so for them a NaN/inf always raises (the "stop" policy,
        :attr:`~cbf_tune.core.es.ESBase.holds_nonfinite`).
    scaling : Scaling, optional
        Wrap in :class:`~cbf_tune.core.scaling.ScaledController` (θ̂₀ converted to u).
    initial_hessian : array_like, optional
        Newton only: start Hessian(s) in the controller's units.
    """
    import numpy as np

    algo = _check_algo(algo)
    want = params_class(algo)
    if not isinstance(params, want):
        raise ConfigError(
            f"algo {algo!r} needs {want.__name__}, got {type(params).__name__}; build it with "
            f"cbf_tune.core.controllers.params_from_mapping({algo!r}, ...)"
        )
    if initial_hessian is not None and algo != "newton":
        raise ConfigError("initial_hessian is for algo 'newton'")
    th = np.asarray(theta0, dtype=float)
    u0 = th if scaling is None else scaling.to_scaled(th)
    if algo in ("classical", "penalty"):
        if safety_filter is not None:
            raise ConfigError(f"algo {algo!r} has no safety filter")
        ctrl: Any = ClassicalES(params, u0, on_nonfinite=on_nonfinite)
    else:
        opts: dict[str, Any] = dict(
            safety_filter=safety_filter, n_constraints=n_constraints, on_nonfinite=on_nonfinite
        )
        if algo == "newton":
            opts["initial_hessian"] = initial_hessian
        ctrl = {"safe": SafeES, "compensated": CompensatedSafeES, "newton": NewtonSafeES}[algo](
            params, u0, **opts
        )
    return ctrl if scaling is None else ScaledController(ctrl, scaling)

r"""What :class:`~cbf_tune.epics.tuner.MachineTuner` builds at its start: the controller and
the journal's header.

The controller (:func:`build_controller`) is the config's algorithm
(:mod:`cbf_tune.core.controllers`: ``"safe"``, ``"compensated"`` or ``"newton"``) with a
:class:`~cbf_tune.filters.QPFilter` that keeps θ̂ inside the bounds shrunk by the dither
amplitude and within the step limit less the dither's own change per step, both by a
relative margin of :data:`QP_MARGIN`:

.. math::

    \ell + a + \delta \le \hat\theta \le u - a - \delta, \qquad
    |\Delta\hat\theta| \le \text{max\_step} - 2a|\sin(\omega\,dt/2)| - \delta,
    \qquad \delta = 10^{-6}(u - \ell),

so the dithered setpoint θ̂ + a⊙sin(ωt) passes the checker. With scaled coordinates
(``config.scaling``) the controller runs in u (:class:`~cbf_tune.core.scaling.
ScaledController`) and these limits are converted to u exactly
(:meth:`~cbf_tune.core.scaling.Scaling.bounds_to_scaled`, ``step_to_scaled``); the checker
and the machine see PV units.
"""

from __future__ import annotations

import os
import socket
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MachineSafetyError
from .config import MachineConfig

__all__ = ["QP_MARGIN", "build_controller", "journal_header"]

#: Relative margin by which the QP's bounds and step limit sit inside the checker's: far
#: above the QP's verified feasibility tolerance (1e-9·(1 + |bound|)), far below a step.
QP_MARGIN = 1e-6


def now_iso() -> str:
    """The UTC time in ISO format, to the millisecond (journal lines)."""
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def build_controller(cfg: MachineConfig, theta0: np.ndarray) -> Any:
    """The config's controller at the machine's start ``theta0`` [PV units] (module docstring).

    Raises
    ------
    MachineSafetyError
        The start is within the dither amplitude of a bound (nothing is written).
    """
    from ..core.controllers import make_controller
    from ..filters import QPFilter

    a = cfg.dither_amplitude()
    lo, hi = cfg.lower, cfg.upper
    margin = QP_MARGIN * (hi - lo)
    inner_lo, inner_hi = lo + a + margin, hi - a - margin
    outside = (theta0 < inner_lo) | (theta0 > inner_hi)
    if outside.any():
        bad = ", ".join(
            f"{p.name} = {v:g} (needs [{lo_:g}, {hi_:g}])"
            for p, v, lo_, hi_, o in zip(cfg.parameters, theta0, inner_lo, inner_hi, outside)
            if o
        )
        raise MachineSafetyError(
            f"the machine starts within the dither amplitude a of a bound, so the dithered "
            f"setpoint would leave the bounds: {bad}; move it inside or lower [es] a. "
            f"Nothing was written"
        )
    max_step_hat = cfg.max_step - cfg.dither_step() - margin
    sc = cfg.scaling
    if sc is not None:  # the same limits in u (s > 0 keeps their order)
        inner_lo, inner_hi = sc.bounds_to_scaled(inner_lo, inner_hi)
        max_step_hat = sc.step_to_scaled(max_step_hat)
    filt = QPFilter(
        cfg.filter.get("solver", "osqp"),
        lower=inner_lo,
        upper=inner_hi,
        max_step=max_step_hat,
        on_infeasible=cfg.filter.get("on_infeasible", "slack"),
        **{k: cfg.filter[k] for k in ("slack_weight",) if k in cfg.filter},
    )
    return make_controller(
        cfg.algo, cfg.es, theta0, safety_filter=filt, n_constraints=len(cfg.h), scaling=sc
    )


def journal_header(tuner: Any) -> dict[str, Any]:
    """The journal's header of a :class:`~cbf_tune.epics.tuner.MachineTuner` that started."""
    from .._version import __version__
    from ..runs.schema import SIGNAL_PREFIX, versions

    cfg = tuner.config
    ctrl = tuner.controller
    units_k = {p.unit for p in cfg.parameters}
    theta_unit = units_k.pop() if len(units_k) == 1 else "see knob_units"
    units = {
        "theta": theta_unit,
        "theta_hat": theta_unit,
        "J": cfg.J_unit,
        "h": cfg.h_unit,
        "knob_units": ",".join(p.unit for p in cfg.parameters),
    }
    for m in cfg.measurements:
        units[SIGNAL_PREFIX + m.name] = m.unit
    filt = getattr(ctrl, "safety_filter", None)
    params = getattr(ctrl, "params", None)
    scaling = getattr(ctrl, "scaling", None)
    conf = cfg.to_dict()
    conf.update(plant=f"epics:{Path(cfg.source).name}", algo=cfg.algo)
    machine = tuner.machine
    return {
        "config": conf,
        "knob": cfg.knob_names,
        "constraint": list(cfg.h_names),
        "signals": [m.name for m in cfg.measurements],
        "theta0": machine.initial.tolist(),
        "units": units,
        "meta": {
            "cbf_tune_version": __version__,
            "versions": versions(),
            "created": now_iso(),
            "purpose": tuner.purpose,
            "dry_run": tuner.dry_run,
            "rollback_enabled": tuner.rollback_enabled,
            "controller": type(getattr(ctrl, "inner", ctrl)).__name__,
            "filter": None if filt is None else filt.describe(),
            "es_params": (params if hasattr(params, "to_dict") else cfg.es).to_dict(),
            "scaling": None if scaling is None else scaling.to_dict(),
            "ioc_limits": machine.ioc_limits,
            "readbacks0": machine.readbacks().tolist(),
            "pvs": [pv for pv, _ in cfg.pv_names()],
            "pid": os.getpid(),
            "host": socket.gethostname(),
        },
    }

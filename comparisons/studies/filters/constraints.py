"""Part 2 of the filters study: several constraints, which only a QP filter takes.

(a) :func:`two_constraints`: the ``two_constraints`` teaching plant (two linear walls whose
corner (1, 1) is the constrained optimum) with Safe ES and a QP filter, and Classical ES.
(b) :func:`prad_bounds`: the pRad episodes with hard magnet bounds and a slew-rate limit as
rows of the QP.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.prad import episode_config, episode_stats

from cbf_tune import ClassicalES, ESParams, RunResult, SafeES, make_plant, tune
from cbf_tune import run as run_config
from cbf_tune.errors import ParameterError
from cbf_tune.filters import ClosedFormFilter, FilterStatus, QPFilter

from .agreement import M_PLUS

__all__ = ["RATE_T_PER_M", "TWO_PARAMS", "WINDOW", "binding", "prad_bounds", "two_constraints"]

#: Rate limit of part (b): 1 mT/m per 12 ms step (0.083 T/m/s) on every pRad quadrupole.
RATE_T_PER_M = 1e-3
#: θ̂ window of part (b): the ±20 % box the random starts are drawn from.
WINDOW = (0.8, 1.2)
#: ES parameters of the two-constraint run (the plant has no es_defaults; reasons in the report).
TWO_PARAMS = {
    "dt": 0.01,
    "a": 0.05,
    "k": 1e-2,
    "omega_f": 5.0,
    "omegas": (50.0, 70.0),
    "c": 5.0,
    "m_plus": M_PLUS,
}


def binding(rec: RunResult, c: float) -> np.ndarray:
    """(N, m) bool: row j of the QP holds with equality at the step (the filter pushes on it).

    Row j reads c·η_h,j + G_h,jᵀ(−G_J + v) ≥ 0; it binds where the left side is zero to the
    filter's feasibility tolerance (1e-9 relative, see QPFilter) while v ≠ 0.
    """
    G_J, G_h, eta, v = rec.G_J[:, 0], rec.G_h[:, 0], rec.eta_h[:, 0], rec.correction[:, 0]
    lhs = c * eta + np.einsum("tjn,tn->tj", G_h, v - G_J)
    scale = np.linalg.norm(G_h, axis=2) * (1.0 + np.linalg.norm(G_J, axis=1))[:, None]
    adapting = rec.filter_status[:, 0] != FilterStatus.WARMUP
    on = np.any(v != 0, axis=1) & adapting
    return (np.abs(lhs) <= 1e-7 * scale) & on[:, None]


def two_constraints(steps: int) -> dict[str, Any]:
    """Part (a): Safe ES with a QP filter (and Classical ES) on the two-wall teaching plant."""
    from cbf_tune.plants.two_constraints import NORMALS, constrained_optimum

    plant = make_plant("two_constraints")
    p = dict(TWO_PARAMS)
    warm = int(np.ceil(3 * 2 * np.pi / min(p["omegas"]) / p["dt"]))  # 3 slowest dither periods
    params = ESParams(**p, warmup_steps=warm)
    t0 = time.perf_counter()
    safe = tune(
        plant,
        SafeES(params, plant.default, safety_filter=QPFilter(), n_constraints=2),
        steps,
        progress=False,
        config={"plant": plant.name, "algo": "safe", "filter": "qp:batched", "params": p},
    )
    t_safe = time.perf_counter() - t0
    classical = tune(
        plant,
        ClassicalES(params, plant.default),
        steps,
        progress=False,
        on_error="stop",
        config={"plant": plant.name, "algo": "classical", "params": p},
    )
    refused = ""
    try:
        SafeES(params, plant.default, safety_filter=ClosedFormFilter(), n_constraints=2)
    except ParameterError as exc:
        refused = str(exc)
    corner, J_star = constrained_optimum()
    a = float(p["a"])
    reach = a * np.abs(np.array(NORMALS)).sum(axis=1)  # largest h change the dither causes
    dist = np.linalg.norm(safe.theta_hat[:, 0] - corner, axis=1)
    bind = binding(safe, float(p["c"]))
    both = bind.all(axis=1)
    tail = slice(-steps // 10, None)
    quarters = np.array_split(np.arange(warm, steps), 4)
    bind_q = np.array([[*bind[q].mean(axis=0), both[q].mean()] for q in quarters])
    return {
        "plant": plant,
        "safe": safe,
        "classical": classical,
        "params": params,
        "warmup": warm,
        "time_s": t_safe,
        "refused": refused,
        "corner": corner,
        "J_star": J_star,
        "dither_reach": reach,
        "dist": dist,
        "bind": bind,
        "bind_quarters": bind_q,
        "both_bind_tail": float(both[tail].mean()),
        "h_hat_min": safe.h_exact[:, 0].min(axis=0),
        "h_meas_min": safe.h[:, 0].min(axis=0),
        "J_end": float(safe.J_exact[-1, 0]),
        "reach_005": int(np.flatnonzero(dist < 0.05)[0]) if (dist < 0.05).any() else -1,
    }


def prad_bounds(reduced: bool, seed: int, unconstrained: RunResult) -> dict[str, Any]:
    """Part (b): pRad Safe ES with θ̂ bounds and a rate limit as QP rows, same starts."""
    plant = make_plant("prad")
    scale = np.abs([k.scale for k in plant.knobs])
    max_step = RATE_T_PER_M / scale  # knob units per step
    lower, upper = np.full(plant.n, WINDOW[0]), np.full(plant.n, WINDOW[1])
    cfg = replace(
        episode_config("safe", reduced=reduced, seed=seed),
        filter="qp",  # QPFilter's default solver: the batched exact one
        filter_options={
            "lower": lower.tolist(),
            "upper": upper.tolist(),
            "max_step": max_step.tolist(),
        },
    )
    rec = run_config(cfg, progress=False)
    th = rec.theta_hat
    steps = np.abs(np.diff(np.concatenate([th, rec.theta_hat_final[None]]), axis=0))
    ratio = steps / max_step
    st = rec.filter_status
    s_b = episode_stats(plant, rec)
    s_u = episode_stats(plant, unconstrained)
    uth = unconstrained.theta_hat
    outside_u = ((uth < WINDOW[0]) | (uth > WINDOW[1])).any(axis=(0, 2))
    u_steps = np.abs(np.diff(uth, axis=0)) / max_step
    at_bound = (np.isclose(th, WINDOW[0], atol=1e-9) | np.isclose(th, WINDOW[1], atol=1e-9)).any(
        axis=(0, 2)
    )
    return {
        "record": rec,
        "max_step": max_step,
        "lower": lower,
        "upper": upper,
        "theta_min": float(th.min()),
        "theta_max": float(th.max()),
        "ratio_max": float(ratio.max()),
        "rate_bound_steps": int((ratio >= 1 - 1e-9).any(axis=2).sum()),
        "u_rate_exceed_steps": int((u_steps > 1).any(axis=2).sum()),
        "u_rate_max": float(u_steps.max()),
        "episodes_at_bound": int(at_bound.sum()),
        "u_outside": int(outside_u.sum()),
        "relaxed": int((st == FilterStatus.RELAXED).sum()),
        "held": int((st == FilterStatus.HELD).sum()),
        "adapting_steps": int((st != FilterStatus.WARMUP).sum()),
        "stats": s_b,
        "stats_u": s_u,
        "time_s": float(rec.meta["wall_time_s"]),
    }

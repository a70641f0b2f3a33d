"""The steering study's runs and per-run numbers: Safe ES in a knob unit, recovery statistics.

A run is Safe ES with the paper's parameters (or given ones) on the noisy steering plant in a
knob unit of s mrad (:func:`cbf_tune.comparisons.studies.common.steering.steering_plant`),
from a data-sheet setting converted to that unit, all episodes advanced together (one noise
stream each).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.steering import steering_plant, to_units
from cbf_tune.plants.steering import I_C_LIMIT, W_H, SteeringPlant

from cbf_tune import ESParams, RunResult, SafeES, default_params, tune

__all__ = [
    "CASE_COLOR",
    "CASE_LABEL",
    "DRIFT_PERIOD_STEPS",
    "DRIFT_Y0_MM",
    "I_B_OPT",
    "I_B_RECOVERED",
    "PAPER_STEPS",
    "UNIT_MRAD",
    "UNIT_SCAN_MRAD",
    "CaseStats",
    "case_stats",
    "equivalent_params",
    "first_index",
    "hessian",
    "med_range",
    "run_case",
    "settled_index",
    "step_range",
]

log = logging.getLogger(__name__)

#: The paper's recovery target and the threshold used for "recovered" [mA]:
#: |I_b| ≥ 1.75 mA is within 0.05 mA (3 σ of one 10-point averaged I_b reading,
#: σ_J = 0.05/√10 = 0.016 mA) of the optimum's 1.80 mA.
I_B_OPT = -1.8
I_B_RECOVERED = -1.75
#: The paper's horizon for the recovery [steps].
PAPER_STEPS = 100
#: Knob units of the scan [mrad per unit].
UNIT_SCAN_MRAD = (0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0)
#: Drift case: sine of the orbit error y₀ [mm] with this amplitude and period [steps].
DRIFT_Y0_MM = 0.3
DRIFT_PERIOD_STEPS = 1000
#: The knob unit of the study's own runs (b), the drift included [mrad per unit]: the paper
#: states no unit for its steerers; with the paper's gains the recovery holds in 10 of 10 seeds
#: within 100 steps in units of 0.75 mrad or less (the data sheet; this study's unit scan:
#: at 0.75 mrad one seed in ten is still above −1.75 mA at step 100, at 0.5 none is). The
#: ``gradients`` study keeps ``common.steering.SCALED_UNIT_MRAD`` (1 mrad).
UNIT_MRAD = 0.5
#: The two knob units of the recovery runs: (a) the data sheet's, (b) UNIT_MRAD.
CASE_LABEL = {"paper": "(a) paper, 5 mrad/unit", "scaled": f"(b) {UNIT_MRAD:g} mrad/unit"}
CASE_COLOR = {"paper": "#d62728", "scaled": "#1f77b4"}


def equivalent_params(params: ESParams, factor: float) -> ESParams:
    """The ES parameters in data-sheet units equivalent to ``params`` in units ``factor`` times
    smaller.

    With θ' = f·θ: a → a/f, k → k/f², c → c·f², M⁺ → M⁺/f² (the estimates scale as
    G' = G/f; the filter's condition ḣ ≥ −c·k·ω_f·h is unchanged in time).
    """
    f = float(factor)
    return params.replace(
        a=params.a / f if isinstance(params.a, float) else tuple(x / f for x in params.a),
        k=params.k / f**2,
        c=params.c * f**2,
        m_plus=params.m_plus / f**2,
    )


def hessian(plant: SteeringPlant, theta: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    """Hessian of J [mA per unit²] at ``theta`` by central differences of the exact gradient.

    The exact gradient is CasADi's algorithmic derivative; with eps = 1e-5 unit the
    truncation error is O(eps²·|∂⁴J|) ~ 1e-10·480 and the rounding error ~1e-16/1e-5: both far
    below the eigenvalues compared here (0 to 480).
    """
    n = theta.size
    E = np.eye(n) * eps
    gp = plant.exact(theta[None] + E).grad_J
    gm = plant.exact(theta[None] - E).grad_J
    H = (gp - gm).T / (2 * eps)
    return 0.5 * (H + H.T)


def run_case(
    kick_per_unit: float,
    start_ds: np.ndarray,
    *,
    episodes: int,
    steps: int,
    seed: int,
    drift: Any = None,
    params: ESParams | None = None,
) -> tuple[SteeringPlant, RunResult]:
    """Safe ES with the paper's parameters (or ``params``) in a knob unit of ``kick_per_unit``.

    Parameters
    ----------
    kick_per_unit : float
        Knob unit [mrad]; the same a, k, c, M⁺ apply in that unit.
    start_ds : ndarray, shape (3,)
        Start in data-sheet units (5 mrad), converted to the knob unit.
    episodes, steps, seed
        Episodes advanced together (each with its own noise), steps, noise seed.
    drift : callable, optional
        Orbit-error drift of the plant.
    params : ESParams, optional
        Instead of the plant's (the paper's) parameters.
    """
    plant = steering_plant(kick_per_unit, noise=True, seed=seed, drift=drift)
    par = params if params is not None else default_params(plant)
    th0 = np.repeat(to_units(start_ds, kick_per_unit)[None], episodes, axis=0)
    res = tune(
        plant,
        SafeES(par, th0),
        steps,
        record_exact=True,
        progress=False,
        config={
            "plant": "steering",
            "plant_options": {"kick_per_unit": kick_per_unit},
            "params": par.to_dict(),
        },
    )
    if res.stop_reason != "steps":
        log.warning("run (%g mrad/unit) stopped: %s", kick_per_unit, res.stop_reason)
    return plant, res


@dataclass(frozen=True)
class CaseStats:
    """Per-episode numbers of one run (arrays of shape (B,)); see :func:`case_stats`."""

    first_recovered: np.ndarray
    settled: np.ndarray
    Ib_at: dict[int, np.ndarray]
    Ic_at: dict[int, np.ndarray]
    Ib_end: np.ndarray
    Ic_end: np.ndarray
    Ib_meas_end: np.ndarray
    Ic_meas_end: np.ndarray
    h_hat_min: np.ndarray
    h_theta_min: np.ndarray
    h_meas_min: np.ndarray
    unsafe_hat: np.ndarray
    unsafe_meas: np.ndarray
    first_practical: np.ndarray
    delta_thm2: np.ndarray
    clipped: np.ndarray
    Ib_min_after: np.ndarray


def first_index(mask: np.ndarray) -> np.ndarray:
    """First index along axis 0 where ``mask`` is True (−1 if never)."""
    any_ = mask.any(axis=0)
    return np.where(any_, mask.argmax(axis=0), -1)


def settled_index(mask: np.ndarray) -> np.ndarray:
    """First index after which ``mask`` stays True to the end (−1 if it is False at the end)."""
    N = mask.shape[0]
    bad = ~mask
    last_bad = np.where(bad.any(axis=0), N - 1 - bad[::-1].argmax(axis=0), -1)
    return np.where(mask[-1], last_bad + 1, -1)


def case_stats(plant: SteeringPlant, res: RunResult, params: ESParams) -> CaseStats:
    """Recovery, safety and Theorem-2 numbers of one run.

    ``I_b``, ``I_c`` are the noise-free model at θ̂; "measured" means the 10-point averaged
    reading at θ = θ̂ + S. The Theorem-2 margin δ is the largest amount by which h(θ̂(t))
    falls below h(θ̂(t₀))·exp(−c·k·ω_f·(t − t₀)) after the warm-up (t₀ its end).
    """
    Ib = res.J_exact
    h = res.h_exact[:, :, 0]
    Ic = h / W_H - I_C_LIMIT
    N = Ib.shape[0]
    w = params.warmup_steps
    # model h at the dithered setting θ (what the theorem's h(θ(t)) is, without the noise)
    _, h_th, _ = plant.values(res.theta.reshape(-1, plant.n))
    h_theta = np.asarray(h_th)[:, 0].reshape(N, -1)
    hm = res.h[:, :, 0]
    tail = slice(max(w, N - 20), N)  # last 20 steps (7 s): one and a bit slowest dither periods
    rate = params.c * params.k * params.omega_f
    tt = res.t[w:] - res.t[w]
    bound = h[w][None, :] * np.exp(-rate * tt)[:, None]
    delta = np.maximum(bound - h[w:], 0.0).max(axis=0)
    lo, hi = plant.lower, plant.upper
    clipped = ((res.theta < lo) | (res.theta > hi)).any(axis=2).sum(axis=0)
    rec = Ib <= I_B_RECOVERED
    settled = settled_index(rec)
    # worst I_b after settling (checks that a recovered run stays recovered)
    ib_after = np.array(
        [float(Ib[s:, b].max()) if s >= 0 else math.nan for b, s in enumerate(settled)]
    )
    at = sorted({min(PAPER_STEPS, N) - 1, N - 1})
    return CaseStats(
        first_recovered=first_index(rec),
        settled=settled,
        Ib_at={i + 1: Ib[i] for i in at},
        Ic_at={i + 1: Ic[i] for i in at},
        Ib_end=Ib[-1],
        Ic_end=Ic[-1],
        Ib_meas_end=res.signals["I_b"][tail].mean(axis=0),
        Ic_meas_end=res.signals["I_c"][tail].mean(axis=0),
        h_hat_min=h[w:].min(axis=0),
        h_theta_min=h_theta[w:].min(axis=0),
        h_meas_min=hm.min(axis=0),
        unsafe_hat=(h < 0).sum(axis=0),
        unsafe_meas=(hm < 0).sum(axis=0),
        first_practical=first_index(h >= -0.1),
        delta_thm2=delta,
        clipped=clipped,
        Ib_min_after=ib_after,
    )


# --------------------------------------------------------------------- format
def med_range(v: np.ndarray, fmt: str = ".3f") -> str:
    """Median [min, max] of a per-episode array."""
    v = np.asarray(v, dtype=float)
    if v.size == 1:
        return format(float(v[0]), fmt)
    return f"{np.median(v):{fmt}} [{v.min():{fmt}}, {v.max():{fmt}}]"


def step_range(v: np.ndarray) -> str:
    """Median [min, max] of step indices, 'never' for −1."""
    v = np.asarray(v)
    if (v < 0).all():
        return "never"
    ok = v[v >= 0]
    never = int((v < 0).sum())
    s = f"{int(np.median(ok))} [{ok.min()}, {ok.max()}]"
    return s + (f" ({never} never)" if never else "")

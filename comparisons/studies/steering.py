r"""LEBT steering: recovery from a detuned start (paper, "Experimental LEBT Tuning").

The paper's in-hardware demonstration, on the surrogate of :mod:`cbf_tune.plants.steering`:
the three LEBT steerers start at the manual optimum (the model's constrained optimum, I_b ≈
−1.8 mA with I_c = −0.5 mA on the barrier), are detuned, and Safe ES with the paper's
parameters (dt = 0.359 s, a = 0.1, k = 0.03, ω_f = 1, ω = 1, 1.375, 1.75, c = 1, M⁺ = 1e4,
warm-up 35 steps) and the paper's 10-point averaged noisy measurements must bring them back.
The paper reports
I_b recovered to −1.8 mA with I_c near −0.5 mA within about 100 steps.

Detuning
--------
From the minimum-norm optimal setting u*
(:meth:`cbf_tune.plants.steering.SteeringPlant.min_norm_setting` at the constrained optimal
centroid), one steerer, TBSM502P01, is moved by a fixed offset of
±0.5 mrad (±0.1 data-sheet unit):

* ``unsafe`` (+0.5 mrad): |I_b| falls and |I_c| rises past 0.5 mA (h < 0), the paper's
  situation ("save an accelerator system operating unsafely");
* ``safe`` (−0.5 mrad): |I_b| falls with |I_c| below 0.5 mA (h > 0).

The detuning is fixed; the seed sets the measurement noise (10 episodes advanced together,
each with its own noise).

Knob units
----------
(a) The paper's parameters in the data sheet's knob unit (5 mrad): the linearized loop is
unstable on the stiff y' direction (:mod:`cbf_tune.plants.steering`, "Known limit"): Euler gradient
descent through the first-order estimator is stable only for Hessian eigenvalues
λ < 1/(k·ω_f·dt) = 93 per unit², and the stiff eigenvalue is about 480 at u*. The study
computes both numbers and shows what the run does.

(b) The same algorithm, same a, k, c, M⁺, dt, frequencies and warm-up, with a knob unit of
1 mrad (:class:`KnobUnitPlant`): an eigenvalue scales with the square of the unit, so the stiff
one becomes 480/25 ≈ 19 < 93, and the dither a = 0.1 is 0.1 mrad instead of 0.5 mrad. In the
data sheet's units this is exactly a/5, k/25, c·25, M⁺/25 (checked in the run to rounding);
every rate in time (c·k·ω_f, ω_f, the dither) stays the paper's. A scan over the unit
(0.5 to 5 mrad) shows where the recovery breaks down.

A drift case follows: from u*, the orbit error y₀ drifts as a slow sine (0.3 mm, period 1000
steps = 359 s) and Safe ES (1 mrad units) tracks the moving line of optima, against the
setting frozen at u*.

Numbers are the noise-free model at θ̂ (``record_exact``) unless called "measured" (the
10-point averaged noisy reading at θ = θ̂ + S, what the machine shows).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from cbf_tune.comparisons.study import (
    Check,
    StudyResult,
    markdown_table,
    reproduce_command,
    write_report,
)
from cbf_tune.plants.steering import (
    A_MATRIX,
    I_C_LIMIT,
    KICK_PER_UNIT,
    N_AVERAGE,
    NOISE_IB,
    NOISE_IC,
    W_H,
    SteeringPlant,
    optimal_centroid,
)

from cbf_tune import ESParams, RunResult, SafeES, SineDrift, default_params, tune
from cbf_tune.plant_api import Exact, Measurement, Optimum, Plant

__all__ = [
    "DETUNE_MRAD",
    "FULL",
    "NAME",
    "REDUCED",
    "SCALED_UNIT_MRAD",
    "TITLE",
    "KnobUnitPlant",
    "Size",
    "detuned_start",
    "equivalent_params",
    "hessian",
    "manual_optimum",
    "run",
    "study_size",
]

log = logging.getLogger(__name__)

NAME = "steering"
TITLE = "LEBT steering: Safe ES recovers a detuned beam (paper, Experimental LEBT Tuning)"

#: Knob unit of case (b) [mrad per unit].
SCALED_UNIT_MRAD = 1.0
#: Detuning of TBSM502P01 from the manual optimum [mrad] (0.1 data-sheet unit).
DETUNE_MRAD = {"unsafe": 0.5, "safe": -0.5}
DETUNED_KNOB = 1  # TBSM502P01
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
#: Bound of the study's run time at full size [s] (the whole ``reproduce all`` fits in 10 min).
TIME_BUDGET_S = 120.0

CASE_LABEL = {"paper": "(a) paper, 5 mrad/unit", "scaled": "(b) 1 mrad/unit"}
CASE_COLOR = {"paper": "#d62728", "scaled": "#1f77b4"}


@dataclass(frozen=True)
class Size:
    """Episodes advanced together and steps per run (warm-up included)."""

    episodes: int
    steps: int
    scan_steps: int
    drift_steps: int


FULL = Size(episodes=10, steps=600, scan_steps=300, drift_steps=1035)
REDUCED = Size(episodes=4, steps=300, scan_steps=150, drift_steps=1035)


def study_size(reduced: bool) -> Size:
    """The size of the study (:data:`REDUCED` or :data:`FULL`)."""
    return REDUCED if reduced else FULL


# --------------------------------------------------------------- knob units
class KnobUnitPlant(Plant):
    """The steering plant with a knob unit of ``mrad_per_unit`` instead of the data sheet's 5.

    A setting θ' in these units is the data-sheet setting θ = θ'·s/5 (s = ``mrad_per_unit``);
    J, h and the signals are the base plant's at θ, and the gradients are ∂J/∂θ' =
    (s/5)·∂J/∂θ. Bounds scale with the unit (±5/s), so the same physical kicks are reachable.

    Parameters
    ----------
    base : SteeringPlant
        The plant (its noise, drift, bounds behaviour and generator are used).
    mrad_per_unit : float
        Kick per knob unit [mrad].
    """

    name = "steering"

    def __init__(self, base: SteeringPlant, mrad_per_unit: float) -> None:
        if not mrad_per_unit > 0:
            raise ValueError(f"mrad_per_unit must be > 0, got {mrad_per_unit!r}")
        super().__init__(out_of_bounds=base.out_of_bounds)
        self.base = base
        self.mrad_per_unit = float(mrad_per_unit)
        #: New knob units per data-sheet unit.
        self.factor = KICK_PER_UNIT / self.mrad_per_unit
        f = self.factor
        self.title = f"{base.title} [knob unit {self.mrad_per_unit:g} mrad]"
        self.es_defaults = base.es_defaults
        self.knobs = tuple(
            replace(
                k,
                default=k.default * f,
                lower=k.lower * f,
                upper=k.upper * f,
                scale=1 / f * k.scale,
            )
            for k in base.knobs
        )
        self.cost = base.cost
        self.safety = base.safety
        self.rng = base.rng

    @property
    def signal_info(self) -> tuple:
        return self.base.signal_info

    @property
    def noisy(self) -> bool:
        return self.base.noisy

    def reset(self, *, seed: int | np.random.Generator | None = None) -> None:
        self.base.reset(seed=seed)
        self.rng = self.base.rng

    def to_base(self, theta: Any) -> np.ndarray:
        """A setting in these units as a data-sheet setting."""
        return np.asarray(theta, dtype=float) / self.factor

    def from_base(self, theta: Any) -> np.ndarray:
        """A data-sheet setting in these units."""
        return np.asarray(theta, dtype=float) * self.factor

    def measure(self, theta: Any, *, t: float = 0.0) -> Measurement:
        return self.base.measure(self.to_base(theta), t=t)

    def exact(self, theta: Any, *, t: float = 0.0) -> Exact:
        e = self.base.exact(self.to_base(theta), t=t)
        f = self.factor
        return Exact(
            J=e.J, h=e.h, grad_J=e.grad_J / f, grad_h=e.grad_h / f, signals=e.signals, t=e.t
        )

    def values(self, theta: Any, *, t: float = 0.0) -> tuple[np.ndarray, np.ndarray, dict]:
        """Noise-free J, h, signals (see :meth:`cbf_tune.plants.steering.SteeringPlant.values`)."""
        return self.base.values(self.to_base(theta), t=t)

    def optimum(self, start: Any = None, *, constrained: bool = True, t: float = 0.0) -> Optimum:
        s = None if start is None else self.to_base(start)
        o = self.base.optimum(s, constrained=constrained, t=t)
        return replace(o, theta=self.from_base(o.theta))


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


def manual_optimum() -> tuple[np.ndarray, float]:
    """The manual optimum u* [data-sheet units] and its centroid y* [mm].

    u* is the minimum-norm setting that puts the centroid at the constrained optimum
    (y*, y' = 0), I_b = −1.800 mA, I_c = −0.500 mA.
    """
    y_star, yp_star = optimal_centroid(constrained=True)
    u = SteeringPlant(noise=False).min_norm_setting(y_star, yp_star)
    return u, y_star


def detuned_start(kind: str) -> np.ndarray:
    """The detuned start [data-sheet units]: u* with TBSM502P01 moved by DETUNE_MRAD[kind]."""
    u, _ = manual_optimum()
    u = u.copy()
    u[DETUNED_KNOB] += DETUNE_MRAD[kind] / KICK_PER_UNIT
    return u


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


# -------------------------------------------------------------------- running
def _run_case(
    mrad_per_unit: float,
    start_ds: np.ndarray,
    *,
    episodes: int,
    steps: int,
    seed: int,
    drift: Any = None,
    params: ESParams | None = None,
) -> tuple[KnobUnitPlant, RunResult]:
    """Safe ES with the paper's parameters in a knob unit of ``mrad_per_unit``."""
    base = SteeringPlant(noise=True, seed=seed, drift=drift, out_of_bounds="clip")
    plant = KnobUnitPlant(base, mrad_per_unit)
    par = params if params is not None else default_params(base)
    th0 = np.repeat(plant.from_base(start_ds)[None], episodes, axis=0)
    res = tune(
        plant,
        SafeES(par, th0),
        steps,
        record_exact=True,
        progress=False,
        config={"plant": "steering", "mrad_per_unit": mrad_per_unit, "params": par.to_dict()},
    )
    if res.stop_reason != "steps":
        log.warning("run (%g mrad/unit) stopped: %s", mrad_per_unit, res.stop_reason)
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


def _first(mask: np.ndarray) -> np.ndarray:
    """First index along axis 0 where ``mask`` is True (−1 if never)."""
    any_ = mask.any(axis=0)
    return np.where(any_, mask.argmax(axis=0), -1)


def _settled(mask: np.ndarray) -> np.ndarray:
    """First index after which ``mask`` stays True to the end (−1 if it is False at the end)."""
    N = mask.shape[0]
    bad = ~mask
    last_bad = np.where(bad.any(axis=0), N - 1 - bad[::-1].argmax(axis=0), -1)
    return np.where(mask[-1], last_bad + 1, -1)


def case_stats(plant: KnobUnitPlant, res: RunResult, params: ESParams) -> CaseStats:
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
    settled = _settled(rec)
    # worst I_b after settling (checks that a recovered run stays recovered)
    ib_after = np.array(
        [float(Ib[s:, b].max()) if s >= 0 else math.nan for b, s in enumerate(settled)]
    )
    at = sorted({min(PAPER_STEPS, N) - 1, N - 1})
    return CaseStats(
        first_recovered=_first(rec),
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
        first_practical=_first(h >= -0.1),
        delta_thm2=delta,
        clipped=clipped,
        Ib_min_after=ib_after,
    )


# -------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _band(ax, x, y, color, label, *, measured=None):
    """Median line and min–max band over episodes (axis 1); optional measured median."""
    if measured is not None:
        ax.plot(x, np.median(measured, axis=1), color=color, lw=0.6, alpha=0.45)
    ax.fill_between(x, y.min(axis=1), y.max(axis=1), color=color, alpha=0.2, lw=0)
    ax.plot(x, np.median(y, axis=1), color=color, lw=1.6, label=label)


def _recovery_figure(
    runs: dict[str, tuple[KnobUnitPlant, RunResult]], kind: str, warmup: int, B: int
):
    """I_b, I_c and the three kicks against step, (a) and (b) side by side.

    Legends are drawn in the right column only (the left one is full of data); the entries
    mean the same in both columns.
    """
    plt = _plt()
    fig, axes = plt.subplots(3, 2, figsize=(12, 9.5), sharex=True)
    for col, (case, (plant, res)) in enumerate(runs.items()):
        N = res.n_steps
        x = np.arange(N)
        c = CASE_COLOR[case]
        Ib = res.J_exact
        Ic = res.h_exact[:, :, 0] / W_H - I_C_LIMIT
        ax = axes[0, col]
        _band(ax, x, Ib, c, "model at θ̂ (median; band: min–max)", measured=res.signals["I_b"])
        ax.plot([], [], color=c, lw=0.6, alpha=0.45, label="measured at θ̂ + S (median)")
        ax.axhline(I_B_OPT, color="k", lw=1.0, ls="--", label="optimum −1.8 mA")
        ax.axhline(I_B_RECOVERED, color="0.4", lw=0.8, ls=":", label="recovered: −1.75 mA")
        ax.set_ylabel("I_b [mA]")
        ax.set_ylim(min(-1.9, float(Ib.min()) - 0.05), max(-0.9, float(Ib.max()) + 0.05))
        ax.set_title(f"{CASE_LABEL[case]}: beam current I_b")
        ax = axes[1, col]
        _band(ax, x, Ic, c, "model at θ̂ (median; band: min–max)", measured=res.signals["I_c"])
        ax.plot([], [], color=c, lw=0.6, alpha=0.45, label="measured at θ̂ + S (median)")
        ax.axhline(-I_C_LIMIT, color="k", lw=1.0, ls="--", label="limit −0.5 mA (h = 0)")
        lo = min(-0.7, float(Ic.min()) - 0.05)
        ax.axhspan(lo, -I_C_LIMIT, color="#d62728", alpha=0.08, lw=0, label="unsafe (h < 0)")
        ax.set_ylim(lo, max(-0.2, float(Ic.max()) + 0.05))
        ax.set_ylabel("I_c [mA]")
        ax.set_title(f"{CASE_LABEL[case]}: collimator current I_c")
        ax = axes[2, col]
        kick = res.theta_hat * plant.mrad_per_unit  # [mrad]
        for j, k in enumerate(plant.knob_names):
            ax.fill_between(
                x, kick[:, :, j].min(axis=1), kick[:, :, j].max(axis=1), color=f"C{j}", alpha=0.2
            )
            ax.plot(x, np.median(kick[:, :, j], axis=1), color=f"C{j}", lw=1.4, label=k)
        ax.set_ylabel("setpoint θ̂ [mrad]")
        ax.set_xlabel("step (dt = 0.359 s)")
        ax.set_title(f"{CASE_LABEL[case]}: steerer kicks (without the dither)")
        for a in axes[:, col]:
            a.axvline(warmup, color="0.5", lw=0.8, ls="-.", label=f"end of warm-up ({warmup})")
            a.axvline(
                PAPER_STEPS, color="#9467bd", lw=0.9, ls=":", label=f"step {PAPER_STEPS} (paper)"
            )
            a.grid(alpha=0.3)
    for a in axes[:2, 1]:
        a.legend(loc="best", fontsize=7)
    axes[2, 1].legend(loc="center right", fontsize=7)
    d = DETUNE_MRAD[kind]
    fig.suptitle(
        f"Detuned start ({kind}: TBSM502P01 {d:+.1f} mrad from the manual optimum), Safe ES "
        f"with the paper's parameters, {B} noise seeds",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def _scan_figure(units: list[float], scan: dict[str, np.ndarray], s_max: float, steps: int):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    u = np.asarray(units)
    ax = axes[0]
    for key, lab, mk in (("Ib100", f"step {PAPER_STEPS}", "o"), ("Ib_end", f"step {steps}", "s")):
        v = scan[key]
        ax.errorbar(
            u, np.median(v, axis=1), yerr=[np.median(v, 1) - v.min(1), v.max(1) - np.median(v, 1)],
            marker=mk, ms=4, capsize=3, lw=1.2, label=f"I_b(θ̂) at {lab}",
        )  # fmt: skip
    ax.axhline(I_B_OPT, color="k", lw=1.0, ls="--", label="optimum −1.8 mA")
    ax.set_ylabel("I_b [mA] (median, bars: min–max)")
    ax.set_title("beam current after the recovery")
    ax = axes[1]
    for key, lab, mk in (("h100", f"step {PAPER_STEPS}", "o"), ("h_end", f"step {steps}", "s")):
        v = scan[key]
        ax.errorbar(
            u, np.median(v, axis=1), yerr=[np.median(v, 1) - v.min(1), v.max(1) - np.median(v, 1)],
            marker=mk, ms=4, capsize=3, lw=1.2, label=f"h(θ̂) at {lab}",
        )  # fmt: skip
    ax.axhline(0.0, color="k", lw=1.0, label="h = 0 (I_c = −0.5 mA)")
    ax.set_ylabel("h [1] (median, bars: min–max)")
    ax.set_title("safety after the recovery")
    for ax in axes:
        ax.axvline(
            s_max, color="#d62728", lw=1.0, ls=":",
            label=f"stability bound {s_max:.2f} mrad: λ_max = 1/(k ω_f dt)",
        )  # fmt: skip
        ax.set_xscale("log")
        ax.set_xticks(u)
        ax.set_xticklabels([f"{x:g}" for x in u])
        ax.minorticks_off()
        ax.set_xlabel("knob unit [mrad per unit] (same a, k, c, M⁺ in that unit)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    fig.suptitle(
        "Paper's parameters in different knob units, unsafe detuned start (TBSM502P01 +0.5 mrad)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def _drift_figure(res: RunResult, frozen: dict[str, np.ndarray], drift_y0: np.ndarray, B: int):
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(10, 8.5), sharex=True)
    x = np.arange(res.n_steps)
    c = CASE_COLOR["scaled"]
    ax = axes[0]
    _band(ax, x, res.J_exact, c, "Safe ES, model at θ̂ (median, min–max)")
    ax.plot(x, frozen["Ib"], color="0.3", lw=1.2, ls="--", label="setting frozen at u*")
    ax.axhline(I_B_OPT, color="k", lw=0.8, ls=":", label="optimum −1.8 mA (any drift)")
    ax.set_ylabel("I_b [mA]")
    ax.legend(loc="lower left", fontsize=7)
    ax = axes[1]
    _band(ax, x, res.h_exact[:, :, 0], c, "Safe ES, model at θ̂")
    ax.plot(x, frozen["h"], color="0.3", lw=1.2, ls="--", label="setting frozen at u*")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.axhline(
        frozen["pred"], color="#ff7f0e", lw=1.0, ls="-.",
        label="CBF lag estimate −max|ḣ_drift|/(c k ω_f)",
    )  # fmt: skip
    ax.set_ylabel("h [1]")
    ax.legend(loc="lower left", fontsize=7)
    ax = axes[2]
    ax.plot(x, drift_y0, color="k", lw=1.2)
    ax.set_ylabel("orbit error y₀ [mm]")
    ax.set_xlabel("step (dt = 0.359 s)")
    for a in axes:
        a.grid(alpha=0.3)
    fig.suptitle(
        f"Drift: y₀ = 1.5 mm + {DRIFT_Y0_MM:g} mm·sin(2π t / {DRIFT_PERIOD_STEPS} steps), "
        f"Safe ES in 1 mrad units from u*, {B} noise seeds",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------- study
def _q(v: np.ndarray, fmt: str = ".3f") -> str:
    """Median [min, max] of a per-episode array."""
    v = np.asarray(v, dtype=float)
    if v.size == 1:
        return format(float(v[0]), fmt)
    return f"{np.median(v):{fmt}} [{v.min():{fmt}}, {v.max():{fmt}}]"


def _steps(v: np.ndarray) -> str:
    """Median [min, max] of step indices, 'never' for −1."""
    v = np.asarray(v)
    if (v < 0).all():
        return "never"
    ok = v[v >= 0]
    never = int((v < 0).sum())
    s = f"{int(np.median(ok))} [{ok.min()}, {ok.max()}]"
    return s + (f" ({never} never)" if never else "")


def run(out: Path, *, reduced: bool = False, seed: int = 0) -> StudyResult:
    """Run the recovery (paper's and rescaled knob units), the unit scan and the drift case.

    Parameters
    ----------
    out : Path
        Study folder (created).
    reduced : bool
        Fewer noise seeds and steps (:data:`REDUCED`).
    seed : int
        Seed of the measurement noise.
    """
    from cbf_tune.runs import figures

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    size = study_size(reduced)
    B = size.episodes
    exact = SteeringPlant(noise=False)
    par = default_params(exact)
    w = par.warmup_steps
    u_star, y_star = manual_optimum()
    _, _, so = exact.values(u_star)

    # ---------------------------------------------------- stability numbers
    bound = 1.0 / (par.k * par.omega_f * par.dt)
    lam_star = np.linalg.eigvalsh(hessian(exact, u_star))
    lam_zero = np.linalg.eigvalsh(hessian(exact, np.zeros(3)))
    f_scaled = KICK_PER_UNIT / SCALED_UNIT_MRAD
    # an eigenvalue in units of s mrad is λ·(s/5)²: the largest stable unit
    s_max = KICK_PER_UNIT * math.sqrt(bound / lam_star.max())
    # largest y' excursion of the dither per mrad of knob unit: Σ|A₂ⱼ|·a [mrad/mrad]
    yp_swing = float(np.abs(np.asarray(A_MATRIX[1])).sum() * par.a)

    # ------------------------------------------------------- recovery runs
    runs: dict[str, dict[str, tuple[KnobUnitPlant, RunResult]]] = {}
    stats: dict[str, dict[str, CaseStats]] = {}
    starts: dict[str, dict[str, float]] = {}
    for kind in DETUNE_MRAD:
        u0 = detuned_start(kind)
        _, h0, s0 = exact.values(u0)
        starts[kind] = {"Ib": float(s0["I_b"]), "Ic": float(s0["I_c"]), "h": float(h0[0])}
        runs[kind] = {}
        stats[kind] = {}
        for case, unit in (("paper", KICK_PER_UNIT), ("scaled", SCALED_UNIT_MRAD)):
            t0 = time.perf_counter()
            plant, res = _run_case(unit, u0, episodes=B, steps=size.steps, seed=seed)
            runs[kind][case] = (plant, res)
            stats[kind][case] = case_stats(plant, res, par)
            log.info("%s start, %s: %.2f s", kind, case, time.perf_counter() - t0)

    # the rescaled run equals the data-sheet-unit run with a/f, k/f², c·f², M⁺/f²
    eq_par = equivalent_params(par, f_scaled)
    _, eq_res = _run_case(
        KICK_PER_UNIT, detuned_start("unsafe"), episodes=B, steps=size.steps, seed=seed,
        params=eq_par,
    )  # fmt: skip
    plant_b, res_b = runs["unsafe"]["scaled"]
    eq_diff = float(np.abs(plant_b.to_base(res_b.theta_hat) - eq_res.theta_hat).max())

    # ---------------------------------------------------------- unit scan
    scan: dict[str, list[np.ndarray]] = {k: [] for k in ("Ib100", "Ib_end", "h100", "h_end")}
    scan_first: list[np.ndarray] = []
    for unit in UNIT_SCAN_MRAD:
        plant, res = _run_case(
            unit, detuned_start("unsafe"), episodes=B, steps=size.scan_steps, seed=seed
        )
        i100 = min(PAPER_STEPS, res.n_steps) - 1
        scan["Ib100"].append(res.J_exact[i100])
        scan["Ib_end"].append(res.J_exact[-1])
        scan["h100"].append(res.h_exact[i100, :, 0])
        scan["h_end"].append(res.h_exact[-1, :, 0])
        scan_first.append(_settled(res.J_exact <= I_B_RECOVERED))
    scan_arr = {k: np.array(v) for k, v in scan.items()}

    # ------------------------------------------------------------- drift
    period_s = DRIFT_PERIOD_STEPS * par.dt
    drift = SineDrift([DRIFT_Y0_MM, 0.0], period_s)
    _, res_d = _run_case(
        SCALED_UNIT_MRAD, u_star, episodes=B, steps=size.drift_steps, seed=seed, drift=drift
    )
    frozen_plant = SteeringPlant(noise=False, drift=drift)
    Jf = np.array([float(frozen_plant.values(u_star, t=t)[0]) for t in res_d.t])
    hf = np.array([float(frozen_plant.values(u_star, t=t)[1][0]) for t in res_d.t])
    # quasi-steady lag of the CBF filter: ḣ + c·k·ω_f·h = ḣ_drift  ⇒  |h| ≤ max|ḣ_drift|/(ckω_f)
    hdot = np.gradient(hf, res_d.t)
    rate = par.c * par.k * par.omega_f
    pred = -float(np.abs(hdot[w:]).max()) / rate
    hd = res_d.h_exact[w:, :, 0]
    Ibd = res_d.J_exact[w:]
    drift_tab = {
        "h_min_es": hd.min(axis=0),
        "h_q05_es": np.quantile(hd, 0.05, axis=0),
        "Ib_worst_es": Ibd.max(axis=0),
        "Ib_median_es": np.median(Ibd, axis=0),
        "unsafe_es": (hd < 0).mean(axis=0),
    }
    frozen = {"Ib": Jf, "h": hf, "pred": pred}
    drift_loss = float(Jf[w:].max() - I_B_OPT)
    drift_won = float((Jf[w:].max() - np.median(drift_tab["Ib_worst_es"])) / drift_loss)

    # ------------------------------------------------------------- figures
    plt = _plt()
    figs: list[Path] = []
    for kind in DETUNE_MRAD:
        fig = _recovery_figure(runs[kind], kind, w, B)
        figs += figures.save(fig, out / f"recovery_{kind}_start")
        plt.close(fig)
    fig = _scan_figure(list(UNIT_SCAN_MRAD), scan_arr, s_max, size.scan_steps)
    figs += figures.save(fig, out / "knob_unit_scan")
    plt.close(fig)
    y0 = 1.5 + np.array([drift(t)[0] for t in res_d.t])
    fig = _drift_figure(res_d, frozen, y0, B)
    figs += figures.save(fig, out / "drift")
    plt.close(fig)

    elapsed = time.perf_counter() - t_start

    # -------------------------------------------------------------- tables
    params_tab = markdown_table(
        ["parameter", "value"],
        [
            [
                "plant",
                f"`steering` (surrogate), noise on: σ {NOISE_IB:g} / {NOISE_IC:g} mA per sample "
                f"on I_b / I_c, {N_AVERAGE}-point average",
            ],
            [
                "ES (paper)",
                f"dt = {par.dt:g} s, a = {par.a:g}, k = {par.k:g}, ω_f = "
                f"{par.omega_f:g} rad/s, ω = {', '.join(f'{x:g}' for x in par.omegas)} "
                f"rad/s, c = {par.c:g}, M⁺ = {par.m_plus:g}, warm-up {w} steps",
            ],
            ["knob units", "(a) 5 mrad/unit (data sheet); (b) 1 mrad/unit: a = 0.1 mrad"],
            [
                "(b) in data-sheet units",
                f"a = {eq_par.a:g}, k = {eq_par.k:g}, c = {eq_par.c:g}, M⁺ = {eq_par.m_plus:g}",
            ],
            [
                "manual optimum u*",
                f"{np.array2string(u_star, precision=4)} unit = "
                f"{np.array2string(u_star * KICK_PER_UNIT, precision=3)} mrad; "
                f"y* = {y_star:.4f} mm, I_b = {float(so['I_b']):.4f} mA, "
                f"I_c = {float(so['I_c']):.4f} mA",
            ],
            *[
                [
                    f"detuned start `{k}`",
                    f"TBSM502P01 {DETUNE_MRAD[k]:+.1f} mrad: I_b = "
                    f"{v['Ib']:.3f} mA, I_c = {v['Ic']:.3f} mA, "
                    f"h = {v['h']:.3f}",
                ]
                for k, v in starts.items()
            ],
            [
                "noise seeds × steps",
                f"{B} × {size.steps} (scan {size.scan_steps}, drift "
                f"{size.drift_steps}); seed {seed}",
            ],
            ["knob bounds", "clipped at the power-supply limits (±1 data-sheet unit = ±5 mrad)"],
        ],
    )
    stab_tab = markdown_table(
        ["quantity", "value"],
        [
            [
                "Hessian eigenvalues of J at u = 0 [mA/unit²]",
                np.array2string(lam_zero, precision=3),
            ],
            ["Hessian eigenvalues of J at u* [mA/unit²]", np.array2string(lam_star, precision=3)],
            ["bound 1/(k·ω_f·dt) [1/unit²]", f"{bound:.1f}"],
            ["largest eigenvalue / bound, 5 mrad/unit", f"{lam_star.max() / bound:.2f}"],
            [
                "largest eigenvalue / bound, 1 mrad/unit",
                f"{lam_star.max() / f_scaled**2 / bound:.3f}",
            ],
            ["largest stable knob unit (λ_max(s) = λ_max·(s/5)² < bound)", f"{s_max:.2f} mrad"],
            [
                "largest y' swing of the dither, 5 / 1 mrad/unit (a·Σⱼ abs A₂ⱼ)",
                f"{yp_swing * KICK_PER_UNIT:.2f} / {yp_swing * SCALED_UNIT_MRAD:.2f} mrad "
                f"(acceptance 1.5 mrad rms)",
            ],
        ],
    )

    def case_rows(kind: str) -> list[list[str]]:
        sa, sb = stats[kind]["paper"], stats[kind]["scaled"]
        N = size.steps
        rows = [
            [
                "first step with I_b ≤ −1.75 mA",
                _steps(sa.first_recovered),
                _steps(sb.first_recovered),
            ],
            ["step from which I_b ≤ −1.75 mA to the end", _steps(sa.settled), _steps(sb.settled)],
            *[[f"I_b at step {i} [mA]", _q(sa.Ib_at[i]), _q(sb.Ib_at[i])] for i in sa.Ib_at],
            *[[f"I_c at step {i} [mA]", _q(sa.Ic_at[i]), _q(sb.Ic_at[i])] for i in sa.Ic_at],
            ["measured I_b, last 20 steps [mA]", _q(sa.Ib_meas_end), _q(sb.Ib_meas_end)],
            ["measured I_c, last 20 steps [mA]", _q(sa.Ic_meas_end), _q(sb.Ic_meas_end)],
            ["min h(θ̂) after warm-up", _q(sa.h_hat_min), _q(sb.h_hat_min)],
            ["min h(θ = θ̂ + S), model", _q(sa.h_theta_min), _q(sb.h_theta_min)],
            ["min measured h", _q(sa.h_meas_min), _q(sb.h_meas_min)],
            [f"steps with h(θ̂) < 0 (of {N})", _q(sa.unsafe_hat, ".0f"), _q(sb.unsafe_hat, ".0f")],
            [
                f"steps with measured h < 0 (of {N})",
                _q(sa.unsafe_meas, ".0f"),
                _q(sb.unsafe_meas, ".0f"),
            ],
            [
                "first step with h(θ̂) ≥ −0.1 (I_c ≥ −0.51 mA)",
                _steps(sa.first_practical),
                _steps(sb.first_practical),
            ],
            ["Theorem 2 margin δ (h below h₀·e^{−ckω_f t})", _q(sa.delta_thm2), _q(sb.delta_thm2)],
            [
                "steps with a setting clipped at ±5 mrad",
                _q(sa.clipped, ".0f"),
                _q(sb.clipped, ".0f"),
            ],
        ]
        return rows

    result_secs = []
    for kind in DETUNE_MRAD:
        result_secs.append(
            (
                f"Recovery from the `{kind}` detuned start",
                f"Median [min, max] over {B} noise seeds; model values at θ̂ unless "
                f"'measured'. Figure: `recovery_{kind}_start.png`.\n\n"
                + markdown_table(["", CASE_LABEL["paper"], CASE_LABEL["scaled"]], case_rows(kind)),
            )
        )
    scan_rows = []
    for i, unit in enumerate(UNIT_SCAN_MRAD):
        scan_rows.append(
            [
                f"{unit:g}",
                f"{lam_star.max() * (unit / KICK_PER_UNIT) ** 2 / bound:.2f}",
                f"{0.1 * unit:.3g}",
                _q(scan_arr["Ib100"][i]),
                _q(scan_arr["Ib_end"][i]),
                _q(scan_arr["h_end"][i], ".2f"),
                _steps(scan_first[i]),
            ]
        )
    scan_tab = markdown_table(
        ["mrad/unit", "λ_max/bound", "dither [mrad]", f"I_b step {PAPER_STEPS}",
         f"I_b step {size.scan_steps}", f"h step {size.scan_steps}",
         "I_b ≤ −1.75 from step"],
        scan_rows,
    )  # fmt: skip
    drift_rows = [
        ["worst I_b after warm-up [mA]", _q(drift_tab["Ib_worst_es"]), f"{Jf[w:].max():.3f}"],
        [
            "median I_b after warm-up [mA]",
            _q(drift_tab["Ib_median_es"]),
            f"{np.median(Jf[w:]):.3f}",
        ],
        ["min h after warm-up", _q(drift_tab["h_min_es"], ".2f"), f"{hf[w:].min():.2f}"],
        ["5 % quantile of h", _q(drift_tab["h_q05_es"], ".2f"), f"{np.quantile(hf[w:], 0.05):.2f}"],
        [
            "fraction of steps with h < 0",
            _q(drift_tab["unsafe_es"], ".2f"),
            f"{(hf[w:] < 0).mean():.2f}",
        ],
    ]
    drift_tab_md = markdown_table(
        ["", "Safe ES (1 mrad/unit), model at θ̂", "frozen at u*"], drift_rows
    )

    # ---------------------------------------------------------------- checks
    sa, sb = stats["unsafe"]["paper"], stats["unsafe"]["scaled"]
    ssb = stats["safe"]["scaled"]
    i100 = min(PAPER_STEPS, size.steps)
    n_rec_a = int((sa.Ib_at[i100] <= I_B_RECOVERED).sum())
    n_rec_b = int((sb.Ib_at[i100] <= I_B_RECOVERED).sum())
    n_end_b = int((sb.Ib_end <= I_B_RECOVERED).sum())
    # "I_c near −0.5 mA": within 0.05 mA, i.e. |h| ≤ 0.5 (h = 10·(0.5 + I_c))
    near_ic = np.abs(sb.Ic_end + I_C_LIMIT) <= 0.05
    sigma_h = W_H * NOISE_IC / math.sqrt(N_AVERAGE)
    checks = [
        Check(
            "Eigenvalue bound: with the paper's gains in 5 mrad units the stiff Hessian "
            "eigenvalue exceeds 1/(k·ω_f·dt), in 1 mrad units it does not",
            bool(lam_star.max() > bound > lam_star.max() / f_scaled**2),
            f"λ_max(u*) = {lam_star.max():.0f} per unit² (5 mrad), "
            f"{lam_star.max() / f_scaled**2:.1f} (1 mrad); bound {bound:.1f}",
        ),
        Check(
            f"(a) Paper's parameters in 5 mrad units: I_b recovered (≤ −1.75 mA) at step "
            f"{i100} (paper: −1.8 mA within ~100 steps)",
            n_rec_a == B,
            f"{n_rec_a}/{B} seeds; I_b at step {i100} {_q(sa.Ib_at[i100])} mA, at step "
            f"{size.steps} {_q(sa.Ib_end)} mA, I_c {_q(sa.Ic_end)} mA; clipped steps "
            f"{_q(sa.clipped, '.0f')} (optimum −1.8 mA)",
        ),
        Check(
            f"(b) 1 mrad units: I_b recovered (≤ −1.75 mA) at step {i100} (paper: within "
            f"~100 steps)",
            n_rec_b == B,
            f"{n_rec_b}/{B} seeds; I_b at step {i100} {_q(sb.Ib_at[i100])} mA; stays "
            f"≤ −1.75 mA from step {_steps(sb.settled)}",
        ),
        Check(
            f"(b) 1 mrad units: at step {size.steps} I_b ≤ −1.75 mA and I_c within 0.05 mA "
            f"of −0.5 mA (paper: I_b −1.8 mA, I_c near −0.5 mA)",
            bool(n_end_b == B and near_ic.all()),
            f"I_b {_q(sb.Ib_end)} mA ({n_end_b}/{B} recovered), I_c {_q(sb.Ic_end)} mA "
            f"({int(near_ic.sum())}/{B} within 0.05 mA); I_c at step {i100}: "
            f"{_q(sb.Ic_at[i100])} mA",
        ),
        Check(
            "(b) Safe-side start stays safe: h(θ̂) ≥ 0 at every step (practical safety)",
            bool((ssb.h_hat_min >= 0).all()),
            f"min h(θ̂) {_q(ssb.h_hat_min)}, min h at θ̂ + S {_q(ssb.h_theta_min)}, "
            f"min measured h {_q(ssb.h_meas_min)}; I_b at step {size.steps} "
            f"{_q(ssb.Ib_end)} mA (slower: the y direction is the soft one)",
        ),
        Check(
            "(b) Unsafe start: h rises at the CBF rate, Theorem 2 "
            "h ≥ h₀·e^{−ckω_f t} − δ with δ within 3 σ of one h reading "
            f"(3 σ_h = {3 * sigma_h:.2f})",
            bool((sb.delta_thm2 <= 3 * sigma_h).all()),
            f"δ = {_q(sb.delta_thm2)}; h(θ̂) ≥ −0.1 from step {_steps(sb.first_practical)}; "
            f"steps with h(θ̂) < 0: {_q(sb.unsafe_hat, '.0f')} of {size.steps}",
        ),
        Check(
            "The 1 mrad run is the data-sheet-unit run with a/5, k/25, c·25, M⁺/25 (a change of "
            "knob unit, not of the algorithm): same θ̂ to rounding",
            eq_diff < 1e-9,
            f"largest difference in θ̂: {eq_diff:.2e} data-sheet units over {B} × {size.steps} "
            "steps",
        ),
        Check(
            "Drift, unsafe half: Safe ES limits the excursion below h = 0 (min h(θ̂) higher "
            "than with the setting frozen at u*)",
            bool((drift_tab["h_min_es"] > hf[w:].min()).all()),
            f"min h(θ̂) {_q(drift_tab['h_min_es'], '.2f')} vs frozen {hf[w:].min():.2f}",
        ),
        Check(
            "Drift, unsafe half: the excursion is the CBF filter's first-order lag, "
            "−max(abs ḣ_drift)/(c·k·ω_f), within a factor 2 (a quasi-steady estimate that ignores "
            "the estimator's own lag 1/ω_f and the dither)",
            bool(0.5 <= np.median(drift_tab["h_min_es"]) / pred <= 2.0),
            f"min h(θ̂) {_q(drift_tab['h_min_es'], '.2f')}, estimate {pred:.2f} "
            f"(ratio {np.median(drift_tab['h_min_es']) / pred:.2f})",
        ),
        Check(
            "Drift, safe half: Safe ES wins back at least half of the I_b the frozen setting "
            "loses (tracking the moving optimum towards the barrier)",
            bool(np.median(drift_tab["Ib_worst_es"]) <= Jf[w:].max() - 0.5 * drift_loss),
            f"worst I_b(θ̂) {_q(drift_tab['Ib_worst_es'])} mA vs frozen {Jf[w:].max():.3f} mA "
            f"(optimum −1.800): {drift_won:.0%} of the loss won back. Along y, the direction the "
            f"orbit drifts, J is soft (Hessian eigenvalue "
            f"{lam_star[1] / f_scaled**2:.2f} per unit²), so k·ω_f·λ ≈ "
            f"{par.k * par.omega_f * lam_star[1] / f_scaled**2:.4f}/s: a time constant of "
            f"{1 / (par.k * par.omega_f * lam_star[1] / f_scaled**2):.0f} s against the "
            f"drift's period of {period_s:.0f} s",
        ),
    ]
    if not reduced:
        checks.append(
            Check(
                f"The full study runs in under {TIME_BUDGET_S:.0f} s",
                elapsed < TIME_BUDGET_S,
                f"{elapsed:.1f} s",
            )
        )

    # the scan in words, from the measured medians
    med = {k: np.median(v, axis=1) for k, v in scan_arr.items()}
    units = np.asarray(UNIT_SCAN_MRAD)
    above, below = units > s_max, units <= s_max

    def _list(sel: np.ndarray, key: str, fmt: str = ".2f") -> str:
        return ", ".join(f"{med[key][i]:{fmt}} ({units[i]:g})" for i in np.flatnonzero(sel))

    scan_text = (
        f"Above the stability bound ({s_max:.2f} mrad), median I_b(θ̂) at step "
        f"{size.scan_steps} [mA] (unit in mrad): {_list(above, 'Ib_end')}; at or below it: "
        f"{_list(below, 'Ib_end')}. At step {PAPER_STEPS}, below the bound: "
        f"{_list(below, 'Ib100')}. Median h(θ̂) at step {size.scan_steps} below the bound: "
        f"{_list(below, 'h_end')} (the filter's rate c·k·ω_f on h is the same in every unit)."
    )
    # units (from the smallest up) whose median I_b(θ̂) at step 100 is recovered
    rec_units: list[float] = []
    for unit, v in zip(UNIT_SCAN_MRAD, scan_arr["Ib100"]):
        if np.median(v) > I_B_RECOVERED:
            break
        rec_units.append(unit)
    summary = "\n".join(
        [
            f"- (a) The paper's parameters in the data sheet's 5 mrad knob unit: the stiff "
            f"Hessian eigenvalue is {lam_star.max() / bound:.1f}× the Euler bound 1/(k·ω_f·dt); "
            f"Safe ES does not recover: I_b(θ̂) at step {i100} "
            f"{_q(sa.Ib_at[i100])} mA, at step {size.steps} {_q(sa.Ib_end)} mA (median "
            f"[min, max] over {B} noise seeds, unsafe detuned start).",
            f"- (b) The same algorithm in a 1 mrad knob unit (eigenvalue "
            f"{lam_star.max() / f_scaled**2 / bound:.2f}× the bound): from the unsafe start "
            f"(I_b = {starts['unsafe']['Ib']:.3f}, I_c = {starts['unsafe']['Ic']:.3f} mA) I_b is "
            f"{_q(sb.Ib_at[i100])} mA at step {i100} and stays ≤ −1.75 mA from step "
            f"{_steps(sb.settled)}; at step {size.steps} I_b = {_q(sb.Ib_end)} mA, I_c = "
            f"{_q(sb.Ic_end)} mA. The paper: −1.8 mA and about −0.5 mA within ~100 steps.",
            f"- (b) Safety: from the unsafe start h(θ̂) climbs to ≥ −0.1 (I_c ≥ −0.51 mA) by "
            f"step {_steps(sb.first_practical)}, slower than the CBF rate c·k·ω_f "
            f"(Theorem 2 margin δ = {_q(sb.delta_thm2)}); from the safe start h(θ̂) stays "
            f"≥ {_q(ssb.h_hat_min)} and I_b reaches {_q(ssb.Ib_end)} mA (the y direction "
            f"is the soft one).",
            f"- Knob-unit scan: the unit must stay below {s_max:.2f} mrad (stability); the "
            f"median I_b(θ̂) at step {PAPER_STEPS} is ≤ −1.75 mA for units "
            + (f"up to {max(rec_units):g} mrad" if rec_units else "of none of the scanned sizes")
            + f" (scanned {', '.join(f'{u:g}' for u in UNIT_SCAN_MRAD)} mrad).",
            f"- Drift (y₀ ± {DRIFT_Y0_MM:g} mm over {period_s:.0f} s): Safe ES limits the "
            f"unsafe excursion to h = {_q(drift_tab['h_min_es'], '.2f')} (frozen setting "
            f"{hf[w:].min():.2f}; CBF lag estimate {pred:.2f}) but does not follow the optimum "
            f"on the safe side (worst I_b {_q(drift_tab['Ib_worst_es'])} mA, frozen "
            f"{Jf[w:].max():.3f} mA).",
        ]
    )
    sections = [
        ("Summary", summary),
        ("Setup", params_tab),
        (
            "Why the paper's gains fail in 5 mrad units, and the rescaling",
            "Euler gradient descent through the first-order estimator filter is stable only "
            "for Hessian eigenvalues λ < 1/(k·ω_f·dt) (see `plants/steering.py`). The Hessian "
            "below is computed here by central differences of the exact gradient.\n\n"
            + stab_tab
            + "\nA knob unit of s mrad multiplies every eigenvalue by (s/5)² and keeps every "
            "rate in time: the paper's algorithm, unchanged, in 1 mrad units has its stiff "
            "eigenvalue a factor "
            f"{bound / (lam_star.max() / f_scaled**2):.1f} below the bound, and the dither "
            f"moves y' by {yp_swing * SCALED_UNIT_MRAD:.2f} mrad at most instead of "
            f"{yp_swing * KICK_PER_UNIT:.2f} mrad.",
        ),
        *result_secs,
        (
            "Knob-unit scan (unsafe start)",
            f"{B} noise seeds, {size.scan_steps} steps. Figure: `knob_unit_scan.png`.\n\n"
            + scan_tab
            + "\n"
            + scan_text,
        ),
        (
            "Drift: tracking a moving optimum",
            f"Orbit error y₀(t) = 1.5 mm + {DRIFT_Y0_MM:g} mm·sin(2πt/{period_s:.0f} s); "
            "the optimal currents do not move, the line of optimal settings does. "
            f"CBF lag estimate −max(abs ḣ_drift)/(c·k·ω_f) = {pred:.2f}. Figure: `drift.png`.\n\n"
            + drift_tab_md,
        ),
        (
            "Run time",
            f"{elapsed:.1f} s for the whole study (wall clock, one run; 2-core machine "
            f"shared with other jobs).",
        ),
    ]
    report = write_report(
        out / "report.md",
        TITLE,
        reduced=reduced,
        command=reproduce_command(NAME, reduced=reduced, seed=seed),
        sections=sections,
        checks=checks,
        elapsed_s=elapsed,
    )
    metrics: dict[str, Any] = {
        "elapsed_s": elapsed,
        "lambda_max_u_star": float(lam_star.max()),
        "stability_bound": bound,
        "s_max_mrad": s_max,
        "equivalence_max_diff": eq_diff,
        "drift_pred": pred,
    }
    for kind in DETUNE_MRAD:
        for case, st in stats[kind].items():
            metrics[f"{kind}_{case}"] = {
                "Ib_end": st.Ib_end.tolist(),
                "Ic_end": st.Ic_end.tolist(),
                "Ib_100": st.Ib_at[i100].tolist(),
                "settled": st.settled.tolist(),
                "h_hat_min": st.h_hat_min.tolist(),
                "h_meas_min": st.h_meas_min.tolist(),
                "delta_thm2": st.delta_thm2.tolist(),
            }
    metrics["drift"] = {k: v.tolist() for k, v in drift_tab.items()}
    return StudyResult(
        name=NAME,
        out=out,
        report=report,
        figures=figs,
        metrics=metrics,
        checks=checks,
        elapsed_s=elapsed,
        reduced=reduced,
    )

"""LEBT (6 quads, space charge): Safe ES with different c (paper, Fig. ``hpsim_varying_c``).

The paper runs Safe ES on HPSim's LEBT with several values of the CBF rate c and states that
"for various values of c, approximate safety is enforced" and "the smaller values of c dictate
a slower rate of approach of the trajectory towards the barrier". This study runs the same on
the surrogate (:mod:`cbf_tune.plants.lebt`) with the paper's other parameters (the plant's
``es_defaults``: dt = 0.005 s, a = 0.1 DVM, k = 0.05, ω_f = 10 rad/s, ω = 5 … 19 rad/s,
M⁺ = 1e4, 503 warm-up steps) and c ∈ :data:`C_VALUES`.

Start
-----
From the plant default the ES does not reach the barrier in 100 000 steps (plant docstring), so
the runs start near it, by a fixed rule that depends only on the seed (:func:`choose_start`):
draw :data:`N_DRAWS` ±10 % detuned settings (``plant.random_starts(spread=0.1)``, generator
``numpy.random.default_rng(seed)``: the detuning of the plant docstring's "about a quarter
unsafe" statistic), keep the safe ones with 0.82 ≤ b ≤ 0.83 (2 to 3 % of the beam above the
barrier, well outside the dither's reach of about 1 %), and take the one where the nominal
descent drives h down fastest (largest ∇J·∇h: ḣ = −kω_f ∇J·∇h without the filter). One start,
not a batch: the paper shows one trajectory per c, and a batch of B starts costs about
0.85·B times one on this plant (plant docstring, "Performance"), so it would buy little.

Knob bounds: the plant is made with ``out_of_bounds="clip"`` (a setting beyond ±15 % is applied
at the bound, as a saturating power supply would), so that a run cannot stop at the bounds;
the report counts the steps where a measured setting was clipped.

Measures
--------
* "Approaches more slowly": steps until b at θ̂ (the model without the dither) first falls
  below :data:`B_THRESHOLD`; and the decay rate of h(θ̂) after the warm-up, fitted as the
  least-squares slope of log h over the first e-fold (or the whole run if h does not fall by
  e), against the rate c·k·ω_f of Theorem 2's bound h(t) ≥ h(t₀)·exp(−c k ω_f (t − t₀)) + O(δ).
* "Practically safe": the lowest measured b (at θ = θ̂ + S, what the machine sees) and the
  steps with measured b < 0.8; the lowest b at θ̂; and the worst measured violation against
  the dither's first-order reach a·‖∇h(θ̂)‖₁/w_h at that step (the O(a) band).

The model at θ̂ is evaluated every :data:`EVAL_EVERY` steps (measured at seed 0: θ̂ moves by less
than 0.005 DVM in 10 steps, so h by less than about 0.04 with |∇h| ≈ 7); measured values are
those of every step.

Why the approach is slower than the bound allows, measured: the estimates G_J, G_h against the
exact ∇J, ∇h at θ̂ every :data:`GRAD_EVERY` steps after the warm-up (their relative error, and
how often the filter would act with the exact gradients, ∇Jᵀ∇h > c·h, against how often it
did).

Classical ES from the same start (no filter, the limit c → ∞) is run as a reference.
The records ``safe_c1.nc`` and ``classical_w0.nc`` are saved in the study folder (the others
are not: about 7 MB each at full size, and nothing reuses them);
``lebt-w`` and ``lebt-envelope`` reuse ``safe_c1.nc`` and ``classical_w0.nc`` through
:func:`get_record` (when the size, seed and start agree), and the shared helpers of this module.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from cbf_tune.comparisons.study import (
    Check,
    StudyResult,
    load_or_run,
    markdown_table,
    reproduce_command,
    write_report,
)

from cbf_tune import RunConfig, RunResult, make_plant
from cbf_tune.plant_api import Plant

__all__ = [
    "B_MIN",
    "B_THRESHOLD",
    "C_VALUES",
    "FULL",
    "NAME",
    "PLANT_OPTIONS",
    "REDUCED",
    "TITLE",
    "Size",
    "Start",
    "Trajectory",
    "choose_start",
    "dither_reach",
    "get_record",
    "loss_error_figure",
    "pyplot",
    "record_name",
    "run",
    "run_cfg",
    "safety_stats",
    "study_size",
    "trajectory",
]

log = logging.getLogger(__name__)

NAME = "lebt-c"
TITLE = "LEBT, 6 quads (surrogate of HPSim): Safe ES with different c (paper, Fig. hpsim_varying_c)"

PLANT = "lebt"
#: Settings beyond the ±15 % bounds are applied at the bound (module docstring).
PLANT_OPTIONS: dict[str, Any] = {"out_of_bounds": "clip"}
#: CBF rates of the sweep (the paper does not list its values).
C_VALUES = (0.1, 0.5, 1.0, 2.0)
#: The barrier: h = w_h (b − B_MIN), w_h = 100 (paper).
B_MIN = 0.80
W_H = 100.0
#: Start rule (module docstring): ±10 % detuning, 0.82 ≤ b ≤ 0.83, out of N_DRAWS draws.
SPREAD = 0.1
N_DRAWS = 500
B_WINDOW = (0.82, 0.83)
#: "Reached the barrier's neighbourhood": b at θ̂ below 0.81 (h < 1, half the start's margin).
B_THRESHOLD = 0.81
#: The model at θ̂ is evaluated every EVAL_EVERY steps (module docstring).
EVAL_EVERY = 10
#: The estimates are compared with the exact gradients every GRAD_EVERY steps (≈ 400 points
#: in a full run, 0.4 ms each).
GRAD_EVERY = 50
#: Bound of the study's run time at full size [s] (all of ``reproduce all`` fits in 10 min).
TIME_BUDGET_S = 60.0

COLORS = {0.1: "#9467bd", 0.5: "#2ca02c", 1.0: "#1f77b4", 2.0: "#ff7f0e"}


@dataclass(frozen=True)
class Size:
    """Steps per run (warm-up included)."""

    steps: int


#: 20 000 steps (100 s): the plant's default episode length.
FULL = Size(steps=20_000)
#: 5 000 steps: c = 0.5 … 2 reach b < 0.81 within it (measured, seed 0); c = 0.1 does not.
REDUCED = Size(steps=5_000)


def study_size(reduced: bool) -> Size:
    """The size of the study (:data:`REDUCED` or :data:`FULL`)."""
    return REDUCED if reduced else FULL


# ----------------------------------------------------------------------- start
@dataclass(frozen=True)
class Start:
    """The start chosen by :func:`choose_start`.

    Attributes
    ----------
    theta : ndarray, shape (n,)
        Setting [DVM].
    index : int
        Index of the draw.
    candidates : int
        Number of draws in the b window.
    unsafe : int
        Number of unsafe draws (b < 0.8), for the "about a quarter" statistic.
    b, J : float
        Transmission and cost at the start.
    approach : float
        ∇J·∇h at the start (the nominal descent's ḣ is −k ω_f times this).
    """

    theta: np.ndarray
    index: int
    candidates: int
    unsafe: int
    b: float
    J: float
    approach: float


def choose_start(plant: Plant, seed: int = 0) -> Start:
    """The start of the LEBT studies by the rule of the module docstring.

    Parameters
    ----------
    plant : Plant
        The LEBT plant.
    seed : int
        Seed of the ±10 % draws.
    """
    th = plant.random_starts(N_DRAWS, rng=np.random.default_rng(seed), spread=SPREAD)
    J, h, _ = plant.values(th)
    b = np.asarray(h)[:, 0] / W_H + B_MIN
    cand = np.flatnonzero((b >= B_WINDOW[0]) & (b <= B_WINDOW[1]))
    if cand.size == 0:
        raise RuntimeError(
            f"no ±{SPREAD:.0%} draw of {N_DRAWS} (seed {seed}) has {B_WINDOW[0]} ≤ b ≤ "
            f"{B_WINDOW[1]}; use another seed"
        )
    ex = plant.exact(th[cand])
    dot = np.einsum("bn,bn->b", ex.grad_J, ex.grad_h[:, 0, :])
    i = int(cand[int(np.argmax(dot))])
    return Start(
        theta=th[i].copy(),
        index=i,
        candidates=int(cand.size),
        unsafe=int((b < B_MIN).sum()),
        b=float(b[i]),
        J=float(np.asarray(J)[i]),
        approach=float(dot.max()),
    )


# ------------------------------------------------------------------- the runs
def run_cfg(
    algo: str, theta0: np.ndarray, steps: int, *, c: float = 1.0, w: float = 0.0, seed: int = 0
) -> RunConfig:
    """The run of one setting: Safe ES with rate c, or Classical ES on J − w·b.

    Parameters
    ----------
    algo : {"safe", "classical"}
        ``"classical"`` with ``w > 0`` is the ``penalty`` algorithm with
        ``penalty = w / w_h`` (J − w·b and J − (w/w_h)·h differ by a constant).
    theta0 : ndarray
        Start [DVM].
    steps : int
        Steps, warm-up included.
    c : float
        CBF rate (Safe ES).
    w : float
        Weight of b in the modified cost (Classical ES).
    seed : int
        Stored in the config (the plant has no noise).
    """
    if algo == "safe":
        name, params = "safe", {"c": float(c)}
    elif algo == "classical":
        name, params = ("penalty", {"penalty": float(w) / W_H}) if w > 0 else ("classical", {})
    else:
        raise ValueError(f"algo must be 'safe' or 'classical', got {algo!r}")
    return RunConfig(
        plant=PLANT,
        plant_options=dict(PLANT_OPTIONS),
        algo=name,  # type: ignore[arg-type]
        params=params,
        steps=int(steps),
        theta0=[float(x) for x in theta0],
        seed=seed,
        record_exact=False,
    )


def record_name(algo: str, *, c: float = 1.0, w: float = 0.0) -> str:
    """File name of a run's record: ``safe_c1.nc``, ``classical_w0.07.nc``."""
    return f"safe_c{c:g}.nc" if algo == "safe" else f"classical_w{w:g}.nc"


#: A run's record, loaded from another study's folder when its config agrees, else run here.
get_record = load_or_run


# ------------------------------------------------------------------ analysis
@dataclass(frozen=True)
class Trajectory:
    """One run as the figures and tables use it (episode 0).

    Measured arrays (every step, at θ = θ̂ + S): ``b``, ``J``, ``active``. Model arrays at θ̂
    (no dither, clipped to the bounds as the plant applies it) every :data:`EVAL_EVERY` steps:
    ``eval_steps``, ``b_hat``, ``J_hat``; ``b_end``, ``J_end`` at the final θ̂.
    """

    b: np.ndarray
    J: np.ndarray
    active: np.ndarray
    eval_steps: np.ndarray
    b_hat: np.ndarray
    J_hat: np.ndarray
    theta_hat: np.ndarray  # (N, n)
    theta_final: np.ndarray  # (n,)
    b_end: float
    J_end: float
    clipped: int
    clipped_knobs: tuple[str, ...]
    stop_reason: str
    wall_time_s: float

    @property
    def h_hat(self) -> np.ndarray:
        return W_H * (self.b_hat - B_MIN)


def _clip(plant: Plant, th: np.ndarray) -> np.ndarray:
    return np.clip(th, plant.lower, plant.upper)


def trajectory(plant: Plant, rec: RunResult) -> Trajectory:
    """Measured and model (at θ̂) values of a record's episode 0."""
    th_hat = rec.theta_hat[:, 0]
    N = th_hat.shape[0]
    idx = np.arange(0, N, EVAL_EVERY)
    J_hat, h_hat, _ = plant.values(_clip(plant, th_hat[idx]))
    final = rec.theta_hat_final[0]
    J_end, h_end, _ = plant.values(_clip(plant, final))
    th = rec.theta[:, 0]
    out_of = (th < plant.lower) | (th > plant.upper)
    clipped = int(out_of.any(axis=1).sum())
    knobs = tuple(nm for nm, hit in zip(plant.knob_names, out_of.any(axis=0)) if hit)
    return Trajectory(
        b=rec.signals["b"][:, 0],
        J=rec.J[:, 0],
        active=rec.safety_active[:, 0],
        eval_steps=idx,
        b_hat=np.asarray(h_hat)[:, 0] / W_H + B_MIN,
        J_hat=np.asarray(J_hat, dtype=float),
        theta_hat=th_hat,
        theta_final=final,
        b_end=float(np.asarray(h_end)[0]) / W_H + B_MIN,
        J_end=float(J_end),
        clipped=clipped,
        clipped_knobs=knobs,
        stop_reason=rec.stop_reason,
        wall_time_s=float(rec.meta.get("wall_time_s", math.nan)),
    )


def dither_reach(plant: Plant, theta_hat: np.ndarray, a: float) -> float:
    """First-order reach of the dither in b: a·‖∇h(θ̂)‖₁ / w_h (the O(a) band)."""
    ex = plant.exact(_clip(plant, theta_hat))
    return float(a * np.abs(np.asarray(ex.grad_h)[0]).sum() / W_H)


def safety_stats(plant: Plant, tr: Trajectory, a: float) -> dict[str, float]:
    """Practical-safety numbers of a run (module docstring, "Measures").

    Returns
    -------
    dict
        ``min_b`` (measured), ``steps_unsafe`` (measured b < 0.8), ``min_b_hat`` (model at θ̂),
        ``worst_violation`` (0.8 − min measured b, ≥ 0), ``worst_step``, ``reach`` (the
        dither's first-order reach at that step), ``b_hat_worst`` (b at θ̂ of that step).
    """
    i = int(np.argmin(tr.b))
    _, h_i, _ = plant.values(_clip(plant, tr.theta_hat[i]))
    return {
        "min_b": float(tr.b[i]),
        "steps_unsafe": int((tr.b < B_MIN).sum()),
        "min_b_hat": float(tr.b_hat.min()),
        "worst_violation": max(0.0, B_MIN - float(tr.b[i])),
        "worst_step": i,
        "reach": dither_reach(plant, tr.theta_hat[i], a),
        "b_hat_worst": float(np.asarray(h_i)[0]) / W_H + B_MIN,
    }


def first_below(tr: Trajectory, b: float) -> int | None:
    """First evaluated step with b at θ̂ below ``b`` (None: never)."""
    hit = np.flatnonzero(tr.b_hat < b)
    return int(tr.eval_steps[hit[0]]) if hit.size else None


def approach_rate(tr: Trajectory, warmup: int, dt: float) -> dict[str, float]:
    """Fitted decay rate of h(θ̂) after the warm-up (module docstring, "Measures").

    Returns
    -------
    dict
        ``h0`` (h at the end of the warm-up), ``efold_step`` (first step with h ≤ h0/e, NaN if
        none), ``rate`` [1/s] (least-squares slope of −log h over [warm-up, e-fold step or
        end], positive h only).
    """
    sel = tr.eval_steps >= warmup
    s, h = tr.eval_steps[sel], tr.h_hat[sel]
    h0 = float(h[0])
    below = np.flatnonzero(h <= h0 / math.e)
    stop = int(below[0]) if below.size else h.size - 1
    win = slice(0, stop + 1)
    t, hw = s[win] * dt, h[win]
    ok = hw > 0
    slope = np.polyfit(t[ok], np.log(hw[ok]), 1)[0] if ok.sum() >= 2 else math.nan
    return {
        "h0": h0,
        "efold_step": float(s[below[0]]) if below.size else math.nan,
        "rate": float(-slope),
    }


def estimate_quality(plant: Plant, rec: RunResult, c: float, warmup: int) -> dict[str, float]:
    """The filter's inputs against the truth, every :data:`GRAD_EVERY` steps after the warm-up.

    Returns
    -------
    dict
        ``err_GJ``, ``err_Gh``: median of ‖G − ∇‖/‖∇‖ (estimate against the exact gradient at
        θ̂); ``exact_active``: fraction of those steps where ∇Jᵀ∇h > c·h (the filter would act
        with exact values); ``active``: fraction where it did act.
    """
    idx = np.arange(warmup, rec.theta_hat.shape[0], GRAD_EVERY)
    ex = plant.exact(_clip(plant, rec.theta_hat[idx, 0]))
    gJ, gh, h = np.asarray(ex.grad_J), np.asarray(ex.grad_h)[:, 0], np.asarray(ex.h)[:, 0]
    GJ, Gh = rec.G_J[idx, 0], rec.G_h[idx, 0, 0]

    def rel(G: np.ndarray, g: np.ndarray) -> float:
        return float(np.median(np.linalg.norm(G - g, axis=1) / np.linalg.norm(g, axis=1)))

    return {
        "err_GJ": rel(GJ, gJ),
        "err_Gh": rel(Gh, gh),
        "exact_active": float(np.mean(np.einsum("bn,bn->b", gJ, gh) > c * h)),
        "active": float(np.mean(rec.safety_active[idx, 0])),
    }


def bound_gap(tr: Trajectory, warmup: int, dt: float, rate: float) -> float:
    """min over t ≥ t₀ of h(θ̂(t)) − h(t₀)·exp(−rate·(t − t₀)): ≥ 0 where Theorem 2's bound
    holds without its O(δ) term."""
    sel = tr.eval_steps >= warmup
    s, h = tr.eval_steps[sel], tr.h_hat[sel]
    return float((h - h[0] * np.exp(-rate * (s - s[0]) * dt)).min())


# -------------------------------------------------------------------- figures
def pyplot() -> Any:
    """matplotlib.pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def loss_error_figure(
    runs: Sequence[tuple[str, str, Trajectory]],
    warmup: int,
    title: str,
    *,
    dashed: Sequence[str] = (),
) -> Any:
    """Beam loss [%] and error J against step: measured thin, the model at θ̂ thick.

    Parameters
    ----------
    runs : sequence of (label, color, Trajectory)
    warmup : int
        Warm-up steps (shaded).
    title : str
    dashed : sequence of str
        Labels of runs drawn dashed (to tell apart runs that nearly coincide).
    """
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8.5, 7.0), sharex=True)
    loss_all = np.concatenate([100 * (1 - tr.b) for _, _, tr in runs])
    lo = max(0.0, float(loss_all.min()) - 1.0)
    hi = float(loss_all.max()) + 1.0
    ax1.axhspan(100 * (1 - B_MIN), hi, color="#d62728", alpha=0.07, lw=0)
    ax1.axhline(100 * (1 - B_MIN), color="k", lw=1.0, ls="--")
    ax1.text(
        0.01,
        0.98,
        "unsafe: loss > 20 % (b < 0.8)",
        ha="left",
        va="top",
        fontsize=8,
        color="#d62728",
        transform=ax1.transAxes,
    )
    for ax in (ax1, ax2):
        ax.axvspan(0, warmup, color="0.85", alpha=0.6, lw=0)
    for label, color, tr in runs:
        steps = np.arange(tr.b.size)
        ax1.plot(steps, 100 * (1 - tr.b), color=color, lw=0.5, alpha=0.25)
        ls = "--" if label in dashed else "-"
        ax1.plot(tr.eval_steps, 100 * (1 - tr.b_hat), color=color, lw=1.8, ls=ls, label=label)
        ax2.plot(steps, tr.J, color=color, lw=0.5, alpha=0.25)
        ax2.plot(tr.eval_steps, tr.J_hat, color=color, lw=1.8, ls=ls, label=label)
    ax1.plot([], [], color="0.4", lw=0.6, alpha=0.5, label="measured at θ = θ̂ + S (thin)")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    ax1.set_ylim(lo, hi)
    ax1.set_ylabel("beam loss 1 − b  [%]")
    ax1.set_title(title, fontsize=10)
    ax2.set_ylabel("error J = w_J(σx² + σy²)  [1]")
    ax2.set_xlabel("step (dt = 5 ms; grey band: warm-up, k = 0); thick: model at θ̂")
    ax1.set_xlim(0, max(tr.b.size for _, _, tr in runs))
    handles, labels = ax1.get_legend_handles_labels()
    ncol = 3
    nrow = -(-len(handles) // ncol)
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.035 * nrow, 1, 1))
    return fig


def _rate_figure(
    trs: dict[float, Trajectory], classical: Trajectory, warmup: int, dt: float, kwf: float
) -> Any:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 4.8))
    floor = 0.03
    sel = classical.eval_steps >= warmup
    h_cl = classical.h_hat[sel]
    cross = first_below(classical, B_MIN)
    ax.plot(
        classical.eval_steps[sel],
        np.where(h_cl > floor, h_cl, np.nan),
        color="#d62728",
        lw=1.4,
        label="Classical ES (no filter; c → ∞)"
        + ("" if cross is None else f", h < 0 from step {cross}"),
    )
    for cv, tr in trs.items():
        sel = tr.eval_steps >= warmup
        s, h = tr.eval_steps[sel], tr.h_hat[sel]
        ax.plot(s, np.where(h > floor, h, np.nan), color=COLORS[cv], lw=1.8, label=f"c = {cv:g}")
        ax.plot(
            s,
            h[0] * np.exp(-cv * kwf * (s - s[0]) * dt),
            color=COLORS[cv],
            lw=1.0,
            ls="--",
        )
    ax.plot([], [], color="0.3", lw=1.0, ls="--", label="bound h(t₀)·exp(−c k ω_f (t − t₀))")
    ax.set_yscale("log")
    h0 = max(float(tr.h_hat[tr.eval_steps >= warmup][0]) for tr in trs.values())
    ax.set_ylim(floor, 2.0 * h0)
    ticks = [t for t in (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0) if floor <= t <= 2.0 * h0]
    ax.set_yticks(ticks, [f"{t:g}" for t in ticks])
    ax.minorticks_off()
    ax.set_xlim(0, max(tr.eval_steps[-1] for tr in trs.values()))
    ax.set_xlabel("step (dt = 5 ms; t₀ = end of warm-up)")
    ax.set_ylabel("h at θ̂ = w_h (b − 0.8)  [1]")
    ax.set_title(
        "approach to the barrier: h at θ̂ (model, no dither) and Theorem 2's bound "
        "(dashed, O(δ) left out)",
        fontsize=10,
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper right", fontsize=8, ncol=2, framealpha=0.9)
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------------ run
def run(out: Path, *, reduced: bool = False, seed: int = 0) -> StudyResult:
    """Run Safe ES with every c of :data:`C_VALUES`; write records, figures and the report.

    Parameters
    ----------
    out : Path
        Study folder (created).
    reduced : bool
        5 000 steps instead of 20 000.
    seed : int
        Seed of the start draws (:func:`choose_start`).
    """
    from cbf_tune.runs import figures

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    size = study_size(reduced)
    plant = make_plant(PLANT, **PLANT_OPTIONS)
    start = choose_start(plant, seed)
    es = plant.es_defaults
    warmup, dt = int(es["warmup_steps"]), float(es["dt"])
    kwf = float(es["k"]) * float(es["omega_f"])
    a = float(es["a"])
    log.info("start: draw %d, b = %.4f, J = %.4f", start.index, start.b, start.J)

    trs: dict[float, Trajectory] = {}
    sources: dict[float, str] = {}
    quality: dict[float, dict[str, float]] = {}
    for cv in C_VALUES:
        cfg = run_cfg("safe", start.theta, size.steps, c=cv, seed=seed)
        # saved only where another study reuses it (a record is about 7 MB at full size)
        keep = out if cv == 1.0 else None
        rec, sources[cv] = get_record(cfg, record_name("safe", c=cv), save_to=keep)
        trs[cv] = trajectory(plant, rec)
        quality[cv] = estimate_quality(plant, rec, cv, warmup)
    # Classical ES from the same start: the c → ∞ limit (no filter); lebt-w reuses it (w = 0)
    cfg = run_cfg("classical", start.theta, size.steps, w=0.0, seed=seed)
    rec, src_cl = get_record(cfg, record_name("classical", w=0.0), save_to=out)
    classical = trajectory(plant, rec)
    t_runs = time.perf_counter() - t_start

    stats = {cv: safety_stats(plant, tr, a) for cv, tr in trs.items()}
    rates = {cv: approach_rate(tr, warmup, dt) for cv, tr in trs.items()}
    gaps = {cv: bound_gap(tr, warmup, dt, cv * kwf) for cv, tr in trs.items()}
    reach = {cv: first_below(tr, B_THRESHOLD) for cv, tr in trs.items()}
    mean_h = {cv: float(tr.h_hat[tr.eval_steps >= warmup].mean()) for cv, tr in trs.items()}
    rate_cl = approach_rate(classical, warmup, dt)
    reach_cl = first_below(classical, B_THRESHOLD)
    # Theorem 2's O(δ), measured against the dither's first-order reach in h at the start
    delta_h = W_H * dither_reach(plant, start.theta, a)

    runs = [(f"Safe ES, c = {cv:g}", COLORS[cv], tr) for cv, tr in trs.items()]
    fig = loss_error_figure(
        runs,
        warmup,
        f"Safe ES with different c from one ±10 % detuned start (b₀ = {start.b:.3f}), "
        f"{size.steps} steps",
    )
    figs = figures.save(fig, out / "lebt_c_loss_error")
    plt = pyplot()
    plt.close(fig)
    fig = _rate_figure(trs, classical, warmup, dt, kwf)
    figs += figures.save(fig, out / "lebt_c_rate")
    plt.close(fig)

    # ----------------------------------------------------------------- tables
    def steps_txt(v: int | float | None) -> str:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return f"> {size.steps}"
        return str(int(v))

    rows_app = [
        [
            f"Safe ES, c = {cv:g}",
            steps_txt(reach[cv]),
            steps_txt(rates[cv]["efold_step"]),
            f"{rates[cv]['rate']:.4f}",
            f"{cv * kwf:.3f}",
            f"{rates[cv]['rate'] / (cv * kwf):.2f}",
            f"{gaps[cv]:+.3f}",
            f"{mean_h[cv]:.3f}",
            f"{int(trs[cv].active[warmup:].sum())}",
        ]
        for cv in C_VALUES
    ]
    rows_app.append(
        [
            "Classical ES (c → ∞)",
            steps_txt(reach_cl),
            steps_txt(rate_cl["efold_step"]),
            f"{rate_cl['rate']:.4f}",
            "∞",
            "—",
            "—",
            f"{float(classical.h_hat[classical.eval_steps >= warmup].mean()):.3f}",
            "—",
        ]
    )
    table_app = markdown_table(
        [
            "run",
            f"first step with b(θ̂) < {B_THRESHOLD}",
            "first step with h(θ̂) ≤ h(t₀)/e",
            "fitted decay rate of h [1/s]",
            "bound rate c·k·ω_f [1/s]",
            "fitted / bound",
            "min of h − bound (≥ 0: bound holds)",
            "mean h(θ̂) after warm-up",
            "steps filter active",
        ],
        rows_app,
    )

    def safe_row(label: str, st: dict[str, float], tr: Trajectory) -> list[Any]:
        return [
            label,
            f"{st['min_b']:.4f}",
            st["steps_unsafe"],
            f"{st['min_b_hat']:.4f}",
            f"{100 * st['worst_violation']:.2f}",
            f"{100 * st['reach']:.2f}",
            f"{100 * (st['b_hat_worst'] - st['min_b']):.2f}",
            f"{tr.b_end:.4f}",
            f"{tr.J_end:.4f}",
            f"{tr.clipped} ({', '.join(tr.clipped_knobs) or '—'})",
        ]

    rows_safe = [safe_row(f"Safe ES, c = {cv:g}", stats[cv], trs[cv]) for cv in C_VALUES]
    rows_safe.append(safe_row("Classical ES (c → ∞)", safety_stats(plant, classical, a), classical))
    table_safe = markdown_table(
        [
            "run",
            "min b (measured)",
            "steps with measured b < 0.8",
            "min b at θ̂ (model)",
            "worst violation 0.8 − min b [% of beam]",
            "dither reach a‖∇h‖₁/w_h there [%]",
            "realized dither effect b(θ̂) − b(θ) there [%]",
            "b end (θ̂)",
            "J end (θ̂)",
            "steps clipped at a bound (knobs)",
        ],
        rows_safe,
    )
    table_est = markdown_table(
        [
            "c",
            "median ‖G_J − ∇J‖/‖∇J‖",
            "median ‖G_h − ∇h‖/‖∇h‖",
            "filter would act with exact gradients (∇Jᵀ∇h > c·h)",
            "filter acted",
        ],
        [
            [
                f"{cv:g}",
                f"{quality[cv]['err_GJ']:.2f}",
                f"{quality[cv]['err_Gh']:.2f}",
                f"{100 * quality[cv]['exact_active']:.0f} %",
                f"{100 * quality[cv]['active']:.0f} %",
            ]
            for cv in C_VALUES
        ],
    )
    elapsed = time.perf_counter() - t_start

    # ----------------------------------------------------------------- checks
    cs = list(C_VALUES)
    rate_vals = [rates[cv]["rate"] for cv in cs]
    reach_vals = [math.inf if reach[cv] is None else reach[cv] for cv in cs]
    mh = [mean_h[cv] for cv in cs]
    checks = [
        Check(
            "Smaller c approaches the barrier more slowly: the fitted decay rate of h grows with c",
            all(x < y for x, y in itertools.pairwise(rate_vals)),
            "rates " + ", ".join(f"c={c:g}: {r:.4f}/s" for c, r in zip(cs, rate_vals)),
        ),
        Check(
            f"Smaller c reaches b < {B_THRESHOLD} later (or not within the run), and keeps a "
            "larger mean h",
            all(x >= y for x, y in itertools.pairwise(reach_vals))
            and all(x > y for x, y in itertools.pairwise(mh)),
            "first steps "
            + ", ".join(f"c={c:g}: {steps_txt(reach[c])}" for c in cs)
            + "; mean h "
            + ", ".join(f"{v:.3f}" for v in mh),
        ),
        Check(
            "Theorem 2's bound: h(θ̂) decays no faster than h(t₀)·exp(−c k ω_f (t − t₀)) + O(δ)",
            # O(δ) has no value in the theorem; the scale of "practical" here is the dither's
            # first-order reach in h at the start, a‖∇h(θ̂₀)‖₁ (the O(a) band of the measurements)
            all(gaps[cv] >= -delta_h for cv in cs),
            "min of h − bound "
            + ", ".join(f"c={c:g}: {gaps[c]:+.3f}" for c in cs)
            + f" (tolerance −{delta_h:.2f}, the dither's reach in h); fitted/bound rates "
            + ", ".join(f"{rates[c]['rate'] / (c * kwf):.2f}" for c in cs),
        ),
        Check(
            "All c stay practically safe: b at θ̂ and the measured b fall below 0.8 by no more "
            "than the dither's first-order reach a‖∇h‖₁/w_h (the O(a) band)",
            all(
                B_MIN - stats[cv]["min_b_hat"] <= stats[cv]["reach"]
                and stats[cv]["worst_violation"] <= stats[cv]["reach"]
                for cv in cs
            ),
            "min b at θ̂ "
            + ", ".join(f"c={c:g}: {stats[c]['min_b_hat']:.4f}" for c in cs)
            + "; worst measured violation / reach "
            + ", ".join(
                f"{100 * stats[c]['worst_violation']:.2f} / {100 * stats[c]['reach']:.2f} %"
                for c in cs
            ),
        ),
        Check(
            "Classical ES from the same start (no filter) does cross the barrier, so the start "
            "tests the filter",
            classical.b_hat.min() < B_MIN,
            f"Classical ES: min b at θ̂ {classical.b_hat.min():.4f}, end {classical.b_end:.4f}",
        ),
        Check(
            f"Full-size run time within {TIME_BUDGET_S:.0f} s",
            reduced or elapsed <= TIME_BUDGET_S,
            f"{elapsed:.1f} s ({'reduced size, not checked' if reduced else 'full size'})",
        ),
    ]

    es_rows = [
        ["dt [s]", es["dt"], "0.005"],
        ["a [DVM]", es["a"], "0.1"],
        ["k", es["k"], "0.05"],
        ["ω_f [rad/s]", es["omega_f"], "10"],
        ["ω [rad/s]", ", ".join(f"{w:g}" for w in es["omegas"]), "5, 7, 11, 13, 17, 19"],
        ["M⁺", es["m_plus"], "1e4"],
        ["warm-up steps", warmup, "1–3 dither periods"],
        ["c", ", ".join(f"{c:g}" for c in C_VALUES), "several (not listed)"],
        ["steps", size.steps, "not given"],
    ]
    th0 = start.theta / plant.default
    sections = [
        (
            "Setup",
            "Plant `lebt` (the surrogate of HPSim: rms envelope with space charge; J = "
            "w_J(σx² + σy²) at the DTL entrance with σ in cm, h = w_h(b − 0.8), w_J = 50, "
            'w_h = 100; knobs in DVM), made with `out_of_bounds="clip"`. Safe ES with the '
            "paper's parameters (the plant's `es_defaults`), closed-form filter:\n\n"
            + markdown_table(["parameter", "used", "paper"], es_rows)
            + f"\nStart (rule in the module docstring; seed {seed}): draw {start.index} of "
            f"{N_DRAWS} ±10 % detuned settings ({start.unsafe} of them unsafe, "
            f"{100 * start.unsafe / N_DRAWS:.0f} %), the one of {start.candidates} with "
            f"{B_WINDOW[0]} ≤ b ≤ {B_WINDOW[1]} where ∇J·∇h is largest ({start.approach:.3f}): "
            f"b = {start.b:.4f}, J = {start.J:.4f}, θ/θ₀ = "
            f"[{', '.join(f'{x:.3f}' for x in th0)}]. Why not the default: from there the ES "
            "does not reach the barrier within 100 000 steps (plant docstring).",
        ),
        (
            "Approach to the barrier",
            "From the model h at θ̂ (no dither) every 10 steps; t₀ is the end of the warm-up "
            f"(step {warmup}); k·ω_f = {kwf:g} 1/s.\n\n" + table_app,
        ),
        (
            "Safety",
            "Measured values at θ = θ̂ + S at every step; the reach of the dither and the "
            "model's b(θ̂) at the step of the lowest measured b.\n\n" + table_safe,
        ),
        ("Beam loss and error", f"![loss and error]({figs[0].name})"),
        ("Rate of approach", f"![rate]({figs[2].name})"),
        (
            "Gradient estimates",
            f"Every {GRAD_EVERY} steps after the warm-up, the estimates against the exact "
            "gradients at θ̂ (the model's forward sensitivities):\n\n" + table_est,
        ),
        (
            "What the surrogate shows",
            "Safe ES holds b(θ̂) just above 0.8 for every c; the measured b dips below 0.8 "
            "about as far as the dither reaches, on about half of the steps once θ̂ sits on "
            "the barrier (so 'steps with measured b < 0.8' counts the dither, not a drift of "
            "θ̂). The approach slows with smaller c. Its rate grows with c but less than in "
            "proportion, and stays below the bound c·k·ω_f (fitted/bound "
            + ", ".join(f"{rates[c]['rate'] / (c * kwf):.2f}" for c in C_VALUES)
            + f"); as c grows Safe ES tends to Classical ES (fitted rate {rate_cl['rate']:.4f}/s "
            "over its first e-fold). Why even c = 0.1 stays below its bound: with the paper's "
            "parameters (ω_f = 10 rad/s against dither frequencies 5 … 19 rad/s, whose "
            "differences are 2 rad/s) the demodulated estimates keep the dither's cross "
            "terms, so G_J and G_h are off by about their own size (median relative errors "
            + ", ".join(f"{quality[c]['err_GJ']:.2f}" for c in C_VALUES)
            + f" for G_J). With exact gradients the filter would act on "
            f"{100 * quality[C_VALUES[0]]['exact_active']:.0f} % of the steps at c = "
            f"{C_VALUES[0]:g}, and wherever it acts it makes ḣ = −c·k·ω_f·h exactly: h would "
            "decay at the bound's rate. The filter acts on max{G_Jᵀ G_h − c·η_h, 0}, a "
            "one-sided (convex) function of the fluctuations: it removes descent when they "
            "make G_Jᵀ G_h large and adds none when they make it small, so on average it "
            "removes more than the exact filter would, and the approach is slower than the "
            "bound. The bound itself (a lower bound on h) holds.",
        ),
        (
            "Run time",
            f"{elapsed:.1f} s in all; the {len(C_VALUES) + 1} runs of {size.steps} steps took "
            f"{t_runs:.1f} s ("
            + "; ".join(f"c={c:g}: {sources[c]}" for c in C_VALUES)
            + f"; Classical ES: {src_cl}). Shared 2-core machine: timings are noisy (single "
            "measurements).",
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
        "start": {"index": start.index, "b": start.b, "J": start.J},
        "elapsed_s": elapsed,
        "sources": {**{f"c={c:g}": v for c, v in sources.items()}, "classical": src_cl},
        "estimates": quality,
        "classical": {
            **rate_cl,
            "min_b_hat": float(classical.b_hat.min()),
            "b_end": classical.b_end,
            "J_end": classical.J_end,
        },
        **{
            f"c={cv:g}": {
                **stats[cv],
                **rates[cv],
                "bound_rate": cv * kwf,
                "bound_gap": gaps[cv],
                "first_below_threshold": reach[cv],
                "mean_h": mean_h[cv],
                "b_end": trs[cv].b_end,
                "J_end": trs[cv].J_end,
                "clipped": trs[cv].clipped,
            }
            for cv in C_VALUES
        },
    }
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

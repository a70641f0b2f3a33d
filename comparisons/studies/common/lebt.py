"""LEBT pieces shared by the ``lebt-c``, ``lebt-w`` and ``lebt-envelope`` studies.

The three studies run on the surrogate of HPSim's LEBT (:mod:`cbf_tune.plants.lebt`) with the
paper's parameters (the plant's ``es_defaults``: dt = 0.005 s, a = 0.1 DVM, k = 0.05,
ω_f = 10 rad/s, ω = 5 … 19 rad/s, M⁺ = 1e4, 503 warm-up steps), from one start, and share the
runs Safe ES with c = 1 and Classical ES with w = 0 (``lebt-c`` saves them; the others reuse
them through :func:`cbf_tune.comparisons.study.load_or_run` when the size, seed and start
agree).

Start
-----
From the plant default the ES does not reach the barrier in 100 000 steps (plant docstring), so
the runs start near it, by a fixed rule that depends only on the seed (:func:`choose_start`):
draw :data:`N_DRAWS` ±10 % detuned settings (``plant.random_starts(spread=0.1)``, generator
``numpy.random.default_rng(seed)``: the detuning of the plant docstring's "about a quarter
unsafe" statistic), keep the safe ones with 0.82 ≤ b ≤ 0.83 (2 to 3 % of the beam above the
barrier, well outside the dither's reach of about 1 %), and take the one where the nominal
descent drives h down fastest (largest ∇J·∇h: ḣ = −kω_f ∇J·∇h without the filter). One start,
not a batch: the paper shows one trajectory per setting, and a batch of B starts costs about
0.85·B times one on this plant (plant docstring, "Performance"), so it would buy little.

Knob bounds: the plant is made with ``out_of_bounds="clip"`` (a setting beyond ±15 % is applied
at the bound, as a saturating power supply would), so that a run cannot stop at the bounds;
the reports count the steps where a measured setting was clipped.

Practical safety
----------------
The lowest measured b (at θ = θ̂ + S, what the machine sees) and the steps with measured
b < 0.8; the lowest b at θ̂; and the worst measured violation against the dither's first-order
reach a·‖∇h(θ̂)‖₁/w_h at that step (the O(a) band). A run is practically safe
(:func:`practically_safe`) when b at θ̂ and the measured b fall below 0.8 by no more than that
reach.

The model at θ̂ is evaluated every :data:`EVAL_EVERY` steps (measured at seed 0: θ̂ moves by less
than 0.005 DVM in 10 steps, so h by less than about 0.04 with |∇h| ≈ 7); measured values are
those of every step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.study import pyplot

from cbf_tune import RunConfig, RunResult
from cbf_tune.plant_api import Plant

__all__ = [
    "B_MIN",
    "B_WINDOW",
    "EVAL_EVERY",
    "FULL",
    "N_DRAWS",
    "PLANT",
    "PLANT_OPTIONS",
    "REDUCED",
    "SPREAD",
    "W_H",
    "Size",
    "Start",
    "Trajectory",
    "choose_start",
    "clip",
    "dither_reach",
    "loss_error_figure",
    "practically_safe",
    "record_name",
    "run_cfg",
    "safety_stats",
    "study_size",
    "trajectory",
]

PLANT = "lebt"
#: Settings beyond the ±15 % bounds are applied at the bound (module docstring).
PLANT_OPTIONS: dict[str, Any] = {"out_of_bounds": "clip"}
#: The barrier: h = w_h (b − B_MIN), w_h = 100 (paper).
B_MIN = 0.80
W_H = 100.0
#: Start rule (module docstring): ±10 % detuning, 0.82 ≤ b ≤ 0.83, out of N_DRAWS draws.
SPREAD = 0.1
N_DRAWS = 500
B_WINDOW = (0.82, 0.83)
#: The model at θ̂ is evaluated every EVAL_EVERY steps (module docstring).
EVAL_EVERY = 10


@dataclass(frozen=True)
class Size:
    """Steps per run (warm-up included)."""

    steps: int


#: 20 000 steps (100 s): the plant's default episode length.
FULL = Size(steps=20_000)
#: 5 000 steps: in ``lebt-c`` c = 0.5 … 2 reach b < 0.81 within it (measured, seed 0); c = 0.1
#: does not.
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


def clip(plant: Plant, th: np.ndarray) -> np.ndarray:
    """A setting clipped to the knob bounds, as the plant made with ``out_of_bounds="clip"``
    applies it."""
    return np.clip(th, plant.lower, plant.upper)


def trajectory(plant: Plant, rec: RunResult) -> Trajectory:
    """Measured and model (at θ̂) values of a record's episode 0."""
    th_hat = rec.theta_hat[:, 0]
    N = th_hat.shape[0]
    idx = np.arange(0, N, EVAL_EVERY)
    J_hat, h_hat, _ = plant.values(clip(plant, th_hat[idx]))
    final = rec.theta_hat_final[0]
    J_end, h_end, _ = plant.values(clip(plant, final))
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
    ex = plant.exact(clip(plant, theta_hat))
    return float(a * np.abs(np.asarray(ex.grad_h)[0]).sum() / W_H)


def safety_stats(plant: Plant, tr: Trajectory, a: float) -> dict[str, float]:
    """Practical-safety numbers of a run (module docstring, "Practical safety").

    Returns
    -------
    dict
        ``min_b`` (measured), ``steps_unsafe`` (measured b < 0.8), ``min_b_hat`` (model at θ̂),
        ``worst_violation`` (0.8 − min measured b, ≥ 0), ``worst_step``, ``reach`` (the
        dither's first-order reach at that step), ``b_hat_worst`` (b at θ̂ of that step).
    """
    i = int(np.argmin(tr.b))
    _, h_i, _ = plant.values(clip(plant, tr.theta_hat[i]))
    return {
        "min_b": float(tr.b[i]),
        "steps_unsafe": int((tr.b < B_MIN).sum()),
        "min_b_hat": float(tr.b_hat.min()),
        "worst_violation": max(0.0, B_MIN - float(tr.b[i])),
        "worst_step": i,
        "reach": dither_reach(plant, tr.theta_hat[i], a),
        "b_hat_worst": float(np.asarray(h_i)[0]) / W_H + B_MIN,
    }


def practically_safe(st: dict[str, float]) -> bool:
    """Below 0.8 by no more than the dither's first-order reach (module docstring)."""
    return B_MIN - st["min_b_hat"] <= st["reach"] and st["worst_violation"] <= st["reach"]


# -------------------------------------------------------------------- figures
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

"""LEBT (6 quads, space charge): Safe ES with different c (paper, Fig. ``hpsim_varying_c``).

The paper runs Safe ES on HPSim's LEBT with several values of the CBF rate c and states that
"for various values of c, approximate safety is enforced" and "the smaller values of c dictate
a slower rate of approach of the trajectory towards the barrier". This study runs the same on
the surrogate (:mod:`cbf_tune.plants.lebt`) with the paper's other parameters and
c ∈ :data:`C_VALUES`, from the start, with the knob bounds and the practical-safety numbers of
:mod:`cbf_tune.comparisons.studies.common.lebt`.

Measures
--------
* "Approaches more slowly": steps until b at θ̂ (the model without the dither) first falls
  below :data:`B_THRESHOLD`; and the decay rate of h(θ̂) after the warm-up, fitted as the
  least-squares slope of log h over the first e-fold (or the whole run if h does not fall by
  e), against the rate c·k·ω_f of Theorem 2's bound h(t) ≥ h(t₀)·exp(−c k ω_f (t − t₀)) + O(δ).
* "Practically safe": :func:`cbf_tune.comparisons.studies.common.lebt.safety_stats`.

Why the approach is slower than the bound allows, measured: the estimates G_J, G_h against the
exact ∇J, ∇h at θ̂ every :data:`GRAD_EVERY` steps after the warm-up (their relative error, and
how often the filter would act with the exact gradients, ∇Jᵀ∇h > c·h, against how often it
did).

Classical ES from the same start (no filter, the limit c → ∞) is run as a reference.
The records ``safe_c1.nc`` and ``classical_w0.nc`` are saved in the study folder (the others
are not: about 7 MB each at full size, and nothing reuses them); ``lebt-w`` and
``lebt-envelope`` reuse them when the size, seed and start agree.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common import lebt
from cbf_tune.comparisons.studies.common.lebt import FULL, REDUCED
from cbf_tune.comparisons.studies.common.sweeps import PlannedRun, sweep_runs
from cbf_tune.comparisons.study import Check, StudyContext, markdown_table, pyplot

from cbf_tune import RunResult, make_plant
from cbf_tune.plant_api import Plant

__all__ = [
    "B_THRESHOLD",
    "C_VALUES",
    "FULL",
    "NAME",
    "REDUCED",
    "TITLE",
    "approach_rate",
    "bound_gap",
    "checks",
    "compute",
    "estimate_quality",
    "figures",
    "first_below",
    "sections",
]

log = logging.getLogger(__name__)

NAME = "lebt-c"
TITLE = "LEBT, 6 quads (surrogate of HPSim): Safe ES with different c (paper, Fig. hpsim_varying_c)"

#: CBF rates of the sweep (the paper does not list its values).
C_VALUES = (0.1, 0.5, 1.0, 2.0)
#: "Reached the barrier's neighbourhood": b at θ̂ below 0.81 (h < 1, half the start's margin).
B_THRESHOLD = 0.81
#: The estimates are compared with the exact gradients every GRAD_EVERY steps (≈ 400 points
#: in a full run, 0.4 ms each).
GRAD_EVERY = 50
#: Bound of the study's run time at full size [s] (all of ``reproduce all`` fits in 10 min).
TIME_BUDGET_S = 60.0

COLORS = {0.1: "#9467bd", 0.5: "#2ca02c", 1.0: "#1f77b4", 2.0: "#ff7f0e"}


# ------------------------------------------------------------------ analysis
def first_below(tr: lebt.Trajectory, b: float) -> int | None:
    """First evaluated step with b at θ̂ below ``b`` (None: never)."""
    hit = np.flatnonzero(tr.b_hat < b)
    return int(tr.eval_steps[hit[0]]) if hit.size else None


def approach_rate(tr: lebt.Trajectory, warmup: int, dt: float) -> dict[str, float]:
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
    ex = plant.exact(lebt.clip(plant, rec.theta_hat[idx, 0]))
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


def bound_gap(tr: lebt.Trajectory, warmup: int, dt: float, rate: float) -> float:
    """min over t ≥ t₀ of h(θ̂(t)) − h(t₀)·exp(−rate·(t − t₀)): ≥ 0 where Theorem 2's bound
    holds without its O(δ) term."""
    sel = tr.eval_steps >= warmup
    s, h = tr.eval_steps[sel], tr.h_hat[sel]
    return float((h - h[0] * np.exp(-rate * (s - s[0]) * dt)).min())


# -------------------------------------------------------------------- figures
def _rate_figure(
    trs: dict[float, lebt.Trajectory],
    classical: lebt.Trajectory,
    warmup: int,
    dt: float,
    kwf: float,
) -> Any:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 4.8))
    floor = 0.03
    sel = classical.eval_steps >= warmup
    h_cl = classical.h_hat[sel]
    cross = first_below(classical, lebt.B_MIN)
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


# ------------------------------------------------------------------------ study
def compute(ctx: StudyContext) -> dict[str, Any]:
    """Run Safe ES with every c of :data:`C_VALUES` and Classical ES (one sweep:
    :func:`~cbf_tune.comparisons.studies.common.sweeps.sweep_runs`); measure the approach.

    Saves ``safe_c1.nc`` and ``classical_w0.nc`` (the runs ``lebt-w`` and ``lebt-envelope``
    reuse).
    """
    size, seed = ctx.size, ctx.seed
    plant = make_plant(lebt.PLANT, **lebt.PLANT_OPTIONS)
    start = lebt.choose_start(plant, seed)
    es = plant.es_defaults
    warmup, dt = int(es["warmup_steps"]), float(es["dt"])
    kwf = float(es["k"]) * float(es["omega_f"])
    a = float(es["a"])
    log.info("start: draw %d, b = %.4f, J = %.4f", start.index, start.b, start.J)

    # one sweep: Safe ES for every c, and Classical ES from the same start (the c → ∞ limit,
    # no filter; lebt-w reuses it as w = 0); records are saved only where another study reuses
    # them (a record is about 7 MB at full size)
    runs = [
        PlannedRun(
            lebt.run_cfg("safe", start.theta, size.steps, c=cv, seed=seed),
            lebt.record_name("safe", c=cv),
            save_to=ctx.out if cv == 1.0 else None,
        )
        for cv in C_VALUES
    ]
    runs.append(
        PlannedRun(
            lebt.run_cfg("classical", start.theta, size.steps, w=0.0, seed=seed),
            lebt.record_name("classical", w=0.0),
            save_to=ctx.out,
        )
    )
    with ctx.timed(f"{len(runs)} runs of {size.steps} steps (one sweep)"):
        *recs, rec_cl = sweep_runs(ctx, runs)
    trs: dict[float, lebt.Trajectory] = {}
    quality: dict[float, dict[str, float]] = {}
    for cv, rec in zip(C_VALUES, recs):
        trs[cv] = lebt.trajectory(plant, rec)
        quality[cv] = estimate_quality(plant, rec, cv, warmup)
    classical = lebt.trajectory(plant, rec_cl)

    stats = {cv: lebt.safety_stats(plant, tr, a) for cv, tr in trs.items()}
    rates = {cv: approach_rate(tr, warmup, dt) for cv, tr in trs.items()}
    gaps = {cv: bound_gap(tr, warmup, dt, cv * kwf) for cv, tr in trs.items()}
    reach = {cv: first_below(tr, B_THRESHOLD) for cv, tr in trs.items()}
    mean_h = {cv: float(tr.h_hat[tr.eval_steps >= warmup].mean()) for cv, tr in trs.items()}
    rate_cl = approach_rate(classical, warmup, dt)
    return {
        "stats": stats,
        "rates": rates,
        "gaps": gaps,
        "reach": reach,
        "mean_h": mean_h,
        "start": start,
        "plant": plant,
        "es": es,
        "warmup": warmup,
        "dt": dt,
        "kwf": kwf,
        "a": a,
        "trajectories": trs,
        "classical_trajectory": classical,
        # Theorem 2's O(δ), measured against the dither's first-order reach in h at the start
        "delta_h": lebt.W_H * lebt.dither_reach(plant, start.theta, a),
        "estimates": quality,
        "classical": {
            **rate_cl,
            "first_below_threshold": first_below(classical, B_THRESHOLD),
            "min_b_hat": float(classical.b_hat.min()),
            "b_end": classical.b_end,
            "J_end": classical.J_end,
            "safety": lebt.safety_stats(plant, classical, a),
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


def _steps_txt(v: int | float | None, steps: int) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return f"> {steps}"
    return str(int(v))


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    """Slower approach for smaller c, Theorem 2's bound, practical safety, a real test."""
    stats, rates, gaps = data["stats"], data["rates"], data["gaps"]
    reach, mean_h = data["reach"], data["mean_h"]
    kwf, delta_h = data["kwf"], data["delta_h"]
    classical = data["classical_trajectory"]

    def steps_txt(v: int | float | None) -> str:
        return _steps_txt(v, ctx.size.steps)

    cs = list(C_VALUES)
    rate_vals = [rates[cv]["rate"] for cv in cs]
    reach_vals = [math.inf if reach[cv] is None else reach[cv] for cv in cs]
    mh = [mean_h[cv] for cv in cs]
    return [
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
            all(lebt.practically_safe(stats[cv]) for cv in cs),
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
            classical.b_hat.min() < lebt.B_MIN,
            f"Classical ES: min b at θ̂ {classical.b_hat.min():.4f}, end {classical.b_end:.4f}",
        ),
    ]


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    """Setup, the approach and safety tables, figures, the estimates, what the surrogate shows."""
    stats, rates, gaps = data["stats"], data["rates"], data["gaps"]
    reach, mean_h = data["reach"], data["mean_h"]
    size, seed, plant, start, es = ctx.size, ctx.seed, data["plant"], data["start"], data["es"]
    warmup, kwf, quality = data["warmup"], data["kwf"], data["estimates"]
    trs, classical = data["trajectories"], data["classical_trajectory"]
    rate_cl, reach_cl = data["classical"], data["classical"]["first_below_threshold"]

    def steps_txt(v: int | float | None) -> str:
        return _steps_txt(v, size.steps)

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

    def safe_row(label: str, st: dict[str, float], tr: lebt.Trajectory) -> list[Any]:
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
    rows_safe.append(safe_row("Classical ES (c → ∞)", data["classical"]["safety"], classical))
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
    return [
        (
            "Setup",
            "Plant `lebt` (the surrogate of HPSim: rms envelope with space charge; J = "
            "w_J(σx² + σy²) at the DTL entrance with σ in cm, h = w_h(b − 0.8), w_J = 50, "
            'w_h = 100; knobs in DVM), made with `out_of_bounds="clip"`. Safe ES with the '
            "paper's parameters (the plant's `es_defaults`), closed-form filter:\n\n"
            + markdown_table(["parameter", "used", "paper"], es_rows)
            + "\nStart (rule in `cbf_tune.comparisons.studies.common.lebt`; "
            f"seed {seed}): draw {start.index} of "
            f"{lebt.N_DRAWS} ±10 % detuned settings ({start.unsafe} of them unsafe, "
            f"{100 * start.unsafe / lebt.N_DRAWS:.0f} %), the one of {start.candidates} with "
            f"{lebt.B_WINDOW[0]} ≤ b ≤ {lebt.B_WINDOW[1]} where ∇J·∇h is largest "
            f"({start.approach:.3f}): "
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
        ("Beam loss and error", "![loss and error](lebt_c_loss_error.png)"),
        ("Rate of approach", "![rate](lebt_c_rate.png)"),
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
    ]


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    """Beam loss and error of every c; the approach to the barrier against Theorem 2's bound."""
    trs, warmup, start = data["trajectories"], data["warmup"], data["start"]
    runs = [(f"Safe ES, c = {cv:g}", COLORS[cv], tr) for cv, tr in trs.items()]
    yield (
        "lebt_c_loss_error",
        lebt.loss_error_figure(
            runs,
            warmup,
            f"Safe ES with different c from one ±10 % detuned start (b₀ = {start.b:.3f}), "
            f"{ctx.size.steps} steps",
        ),
    )
    yield (
        "lebt_c_rate",
        _rate_figure(trs, data["classical_trajectory"], warmup, data["dt"], data["kwf"]),
    )

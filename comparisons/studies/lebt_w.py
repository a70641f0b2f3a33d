"""LEBT (6 quads, space charge): Classical ES on J − w·b for several w against Safe ES (paper,
Fig. ``hpsim_varying_w``).

The paper compares Safe ES with the usual trick of adding safety to Classical ES: descend the
modified cost J − w·b. Its claims: such a run "does not always remain safe and the weight w
cannot be known ahead of time to guarantee best performance and safety"; on HPSim, "choosing
w ≈ 0.07 ... would deliver performance and safety comparable to that of the Safe ES
controllers", a value found only with "excessive effort, or extra system knowledge".

Here Classical ES runs on J − w·b for every w of the sweep (:data:`FULL_SWEEP`; the ``penalty``
algorithm with ``penalty = w / w_h``: J − w·b and J − (w/w_h)·h differ by a constant, which ES
cannot see), with the paper's other parameters, from the start of ``lebt-c``
(:mod:`cbf_tune.comparisons.studies.common.lebt`), against Safe ES with c = 1. The errors shown
and tabulated are J = w_J(σx² + σy²) without the penalty (the plant's J, as the paper's
caption says); the records store that J, the controller descends the penalized one.

Which w "works" is found by the sweep itself: among the w > 0 that are practically safe by the
criterion of ``lebt-c`` (b at θ̂ and the measured b below 0.8 by no more than the dither's
first-order reach), the one with the lowest final J. As an explanation that needs the model
(the "extra system knowledge"), the report gives the balance weight
w* = w_h ∇J·∇h / ‖∇h‖² at Safe ES's end point on the barrier: the weight at which the penalty
cancels the part of ∇J that pushes into the barrier there.

Runs of the same start, size and seed are reused from ``lebt-c`` (``safe_c1.nc``,
``classical_w0.nc``) when that study's folder has them; otherwise they are run here and saved
(``lebt-envelope`` reuses them). The other runs are not saved (about 7 MB each at full size);
``sweep.csv`` has their numbers.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common import lebt
from cbf_tune.comparisons.studies.common.sweeps import PlannedRun, sweep_runs
from cbf_tune.comparisons.study import Check, StudyContext, markdown_table, pyplot

from cbf_tune import make_plant
from cbf_tune.plant_api import Plant

__all__ = [
    "FULL",
    "FULL_SWEEP",
    "NAME",
    "REDUCED",
    "REDUCED_SWEEP",
    "TITLE",
    "W_PAPER",
    "Size",
    "balance_weight",
    "checks",
    "compute",
    "figures",
    "sections",
]

log = logging.getLogger(__name__)

NAME = "lebt-w"
TITLE = (
    "LEBT, 6 quads (surrogate of HPSim): Classical ES on J − w·b vs Safe ES "
    "(paper, Fig. hpsim_varying_w)"
)
#: The studies whose records this one reuses (run before it by ``reproduce``).
REUSES = ("lebt-c",)

#: The paper's weight for HPSim.
W_PAPER = 0.07
#: The sweep at full size: 0, the paper's 0.07, then roughly ×2–3 steps to 10.
FULL_SWEEP = (0.0, 0.07, 0.3, 1.0, 1.5, 2.0, 3.0, 10.0)
#: The sweep at reduced size (fewer points, the same code path).
REDUCED_SWEEP = (0.0, 0.07, 1.0, 2.0, 10.0)
#: "Comparable performance" to Safe ES: at least this fraction of Safe ES's reduction of J
#: from the start (the paper gives no number; 90 % reads "comparable" as "not clearly worse").
COMPARABLE = 0.9
#: Full-size run time bound of this study [s] (the whole ``reproduce all`` fits in 10 min).
TIME_BUDGET_S = 90.0

SAFE_COLOR = "#1f77b4"
W_COLORS = ("#d62728", "#ff7f0e", "#2ca02c", "#8c564b", "#e377c2", "#7f7f7f")


@dataclass(frozen=True)
class Size:
    """Steps per run (the LEBT studies' sizes, so that records are shared) and the sweep."""

    steps: int
    sweep: tuple[float, ...]


FULL = Size(steps=lebt.FULL.steps, sweep=FULL_SWEEP)
REDUCED = Size(steps=lebt.REDUCED.steps, sweep=REDUCED_SWEEP)


def balance_weight(plant: Plant, theta: np.ndarray) -> float:
    """w* = w_h ∇J·∇h / ‖∇h‖² at θ: the weight of b that cancels ∇J's push into the barrier."""
    ex = plant.exact(lebt.clip(plant, theta))
    gJ, gh = np.asarray(ex.grad_J), np.asarray(ex.grad_h)[0]
    return float(lebt.W_H * (gJ @ gh) / (gh @ gh))


def _sweep_figure(table: list[dict[str, Any]], safe: dict[str, float]) -> Any:
    """End points of every w: beam loss and error J, against Safe ES's."""
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    x = np.arange(len(table))
    labels = [f"{r['w']:g}" for r in table]
    loss = [100 * (1 - r["b_end"]) for r in table]
    colors = ["#2ca02c" if r["safe"] else "#d62728" for r in table]
    ax1.axhline(100 * (1 - lebt.B_MIN), color="k", lw=1.0, ls="--", label="barrier (20 %)")
    ax1.axhline(100 * (1 - safe["b_end"]), color=SAFE_COLOR, lw=1.5, label="Safe ES, c = 1")
    ax1.scatter(x, loss, c=colors, s=40, zorder=3)
    ax1.set_ylabel("beam loss at the end  [%]")
    ax2.axhline(safe["J_end"], color=SAFE_COLOR, lw=1.5, label="Safe ES, c = 1")
    ax2.axhline(safe["J_start"], color="0.5", lw=1.0, ls=":", label="start")
    ax2.scatter(x, [r["J_end"] for r in table], c=colors, s=40, zorder=3)
    ax2.set_ylabel("error J at the end  [1]")
    for ax in (ax1, ax2):
        ax.set_xticks(x, labels)
        ax.set_xlabel("weight w of b in J − w·b")
        ax.grid(alpha=0.3)
        ax.scatter([], [], c="#2ca02c", s=30, label="Classical ES, practically safe")
        ax.scatter([], [], c="#d62728", s=30, label="Classical ES, unsafe")
        ax.legend(fontsize=8, loc="best", framealpha=0.9)
    fig.suptitle("end of the runs against w (not to scale in w)", fontsize=10)
    fig.tight_layout()
    return fig


def compute(ctx: StudyContext) -> dict[str, Any]:
    """Run the w sweep and Safe ES (c = 1) from the LEBT start; write ``sweep.csv``.

    Safe ES and w = 0 are loaded from ``lebt-c``'s folder when it holds them, and saved here.
    """
    size, seed = ctx.size, ctx.seed
    ws = size.sweep
    plant = make_plant(lebt.PLANT, **lebt.PLANT_OPTIONS)
    start = lebt.choose_start(plant, seed)
    es = plant.es_defaults
    warmup, a = int(es["warmup_steps"]), float(es["a"])
    search = [ctx.sibling("lebt-c")]

    # one sweep: Safe ES (c = 1) and every w; the runs lebt-c saved (Safe ES, w = 0) are
    # loaded from there and saved here, the others are not saved (about 7 MB each)
    runs = [
        PlannedRun(
            lebt.run_cfg("safe", start.theta, size.steps, c=1.0, seed=seed),
            lebt.record_name("safe", c=1.0),
            search,
            save_to=ctx.out,
        )
    ]
    for w in ws:
        shared = w == 0.0
        runs.append(
            PlannedRun(
                lebt.run_cfg("classical", start.theta, size.steps, w=w, seed=seed),
                lebt.record_name("classical", w=w),
                search if shared else (),
                save_to=ctx.out if shared else None,
            )
        )
    with ctx.timed(f"{len(runs)} runs of {size.steps} steps (one sweep)"):
        rec_safe, *recs = sweep_runs(ctx, runs)
    safe_tr = lebt.trajectory(plant, rec_safe)
    trs: dict[float, lebt.Trajectory] = {}
    for w, rec in zip(ws, recs):
        trs[w] = lebt.trajectory(plant, rec)
        log.info("w = %g: b end %.4f, J end %.4f", w, trs[w].b_end, trs[w].J_end)

    safe_st = lebt.safety_stats(plant, safe_tr, a)
    safe = {"b_end": safe_tr.b_end, "J_end": safe_tr.J_end, "J_start": start.J, **safe_st}
    table: list[dict[str, Any]] = []
    for w, tr in trs.items():
        st = lebt.safety_stats(plant, tr, a)
        table.append(
            {
                "w": w,
                "b_end": tr.b_end,
                "J_end": tr.J_end,
                **st,
                "hat_unsafe": int((tr.b_hat < lebt.B_MIN).sum()) * lebt.EVAL_EVERY,
                "clipped": tr.clipped,
                "safe": lebt.practically_safe(st),
                "gain": (start.J - tr.J_end) / (start.J - safe_tr.J_end),
            }
        )
    safe_rows = [r for r in table if r["w"] > 0 and r["safe"]]
    best = min(safe_rows, key=lambda r: r["J_end"]) if safe_rows else None
    w_best = None if best is None else float(best["w"])
    w_star_end = balance_weight(plant, safe_tr.theta_final)
    w_star_start = balance_weight(plant, start.theta)
    with ctx.timed("IPOPT"):
        opt = plant.optimum(start.theta, constrained=True)

    lines = ["w,b_end,J_end,min_b,min_b_hat,steps_unsafe,hat_unsafe,reach,clipped,safe"]
    for r in table:
        lines.append(
            f"{r['w']:g},{r['b_end']:.6f},{r['J_end']:.6f},{r['min_b']:.6f},"
            f"{r['min_b_hat']:.6f},{r['steps_unsafe']},{r['hat_unsafe']},{r['reach']:.6f},"
            f"{r['clipped']},{int(r['safe'])}"
        )
    lines.append(
        f"safe_c1,{safe_tr.b_end:.6f},{safe_tr.J_end:.6f},{safe_st['min_b']:.6f},"
        f"{safe_st['min_b_hat']:.6f},{safe_st['steps_unsafe']},"
        f"{int((safe_tr.b_hat < lebt.B_MIN).sum()) * lebt.EVAL_EVERY},{safe_st['reach']:.6f},"
        f"{safe_tr.clipped},{int(lebt.practically_safe(safe_st))}"
    )
    (ctx.out / "sweep.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")

    return {
        "w_best": w_best,
        "w_star_end": w_star_end,
        "w_star_start": w_star_start,
        "safe": {
            **safe,
            "hat_unsafe": int((safe_tr.b_hat < lebt.B_MIN).sum()) * lebt.EVAL_EVERY,
            "clipped": safe_tr.clipped,
        },
        "sweep": table,
        "best": best,
        "start": start,
        "warmup": warmup,
        "safe_trajectory": safe_tr,
        "trajectories": trs,
        "optimum": opt,
    }


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    """Not always safe, the w that works, the paper's w, no w right in advance, Safe ES."""
    ws, table, start = ctx.size.sweep, data["sweep"], data["start"]
    best, w_best, w_star_end = data["best"], data["w_best"], data["w_star_end"]
    safe_tr, safe_st = data["safe_trajectory"], data["safe"]
    by_w = {r["w"]: r for r in table}
    unsafe_ws = [r["w"] for r in table if not r["safe"]]
    largest = by_w[max(ws)]
    paper = by_w.get(W_PAPER)
    return [
        Check(
            "Classical ES on the modified cost does not always remain safe (w = 0 and small w "
            "cross the barrier)",
            bool(unsafe_ws) and not by_w[0.0]["safe"],
            f"unsafe for w = {', '.join(f'{w:g}' for w in unsafe_ws) or 'none'}; w = 0 ends "
            f"at b = {by_w[0.0]['b_end']:.4f}",
        ),
        Check(
            "Some w gives both safety and performance comparable to Safe ES (paper: w ≈ 0.07 "
            f"on HPSim; here: practically safe and ≥ {COMPARABLE:.0%} of Safe ES's J reduction)",
            best is not None and best["gain"] >= COMPARABLE,
            "none in the sweep"
            if best is None
            else f"best safe w = {w_best:g}: b end {best['b_end']:.4f}, J end "
            f"{best['J_end']:.4f} ({100 * best['gain']:.0f} % of Safe ES's reduction; Safe ES "
            f"J end {safe_tr.J_end:.4f})",
        ),
        Check(
            "The paper's w = 0.07 gives safety and comparable performance on this surrogate",
            paper is not None and paper["safe"] and paper["gain"] >= COMPARABLE,
            "not in the sweep"
            if paper is None
            else f"w = 0.07: b end {paper['b_end']:.4f}, min b at θ̂ {paper['min_b_hat']:.4f}"
            f" ({'safe' if paper['safe'] else 'unsafe'}); the working w here is "
            + ("none" if w_best is None else f"{w_best:g}")
            + f"; balance weight w* at Safe ES's end point {w_star_end:.2f}",
        ),
        Check(
            "No w is right in advance: a larger w than needed stays safe but loses performance "
            "(J end above Safe ES's)",
            largest["safe"] and largest["J_end"] > safe_tr.J_end,
            f"w = {largest['w']:g}: b end {largest['b_end']:.4f}, J end {largest['J_end']:.4f}"
            f" ({100 * largest['gain']:.0f} % of Safe ES's reduction)",
        ),
        Check(
            "Safe ES (c = 1) is practically safe and lowers J from the start",
            lebt.practically_safe(safe_st) and safe_tr.J_end < start.J,
            f"min b at θ̂ {safe_st['min_b_hat']:.4f}, measured {safe_st['min_b']:.4f} (dither "
            f"reach {100 * safe_st['reach']:.2f} %); J {start.J:.4f} → {safe_tr.J_end:.4f}",
        ),
    ]


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    """Setup, the sweep table, the w that works, the figures."""
    size, seed, ws, table, start = ctx.size, ctx.seed, ctx.size.sweep, data["sweep"], data["start"]
    best, w_best, opt = data["best"], data["w_best"], data["optimum"]
    w_star_end, w_star_start = data["w_star_end"], data["w_star_start"]
    safe_all = data["safe"]
    unsafe_ws = [r["w"] for r in table if not r["safe"]]
    paper = {r["w"]: r for r in table}.get(W_PAPER)
    shown = _shown(ws, w_best)

    def row(label: str, r: dict[str, Any], ok: bool, gain: float) -> list[Any]:
        return [
            label,
            f"{r['b_end']:.4f}",
            f"{100 * (1 - r['b_end']):.1f}",
            f"{r['J_end']:.4f}",
            f"{100 * gain:.0f}",
            f"{r['min_b']:.4f}",
            f"{r['min_b_hat']:.4f}",
            r["steps_unsafe"],
            r["hat_unsafe"],
            r["clipped"],
            "yes" if ok else "**no**",
        ]

    rows = [row(f"Classical ES, w = {r['w']:g}", r, r["safe"], r["gain"]) for r in table]
    rows.append(row("Safe ES, c = 1", safe_all, lebt.practically_safe(safe_all), 1.0))
    sweep_table = markdown_table(
        [
            "run",
            "final b",
            "final loss [%]",
            "final J",
            "J reduction vs Safe ES's [%]",
            "min b (measured)",
            "min b at θ̂",
            "steps measured b < 0.8",
            "≈ steps b(θ̂) < 0.8",
            "steps clipped",
            "practically safe",
        ],
        rows,
    )
    return [
        (
            "Setup",
            f'Plant `lebt` with `out_of_bounds="clip"`, the start of `lebt-c` (seed {seed}: '
            f"draw {start.index}, b = {start.b:.4f}, J = {start.J:.4f}; a ±10 % detuned start "
            "near the barrier, as from the default the ES does not reach it within 100 000 "
            f"steps), {size.steps} steps, "
            "the paper's parameters (dt = 0.005 s, a = 0.1 DVM, k = 0.05, ω_f = 10 rad/s, "
            "ω = 5 … 19 rad/s, 503 warm-up steps). Classical ES descends J − w·b "
            '(`algo="penalty"`, `penalty = w/100`); Safe ES has c = 1 and ignores w. '
            f"Sweep w ∈ {{{', '.join(f'{w:g}' for w in ws)}}}. The paper's J and h weights "
            "(w_J = 50, w_h = 100) are kept; on this surrogate J is about 1 rather than the "
            "paper's order 10 (plant docstring, 'Cost and safety, units'), so a weight of b "
            "means something else here than on HPSim.",
        ),
        ("Sweep", sweep_table),
        (
            "The w that works",
            (
                "No w > 0 of the sweep is practically safe."
                if w_best is None
                else f"The best practically safe w of the sweep is **{w_best:g}** (final b "
                f"{best['b_end']:.4f}, J {best['J_end']:.4f}); "
                + (
                    "the largest unsafe w is "
                    f"{max(w for w in unsafe_ws if w < w_best):g}, so the threshold lies "
                    "between them."
                    if any(w < w_best for w in unsafe_ws)
                    else "every smaller w of the sweep is safe too."
                )
            )
            + f" The paper's w = {W_PAPER:g} is "
            + (
                "not in the sweep."
                if paper is None
                else f"{'safe' if paper['safe'] else 'unsafe'} here (final b {paper['b_end']:.4f})."
            )
            + f" With the model's gradients the balance weight w* = w_h ∇J·∇h/‖∇h‖² is "
            f"{w_star_end:.2f} at Safe ES's end point on the barrier and {w_star_start:.2f} at "
            "the start: a weight of that size is what the penalty needs to stop the descent "
            "at the barrier, and finding it takes the model (or a sweep like this one). "
            f"IPOPT's constrained optimum from the start: J = {opt.J:.4f}, b = "
            f"{float(opt.h[0]) / lebt.W_H + lebt.B_MIN:.4f} ({opt.status}, "
            f"{ctx.timings['IPOPT']:.1f} s): "
            "neither Safe ES nor the penalized runs get there in "
            f"{size.steps} steps.",
        ),
        (
            "Beam loss and error",
            "Shown: w = "
            + ", ".join(f"{w:g}" for w in shown)
            + " and Safe ES (every w of the sweep is in the table above and in the next "
            "figure); the paper's w is dashed, as it nearly coincides with w = 0 here.\n\n"
            "![loss and error](lebt_w_loss_error.png)",
        ),
        ("End points against w", "![sweep](lebt_w_sweep.png)"),
    ]


def _shown(ws: tuple[float, ...], w_best: float | None) -> list[float]:
    """The w drawn in the loss/error figure: 0, the paper's, the best, the largest."""
    shown = [0.0, W_PAPER, *([w_best] if w_best is not None else []), max(ws)]
    return [w for w in dict.fromkeys(shown) if w in ws]


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    """Beam loss and error of the shown w and Safe ES; the end points against w."""
    trs, w_best, start = data["trajectories"], data["w_best"], data["start"]
    runs = [
        (
            f"Classical ES, w = {w:g}"
            + (" (paper)" if w == W_PAPER else "")
            + (" (best safe w here)" if w == w_best else ""),
            W_COLORS[i % len(W_COLORS)],
            trs[w],
        )
        for i, w in enumerate(_shown(ctx.size.sweep, w_best))
    ]
    runs.append(("Safe ES, c = 1", SAFE_COLOR, data["safe_trajectory"]))
    title = (
        f"Classical ES on J − w·b vs Safe ES (c = 1), {ctx.size.steps} steps from one ±10 % "
        f"detuned start (b₀ = {start.b:.3f})\nerror shown without the penalty: "
        "J = w_J(σx² + σy²)"
    )
    # the paper's w is dashed: on this surrogate it nearly coincides with w = 0
    paper = [lab for lab, _, _ in runs if "(paper)" in lab]
    yield "lebt_w_loss_error", lebt.loss_error_figure(runs, data["warmup"], title, dashed=paper)
    yield "lebt_w_sweep", _sweep_figure(table=data["sweep"], safe=data["safe"])

"""pRad: Safe ES against Classical ES over random episodes (paper, "Simulated pRad Tuning").

The paper's experiment: start from the default quadrupole settings perturbed by up to ±20 %
(keeping starts with beam remaining b ≥ 0.2), run Safe ES and Classical ES with the same
parameters for 2,500 steps, and show the initial and final (error J, beam remaining b) of every
episode as an arrow (paper, Fig. ``prad_error_summary``).

The runs, their sizes and the per-episode numbers are those of
:mod:`cbf_tune.comparisons.studies.common.prad`. The records (``safe.nc``, ``classical.nc``)
are saved in the study folder; the ``filters`` and ``prad-trajectory`` studies reuse them.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.prad import (
    COLORS,
    FULL,
    LABELS,
    PRACTICAL_H,
    RECORD_FILES,
    REDUCED,
    EpisodeStats,
    episode_records,
    episode_stats,
)
from cbf_tune.comparisons.study import Check, StudyContext, markdown_table, pyplot

from cbf_tune import RunResult, make_plant

__all__ = ["FULL", "NAME", "REDUCED", "TITLE", "checks", "compute", "figures", "sections"]

NAME = "prad-episodes"
TITLE = "pRad Line C: Safe ES vs Classical ES from random starts (paper, Fig. prad_error_summary)"
#: Bound of the study's run time at full size (issue #5: under 60 s on this machine).
TIME_BUDGET_S = 60.0


# ----------------------------------------------------------------------- figure
def _figure(stats: dict[str, EpisodeStats], title: str):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), sharex=True, sharey=True)
    allJ = np.concatenate([np.r_[s.J_start, s.J_end] for s in stats.values()])
    allb = np.concatenate([np.r_[s.b_start, s.b_end] for s in stats.values()])
    xlo, xhi = allJ.min() / 1.5, allJ.max() * 1.5
    ylo = min(0.75, allb.min() - 0.03)
    yhi = max(1.0, allb.max() + 0.02)
    for ax, (algo, s) in zip(axes, stats.items()):
        ax.axhspan(ylo, 0.8, color="#d62728", alpha=0.08, lw=0)
        ax.axhline(0.8, color="k", lw=1.0, ls="--")
        for j0, b0, j1, b1 in zip(s.J_start, s.b_start, s.J_end, s.b_end):
            ax.annotate(
                "",
                xy=(j1, b1),
                xytext=(j0, b0),
                arrowprops={
                    "arrowstyle": "-|>",
                    "color": COLORS[algo],
                    "lw": 0.8,
                    "alpha": 0.75,
                    "mutation_scale": 8,
                    "shrinkA": 0,
                    "shrinkB": 0,
                },
            )
        ax.plot(s.J_start, s.b_start, "o", ms=2.5, color="0.35", label="start (θ̂₀)")
        ax.plot(s.J_end, s.b_end, "o", ms=2.5, color=COLORS[algo], label="end (final θ̂)")
        n_safe = int((s.h_end >= 0).sum())
        ax.set_title(f"{LABELS[algo]}: {n_safe}/{s.h_end.size} episodes end with b ≥ 0.8")
        ax.set_xscale("log")
        ax.set_xlim(xlo, xhi)
        ax.set_ylim(ylo, yhi)
        ax.set_xlabel("error J = (σx − 25 mm)² + (σy − 25 mm)²  [m²]")
        ax.grid(alpha=0.3)
        ax.text(
            0.02, 0.8, " h = 0 (b = 0.8)", transform=ax.get_yaxis_transform(),
            va="bottom", ha="left", fontsize=8,
        )  # fmt: skip
        ax.text(
            0.02, 0.797, " unsafe (h < 0)", transform=ax.get_yaxis_transform(),
            va="top", ha="left", fontsize=8, color="#d62728",
        )  # fmt: skip
        ax.legend(loc="lower left", fontsize=8)
    axes[0].set_ylabel("beam remaining b  [1]")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------------ study
def _table(stats: dict[str, EpisodeStats], records: dict[str, RunResult]) -> tuple[str, dict]:
    """The results table (Markdown) and the headline numbers per algorithm."""
    s0 = stats["safe"]
    unsafe0 = s0.h_start < 0
    safe0 = ~unsafe0
    B = s0.h_start.size

    def worst_safe0(s: EpisodeStats) -> float:
        return float(s.h_min[safe0].min()) if safe0.any() else float("nan")

    # (label, metric key or None, value of an algorithm's stats, format)
    spec: list[tuple[str, str | None, Any, str]] = [
        ("episodes", None, lambda s: B, "d"),
        ("start unsafe (h < 0 at θ̂₀)", None, lambda s: int(unsafe0.sum()), "d"),
        ("end safe (h ≥ 0)", "end_safe", lambda s: int((s.h_end >= 0).sum()), "d"),
        (
            "end practically safe (h ≥ −0.02)",
            "end_practically_safe",
            lambda s: int((s.h_end >= PRACTICAL_H).sum()),
            "d",
        ),
        ("end with b < 0.7", "end_below_0.7", lambda s: int((s.b_end < 0.7).sum()), "d"),
        (
            "start unsafe → end safe (h ≥ 0)",
            "start_unsafe_end_safe",
            lambda s: int((unsafe0 & (s.h_end >= 0)).sum()),
            "d",
        ),
        (
            "start unsafe → h higher at the end",
            "start_unsafe_improved",
            lambda s: int((unsafe0 & (s.h_end > s.h_start)).sum()),
            "d",
        ),
        (
            "start safe → end unsafe (h < 0)",
            "start_safe_end_unsafe",
            lambda s: int((safe0 & (s.h_end < 0)).sum()),
            "d",
        ),
        (
            "start safe → measured h < −0.02 at some step",
            "start_safe_left_practically",
            lambda s: int((safe0 & (s.h_min < PRACTICAL_H)).sum()),
            "d",
        ),
        ("median J start [m²]", None, lambda s: float(np.median(s.J_start)), ".3e"),
        ("median J end [m²]", "median_J_end", lambda s: float(np.median(s.J_end)), ".3e"),
        (
            "episodes with J end < J start",
            "J_improved",
            lambda s: int((s.J_end < s.J_start).sum()),
            "d",
        ),
        ("median b end", "median_b_end", lambda s: float(np.median(s.b_end)), ".4f"),
        (
            "worst min h over the run (measured)",
            "worst_h_min",
            lambda s: float(s.h_min.min()),
            ".4f",
        ),
        ("worst min h over the run, safe starts", "worst_h_min_safe_starts", worst_safe0, ".4f"),
        ("worst h at the end", "worst_h_end", lambda s: float(s.h_end.min()), ".4f"),
        (
            "steps with measured h < 0 (all episodes)",
            "steps_unsafe",
            lambda s: int(s.steps_unsafe.sum()),
            "d",
        ),
        (
            "median ‖θ̂ − θ̂₀‖∞ at the end [1]",
            "median_dtheta",
            lambda s: float(np.median(s.dtheta)),
            ".4f",
        ),
    ]
    metrics: dict[str, Any] = {
        "episodes": int(B),
        "start_unsafe": int(unsafe0.sum()),
        "median_J_start": float(np.median(s0.J_start)),
    }
    rows = []
    for label, key, f, fmt in spec:
        vals = {a: f(s) for a, s in stats.items()}
        rows.append([label, *(format(v, fmt) for v in vals.values())])
        if key is not None:
            for a, v in vals.items():
                metrics.setdefault(a, {})[key] = v
    rows.append(
        [
            "wall time of the batched run [s]",
            *(f"{records[a].meta.get('wall_time_s', 0.0):.2f}" for a in stats),
        ]
    )
    return markdown_table(["", *(LABELS[a] for a in stats)], rows), metrics


def compute(ctx: StudyContext) -> dict[str, Any]:
    """Run both algorithms over the random episodes; save the records and ``episodes.csv``.

    Returns the records, the per-episode :class:`EpisodeStats` of each algorithm, the results
    table and its numbers (``"safe"``, ``"classical"``: metric → value; ``"episodes"``,
    ``"start_unsafe"``, ``"median_J_start"``), and the counts the notes quote.
    """
    with ctx.timed("batched runs (both algorithms)"):
        records, sources = episode_records(None, reduced=ctx.reduced, seed=ctx.seed)
    ctx.sources.update(sources)
    for algo, rec in records.items():
        rec.save(ctx.out / RECORD_FILES[algo])
    plant = make_plant("prad")
    stats = {a: episode_stats(plant, r) for a, r in records.items()}
    table, data = _table(stats, records)

    # per-episode table (CSV) for reuse
    lines = ["episode,J_start,b_start,algo,J_end,b_end,h_min,steps_unsafe,dtheta_max"]
    for a, s in stats.items():
        for b in range(s.h_start.size):
            lines.append(
                f"{b},{s.J_start[b]:.6e},{s.b_start[b]:.6f},{a},{s.J_end[b]:.6e},"
                f"{s.b_end[b]:.6f},{s.h_min[b]:.6f},{int(s.steps_unsafe[b])},{s.dtheta[b]:.6f}"
            )
    (ctx.out / "episodes.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")

    active = records["safe"].safety_active.any(axis=0)
    data["safe"]["episodes_filter_active"] = int(active.sum())
    idle = ~active
    same = (
        float(
            np.abs(
                records["safe"].theta_hat[:, idle] - records["classical"].theta_hat[:, idle]
            ).max()
        )
        if idle.any()
        else 0.0
    )
    return {
        **data,
        "records": records,
        "stats": stats,
        "table": table,
        "es": plant.es_defaults,
        "idle_max_diff": same,
    }


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    """The paper's claims about the two algorithms, over every episode."""
    ss, sc = data["stats"]["safe"], data["stats"]["classical"]
    unsafe0 = ss.h_start < 0
    safe0 = ~unsafe0
    n = ss.h_start.size
    n_u = int(unsafe0.sum())
    dJ = sc.J_end - ss.J_end
    # "equal": identical runs (the filter never acted) agree to rounding of J ~ 1e-4 m²
    tie = 1e-15
    return [
        Check(
            "Safe ES: every episode ends practically safe, b ≥ ~0.8 (paper: all Safe ES "
            "trajectories end with about 80 % beam or more)",
            bool((ss.h_end >= PRACTICAL_H).all()),
            f"{int((ss.h_end >= PRACTICAL_H).sum())}/{n} end with h ≥ −0.02, "
            f"{int((ss.h_end >= 0).sum())}/{n} with h ≥ 0; worst end b = {ss.b_end.min():.4f}",
        ),
        Check(
            "Safe ES: every unsafe start improves its safety (practical-safety theorem: h "
            "rises from an unsafe start)",
            bool((ss.h_end[unsafe0] > ss.h_start[unsafe0]).all()),
            f"{int((ss.h_end[unsafe0] > ss.h_start[unsafe0]).sum())}/{n_u} unsafe starts end "
            f"higher; {int((ss.h_end[unsafe0] >= 0).sum())}/{n_u} reach h ≥ 0"
            + (
                f" (start h from {ss.h_start[unsafe0].min():.3f})"
                if n_u
                else " (no unsafe start at this size)"
            ),
        ),
        Check(
            "Safe ES: safe starts stay practically safe all along (measured h ≥ −0.02 at "
            "every step, dither included)",
            bool((ss.h_min[safe0] >= PRACTICAL_H).all()),
            f"worst measured h over the run from the {int(safe0.sum())} safe starts: "
            f"{ss.h_min[safe0].min():.4f}",
        ),
        Check(
            "Classical ES: some episodes end unsafe (paper: 'various levels of safety')",
            bool((sc.h_end < 0).any()),
            f"{int((sc.h_end < 0).sum())}/{n} end with h < 0 ({int((sc.b_end < 0.7).sum())} "
            f"with b < 0.7); worst end b = {sc.b_end.min():.4f}",
        ),
        Check(
            "Classical ES: better median final error J than Safe ES (paper: 'better "
            "performance in general')",
            bool(np.median(sc.J_end) < np.median(ss.J_end)),
            f"median J end {np.median(sc.J_end):.3e} (classical) vs {np.median(ss.J_end):.3e} m² "
            f"(safe), start {np.median(ss.J_start):.3e}; per episode classical lower in "
            f"{int((dJ < -tie).sum())}, equal in {int((abs(dJ) <= tie).sum())} (the filter "
            f"never acted: identical runs), higher in {int((dJ > tie).sum())}",
        ),
        Check(
            "Classical ES drives safe starts into the unsafe region (the paper's arrows that "
            "cross b = 0.8 downwards)",
            bool((safe0 & (sc.h_end < 0)).any()),
            f"{int((safe0 & (sc.h_end < 0)).sum())} of {int(safe0.sum())} safe starts end "
            f"unsafe; of the {int((sc.h_end < 0).sum())} unsafe classical endings, "
            f"{int((unsafe0 & (sc.h_end < 0)).sum())} started unsafe and were not recovered: "
            f"in this surrogate Classical ES mostly fails to recover rather than leaves "
            f"the safe set",
        ),
    ]


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    """Parameters, the results table, the figure and notes on the surrogate."""
    size, seed, es = ctx.size, ctx.seed, data["es"]
    n = data["episodes"]
    n_u = data["start_unsafe"]
    n_active = data["safe"]["episodes_filter_active"]
    same = data["idle_max_diff"]
    table = data["table"]
    params = markdown_table(
        ["parameter", "value"],
        [
            ["plant", "`prad` (surrogate Line C, knobs θᵢ = Gᵢ/G₀ᵢ, G₀ = [4, −4, 3, −3] T/m)"],
            ["episodes × steps", f"{size.episodes} × {size.steps} (warm-up {es['warmup_steps']})"],
            ["starts", f"`random_starts`: θ₀ ∈ [0.8, 1.2]⁴ uniform, kept if b ≥ 0.2; seed {seed}"],
            ["dt, a, k, ω_f", f"{es['dt']} s, {es['a']}, {es['k']}, {es['omega_f']} rad/s"],
            ["ω", f"{', '.join(f'{w:g}' for w in es['omegas'])} rad/s"],
            ["c, M⁺", f"{es['c']}, {es['m_plus']:g} (Safe ES, closed-form filter)"],
            ["noise", "none (the paper's simulation)"],
        ],
    )
    return [
        ("Parameters", params + "\nSame starts and parameters for both algorithms (the paper's)."),
        (
            "Results",
            "Start and end values are the noise-free model at θ̂₀ and at the final θ̂ (no "
            "dither); run minima are over the measured h at θ = θ̂ + S of every step.\n\n" + table,
        ),
        (
            "Figure",
            "![episodes](prad_episodes.png)\n\nEach arrow is one episode, from its start to its "
            "end; the dashed line is h = 0 (b = 0.8), the shaded band the unsafe side. Both "
            "panels share the starts.",
        ),
        (
            "Notes on the surrogate",
            "The paper's text says Safe ES trajectories 'achieve approximately 20 % or better "
            "beam remaining'; with h = b − 0.80 this must mean 80 % (a loss of at most 20 %), "
            "which is what is checked here. The paper gives no counts, so the numbers above are "
            "the surrogate's own. "
            f"{n_u} of {n} starts begin unsafe. The safety filter acted at some step in "
            f"{n_active} of {n} episodes; in the other {n - n_active} Safe ES and Classical "
            "ES are the same run (largest difference in θ̂ over all their steps "
            f"{same:.1e}), so the two differ only where the constraint matters. "
            "Classical ES's unsafe endings "
            "come mostly from those: it follows −∇J and does not recover, while Safe ES "
            "climbs back to b ≈ 0.8 and then tunes along the boundary. The difference in J is "
            "small (the knobs move by a few percent in an episode): the paper's 'more red "
            "arrows on the left' shows here as a lower median, not as a separate cluster. "
            "Records: `safe.nc`, `classical.nc` (NetCDF, replayable with `cbf_tune.replay`); "
            "per-episode numbers: `episodes.csv`.",
        ),
    ]


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    """The arrows from start to end of every episode, one panel per algorithm."""
    title = (
        f"pRad: {ctx.size.episodes} random starts (±20 %, b ≥ 0.2), {ctx.size.steps} steps; "
        f"arrows from start to end"
    )
    yield "prad_episodes", _figure(data["stats"], title)

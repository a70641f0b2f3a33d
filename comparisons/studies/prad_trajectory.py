"""pRad: one episode, Safe ES against Classical ES along the way (paper, Figs.
``prad_error_beamre_summary`` and ``prad_safe_vs_classical``).

The episode is taken from the ``prad-episodes`` study's runs
(:mod:`cbf_tune.comparisons.studies.common.prad`: same size and seed; its records are reused
when they are in the sibling folder ``../prad-episodes``, else the runs are made here). It is
chosen by a fixed rule from those runs, so it depends only on the seed:

1. the first non-empty tier of candidates, in this order:

   * tier 1: the start is safe (h ≥ 0 at θ̂₀), Classical ES *ends* unsafe (h < 0 at its final
     θ̂), Safe ES stays practically safe at every step (measured h ≥ −0.02) and ends safe;
   * tier 2: as tier 1, but Classical ES only *goes* beyond the dither's reach into the unsafe
     set at some step (measured h < −0.02) instead of ending there;
   * tier 3: Classical ES ends unsafe and Safe ES ends safe (the start may be unsafe);
   * tier 4: every episode;

2. within the tier, the episode where Classical ES ends with the lowest h (the clearest
   contrast, as the paper chose one to illustrate), ties to the lowest index.

Figures: beam remaining b and error J against step (measured, θ = θ̂ + S), and the change of
each magnet's gradient, (θ̂ − θ̂₀)·G₀ in T/m. The same start is also run alone (one episode) to
check that batching does not change the trajectory, and Safe ES is run four times longer from
it to check the paper's remark that a longer run may reach near-perfect performance.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common import prad as ep
from cbf_tune.comparisons.study import Check, StudyContext, markdown_table, pyplot

from cbf_tune import RunResult, make_plant
from cbf_tune import run as run_config

__all__ = ["NAME", "TITLE", "checks", "choose_episode", "compute", "figures", "sections"]

log = logging.getLogger(__name__)

NAME = "prad-trajectory"
TITLE = "pRad Line C: one episode, Safe ES vs Classical ES (paper: b, J and magnet trajectories)"
#: The studies whose records this one reuses (run before it by ``reproduce``).
REUSES = (ep.EPISODES_STUDY,)

TIERS = (
    "start safe; Classical ES ends unsafe; Safe ES practically safe at every step, ends safe",
    "start safe; Classical ES below h = −0.02 at some step; Safe ES practically safe, ends safe",
    "Classical ES ends unsafe; Safe ES ends safe (the start may be unsafe)",
    "any episode (no episode of the tiers above)",
)
#: Length of the long Safe ES run, in multiples of the episode length (paper: "running the
#: simulation for longer than 2,500 steps may ... achieve near perfect performance").
LONG_FACTOR = 4
#: Batched vs single-episode run of the same start: the kernel is the same arithmetic per
#: episode, so anything above a few ulps of θ̂ ~ 1 would be a batching error.
BATCH_TOL = 1e-12


def choose_episode(safe: ep.EpisodeStats, classical: ep.EpisodeStats) -> tuple[int, int, list]:
    """The illustrated episode by the rule of the module docstring.

    Returns
    -------
    episode : int
    tier : int
        1-based index into :data:`TIERS`.
    counts : list of int
        Number of candidates in each tier.
    """
    P = ep.PRACTICAL_H
    start_safe = safe.h_start >= 0
    safe_ok = (safe.h_min >= P) & (safe.h_end >= 0)
    masks = [
        start_safe & (classical.h_end < 0) & safe_ok,
        start_safe & (classical.h_min < P) & safe_ok,
        (classical.h_end < 0) & (safe.h_end >= 0),
        np.ones_like(start_safe),
    ]
    counts = [int(m.sum()) for m in masks]
    for tier, m in enumerate(masks, start=1):
        if m.any():
            idx = np.flatnonzero(m)
            best = idx[np.argmin(classical.h_end[idx])]
            return int(best), tier, counts
    raise AssertionError("tier 4 contains every episode")  # pragma: no cover (unreachable)


def _episode(plant, rec: RunResult, b: int) -> dict[str, np.ndarray]:
    """Episode b of a record, plus the model's J and b at θ̂ (no dither) at every step."""
    J_hat, h_hat, _ = plant.values(rec.theta_hat[:, b])
    return {
        "J_hat": np.asarray(J_hat, dtype=float),
        "b_hat": np.asarray(h_hat, dtype=float)[:, 0] + 0.8,
        "theta_hat": rec.theta_hat[:, b],
        "J": rec.J[:, b],
        "h": rec.h[:, b, 0],
        "b": rec.signals["b"][:, b],
        "active": rec.safety_active[:, b],
    }


def compute(ctx: StudyContext) -> dict[str, Any]:
    """Choose the episode; run its start alone (batching) and Safe ES longer from it."""
    reduced, seed = ctx.reduced, ctx.seed
    size = ep.study_size(reduced)
    with ctx.timed("episode runs (loaded or run)"):
        records, sources = ep.episode_records(
            ctx.sibling(ep.EPISODES_STUDY), reduced=reduced, seed=seed
        )
    ctx.sources.update(sources)
    plant = make_plant("prad")
    stats = {a: ep.episode_stats(plant, r) for a, r in records.items()}
    b, tier, counts = choose_episode(stats["safe"], stats["classical"])
    log.info("episode %d (tier %d; candidates per tier %s)", b, tier, counts)
    data = {a: _episode(plant, r, b) for a, r in records.items()}
    start = records["safe"].theta_hat[0, b]
    warmup = int(plant.es_defaults["warmup_steps"])

    # the same start alone: batching must not change the trajectory
    batch_diff = 0.0
    with ctx.timed("the start alone (both algorithms)"):
        for algo in ep.ALGOS:
            cfg = replace(
                ep.episode_config(algo, reduced=reduced, seed=seed),
                episodes=1,
                start="default",
                theta0=start.tolist(),
            )
            single = run_config(cfg, progress=False)
            batch_diff = max(
                batch_diff,
                float(np.abs(single.theta_hat[:, 0] - data[algo]["theta_hat"]).max()),
            )
    # Safe ES from the same start, longer
    factor = 2 if reduced else LONG_FACTOR
    cfg = replace(
        ep.episode_config("safe", reduced=reduced, seed=seed),
        episodes=1,
        start="default",
        theta0=start.tolist(),
        steps=factor * size.steps,
    )
    with ctx.timed(f"Safe ES, {cfg.steps} steps"):
        long = run_config(cfg, progress=False)
    J_long, h_long, _ = plant.values(long.theta_hat_final[0])
    with ctx.timed("IPOPT"):
        opt = plant.optimum(start, constrained=True)

    ends = {
        algo: {"J_end": float(stats[algo].J_end[b]), "h_end": float(stats[algo].h_end[b])}
        for algo in ep.ALGOS
    }
    return {
        "episode": b,
        "tier": tier,
        "tier_counts": counts,
        "J_start": float(stats["safe"].J_start[b]),
        "h_start": float(stats["safe"].h_start[b]),
        "batch_diff": batch_diff,
        "J_long": float(J_long),
        "h_long": float(np.asarray(h_long)[0]),
        "h_long_min": float(long.h.min()),
        "long_steps": cfg.steps,
        "long_factor": factor,
        **{f"{a}_{k}": v for a, e in ends.items() for k, v in e.items()},
        "safe_h_min": float(data["safe"]["h"].min()),
        "classical_h_min": float(data["classical"]["h"].min()),
        "records": records,
        "stats": stats,
        "trajectories": data,
        "start": start,
        "plant": plant,
        "warmup": warmup,
        "optimum": opt,
    }


def checks(d: dict[str, Any], ctx: StudyContext) -> list[Check]:
    """The paper's contrast in this episode, the longer run, and batching."""
    data, b, tier, counts = d["trajectories"], d["episode"], d["tier"], d["tier_counts"]
    J0, J_long, long_hmin, opt = d["J_start"], d["J_long"], d["h_long_min"], d["optimum"]
    J_safe, J_cl = d["safe_J_end"], d["classical_J_end"]
    return [
        Check(
            "The paper's situation occurs: an episode where Classical ES goes unsafe and Safe "
            "ES does not (tier 1 or 2)",
            tier <= 2,
            f"candidates per tier {counts}; chosen episode {b} from tier {tier}",
        ),
        Check(
            "Classical ES reaches a lower error J than Safe ES in this episode (unsafe 'in "
            "favor of better performance')",
            J_cl < J_safe,
            f"J end {J_cl:.3e} (classical) vs {J_safe:.3e} m² (safe), start {J0:.3e}",
        ),
        Check(
            "Safe ES still improves the spot while keeping b ≥ ~0.8 ('good performance ... "
            "while keeping the system safe')",
            J_safe < J0 and d["safe_h_min"] >= ep.PRACTICAL_H,
            f"J {J0:.3e} → {J_safe:.3e} m² ({100 * (1 - J_safe / J0):.0f} % lower); "
            f"min measured b {float(data['safe']['b'].min()):.4f}",
        ),
        Check(
            f"Safe ES run {d['long_factor']}× longer lowers J further and stays practically "
            "safe (paper: a longer run 'may ultimately achieve near perfect performance')",
            J_long < J_safe and long_hmin >= ep.PRACTICAL_H,
            f"after {d['long_steps']} steps J = {J_long:.3e} m² (vs {J_safe:.3e} after "
            f"{ep.study_size(ctx.reduced).steps}), b = {d['h_long'] + 0.8:.4f}, min measured b "
            f"{long_hmin + 0.8:.4f}; IPOPT's constrained optimum from this start: "
            f"J = {opt.J:.1e} m², b = {float(opt.h[0]) + 0.8:.4f}",
        ),
        Check(
            "The batched episode is the same trajectory as the start run alone",
            d["batch_diff"] <= BATCH_TOL,
            f"largest difference in θ̂ between the batched and the single-episode run: "
            f"{d['batch_diff']:.1e} "
            f"(tolerance {BATCH_TOL:g})",
        ),
    ]


def sections(d: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    """The rule and the chosen episode, the results table, notes, figures, the longer run."""
    size = ep.study_size(ctx.reduced)
    stats, data, records, plant = d["stats"], d["trajectories"], d["records"], d["plant"]
    b, tier, counts, start, opt = (
        d["episode"],
        d["tier"],
        d["tier_counts"],
        d["start"],
        d["optimum"],
    )
    rows = []
    scale = np.array([k.scale for k in plant.knobs])
    for algo in ep.ALGOS:
        s, tr = stats[algo], data[algo]
        unsafe_steps = np.flatnonzero(tr["h"] < 0)
        dG = (records[algo].theta_hat_final[b] - start) * scale
        rows.append(
            [
                ep.LABELS[algo],
                f"{s.J_end[b]:.3e}",
                f"{s.b_end[b]:.4f}",
                f"{float(tr['b'].min()):.4f}",
                f"{float(tr['b_hat'].min()):.4f}",
                int((tr["h"] < 0).sum()),
                "—" if unsafe_steps.size == 0 else int(unsafe_steps[0]),
                int(tr["active"].sum()),
                ", ".join(f"{x * 1e3:+.1f}" for x in dG),
            ]
        )
    table = markdown_table(
        [
            "",
            "J end [m²]",
            "b end",
            "min b (measured)",
            "min b at θ̂ (model)",
            "steps with measured b < 0.8",
            "first such step",
            "steps filter active",
            "ΔG at the end, AQM1, AQM2, XQM3, XQM4 [mT/m]",
        ],
        rows,
    )
    J0, h0 = d["J_start"], d["h_start"]
    G0 = start * scale
    tier_rows = [[i + 1, TIERS[i], counts[i]] for i in range(len(TIERS))]
    safe_start = stats["safe"].h_start >= 0
    n_s2u = int((safe_start & (stats["classical"].h_end < 0)).sum())
    bc, bs = float(data["classical"]["b_hat"].min()), float(data["safe"]["b_hat"].min())
    notes = (
        f"Classical ES ended {n_s2u} of {int(safe_start.sum())} safe starts unsafe. In the "
        f"chosen episode its b at θ̂ falls to {bc:.4f}, Safe ES's to {bs:.4f}"
        + (
            ": the excursion is shallow (within 0.02 of the boundary), unlike the paper's figure."
            if bc >= 0.8 + ep.PRACTICAL_H
            else "."
        )
        + f" The surrogate's strong contrast is from unsafe starts "
        f"({int((~safe_start).sum())} of {size.episodes}): Safe ES recovers to b ≈ 0.8 and "
        "Classical ES does not (study `prad-episodes`)."
    )
    sources = "; ".join(f"{ep.LABELS[a]} {ctx.sources[f]}" for a, f in ep.RECORD_FILES.items())
    return [
        (
            "Episode",
            f"Chosen from the {size.episodes} episodes of `prad-episodes` (seed {ctx.seed}; "
            f"records: {sources}) by the rule: the first "
            "non-empty tier below, and in it the episode where Classical ES ends with the "
            "lowest h (the clearest contrast; ties to the lowest index).\n\n"
            + markdown_table(["tier", "rule", "candidates"], tier_rows)
            + f"\nEpisode **{b}** (tier {tier}). Start: G = "
            f"[{', '.join(f'{g:+.3f}' for g in G0)}] T/m (θ̂₀ = "
            f"[{', '.join(f'{t:.4f}' for t in start)}]), J = {J0:.3e} m², b = {h0 + 0.8:.4f}. "
            f"Parameters: the plant's `es_defaults` (the paper's), {size.steps} steps, "
            f"warm-up {d['warmup']}.",
        ),
        (
            "Results",
            "End values from the model at the final θ̂ (no dither); min b and the step counts "
            "from the measured b at θ = θ̂ + S.\n\n" + table,
        ),
        ("What the surrogate shows", notes),
        ("Beam remaining and error", "![b and J](prad_trajectory_b_J.png)"),
        ("Magnet changes", "![magnets](prad_trajectory_magnets.png)"),
        (
            "Longer run",
            f"Safe ES from the same start for {d['long_steps']} steps: J = {d['J_long']:.3e} "
            f"m², b = {d['h_long'] + 0.8:.4f} at the end, lowest measured b "
            f"{d['h_long_min'] + 0.8:.4f}. IPOPT (constrained, from the start) finds "
            f"J = {opt.J:.2e} m² with b = {float(opt.h[0]) + 0.8:.4f} ({opt.status}): in this "
            "surrogate the safe optimum is an exact spot, so the error Safe ES leaves after an "
            "episode is not a limit of the safe set; the longer run gets closer along the "
            "boundary.",
        ),
    ]


def figures(d: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    """b and J against step (measured and at θ̂), and the change of each magnet's gradient."""
    data, plant, warmup, episode = d["trajectories"], d["plant"], d["warmup"], d["episode"]
    plt = pyplot()
    steps = np.arange(data["safe"]["J"].shape[0])
    # --- b and J against step: measured (with the dither) thin, the model at θ̂ thick
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.4), sharex=True)
    bvals = np.concatenate([d["b"] for d in data.values()])
    lo, hi = float(bvals.min()) - 0.01, float(bvals.max()) + 0.03
    ax1.axhspan(lo, 0.8, color="#d62728", alpha=0.08, lw=0)
    ax1.axhline(0.8, color="k", lw=1.0, ls="--")
    ax1.text(steps[0], lo + 0.002, " unsafe (b < 0.8)", ha="left", va="bottom", fontsize=8,
             color="#d62728")  # fmt: skip
    for ax in (ax1, ax2):
        ax.axvspan(0, warmup, color="0.85", alpha=0.5, lw=0)
    for algo, d in data.items():
        c = ep.COLORS[algo]
        ax1.plot(steps, d["b"], color=c, lw=0.7, alpha=0.45)
        ax1.plot(steps, d["b_hat"], color=c, lw=1.6, label=f"{ep.LABELS[algo]}, at θ̂")
        ax2.plot(steps, d["J"], color=c, lw=0.7, alpha=0.45)
        ax2.plot(steps, d["J_hat"], color=c, lw=1.6, label=f"{ep.LABELS[algo]}, at θ̂")
    for ax in (ax1, ax2):
        ax.plot([], [], color="0.4", lw=0.7, alpha=0.6, label="measured at θ̂ + S")
    ax1.set_ylim(lo, hi)
    ax1.set_ylabel("beam remaining b  [1]")
    ax1.legend(loc="upper right", fontsize=8, ncol=3)
    ax1.grid(alpha=0.3)
    ax1.set_title(f"episode {episode} (grey band: warm-up, k = 0)")
    ax2.set_yscale("log")
    ax2.set_ylabel("error J  [m²]")
    ax2.set_xlabel("step (dt = 12 ms)")
    ax2.legend(loc="lower left", fontsize=8)
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    yield "prad_trajectory_b_J", fig
    # --- magnet changes in T/m
    fig, axes = plt.subplots(2, 2, figsize=(9, 5.8), sharex=True)
    for j, (ax, knob) in enumerate(zip(axes.ravel(), plant.knobs)):
        for algo, d in data.items():
            dG = (d["theta_hat"][:, j] - d["theta_hat"][0, j]) * knob.scale
            ax.plot(steps, dG * 1e3, color=ep.COLORS[algo], lw=1.2, label=ep.LABELS[algo])
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.axvspan(0, warmup, color="0.85", alpha=0.5, lw=0)
        g0 = data["safe"]["theta_hat"][0, j] * knob.scale
        ax.set_title(f"{knob.name} (G at start {g0:+.3f} T/m)", fontsize=10)
        if j % 2 == 0:
            ax.set_ylabel("ΔG = (θ̂ − θ̂₀)·G₀  [mT/m]")
        ax.grid(alpha=0.3)
        if j >= 2:
            ax.set_xlabel("step")
    axes[0, 0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"episode {episode}: change in magnet strength, Safe ES vs Classical ES")
    fig.tight_layout()
    yield "prad_trajectory_magnets", fig

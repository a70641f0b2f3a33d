"""The filters study's report: the setting, both agreement tables, the uncapped QP, part 2."""

from __future__ import annotations

from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.prad import PRACTICAL_H, Size, study_size
from cbf_tune.comparisons.study import StudyContext, markdown_table

from cbf_tune.filters import available_solvers

from .agreement import M_PLUS, C, agreement_table
from .constraints import RATE_T_PER_M, WINDOW

__all__ = ["BEFORE_ISSUE_15", "sections"]

#: This study before issue 15 (main at c2f89de: DAQP in part 2, no batched or block-OSQP
#: rows, every backend's timed single calls solved again) against this code (with main
#: merged in), both ``cbf-tune reproduce filters --out OUT`` started at the same time on
#: this 2-core shared machine (2026-12-15 03:42 UTC, load average about 5, records of
#: ``prad-episodes`` reused): wall clock and CPU time (user + sys) of the process [s].
BEFORE_ISSUE_15 = {
    "before: wall": 250.2,
    "before: CPU": 69.5,
    "after: wall": 226.5,
    "after: CPU": 56.1,
}


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    """Setting, visited and random states, why the uncapped QP differs, (a) and (b)."""
    size, seed, esz = ctx.size, ctx.seed, study_size(ctx.reduced)
    rows_v, rows_r, info_v, info_r = data["rows_v"], data["rows_r"], data["visited"], data["random"]
    rec_diff, two, pb = data["recorded_vs_closed_form"], data["two"], data["bounds"]
    solvers = available_solvers()
    return [
        (
            "Setting",
            f"c = {C:g}, M⁺ = {M_PLUS:g} (the paper's). Visited states: the `prad-episodes` Safe "
            f"ES run, {esz.episodes} episodes × {esz.steps} steps, every step after the warm-up "
            f"({ctx.sources['safe.nc']}). Random states: `random_states(4, {size.random_states}, "
            f"rng={seed})`. Installed qpsolvers backends: {', '.join(solvers)}. A state "
            "'needs a correction' where r = G_JᵀG_h − c·η_h > 0 (the closed form's v ≠ 0); "
            "elsewhere every filter returns v = 0 without a solver call (exact). The in-loop "
            "paths (the batched exact solver, QPFilter's default; block-diagonal OSQP; the "
            "fast osqp/daqp) and the uncapped QP see every visited state; each slower backend "
            "every state "
            f"needing none plus a seeded subsample of {size.slow_active} of those needing one "
            "(tiny ‖G_h‖ first; there were none among the visited states needing a "
            "correction). Solves go in batches of "
            f"{esz.episodes} states, as the {esz.episodes} episodes would in the loop.\n\n"
            "Tolerances (from `tests/test_filters.py`): a state differs when "
            "‖v_QP − v_closed‖∞ > 1e-8·(1 + ‖v_closed‖∞); for Clarabel (qpsolvers and cvxpy) and "
            "HiGHS the floor is 1e-6: an interior-point gap tolerance on ‖v‖² ≈ 1e-17 bounds v "
            "only to about its square root (measured 3e-7, tighter settings stop with "
            "AlmostSolved), and HiGHS's QP stops with optimality errors up to ~1e-7 whatever its "
            "tolerance settings. 'Relaxed or held': the backend returned no verified solution; "
            "the filter's policy then solved the slack problem or held θ̂ (never the nominal "
            "step), and the state is left out of the differences.",
        ),
        (
            "Visited pRad states",
            f"{info_v['states']} states, {info_v['active']} needing a correction, "
            f"{info_v['tiny']} with ‖G_h‖² < 1/M⁺ ({info_v['tiny_active']} of them needing a "
            f"correction). Closed form: {info_v['cf_call_us']:.0f} µs per call on one state, "
            f"{info_v['cf_batch_us']:.2f} µs per state batched. The in-loop closed form's "
            f"recorded corrections equal ClosedFormFilter's to {rec_diff:.1e}.\n\n"
            + agreement_table(rows_v),
        ),
        (
            "Random states",
            f"{info_r['states']} states, {info_r['active']} needing a correction, "
            f"{info_r['tiny']} with ‖G_h‖² < 1/M⁺ ({info_r['tiny_active']} needing a "
            f"correction), ‖v‖∞ up to {info_r['v_max']:.2g}.\n\n" + agreement_table(rows_r),
        ),
        (
            "Why the uncapped QP differs",
            "QP1–QP2 verbatim has the solution r·G_h/‖G_h‖²; the closed form caps the gain at M⁺, "
            "giving M⁺·r·G_h where ‖G_h‖² < 1/M⁺. Both agree wherever ‖G_h‖² ≥ 1/M⁺ and the "
            "uncapped v is larger by 1/(M⁺‖G_h‖²) below: it grows without bound as the gradient "
            "estimate vanishes, which is what the cap is for (where ‖G_h‖ is tiny the estimate "
            "is mostly noise or dither). On the visited pRad states the question does not "
            f"arise: none of the {info_v['tiny']} states with ‖G_h‖² < 1/M⁺ needed a correction. "
            f"Their η_h ≥ {info_v['tiny_eta_min']:.3f} (b ≥ {info_v['tiny_eta_min'] + 0.8:.3f}: "
            "the beam inside the pipe, where only the small halo loss varies), while the filter "
            f"acted only where η_h ≤ {info_v['active_eta_max']:.3f}.\n\n"
            "![agreement](filters_agreement.png)\n\n![M⁺ cap](filters_mplus.png)",
        ),
        (
            "(a) Two constraints: the teaching plant",
            _two_text(two) + "\n\n![two constraints](filters_two_constraints.png)",
        ),
        (
            "(b) pRad with magnet bounds and a rate limit",
            _bounds_text(pb, esz) + "\n\n![pRad bounds](filters_prad_bounds.png)",
        ),
        ("Time against the study before issue 15", _before_text(ctx)),
    ]


def _before_text(ctx: StudyContext) -> str:
    b = BEFORE_ISSUE_15
    return (
        f"This run: {ctx.elapsed_s:.1f} s (wall clock, the Run time section). Measured side by "
        "side at full size (both studies started at the same time on this shared 2-core "
        "machine, `BEFORE_ISSUE_15` in `comparisons/studies/filters/report.py`): before "
        f"issue 15 (DAQP in part 2, no batched or block-OSQP rows) {b['before: wall']:.1f} s "
        f"wall, {b['before: CPU']:.1f} s CPU; with the batched solver and two more in-loop "
        f"backends checked on every state {b['after: wall']:.1f} s wall, "
        f"{b['after: CPU']:.1f} s CPU ({b['after: CPU'] / b['before: CPU'] - 1:+.0%} CPU). "
        "Wall-clock times on this machine vary by a factor of three with the other jobs; "
        "CPU time varies less."
    )


def _two_text(two: dict[str, Any]) -> str:
    p = two["params"]
    safe = two["safe"]
    rows = [
        ["dt", f"{p.dt} s", "ω·dt = 0.5, 0.7: 9 or more samples per dither period"],
        ["ω", "50, 70 rad/s", "distinct, no common low harmonics"],
        [
            "ω_f",
            f"{p.omega_f} rad/s",
            "a tenth of ω (the paper allows a smaller ω_f for smoothing): the 2ω ripple of "
            "the demodulated gradients is cut to ~ω_f/(2ω) ≈ 5 %; with ω_f = 20 the filter "
            "switched on and off from step to step on that ripple",
        ],
        [
            "a",
            f"{p.a}",
            "J swings by a·‖∇J‖ ≈ 0.3 to 0.8, well visible; the dither moves hⱼ by up to "
            f"a·‖nⱼ‖₁ = {two['dither_reach'][0]:.2f}, {two['dither_reach'][1]:.2f}",
        ],
        [
            "k",
            f"{p.k:g}",
            "kω_f = 0.05 /s: θ̂ moves at kω_f·‖∇J‖ ≤ 0.8 /s, a third of the dither's speed "
            "a·ω = 2.5 /s, so the estimates are not swamped by the drift of J and h "
            "(with kω_f = 0.5 /s the gradient estimate broke down and θ̂ ran off)",
        ],
        [
            "c",
            f"{p.c:g}",
            "h may fall at most at rate c·kω_f = 0.25 /s: the corner is approached in tens "
            "of seconds (c = 1: five times slower)",
        ],
        ["M⁺", f"{p.m_plus:g}", "the paper's"],
        ["warm-up", f"{two['warmup']} steps", "3 periods of the slowest dither (paper: 1–3)"],
        [
            "filter",
            "QPFilter() (the batched exact solver), both rows",
            "the closed form takes one row only",
        ],
    ]
    hh, hm = two["h_hat_min"], two["h_meas_min"]
    bq = two["bind_quarters"]
    return (
        "The plant's `es_defaults` is empty, so the parameters are chosen here:\n\n"
        + markdown_table(["parameter", "value", "why"], rows)
        + f"\nStart θ̂₀ = (−2, −3) (h = 10, 6). Safe ES ends at θ̂ = "
        f"({safe.theta_hat_final[0, 0]:.4f}, {safe.theta_hat_final[0, 1]:.4f}), "
        f"‖θ̂ − (1, 1)‖ = {two['dist'][-1]:.1e}, J = {two['J_end']:.4f} (J* = "
        f"{two['J_star']:.2f}). Lowest h at θ̂: h₁ = {hh[0]:.1e}, h₂ = {hh[1]:.1e}; lowest "
        f"measured h (θ = θ̂ + S): {hm[0]:.3f}, {hm[1]:.3f}, the dither's reach at the corner, "
        "where h(θ̂) = 0: with a barrier exactly at the optimum the measured h must dip by "
        "O(a), which is the paper's 'practical' safety; a margin in h of a·‖nⱼ‖₁ would make it "
        "exact. Fraction of the steps in which each QP row binds (holds with equality), by "
        "quarter of the adapting steps:\n\n"
        + markdown_table(
            ["quarter", "row h₁", "row h₂", "both"],
            [[i + 1, *(f"{100 * x:.0f} %" for x in q)] for i, q in enumerate(two["bind_quarters"])],
        )
        + f"\nIn the first quarter row h{1 + int(bq[0, 1] > bq[0, 0])} binds more often; in "
        f"the last both bind in {100 * bq[-1, 2]:.0f} % of the steps: the corner is held by "
        "two active rows at once, which a one-row filter cannot do. "
        f"Safe ES run: {two['time_s']:.2f} s "
        f"for {safe.n_steps} steps. Classical ES from the same start heads for the unsafe goal "
        f"g = (2, 3.5) (ends at ({two['classical'].theta_hat_final[0, 0]:.2f}, "
        f"{two['classical'].theta_hat_final[0, 1]:.2f}), stop: {two['classical'].stop_reason})."
    )


def _bounds_text(pb: dict[str, Any], esz: Size) -> str:
    sb, su = pb["stats"], pb["stats_u"]
    ms = ", ".join(f"{m:.2e}" for m in pb["max_step"])
    rows = [
        ["end with h ≥ 0", int((su.h_end >= 0).sum()), int((sb.h_end >= 0).sum())],
        [
            "end with h ≥ −0.02",
            int((su.h_end >= PRACTICAL_H).sum()),
            int((sb.h_end >= PRACTICAL_H).sum()),
        ],
        ["worst h at the end", f"{su.h_end.min():.4f}", f"{sb.h_end.min():.4f}"],
        ["worst measured h over the run", f"{su.h_min.min():.4f}", f"{sb.h_min.min():.4f}"],
        [
            "episode-steps with measured h < 0",
            int(su.steps_unsafe.sum()),
            int(sb.steps_unsafe.sum()),
        ],
        [
            "median J end [m²]",
            f"{np.median(su.J_end):.3e}",
            f"{np.median(sb.J_end):.3e}",
        ],
        ["episodes leaving [0.8, 1.2] / at a bound", pb["u_outside"], pb["episodes_at_bound"]],
        [
            "episode-steps over the rate limit / at it",
            pb["u_rate_exceed_steps"],
            pb["rate_bound_steps"],
        ],
        ["relaxed / held filter steps", "—", f"{pb['relaxed']} / {pb['held']}"],
    ]
    return (
        "A second *measured* safety metric for pRad (e.g. a spot-size or loss-at-a-monitor "
        "limit) needs a plant option that `PRadPlant` does not have (its h has one row; an "
        "option such as `spot_limit=σ_max [m]` adding the rows 1 − σx/σ_max and 1 − σy/σ_max "
        "would do), so this part uses what needs no plant change: hard rows of the QP. "
        "Bounds: θ̂ in the "
        f"window [{WINDOW[0]}, {WINDOW[1]}] of the random starts (the dithered setting may "
        "exceed it by a = 0.005); rate limit: at most "
        f"{RATE_T_PER_M * 1e3:g} mT/m per 12 ms step on each quad ({RATE_T_PER_M / 0.012:.3f} "
        f"T/m/s; max_step = {ms} in knob units). "
        f"Same {esz.episodes} starts and paper parameters as `prad-episodes`, "
        f"`QPFilter(lower=, upper=, max_step=)` (the batched exact solver), {esz.steps} steps "
        f"({pb['time_s']:.1f} s). Record: `prad_bounds_safe.nc`.\n\n"
        + markdown_table(["", "Safe ES (closed form)", "Safe ES + bounds + rate limit (QP)"], rows)
        + "\nWhere the CBF row asks for a faster recovery than the rate limit allows, the QP "
        "is infeasible; the filter then solves the slack problem (rate limit and bounds hard, "
        "the CBF row relaxed by the least amount), so unsafe starts recover more slowly but "
        "still recover."
    )

"""Safety filters: the paper's closed form against every QP backend, and what only a QP can do.

Part 1, agreement. The paper's closed form (eq. sf_term_exact with the M⁺ cap of eq. th_dyn)
is the solution of the CBF-QP QP1–QP2 wherever ‖G_h‖² ≥ 1/M⁺. It is compared with the QP
solved by the batched exact solver (``QPFilter()``, the default), one block-diagonal OSQP
problem (``QPFilter("osqp-block")``), the per-episode fast paths (``QPFilter("osqp")``,
``QPFilter("daqp")``), every installed qpsolvers backend (``QPFilter(s, fast=False)``),
cvxpy (``CvxpyFilter``, Clarabel), and QP1–QP2 verbatim without the cap
(``QPFilter("daqp", m_plus_cap=False)``), on two sets of filter states (G_J, G_h, η_h):

* every state the filter saw in the ``prad-episodes`` Safe ES run (every step after warm-up of
  every episode; its record is reused from ``../prad-episodes`` when present, else the run is
  made here through :func:`cbf_tune.comparisons.studies.common.prad.episode_records`);
* random states (:func:`cbf_tune.filters.random_states`: gradients over six decades, 15 % with
  ‖G_h‖² < 1/M⁺, about half needing a correction).

The in-loop paths (batched, osqp-block, the fast osqp/daqp) see every visited state; the
slower backends see every state that needs no correction (no solver call: v = 0 is exact
there) plus a seeded subsample of the states that do. All backends see every random state.
A backend without warm starts solves the timed states (one call each, for the µs column)
only once: those calls are its solutions there (the same as in a batch).

Part 2 runs with QPFilter's default, the batched exact solver.

Part 2, several constraints. (a) The ``two_constraints`` teaching plant (two linear walls whose
corner (1, 1) is the constrained optimum) with Safe ES and a QP filter; the closed form cannot
take two rows. (b) The pRad plant with hard magnet bounds and a slew-rate limit as rows of the
QP, over the ``prad-episodes`` starts.

Modules: :mod:`.agreement` (part 1), :mod:`.constraints` (part 2), :mod:`.plots`,
:mod:`.report`; this one computes and checks.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.prad import (
    EPISODES_STUDY,
    PRACTICAL_H,
    episode_records,
    study_size,
)
from cbf_tune.comparisons.study import Check, StudyContext

from cbf_tune.filters import ClosedFormFilter, FilterStatus, random_states

from .agreement import (
    IPM_FLOOR,
    M_PLUS,
    Backend,
    BackendRow,
    C,
    States,
    backends,
    compare,
    row_dict,
    visited_states,
)
from .constraints import RATE_T_PER_M, WINDOW, prad_bounds, two_constraints
from .plots import figures
from .report import sections

__all__ = [
    "FULL",
    "IPM_FLOOR",
    "NAME",
    "REDUCED",
    "TITLE",
    "WINDOW",
    "Backend",
    "BackendRow",
    "Size",
    "States",
    "checks",
    "compare",
    "compute",
    "figures",
    "sections",
]

log = logging.getLogger(__name__)

NAME = "filters"
TITLE = "Safety filter: the paper's closed form against every QP backend, and several constraints"
#: The studies whose records this one reuses (run before it by ``reproduce``).
REUSES = (EPISODES_STUDY,)


@dataclass(frozen=True)
class Size:
    """Sizes of the study (see the module docstring)."""

    random_states: int  #: number of random states
    slow_active: int  #: visited states needing a correction, per slow backend
    timing: int  #: states timed one call each, per backend
    two_steps: int  #: steps of the two-constraint run


FULL = Size(random_states=2000, slow_active=1500, timing=300, two_steps=4000)
REDUCED = Size(random_states=300, slow_active=150, timing=60, two_steps=4000)


def compute(ctx: StudyContext) -> dict[str, Any]:
    """Part 1 (closed form vs every backend on two state sets) and part 2 (several rows).

    Saves ``prad_bounds_safe.nc`` (the pRad run with bounds and a rate limit).
    """
    size, seed, reduced = ctx.size, ctx.seed, ctx.reduced
    esz = study_size(reduced)
    with ctx.timed("episode record (loaded or run)"):
        recs, sources = episode_records(
            ctx.sibling(EPISODES_STUDY), reduced=reduced, seed=seed, algos=("safe",)
        )
    ctx.sources.update(sources)
    rec = recs["safe"]
    sv = visited_states(rec)
    G_J, G_h, eta = random_states(4, size.random_states, rng=seed)
    sr = States(G_J, G_h[:, None, :], eta[:, None])
    bks = backends()
    rng = np.random.default_rng(seed + 1)
    with ctx.timed("visited states"):
        info_v, rows_v = compare(
            sv, bks, slow_active=size.slow_active, timing=size.timing, chunk=esz.episodes, rng=rng
        )
    with ctx.timed("random states"):
        info_r, rows_r = compare(
            sr, bks, slow_active=None, timing=size.timing, chunk=esz.episodes, rng=rng
        )
    # cross-check of the in-loop filter: the recorded corrections are the closed form's
    mask = rec.filter_status != FilterStatus.WARMUP
    v_rec = rec.correction[mask]
    v_cf = ClosedFormFilter(m_plus=M_PLUS).solve(sv.G_J, sv.G_h, sv.eta_h, C, m_plus=M_PLUS).v
    rec_diff = float(np.abs(v_rec - v_cf).max(initial=0.0))
    with ctx.timed("two-constraint runs"):
        two = two_constraints(size.two_steps)
    with ctx.timed("pRad with bounds"):
        pb = prad_bounds(reduced, seed, rec)
    pb["record"].save(ctx.out / "prad_bounds_safe.nc")
    sb = pb["stats"]
    return {
        "visited": info_v,
        "random": info_r,
        "rows_visited": {r.label: row_dict(r) for r in rows_v},
        "rows_random": {r.label: row_dict(r) for r in rows_r},
        "recorded_vs_closed_form": rec_diff,
        "two_h_hat_min": two["h_hat_min"].tolist(),
        "two_h_meas_min": two["h_meas_min"].tolist(),
        "two_dist_end": float(two["dist"][-1]),
        "two_both_bind_tail": two["both_bind_tail"],
        "bounds_theta_range": (pb["theta_min"], pb["theta_max"]),
        "bounds_rate_ratio_max": pb["ratio_max"],
        "bounds_h_end_min": float(sb.h_end.min()),
        "bounds_relaxed": pb["relaxed"],
        "bounds_held": pb["held"],
        "backends": bks,
        "rows_v": rows_v,
        "rows_r": rows_r,
        "visited_states": sv,
        "random_states": sr,
        "two": two,
        "bounds": pb,
    }


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    """Agreement of every capped backend; the in-loop closed form; the uncapped QP; part 2."""
    bks, rows_v, rows_r = data["backends"], data["rows_v"], data["rows_r"]
    info_v, info_r, rec_diff = data["visited"], data["random"], data["recorded_vs_closed_form"]
    two, pb, size = data["two"], data["bounds"], ctx.size
    esz = study_size(ctx.reduced)
    capped = [b.label for b in bks if b.capped]
    unc = rows_v[-1].label if not bks[-1].capped else None

    def worst(rows: list[BackendRow]) -> tuple[str, float]:
        r = max((x for x in rows if x.label in capped), key=lambda x: x.max_diff_regular)
        return r.label, r.max_diff_regular

    bad_v = [r.label for r in rows_v if r.label in capped and r.differ_regular]
    bad_r = [r.label for r in rows_r if r.label in capped and r.differ_regular + r.differ_tiny]
    fail_v = {r.label: r.relaxed_or_held for r in rows_v if r.label in capped and r.relaxed_or_held}
    fail_r = {r.label: r.relaxed_or_held for r in rows_r if r.label in capped and r.relaxed_or_held}
    wl_v, wd_v = worst(rows_v)
    wl_r, wd_r = worst(rows_r)
    # HiGHS may return no solution where the row is barely active (r̂ ≲ 1e-4, objective
    # ~1e-9; tests/test_filters.py): reported and handled by the policy, never a silent wrong v.
    # Any other backend failing is a finding.
    may_fail = {"qp:highs (qpsolvers)"}
    checks = [
        Check(
            "Every QP backend with the M⁺ cap agrees with the closed form on every visited pRad "
            "state where it returns a solution (1e-8·(1+‖v‖∞); Clarabel and HiGHS to their 1e-6 "
            "floor), and only HiGHS reports failures",
            not bad_v and set(fail_v) <= may_fail,
            f"largest difference {wd_v:.1e} ({wl_v}); over {info_v['states']} states, "
            f"{info_v['active']} needing a correction"
            + (f"; beyond tolerance: {', '.join(bad_v)}" if bad_v else "")
            + (
                f"; backends reporting a failure (handled: slack, then hold): {fail_v}"
                if fail_v
                else ""
            ),
        ),
        Check(
            "... and on random states over six decades, including ‖G_h‖² < 1/M⁺",
            not bad_r and set(fail_r) <= may_fail,
            f"largest difference on regular states {wd_r:.1e} ({wl_r}); "
            f"{info_r['tiny_active']} tiny states needing a correction; largest there "
            f"{max(r.max_diff_tiny for r in rows_r if r.label in capped):.1e}"
            + (f"; beyond tolerance: {', '.join(bad_r)}" if bad_r else "")
            + (
                f"; backends reporting a failure (handled: slack, then hold): {fail_r}"
                if fail_r
                else ""
            ),
        ),
        Check(
            "The in-loop closed form (CasADi step kernel) gave the same corrections as "
            "ClosedFormFilter on every visited state",
            rec_diff <= 1e-12,
            f"largest difference {rec_diff:.1e} (tolerance 1e-12: same formula, rounding of "
            f"‖v‖ ≤ {info_v['v_max']:.2g})",
        ),
    ]
    if unc is not None:
        ru, rr = rows_v[-1], rows_r[-1]
        checks.append(
            Check(
                "QP1–QP2 verbatim (no M⁺ cap) departs from the capped closed form only where "
                "‖G_h‖² < 1/M⁺",
                ru.differ_regular == 0 and rr.differ_regular == 0 and rr.differ_tiny > 0,
                f"random states: {rr.differ_tiny} tiny / {rr.differ_regular} regular states "
                f"differ (largest {rr.max_diff_tiny:.1e}), {rr.relaxed_or_held} relaxed or held; "
                f"visited states: {ru.differ_tiny + ru.differ_regular} differ "
                f"({info_v['tiny_active']} tiny states needing a correction)",
            )
        )
    hh, hm, rch = two["h_hat_min"], two["h_meas_min"], two["dither_reach"]
    checks += [
        Check(
            "Two constraints (QP): both held at θ̂ to a tenth of the dither's reach, and the "
            "measured h never below the dither's reach",
            bool(np.all(hh >= -0.1 * rch) and np.all(hm >= -rch * (1 + 1e-6))),
            f"min h at θ̂ = {hh[0]:.1e}, {hh[1]:.1e}; min measured h = {hm[0]:.3f}, "
            f"{hm[1]:.3f}; dither reach a·‖nⱼ‖₁ = {rch[0]:.2f}, {rch[1]:.2f}",
        ),
        Check(
            "Two constraints (QP): Safe ES reaches the corner optimum (1, 1), where both rows bind",
            bool(two["dist"][-1] < 0.01 and two["both_bind_tail"] > 0.5),
            f"‖θ̂ − (1, 1)‖ = {two['dist'][0]:.2f} → {two['dist'][-1]:.1e} after "
            f"{size.two_steps} steps (< 0.05 from step {two['reach_005']}); J = "
            f"{two['J_end']:.4f} vs J* = {two['J_star']:.2f}; both rows bind in "
            f"{100 * two['both_bind_tail']:.0f} % of the last tenth of the steps",
        ),
        Check(
            "Two constraints: the closed form refuses them (it has one row); Classical ES ends "
            "unsafe for both",
            bool(two["refused"]) and bool(np.all(two["classical"].h_exact[-1, 0] < 0)),
            f"ClosedFormFilter: '{two['refused'][:60]}…'; Classical ES ends at θ̂ = "
            f"({two['classical'].theta_hat_final[0, 0]:.2f}, "
            f"{two['classical'].theta_hat_final[0, 1]:.2f}), h = "
            f"({two['classical'].h_exact[-1, 0, 0]:.2f}, {two['classical'].h_exact[-1, 0, 1]:.2f})",
        ),
    ]
    sb = pb["stats"]
    checks += [
        Check(
            "pRad + QP bounds: θ̂ stays in the window [0.8, 1.2] (hard rows)",
            WINDOW[0] - 1e-9 <= pb["theta_min"] and pb["theta_max"] <= WINDOW[1] + 1e-9,
            f"θ̂ ∈ [{pb['theta_min']:.6f}, {pb['theta_max']:.6f}]; episodes reaching a bound: "
            f"{pb['episodes_at_bound']}; without the bounds {pb['u_outside']} of {esz.episodes} "
            f"episodes leave the window",
        ),
        Check(
            f"pRad + QP rate limit: each quad moves by at most {RATE_T_PER_M * 1e3:g} mT/m per "
            "step (hard rows)",
            pb["ratio_max"] <= 1 + 1e-6,
            f"largest step / max_step = {pb['ratio_max']:.9f} (tolerance 1e-6: the solution is "
            f"verified to 1e-9 relative in v, Δθ̂ = κ(−G_J + v)); the limit binds in "
            f"{pb['rate_bound_steps']} episode-steps; without it {pb['u_rate_exceed_steps']} "
            f"episode-steps exceed it (up to {pb['u_rate_max']:.0f}×)",
        ),
        Check(
            "pRad + QP bounds and rate limit: every episode still ends practically safe",
            bool((sb.h_end >= PRACTICAL_H).all()) and pb["held"] == 0,
            f"{int((sb.h_end >= 0).sum())}/{sb.h_end.size} end with h ≥ 0 (worst "
            f"{sb.h_end.min():.4f}); {pb['relaxed']} of {pb['adapting_steps']} episode-steps "
            f"relaxed (the CBF row needed a bigger step than the rate limit allows), "
            f"{pb['held']} held",
        ),
    ]
    return checks

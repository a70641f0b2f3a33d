r"""Gains that transfer: designed gains, Newton Safe ES and Γ compensation (issue 11).

The measurements of issue 11's "Must show" list that belong to a study, each against the
paper's gains:

* **Steering**, the data sheet's 5 mrad unit, the ``steering`` study's unsafe detuned start,
  noise and the 10-point average: gains designed from the model and from a simulated probe
  (:mod:`cbf_tune.design`), Γ-compensated Safe ES.
* **pRad**, the starts of ``prad-episodes``: the paper's gains, designed Safe ES,
  compensated and Newton Safe ES, and scipy's COBYLA with h ≥ 0 as its constraint and the
  same evaluation budget; noise-free and with σ_J = 1e-5 m², σ_h = 2e-3.
* **LEBT**, the LEBT studies' start: designed gains against the paper's (J and b at the end).
* **Conditioning**: steering from a setting suboptimal only along the flat valley: Newton
  Safe ES against exact-gradient descent at the Euler limit.
* **Γ compensation**: the decay rate of h while the filter is active against Theorem 2's
  c·k·ω_f: the averaged loop, the paper's and the compensated Safe ES, and compensated Safe
  ES with the corrections of the two biases the experiments isolate (:mod:`.gamma`).

The experiments are :mod:`.cases` and :mod:`.gamma`; the Γ section's text
:mod:`.gamma_report`; the figures :mod:`.plots`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.study import Check, StudyContext, markdown_table, sizes

from . import cases
from .gamma_report import gamma_checks, gamma_section
from .plots import conditioning_figure, gamma_figure, prad_figure, steering_figure

__all__ = ["FULL", "IN_ALL", "NAME", "REDUCED", "TITLE", "checks", "compute", "figures", "sections"]

NAME = "tuning"
TITLE = "Gains that transfer: designed gains, Newton Safe ES, Γ compensation (issue 11)"
#: ``reproduce all`` leaves it out: 585 s at full size on this machine (345 s of it the
#: pRad comparison of 100 episodes × 6 methods × 2 noise settings, 146 s the Γ
#: experiments); run it by name.
IN_ALL = False


@dataclass(frozen=True)
class Size:
    """Sizes of the experiments (episodes/seeds and steps)."""

    steer_seeds: int
    steer_steps: int
    prad_episodes: int
    prad_steps: int
    prad_design_starts: int
    lebt_steps: int
    cond_seeds: int
    cond_steps: int
    gamma_steps: int
    gamma_k_fractions: tuple[float, ...]
    gamma_noise_episodes: int


FULL, REDUCED = sizes(
    Size,
    {  # field: (full, reduced)
        "steer_seeds": (10, 3),
        "steer_steps": (300, 200),
        "prad_episodes": (100, 3),
        "prad_steps": (2500, 400),
        "prad_design_starts": (10, 2),
        "lebt_steps": (20_000, 300),
        "cond_seeds": (10, 2),
        "cond_steps": (400, 150),
        "gamma_steps": (8000, 2000),
        "gamma_k_fractions": ((1 / 3, 1 / 10), ()),
        "gamma_noise_episodes": (10, 3),
    },
)
#: The pRad target of issue 11: median final J [m²].
J_TARGET = 1e-5


def compute(ctx: StudyContext) -> dict[str, Any]:
    """Run the five experiments (:mod:`.cases`)."""
    s, seed = ctx.size, ctx.seed
    data: dict[str, Any] = {}
    with ctx.timed("steering recovery"):
        data["steering"] = cases.steering_recovery(
            episodes=s.steer_seeds, steps=s.steer_steps, seed=seed
        )
    with ctx.timed("pRad episodes"):
        data["prad"] = cases.prad_compare(
            episodes=s.prad_episodes,
            steps=s.prad_steps,
            seed=seed,
            design_starts=s.prad_design_starts,
            validate=10 if ctx.reduced else None,  # the design's own check, reduced
        )
    with ctx.timed("LEBT"):
        data["lebt"] = cases.lebt_compare(steps=s.lebt_steps, seed=seed)
    with ctx.timed("conditioning"):
        data["cond"] = cases.conditioning(episodes=s.cond_seeds, steps=s.cond_steps, seed=seed)
    with ctx.timed("Γ compensation"):
        data["gamma"] = cases.gamma_rates(
            steps=s.gamma_steps,
            seed=seed,
            k_fractions=s.gamma_k_fractions,
            noise_episodes=s.gamma_noise_episodes,
        )
    return data


def _prad_ok(r: dict[str, Any]) -> bool:
    return r["median_J"] <= J_TARGET and r["end_unsafe"] == 0 and r["safe_below"] == 0


def _prad_detail(r: dict[str, Any]) -> str:
    return (
        f"median J {r['median_J']:.3g} m², {r['end_unsafe']} episodes end with h(θ̂) < 0, "
        f"{r['safe_below']}/{r['safe_starts']} safe starts measure h < −0.02 (worst "
        f"{r['safe_min_meas_h']:.4f})"
    )


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    """The issue's targets, each with its numbers."""
    s = ctx.size
    out: list[Check] = []
    st = data["steering"]
    need = int(np.ceil(0.9 * s.steer_seeds))
    for c in st["cases"][1:]:
        out.append(
            Check(
                f"Steering, 5 mrad unit, {c.label}: I_b(θ̂) ≤ −1.75 mA by step 150 in at least "
                f"{need} of {s.steer_seeds} noise seeds",
                c.recovered_by(150) >= need,
                f"{c.recovered_by(150)}/{s.steer_seeds}; first step {c.first_recovered.min()}–"
                f"{c.first_recovered.max()} (−1: never)",
            )
        )
        worst = (
            float(np.nanmin(c.Ic_min_after_safe))
            if np.isfinite(c.Ic_min_after_safe).any()
            else float("nan")
        )
        out.append(
            Check(
                f"Steering, {c.label}: I_c(θ̂) never below −0.55 mA after warm-up (the start has "
                f"I_c = {st['Ic_start']:.3f} mA: read as never below its start value, and never "
                f"below −0.55 once it has climbed back there)",
                bool((c.below_start == 0).all() and worst >= cases.I_C_TARGET - 1e-3),
                f"steps below the start value: {int(c.below_start.sum())}; min after reaching "
                f"−0.55: {worst:.3f} mA; min after warm-up {c.Ic_min_after_warmup.min():.3f} mA",
            )
        )
    for label, rows in data["prad"]["rows"].items():
        for name in ("designed, SafeES", "designed, NewtonSafeES"):
            r = rows[name]
            out.append(
                Check(
                    f"pRad {label}, {name}: median final J ≤ 1e-5 m² in {s.prad_steps} steps, "
                    f"every episode ends with h(θ̂) ≥ 0, no safe start measures h < −0.02",
                    _prad_ok(r),
                    _prad_detail(r),
                )
            )
    lb = data["lebt"]["rows"]
    p, d = lb["paper's gains"], lb["designed (Safe ES)"]
    out.append(
        Check(
            "LEBT: designed gains end at a lower J than the paper's, with b ≥ 0.795 at the end",
            bool(d["J"] < p["J"] and d["b"] >= 0.795),
            f"paper's gains J {p['J']:.4f}, b {p['b']:.4f}; designed J {d['J']:.4f}, "
            f"b {d['b']:.4f} "
            f"(IPOPT's constrained optimum J {data['lebt']['optimum']['J']:.4f})",
        )
    )
    cd = data["cond"]
    nw = cd["runs"]["NewtonSafeES"]["first"]
    gd1 = cd["gd_steps"][1.0]
    nw_max = int(nw.max()) if (nw >= 0).all() else -1
    out.append(
        Check(
            "Conditioning: Newton Safe ES reaches I_b ≤ −1.75 mA in fewer steps than "
            "exact-gradient descent at the Euler limit (α = 1/λ_max) needs, in every seed",
            bool(nw_max >= 0 and nw_max < gd1),
            f"Newton Safe ES: steps {int(nw.min())}–{int(nw.max())} (warm-up included); gradient "
            f"descent {gd1} steps at α = 1/λ_max, {cd['gd_steps'][1.9]} at α = 1.9/λ_max",
        )
    )
    out.extend(gamma_checks(data["gamma"]))
    return out


def _steering_table(st: dict[str, Any]) -> str:
    rows = []
    for c in st["cases"]:
        fr = c.first_recovered
        p = c.params
        rows.append(
            [
                c.label,
                f"{c.recovered_by(150)}/{fr.size}",
                f"{fr.min()}–{fr.max()}",
                f"{c.Ic_min_after_warmup.min():.3f}",
                f"{np.nanmin(c.Ic_min_after_safe):.3f}"
                if np.isfinite(c.Ic_min_after_safe).any()
                else "never reached",
                f"{np.median(c.Ib_end):.3f}",
                f"{np.median(c.Ic_end):.3f}",
                f"{c.h_meas_min:.2f}",
                f"a {p.a:.4g}, k {p.k:.4g}, ω_f {p.omega_f:.3g}, c {p.c:.4g}, "
                f"warm-up {p.warmup_steps}",
            ]
        )
    return markdown_table(
        [
            "gains",
            "I_b ≤ −1.75 by step 150",
            "first step",
            "min I_c after warm-up",
            "min I_c after reaching −0.55",
            "end I_b",
            "end I_c",
            "min measured h",
            "parameters",
        ],
        rows,
    )


def _prad_table(rows: dict[str, Any]) -> str:
    return markdown_table(
        [
            "method",
            "median final J [m²]",
            "q90 J",
            "end h(θ̂) < 0",
            "min end h(θ̂)",
            "safe starts measuring h < −0.02",
            "evaluated points with h < −0.02 (safe starts)",
            "worst measured h (safe starts)",
        ],
        [
            [
                n,
                f"{r['median_J']:.3g}",
                f"{r['q90_J']:.3g}",
                r["end_unsafe"],
                f"{r['min_h_end']:+.4f}",
                f"{r['safe_below']}/{r['safe_starts']}",
                f"{100 * r['safe_points_below']:.2f} %",
                f"{r['safe_min_meas_h']:+.4f}",
            ]
            for n, r in rows.items()
        ],
    )


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    """One section per experiment: what was run, the table, the figure."""
    s = ctx.size
    st, prad, lb, cd, gm = (data[k] for k in ("steering", "prad", "lebt", "cond", "gamma"))
    steer = (
        f"Start: the `steering` study's unsafe detuned start (I_b = {st['Ib_start']:.3f} mA, "
        f"I_c = {st['Ic_start']:.3f} mA), knobs in the data sheet's unit (±1 = ±5 mrad), noise "
        f"and the 10-point average on, {s.steer_seeds} noise seeds, {s.steer_steps} steps. "
        "Designed gains: Γ-compensated Safe ES, from the model (`design_from_model`) and from "
        f"two simulated probes at the start (k = 0; the second with a = {st['probe_a']:.4g}, "
        f"its measured h ≥ {st['probe_h_min']:.2f}). The margins: a dither dip of h ≤ 0.5, h "
        "above −1.75, ω ≤ 1.75 rad/s, noise excess of I_b ≤ 0.01 mA. Values at θ̂ are the "
        "noise-free model's.\n\n"
        + _steering_table(st)
        + "\n![steering](tuning_steering.png)\n\nThe paper's gains are past the Euler limit in "
        "this unit (see the `steering` study): they reach −1.75 mA early and then lose the beam."
    )
    prad_text = (
        f"The first {prad['episodes']} starts of `prad-episodes` ({prad['safe_starts']} safe), "
        f"{s.prad_steps} steps. The designed rows' gains are made by the CLI from "
        f"{s.prad_design_starts} other random starts and run as `cbf-tune run prad --config "
        "FILE` runs them (Newton Safe ES: least-squares estimator, Newton-metric filter, "
        "trust region, P₀ from the file's one Hessian); the commands:\n\n"
        + "\n".join(f"    {c}" for c in prad.get("commands", {}).values())
        + "\n\n'evaluated points with h < −0.02' counts every measured setting of the "
        "episodes from safe starts (the applied settings, dither included). COBYLA: scipy, "
        "h ≥ 0 as its constraint, rhobeg 0.05, at most "
        f"{s.prad_steps} evaluations, measured like ES (noise included). End values: the model at "
        "the final θ̂; run minima: the measured h.\n\n"
        + "\n".join(f"**{label}**\n\n{_prad_table(rows)}" for label, rows in prad["rows"].items())
        + "\n![pRad](tuning_prad.png)\n"
    )
    lebt_text = (
        f"The LEBT studies' start (b = {lb['start']['b']:.4f}, J = {lb['start']['J']:.4f}), "
        f"{s.lebt_steps} steps, noise-free; designed from the model at the start (Hessians by "
        "differences of the exact gradient). IPOPT's constrained optimum from there: J = "
        f"{lb['optimum']['J']:.4f}, b = {lb['optimum']['b']:.4f}.\n\n"
        + markdown_table(
            ["gains", "end J", "end b", "min measured b"],
            [
                [n, f"{r['J']:.4f}", f"{r['b']:.4f}", f"{r['b_meas_min']:.4f}"]
                for n, r in lb["rows"].items()
            ],
        )
    )
    nw, cp = cd["runs"]["NewtonSafeES"], cd["runs"]["CompensatedSafeES"]
    cond_text = (
        f"Start: the minimum-norm setting with the centroid at y = 1.12 mm, y' = 0: I_b = "
        f"{cd['Ib_start']:.3f} mA, eigenvalues of ∇²J "
        f"{', '.join(f'{x:.2f}' for x in cd['eig_start'])} mA per unit²; reaching −1.75 mA "
        "means moving along the soft direction. λ_max on the "
        f"path to the constrained optimum: {cd['lam_max']:.1f}. Exact-gradient descent "
        f"θ ← θ − α∇J: {cd['gd_steps'][1.0]} steps at the ES loop's Euler limit α = 1/λ_max, "
        f"{cd['gd_steps'][1.9]} at α = 1.9/λ_max (descent's own limit is 2/λ_max). Designed "
        f"Newton Safe ES (noise on, {s.cond_seeds} seeds, P₀ from the model Hessian at the start, "
        f"held fixed): steps {int(nw['first'].min())}–{int(nw['first'].max())} (warm-up of "
        f"{nw['params'].warmup_steps} included), min I_c(θ̂) {nw['Ic_min']:.3f} mA. Designed "
        f"compensated Safe ES: steps {int(cp['first'].min())}–{int(cp['first'].max())} (−1: "
        f"not within {s.cond_steps}).\n\n![conditioning](tuning_conditioning.png)\n"
    )
    gam_text = gamma_section(gm, s.gamma_steps)
    return [
        ("Steering: designed gains in the data sheet's unit", steer),
        ("pRad: designed gains, Newton Safe ES and COBYLA", prad_text),
        ("LEBT: designed against the paper's gains", lebt_text),
        ("Conditioning: Newton Safe ES on the flat valley", cond_text),
        ("Γ compensation and Theorem 2's rate", gam_text),
    ]


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    """Steering recovery, pRad final errors, conditioning, Γ rates."""
    yield "tuning_steering", steering_figure(data["steering"])
    yield "tuning_prad", prad_figure(data["prad"])
    yield "tuning_conditioning", conditioning_figure(data["cond"])
    yield "tuning_gamma", gamma_figure(data["gamma"])

"""The tuning study's Γ section: its checks, tables and verdict, from :func:`.gamma.gamma_rates`."""

from __future__ import annotations

from typing import Any

import numpy as np
from cbf_tune.comparisons.study import Check, markdown_table

from cbf_tune.core.fast_es import MIN_GAIN

from .gamma import NOISE_SIGMA, NOISY_VARIANTS, VARIANTS

__all__ = ["FIXED", "RATE_TOL", "gamma_checks", "gamma_section"]

#: Theorem 2's rate is met when the measured rate is within this fraction of c·k·ω_f.
RATE_TOL = 0.25
#: The variant the Must-show is checked on: compensated, both fixes.
FIXED = "+ both"


def _episodes(gm: dict[str, Any]) -> int:
    """How many noisy episodes the rows ran (each non-refused noisy run says)."""
    return next(
        (r["episodes"] for row in gm.values() for r in row["noisy"].values() if "episodes" in r),
        0,
    )


def _within(x: float) -> bool:
    return bool(np.isfinite(x) and abs(x - 1) <= RATE_TOL)


def _ratio(r: dict[str, Any]) -> str:
    if "refused" in r:
        return "refused"
    done = "" if r["completed"] == r["steps"] else f" (stopped at step {r['completed']})"
    return f"{r['ratio']:.3f}{done}"


def _gammas(row: dict[str, Any]) -> str:
    return ", ".join(f"{g:.2f}" for g in row["gamma"])


def _noisy(r: dict[str, Any]) -> str:
    if "refused" in r:
        return "refused"
    if r["completed"] < r["steps"]:
        return f"diverged at step {r['completed']}"
    return f"min {r['min_h']:+.4f}, end {r['end_h']:+.4f}"


def gamma_checks(gm: dict[str, Any]) -> list[Check]:
    """One check per gain set: compensated Safe ES with both fixes within 25 % of c·k·ω_f;
    where the estimator's response R_i comes within MIN_GAIN of singular (ω_f above a gap
    |ω_i − ω_j|), that the fixes are refused there instead (they would amplify ripple and
    noise by 1/σ_min)."""
    out = []
    for label, row in gm.items():
        runs = row["runs"]
        fx = runs[FIXED]
        beside = (
            f"plain compensated {runs['compensated']['ratio']:.3f}×, uncompensated "
            f"{runs['Safe ES (paper)']['ratio']:.3f}× c·k·ω_f ({row['theory']:.4f} /s); "
            f"noise-free. With noise σ = {NOISE_SIGMA:g}: {_noisy(row['noisy'][FIXED])}"
        )
        if row["sigma_min"] < MIN_GAIN:
            out.append(
                Check(
                    f"Γ compensation, {label} (Γ = {_gammas(row)}): the estimator's response "
                    f"R_i is near-singular (σ_min < {MIN_GAIN}), so the corrections are refused "
                    "(no rate is claimed for this set)",
                    "refused" in fx,
                    f"σ_min(R_i) = {row['sigma_min']:.3g}; "
                    + ("refused" if "refused" in fx else f"not refused: {fx['ratio']:.3f}×")
                    + f"; {beside}",
                )
            )
            continue
        out.append(
            Check(
                f"Γ compensation, {label} (Γ = {_gammas(row)}): while the filter is active, "
                "compensated Safe ES (instantaneous decoding, moving reference) decays within "
                "25 % of c·k·ω_f",
                "refused" not in fx and _within(fx["ratio"]),
                f"{_ratio(fx)}{'' if 'refused' in fx else '×'}; {beside}",
            )
        )
    return out


def _verdict(gm: dict[str, Any]) -> str:
    far = {k: r for k, r in gm.items() if min(r["gamma"]) < 0.8}
    avg_fast = [k for k, r in far.items() if r["averaged"]["Safe ES (paper)"] > 1 + RATE_TOL]
    avg_ok = [k for k, r in gm.items() if _within(r["averaged"]["compensated"])]
    plain = [k for k, r in far.items() if _within(r["runs"]["compensated"]["ratio"])]
    fixed = [k for k, r in gm.items() if _within(r["runs"][FIXED]["ratio"])]
    refused = [k for k, r in gm.items() if "refused" in r["runs"][FIXED]]
    noisy = {k: r["noisy"][FIXED] for k, r in gm.items() if "refused" not in r["noisy"][FIXED]}
    broke = [k for k, r in noisy.items() if r["completed"] < r["steps"]]
    return (
        f"**Averaged loop** (estimates replaced by Γ⊙∇J(θ̂), Γ⊙∇h(θ̂), h(θ̂)): of the {len(far)} "
        f"gain sets with some Γ_i < 0.8 the uncompensated rate exceeds c·k·ω_f by more than "
        f"25 % in {len(avg_fast)}, and compensated it is within 25 % in {len(avg_ok)} of "
        f"{len(gm)}: there the issue's premise holds. **With the paper's estimators** plain "
        f"compensation is within 25 % in {len(plain)} of the {len(far)}: two biases the "
        "averaged loop does not have dominate (next table). **Compensated with instantaneous "
        f"decoding and moving reference**: within 25 % in {len(fixed)} of {len(gm)}"
        + (
            f"; refused in {len(refused)} ({', '.join(refused)}), whose response R_i to unit "
            f"gradients comes within σ_min < {MIN_GAIN} of singular"
            if refused
            else ""
        )
        + f". With noise (σ = {NOISE_SIGMA:g} on J and h, {_episodes(gm)} episodes) it "
        + (
            f"diverged in {len(broke)} of {len(noisy)} ({', '.join(broke)}): the moving "
            "reference closes a loop through the estimates (with the filter inactive, η_J's "
            "error e = J(θ̂) − η_J obeys e ← (1 − β)e + g·ĝ_Jᵀ(ĝ_J − ∇J), and ĝ_J − ∇J carries "
            "e·M), which noise and the ripple of ω_f near ω_i set off; so it is opt-in, not a "
            "default"
            if broke
            else f"completed every run ({len(noisy)})"
        )
        + "."
    )


def _single_fixes(gm: dict[str, Any]) -> str:
    """Where one fix alone moves the rate farther from c·k·ω_f than plain compensation."""
    worse = []
    for label, row in gm.items():
        plain = abs(row["runs"]["compensated"]["ratio"] - 1)
        for name in ("+ instantaneous decoding", "+ moving reference"):
            x = row["runs"][name]["ratio"]
            if np.isfinite(x) and abs(x - 1) > plain:
                worse.append(f"{name.removeprefix('+ ')} in “{label}”")
    if not worse:
        return "Neither fix alone moves the rate away from c·k·ω_f."
    return (
        "One fix alone moves the rate farther from c·k·ω_f than plain compensation in "
        + ", ".join(worse)
        + ": the two biases partly cancel, so removing one lets the other act alone."
    )


def gamma_section(gm: dict[str, Any], steps: int) -> str:
    """The section's text: what was run, the two tables, the verdict, the figure."""
    names = list(VARIANTS)
    main = markdown_table(
        ["gains", "Γ", "σ_min(R_i)", "c·k·ω_f [1/s]", "Euler's factor"]
        + ["averaged: paper", "averaged: compensated"]
        + names
        + ["steps fitted (paper / + both)"],
        [
            [
                label,
                _gammas(row),
                f"{row['sigma_min']:.3f}",
                f"{row['theory']:.4f}",
                f"{row['euler']:.4f}",
                f"{row['averaged']['Safe ES (paper)']:.3f}",
                f"{row['averaged']['compensated']:.3f}",
            ]
            + [_ratio(row["runs"][n]) for n in names]
            + [f"{row['runs'][names[0]]['fitted']}/{row['runs'][FIXED]['fitted']}"]
            for label, row in gm.items()
        ],
    )
    fracs = list(next(iter(gm.values()))["small_k"]) if gm else []
    fr = [f"k/{1 / f:.0f}" for f in fracs]
    mech = markdown_table(
        ["gains", "⟨ρ⟩ predicted", "measured: + moving reference"]
        + [f"compensated at {x}" for x in fr]
        + ["motion ripple / ‖∇h‖ at the start (per knob)"],
        [
            [
                label,
                f"{row['rho']:.3f}",
                _ratio(row["runs"]["+ moving reference"]),
            ]
            + [f"{row['small_k'][f]:.3f}" for f in fracs]
            + [", ".join(f"{x:.2f}" for x in row["motion"])]
            for label, row in gm.items()
        ],
    )
    return (
        "Teaching plant `quadratic` (J = ‖θ − (2, 2)‖², linear barrier), its default start, "
        f"noise-free, {steps} steps. Rate: the least-squares slope of −ln h(θ̂) over the steps "
        "where the filter is active and h(θ̂) is between 5 % and 80 % of its value at the "
        "switch-on, in units of c·k·ω_f (Theorem 2's rate). Columns: the averaged loop "
        "(`gamma.controlled_loop`, the paper's loop with its estimates replaced by their "
        "averages), the paper's Safe ES, and `CompensatedSafeES` plain, with "
        '`decoding="instantaneous"`, with `track_reference=True`, and with both. σ_min(R_i): '
        "the smallest singular value, after the warm-up, of the estimator's exact response to "
        "unit gradients (`decoding.unit_response`; its mean is diag Γ). Euler's factor: "
        "−ln(1 − c·g)/(c·g), g = dt·k·ω_f, the rate (in these units) of the exact discrete law "
        "h_{i+1} = (1 − c·g)·h_i on a linear barrier.\n\n"
        + main
        + "\n"
        + _verdict(gm)
        + "\n\nThe two biases, isolated (module docstring of `tuning.gamma` for the "
        "derivations). (1) **Demodulation ripple**: at a frozen θ̂ the estimates are "
        "G = R_i∇J and R_i∇h with the same R_i, so their ripples (at 2ω_i, ω_i ± ω_j) are "
        "coherent, and the law's ratio turns them into a rate factor ⟨ρ⟩ = ⟨uᵀP_iu/‖P_iu‖²⟩ "
        "(P_i = R_i ⊘ Γ, u = ∇h/‖∇h‖), computed from the design constants alone; it does not "
        "shrink with k (the k/3 and k/10 columns) and is what remains once the moving "
        "reference has removed (2); instantaneous decoding removes it. (2) **Motion "
        "ripple**: η lags y(θ̂) by about ẏ/ω_f and (y(θ̂) − η)·M is a ripple at ω_i common to "
        "both estimates, of relative size 2ck(h/a_i)·ω_f√(ω_i² + ω_f²)/ω_i²/‖∇h‖ (last "
        "column, at the start's h; O(k/a), so it fades at smaller k), which the moving "
        "reference removes. "
        + _single_fixes(gm)
        + "\n\n"
        + mech
        + f"\nWith noise (σ = {NOISE_SIGMA:g} on J and on h, {_episodes(gm)} episodes; min and "
        "median final h(θ̂) after the warm-up):\n\n"
        + markdown_table(
            ["gains", *NOISY_VARIANTS],
            [[lb] + [_noisy(r["noisy"][n]) for n in NOISY_VARIANTS] for lb, r in gm.items()],
        )
        + "\n![gamma](tuning_gamma.png)\n"
    )

"""The steering study's report: setup, stability, recovery tables, the scan, the drift."""

from __future__ import annotations

from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.steering import DETUNE_MRAD
from cbf_tune.comparisons.study import StudyContext, markdown_table
from cbf_tune.plants.steering import KICK_PER_UNIT, N_AVERAGE, NOISE_IB, NOISE_IC

from .cases import (
    CASE_LABEL,
    DRIFT_Y0_MM,
    I_B_RECOVERED,
    PAPER_STEPS,
    UNIT_MRAD,
    UNIT_SCAN_MRAD,
    med_range,
    step_range,
)

__all__ = ["sections"]


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    """Summary, setup, why 5 mrad fails, recovery from each start, the scan, the drift."""
    size, seed, B, i100 = ctx.size, ctx.seed, ctx.size.episodes, data["i100"]
    par, eq_par, w = data["params"], data["eq_params"], data["params"].warmup_steps
    u_star, y_star, so, starts = (
        data["u_star"],
        data["y_star"],
        data["optimum_signals"],
        data["starts"],
    )
    lam_zero, lam_star, bound = data["lam_zero"], data["lam_star"], data["stability_bound"]
    f_scaled, s_max, yp_swing = data["f_scaled"], data["s_max_mrad"], data["yp_swing"]
    stats, scan_arr, scan_first = data["stats"], data["scan"], data["scan_settled"]
    drift_tab, frozen, period_s = data["drift_table"], data["frozen"], data["period_s"]
    Jf, hf, pred = frozen["Ib"], frozen["h"], frozen["pred"]
    params_tab = markdown_table(
        ["parameter", "value"],
        [
            [
                "plant",
                f"`steering` (surrogate), noise on: σ {NOISE_IB:g} / {NOISE_IC:g} mA per sample "
                f"on I_b / I_c, {N_AVERAGE}-point average",
            ],
            [
                "ES (paper)",
                f"dt = {par.dt:g} s, a = {par.a:g}, k = {par.k:g}, ω_f = "
                f"{par.omega_f:g} rad/s, ω = {', '.join(f'{x:g}' for x in par.omegas)} "
                f"rad/s, c = {par.c:g}, M⁺ = {par.m_plus:g}, warm-up {w} steps",
            ],
            [
                "knob units",
                f"(a) 5 mrad/unit (data sheet); (b) {UNIT_MRAD:g} mrad/unit: a = "
                f"{par.a * UNIT_MRAD:g} mrad",
            ],
            [
                "(b) in data-sheet units",
                f"a = {eq_par.a:g}, k = {eq_par.k:g}, c = {eq_par.c:g}, M⁺ = {eq_par.m_plus:g}",
            ],
            [
                "manual optimum u*",
                f"{np.array2string(u_star, precision=4)} unit = "
                f"{np.array2string(u_star * KICK_PER_UNIT, precision=3)} mrad; "
                f"y* = {y_star:.4f} mm, I_b = {float(so['I_b']):.4f} mA, "
                f"I_c = {float(so['I_c']):.4f} mA",
            ],
            *[
                [
                    f"detuned start `{k}`",
                    f"TBSM502P01 {DETUNE_MRAD[k]:+.1f} mrad: I_b = "
                    f"{v['Ib']:.3f} mA, I_c = {v['Ic']:.3f} mA, "
                    f"h = {v['h']:.3f}",
                ]
                for k, v in starts.items()
            ],
            [
                "noise seeds × steps",
                f"{B} × {size.steps} (scan {size.scan_steps}, drift "
                f"{size.drift_steps}); seed {seed}",
            ],
            ["knob bounds", "clipped at the power-supply limits (±1 data-sheet unit = ±5 mrad)"],
        ],
    )
    stab_tab = markdown_table(
        ["quantity", "value"],
        [
            [
                "Hessian eigenvalues of J at u = 0 [mA/unit²]",
                np.array2string(lam_zero, precision=3),
            ],
            ["Hessian eigenvalues of J at u* [mA/unit²]", np.array2string(lam_star, precision=3)],
            ["bound 1/(k·ω_f·dt) [1/unit²]", f"{bound:.1f}"],
            ["largest eigenvalue / bound, 5 mrad/unit", f"{lam_star.max() / bound:.2f}"],
            [
                f"largest eigenvalue / bound, {UNIT_MRAD:g} mrad/unit",
                f"{lam_star.max() / f_scaled**2 / bound:.3f}",
            ],
            ["largest stable knob unit (λ_max(s) = λ_max·(s/5)² < bound)", f"{s_max:.2f} mrad"],
            [
                f"largest y' swing of the dither, 5 / {UNIT_MRAD:g} mrad/unit (a·Σⱼ abs A₂ⱼ)",
                f"{yp_swing * KICK_PER_UNIT:.2f} / {yp_swing * UNIT_MRAD:.2f} mrad "
                f"(acceptance 1.5 mrad rms)",
            ],
        ],
    )

    def case_rows(kind: str) -> list[list[str]]:
        sa, sb = stats[kind]["paper"], stats[kind]["scaled"]
        N = size.steps
        rows = [
            [
                "first step with I_b ≤ −1.75 mA",
                step_range(sa.first_recovered),
                step_range(sb.first_recovered),
            ],
            [
                "step from which I_b ≤ −1.75 mA to the end",
                step_range(sa.settled),
                step_range(sb.settled),
            ],
            *[
                [f"I_b at step {i} [mA]", med_range(sa.Ib_at[i]), med_range(sb.Ib_at[i])]
                for i in sa.Ib_at
            ],
            *[
                [f"I_c at step {i} [mA]", med_range(sa.Ic_at[i]), med_range(sb.Ic_at[i])]
                for i in sa.Ic_at
            ],
            [
                "measured I_b, last 20 steps [mA]",
                med_range(sa.Ib_meas_end),
                med_range(sb.Ib_meas_end),
            ],
            [
                "measured I_c, last 20 steps [mA]",
                med_range(sa.Ic_meas_end),
                med_range(sb.Ic_meas_end),
            ],
            ["min h(θ̂) after warm-up", med_range(sa.h_hat_min), med_range(sb.h_hat_min)],
            ["min h(θ = θ̂ + S), model", med_range(sa.h_theta_min), med_range(sb.h_theta_min)],
            ["min measured h", med_range(sa.h_meas_min), med_range(sb.h_meas_min)],
            [
                f"steps with h(θ̂) < 0 (of {N})",
                med_range(sa.unsafe_hat, ".0f"),
                med_range(sb.unsafe_hat, ".0f"),
            ],
            [
                f"steps with measured h < 0 (of {N})",
                med_range(sa.unsafe_meas, ".0f"),
                med_range(sb.unsafe_meas, ".0f"),
            ],
            [
                "first step with h(θ̂) ≥ −0.1 (I_c ≥ −0.51 mA)",
                step_range(sa.first_practical),
                step_range(sb.first_practical),
            ],
            [
                "Theorem 2 margin δ (h below h₀·e^{−ckω_f t})",
                med_range(sa.delta_thm2),
                med_range(sb.delta_thm2),
            ],
            [
                "steps with a setting clipped at ±5 mrad",
                med_range(sa.clipped, ".0f"),
                med_range(sb.clipped, ".0f"),
            ],
        ]
        return rows

    result_secs = []
    for kind in DETUNE_MRAD:
        result_secs.append(
            (
                f"Recovery from the `{kind}` detuned start",
                f"Median [min, max] over {B} noise seeds; model values at θ̂ unless "
                f"'measured'. Figure: `recovery_{kind}_start.png`.\n\n"
                + markdown_table(["", CASE_LABEL["paper"], CASE_LABEL["scaled"]], case_rows(kind)),
            )
        )
    scan_rows = []
    for i, unit in enumerate(UNIT_SCAN_MRAD):
        scan_rows.append(
            [
                f"{unit:g}",
                f"{lam_star.max() * (unit / KICK_PER_UNIT) ** 2 / bound:.2f}",
                f"{0.1 * unit:.3g}",
                med_range(scan_arr["Ib100"][i]),
                med_range(scan_arr["Ib_end"][i]),
                med_range(scan_arr["h_end"][i], ".2f"),
                step_range(scan_first[i]),
            ]
        )
    scan_tab = markdown_table(
        ["mrad/unit", "λ_max/bound", "dither [mrad]", f"I_b step {PAPER_STEPS}",
         f"I_b step {size.scan_steps}", f"h step {size.scan_steps}",
         "I_b ≤ −1.75 from step"],
        scan_rows,
    )  # fmt: skip
    drift_rows = [
        [
            "worst I_b after warm-up [mA]",
            med_range(drift_tab["Ib_worst_es"]),
            f"{Jf[w:].max():.3f}",
        ],
        [
            "median I_b after warm-up [mA]",
            med_range(drift_tab["Ib_median_es"]),
            f"{np.median(Jf[w:]):.3f}",
        ],
        ["min h after warm-up", med_range(drift_tab["h_min_es"], ".2f"), f"{hf[w:].min():.2f}"],
        [
            "5 % quantile of h",
            med_range(drift_tab["h_q05_es"], ".2f"),
            f"{np.quantile(hf[w:], 0.05):.2f}",
        ],
        [
            "fraction of steps with h < 0",
            med_range(drift_tab["unsafe_es"], ".2f"),
            f"{(hf[w:] < 0).mean():.2f}",
        ],
    ]
    drift_tab_md = markdown_table(
        ["", f"Safe ES ({UNIT_MRAD:g} mrad/unit), model at θ̂", "frozen at u*"], drift_rows
    )

    sa, sb = stats["unsafe"]["paper"], stats["unsafe"]["scaled"]
    ssb = stats["safe"]["scaled"]
    # the scan in words, from the measured medians
    med = {k: np.median(v, axis=1) for k, v in scan_arr.items()}
    units = np.asarray(UNIT_SCAN_MRAD)
    above, below = units > s_max, units <= s_max

    def _list(sel: np.ndarray, key: str, fmt: str = ".2f") -> str:
        return ", ".join(f"{med[key][i]:{fmt}} ({units[i]:g})" for i in np.flatnonzero(sel))

    scan_text = (
        f"Above the stability bound ({s_max:.2f} mrad), median I_b(θ̂) at step "
        f"{size.scan_steps} [mA] (unit in mrad): {_list(above, 'Ib_end')}; at or below it: "
        f"{_list(below, 'Ib_end')}. At step {PAPER_STEPS}, below the bound: "
        f"{_list(below, 'Ib100')}. Median h(θ̂) at step {size.scan_steps} below the bound: "
        f"{_list(below, 'h_end')} (the filter's rate c·k·ω_f on h is the same in every unit)."
    )
    # units (from the smallest up) whose median I_b(θ̂) at step 100 is recovered
    rec_units: list[float] = []
    for unit, v in zip(UNIT_SCAN_MRAD, scan_arr["Ib100"]):
        if np.median(v) > I_B_RECOVERED:
            break
        rec_units.append(unit)
    summary = "\n".join(
        [
            f"- (a) The paper's parameters in the data sheet's 5 mrad knob unit: the stiff "
            f"Hessian eigenvalue is {lam_star.max() / bound:.1f}× the Euler bound 1/(k·ω_f·dt); "
            f"Safe ES does not recover: I_b(θ̂) at step {i100} "
            f"{med_range(sa.Ib_at[i100])} mA, at step {size.steps} {med_range(sa.Ib_end)} mA "
            f"(median [min, max] over {B} noise seeds, unsafe detuned start).",
            f"- (b) The same algorithm in a {UNIT_MRAD:g} mrad knob unit (eigenvalue "
            f"{lam_star.max() / f_scaled**2 / bound:.2f}× the bound): from the unsafe start "
            f"(I_b = {starts['unsafe']['Ib']:.3f}, I_c = {starts['unsafe']['Ic']:.3f} mA) I_b is "
            f"{med_range(sb.Ib_at[i100])} mA at step {i100} and stays ≤ −1.75 mA from step "
            f"{step_range(sb.settled)}; at step {size.steps} I_b = {med_range(sb.Ib_end)} mA, "
            f"I_c = {med_range(sb.Ic_end)} mA. The paper: −1.8 mA and about −0.5 mA within "
            "~100 steps.",
            f"- (b) Safety: from the unsafe start h(θ̂) climbs to ≥ −0.1 (I_c ≥ −0.51 mA) by "
            f"step {step_range(sb.first_practical)}, slower than the CBF rate c·k·ω_f "
            f"(Theorem 2 margin δ = {med_range(sb.delta_thm2)}); from the safe start h(θ̂) stays "
            f"≥ {med_range(ssb.h_hat_min)} and I_b reaches {med_range(ssb.Ib_end)} mA (the y "
            f"direction is the soft one).",
            f"- Knob-unit scan: the unit must stay below {s_max:.2f} mrad (stability); the "
            f"median I_b(θ̂) at step {PAPER_STEPS} is ≤ −1.75 mA for units "
            + (f"up to {max(rec_units):g} mrad" if rec_units else "of none of the scanned sizes")
            + f" (scanned {', '.join(f'{u:g}' for u in UNIT_SCAN_MRAD)} mrad).",
            f"- Drift (y₀ ± {DRIFT_Y0_MM:g} mm over {period_s:.0f} s): Safe ES limits the "
            f"unsafe excursion to h = {med_range(drift_tab['h_min_es'], '.2f')} (frozen setting "
            f"{hf[w:].min():.2f}; CBF lag estimate {pred:.2f}) but does not follow the optimum "
            f"on the safe side (worst I_b {med_range(drift_tab['Ib_worst_es'])} mA, frozen "
            f"{Jf[w:].max():.3f} mA).",
        ]
    )
    return [
        ("Summary", summary),
        ("Setup", params_tab),
        (
            "Why the paper's gains fail in 5 mrad units, and the rescaling",
            "Euler gradient descent through the first-order estimator filter is stable only "
            "for Hessian eigenvalues λ < 1/(k·ω_f·dt) (see `plants/steering.py`). The Hessian "
            "below is computed here by central differences of the exact gradient.\n\n"
            + stab_tab
            + "\nA knob unit of s mrad multiplies every eigenvalue by (s/5)² and keeps every "
            f"rate in time: the paper's algorithm, unchanged, in {UNIT_MRAD:g} mrad units has "
            "its stiff eigenvalue a factor "
            f"{bound / (lam_star.max() / f_scaled**2):.1f} below the bound, and the dither "
            f"moves y' by {yp_swing * UNIT_MRAD:.2f} mrad at most instead of "
            f"{yp_swing * KICK_PER_UNIT:.2f} mrad.",
        ),
        *result_secs,
        (
            "Knob-unit scan (unsafe start)",
            f"{B} noise seeds, {size.scan_steps} steps. Figure: `knob_unit_scan.png`.\n\n"
            + scan_tab
            + "\n"
            + scan_text,
        ),
        (
            "Drift: tracking a moving optimum",
            f"Orbit error y₀(t) = 1.5 mm + {DRIFT_Y0_MM:g} mm·sin(2πt/{period_s:.0f} s); "
            "the optimal currents do not move, the line of optimal settings does. "
            f"CBF lag estimate −max(abs ḣ_drift)/(c·k·ω_f) = {pred:.2f}. Figure: `drift.png`.\n\n"
            + drift_tab_md,
        ),
    ]

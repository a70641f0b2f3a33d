"""The gradients study's report: summary, setup and the tables of the four parts."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from cbf_tune.comparisons.study import StudyContext, markdown_table

from .estimators import quantiles
from .experiments import SET_LABEL, paper_value

__all__ = ["sections"]


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    """Summary, setup, and parts 1–4: along runs, bias against a, ω_f and lag, warm-up."""
    size = ctx.size
    errs, notes, sweeps, sg, wf, lag, curves, floors, eff = (
        data[k]
        for k in (
            "errors",
            "notes",
            "sweeps",
            "small_gradient",
            "omega_f",
            "lag",
            "warmup_curves",
            "warmup_floors",
            "warmup_effect",
        )
    )
    descent, big, lag_ratio = (
        data["descent_fraction"],
        data["first_step_ratio"],
        np.asarray(data["lag_ratio"]),
    )
    pp, ss, qq = sweeps["prad_paper"], sweeps["steering"], sweeps["quadratic"]
    half_J, half_J2 = paper_value(pp, "J", 0.5), paper_value(pp, "J2", 0.5)
    sg_on = sg["noise on"]
    set_rows = [
        [
            SET_LABEL[key],
            np.array2string(e.gain, precision=2),
            *quantiles(e.cosJ)[:2],
            *quantiles(e.magJ)[:2],
            *quantiles(e.cosJ_c)[:2],
        ]
        for key, e in data["set_errors"].items()
    ]

    def qrow(label: str, arrs: list[np.ndarray]) -> list[Any]:
        vals: list[Any] = [label]
        for a in arrs:
            vals += list(quantiles(a))
        return vals

    head = ["plant"] + [
        f"{m} {qn}"
        for m in ("1−cos G_J", "mag G_J", "1−cos G_h", "mag G_h")
        for qn in ("med", "90 %", "max")
    ]
    raw_rows = [qrow(e.label, [e.cosJ, e.magJ, e.cosh, e.magh]) for e in errs.values()]
    cor_rows = [qrow(e.label, [e.cosJ_c, e.magJ_c, e.cosh_c, e.magh_c]) for e in errs.values()]
    eta_rows = [
        [e.label, *quantiles(e.etaJ), e.units[0], *quantiles(e.etah)] for e in errs.values()
    ]
    gain_rows = [
        [e.label, np.array2string(e.gain, precision=3), f"{descent[k]:.3f}", notes[k]]
        for k, e in errs.items()
    ]
    if "lebt" not in errs:
        gain_rows.append(["LEBT", "—", "—", notes["lebt"]])
    sweep_rows = []
    for key, s in sweeps.items():
        sweep_rows.append(
            [
                s.label,
                f"{s.a_paper:g}",
                np.array2string(s.gain, precision=3),
                s.exponent("J"),
                s.exponent("h"),
                paper_value(s, "J", 0.5),
                paper_value(s, "J2", 0.5) if s.J2 is not None and key != "quadratic" else "—",
                paper_value(s, "J"),
                paper_value(s, "J2") if s.J2 is not None and key != "quadratic" else "—",
                paper_value(s, "J_raw"),
            ]
        )
    sg_rows = []
    for key, d in sg.items():
        for i in range(len(d["delta"])):
            sg_rows.append(
                [
                    key,
                    float(d["delta"][i]),
                    float(d["norm"][i]),
                    float(d["inst_med"][i]),
                    float(d["inst_q90"][i]),
                    float(d["avg"][i]),
                ]
            )
    wf_rows = []
    for key, d in wf.items():
        for i in range(len(d["omega_f"])):
            wf_rows.append(
                [
                    key,
                    float(d["omega_f"][i]),
                    float(d["gain_min"][i]),
                    float(d["rel"][i]),
                    float(d["rel_c"][i]),
                    float(d["lag_pred"][i]),
                    float(d["cos"][i]),
                    int(d["clipped"][i]),
                ]
            )
    lag_rows = [
        [float(w), 1 / float(w), float(t), float(r)]
        for w, t, r in zip(lag["omega_f"], lag["tau"], lag_ratio)
    ]
    warm_rows = []
    for key, c in curves.items():
        for W in size.warmup_periods:
            i = round(W * (len(c["x"]) - 1) / c["x"][-1])
            if W > 0 and i < len(c["err"]):
                warm_rows.append(
                    [key, W, float(c["err"][i]), float(np.exp(-c["rate"] * W)), floors[key]]
                )
    eff_rows = []
    for key, d in eff.items():
        for i in range(len(d["W"])):
            eff_rows.append(
                [key, float(d["W"][i]), float(d["cos"][i]), float(d["step"][i]), float(d["dh"][i])]
            )

    def f4(x: Any) -> Any:
        return f"{x:.3g}" if isinstance(x, float) else x

    def tab(header: list[str], rows: list[list[Any]]) -> str:
        return markdown_table(header, [[f4(x) for x in r] for r in rows])

    pr_exp = sweeps["prad_resonant"].exponent("J") if "prad_resonant" in sweeps else math.nan
    summary = "\n".join(
        [
            "- Demodulation gain Γ = Re[1 − H(e^{jω dt})] (η's filter eats part of the dither "
            "signal): "
            + "; ".join(
                f"{e.label} {e.gain.min():.2f} to {e.gain.max():.2f}"
                for k, e in errs.items()
                if k != "steering_noise_on"
            )
            + f". On the quadratic the averaged estimate is Γ⊙∇J to {np.nanmax(qq.J):.0e}.",
            f"- Bias at frozen θ̂ relative to Γ⊙∇J: exponent in a {pp.exponent('J'):.2f} (pRad "
            f"G_J), {pp.exponent('h'):.2f} (pRad G_h), {ss.exponent('J'):.2f} / "
            f"{ss.exponent('h'):.2f} (steering); at the paper's a it is "
            f"{paper_value(pp, 'J'):.1e} (pRad) and {paper_value(ss, 'J'):.1e} (steering), "
            f"while the gain alone makes the estimate {paper_value(pp, 'J_raw'):.0%} and "
            f"{paper_value(ss, 'J_raw'):.0%} off ∇J. The predicted a² term (third "
            f"derivatives) removes {half_J / half_J2:.0f}× of the pRad bias at a_paper/2. A "
            f"resonant set (12 = 5 + 7) is first order: exponent {pr_exp:.2f}.",
            f"- Lag: on an open-loop ramp the estimate lags by τ·ω_f = "
            f"{lag_ratio.min():.2f} to {lag_ratio.max():.2f} (theory 1).",
            "- Along runs (after the warm-up), median 1 − cos(G_J, ∇J): "
            + ", ".join(f"{e.label} {quantiles(e.cosJ)[0]:.3f}" for e in errs.values())
            + "; the estimate is a descent direction in "
            + ", ".join(f"{descent[k]:.0%}" for k in errs)
            + " of the steps. The ripple of the demodulated products, not the O(a²) bias, "
            "sets these errors.",
            f"- Near ∇h = 0 (steering) the relative error of G_h grows like 1/‖∇h‖ once the "
            f"absolute error (noise, second-order ripple) dominates: "
            f"{sg_on['inst_med'][0]:.0f} (noise on) and {sg['noise off']['inst_med'][0]:.1f} "
            f"(noise off) at ‖∇h‖ = {sg_on['norm'][0]:.3f}, against "
            f"{sg_on['inst_med'][-1]:.1f} at {sg_on['norm'][-1]:.1f}.",
            "- Warm-up: the start-up transient decays as e^(−ω_f t); after it the error is at "
            "the ripple floor, so longer warm-ups do not help. Without any warm-up, unsafe "
            "starts take "
            + ", ".join(f"{v:.0f}×" for v in big.values())
            + " larger first steps (pRad, steering).",
        ]
    )
    return [
        ("Summary", summary),
        (
            "Setup",
            "Each plant runs with its paper parameters (`es_defaults`); steering in a knob unit "
            "of 1 mrad (see the `steering` study). Errors after the warm-up, pooled over steps "
            "and episodes. Γ: demodulation gain per knob; descent: fraction of adapting steps "
            "with cos(G_J, ∇J) > 0.\n\n"
            + markdown_table(["plant", "Γ", "descent", "run"], gain_rows),
        ),
        (
            "1. Along Safe ES runs: error quantiles",
            "Against ∇J, ∇h at θ̂ (raw). 1 − cos: direction error (0 same, 1 orthogonal, 2 "
            "opposite); mag: |‖G‖ − ‖∇‖|/‖∇‖. Figure: `along_runs.png`.\n\n"
            + tab(head, raw_rows)
            + "\nAgainst Γ⊙∇J, Γ⊙∇h (what the estimator converges to at frozen θ̂):\n\n"
            + tab(head, cor_rows)
            + "\nErrors of η_J, η_h against J(θ̂), h(θ̂) (absolute; they include the O(a) "
            "ripple of the dither and, with noise, the filtered noise):\n\n"
            + tab(
                [
                    "plant",
                    "η_J med",
                    "η_J 90 %",
                    "η_J max",
                    "J unit",
                    "η_h med",
                    "η_h 90 %",
                    "η_h max",
                ],
                eta_rows,
            )
            + "\nThe ripple of the demodulated products (frequencies ωᵢ ± ωⱼ and 2ωᵢ, "
            "attenuated by the G filter only as ω_f/√(ω_f² + ν²)) dominates these numbers "
            "wherever ω_f is not small against the frequency differences (pRad: ω_f = 10 against "
            "differences of 2 rad/s; steering: 1 against 0.375; LEBT: 10 against 2); the "
            "magnitude error comes from the ripple and from Γ. The quadratic (ω_f = 2 against "
            "a difference of 4 rad/s, Γ ≈ 0.93 to 0.98) has the smallest errors.",
        ),
        (
            "2. Frozen θ̂: bias against the dither amplitude",
            f"k = 0; window of {size.window_periods} periods of the fundamental frequency, "
            "Hann-weighted, after a 30/ω_f transient; median over θ̂ (pRad: default and ±10 % "
            "starts; steering: u* and three settings within ±0.2 unit; quadratic: four random "
            "points). Exponent: least-squares slope on a ≤ a_paper. c: the predicted a² "
            "coefficient from finite-difference third derivatives. LEBT not swept (each "
            "exact Jacobian costs ~1 ms; the window needs ~10⁴ steps per amplitude). "
            "Figure: `bias_vs_a.png`.\n\n"
            + tab(
                [
                    "case",
                    "a_paper",
                    "Γ",
                    "exp. G_J",
                    "exp. G_h",
                    "err vs Γ⊙∇J, a_paper/2",
                    "after a²c",
                    "err vs Γ⊙∇J, a_paper",
                    "after a²c",
                    "err vs ∇J, a_paper",
                ],
                sweep_rows,
            )
            + "\nNear ∇h = 0 (steering, centroid y = d − δ, d = 2.88 mm the collimator's "
            "centre): relative error of G_h against ‖∇h‖. Figure: `bias_vs_a.png`, right.\n\n"
            + tab(
                [
                    "noise",
                    "δ [mm]",
                    "‖∇h‖",
                    "instantaneous med",
                    "instantaneous 90 %",
                    "window average",
                ],
                sg_rows,
            ),
        ),
        (
            "3. Filter rate ω_f and frequency set",
            "Closed loop at the paper's k·ω_f (warm-up ≥ 10/ω_f), medians over adapting steps; "
            "'lag' is the error a delay of 1/ω_f alone would cause, (1/ω_f)·‖d∇J/dt‖/‖∇J‖. "
            "Figure: `omega_f.png`.\n\n"
            + tab(
                [
                    "plant",
                    "ω_f",
                    "min Γ",
                    "rel. err vs ∇J",
                    "vs Γ⊙∇J",
                    "lag",
                    "1 − cos",
                    "settings clipped",
                ],
                wf_rows,
            )
            + "\nOpen-loop ramp (quadratic, θ = θ₀ + r·t with r = 0.1/s per knob, k = 0): "
            "fitted lag\n\n"
            + tab(["ω_f", "1/ω_f [s]", "τ [s]", "τ·ω_f"], lag_rows)
            + "\npRad along Safe ES runs by frequency set (paper's a, k, ω_f):\n\n"
            + tab(
                [
                    "set",
                    "Γ",
                    "1−cos G_J med",
                    "90 %",
                    "mag G_J med",
                    "90 %",
                    "1−cos vs Γ⊙∇J med",
                    "90 %",
                ],
                set_rows,
            ),
        ),
        (
            "4. Warm-up",
            "Error of G_J after W slowest dither periods of k = 0 from G = 0 (median over θ̂), "
            "the start-up transient e^(−ω_f t) it contains, and the ripple floor (median after "
            "30/ω_f). Then the first adapting period after a warm-up of W periods (largest θ̂ "
            "step; lowest h(θ̂) − h(θ̂₀) over two periods). Figure: `warmup.png`.\n\n"
            + tab(["plant", "W", "error", "e^(−ω_f t)", "ripple floor"], warm_rows)
            + "\n"
            + tab(["plant", "W", "1−cos(G_J, ∇J)", "largest θ̂ step", "worst Δh"], eff_rows),
        ),
    ]

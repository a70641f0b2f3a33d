r"""LEBT steering: recovery from a detuned start (paper, "Experimental LEBT Tuning").

The paper's in-hardware demonstration, on the surrogate of :mod:`cbf_tune.plants.steering`:
the three LEBT steerers start at the manual optimum (the model's constrained optimum, I_b ≈
−1.8 mA with I_c = −0.5 mA on the barrier), are detuned, and Safe ES with the paper's
parameters (dt = 0.359 s, a = 0.1, k = 0.03, ω_f = 1, ω = 1, 1.375, 1.75, c = 1, M⁺ = 1e4,
warm-up 35 steps) and the paper's 10-point averaged noisy measurements must bring them back.
The paper reports
I_b recovered to −1.8 mA with I_c near −0.5 mA within about 100 steps.

Detuning
--------
From the minimum-norm optimal setting u*
(:meth:`cbf_tune.plants.steering.SteeringPlant.min_norm_setting` at the constrained optimal
centroid), one steerer, TBSM502P01, is moved by a fixed offset of
±0.5 mrad (±0.1 data-sheet unit):

* ``unsafe`` (+0.5 mrad): |I_b| falls and |I_c| rises past 0.5 mA (h < 0), the paper's
  situation ("save an accelerator system operating unsafely");
* ``safe`` (−0.5 mrad): |I_b| falls with |I_c| below 0.5 mA (h > 0).

The detuning is fixed; the seed sets the measurement noise (10 episodes advanced together,
each with its own noise).

Knob units
----------
(a) The paper's parameters in the data sheet's knob unit (5 mrad): the linearized loop is
unstable on the stiff y' direction (:mod:`cbf_tune.plants.steering`, "Known limit"): Euler gradient
descent through the first-order estimator is stable only for Hessian eigenvalues
λ < 1/(k·ω_f·dt) = 93 per unit², and the stiff eigenvalue is about 480 at u*. The study
computes both numbers and shows what the run does.

(b) The same algorithm, same a, k, c, M⁺, dt, frequencies and warm-up, with a knob unit of
0.5 mrad (:data:`~.cases.UNIT_MRAD`, the plant's ``kick_per_unit=0.5`` option; the paper
states no unit for its steerers, and the data sheet says the paper's gains recover in units
of 0.75 mrad or less): an eigenvalue scales with the square of the unit, so the stiff one
becomes 480/100 ≈ 4.8 < 93, and the dither a = 0.1 is 0.05 mrad instead of 0.5 mrad. In the
data sheet's units this is exactly a/f, k/f², c·f², M⁺/f² with f = 10 (checked in the run to
rounding); every rate in time (c·k·ω_f, ω_f, the dither) stays the paper's. A scan over the unit
(0.5 to 5 mrad) shows where the recovery breaks down.

A drift case follows: from u*, the orbit error y₀ drifts as a slow sine (0.3 mm, period 1000
steps = 359 s) and Safe ES (unit (b)) tracks the moving line of optima, against the
setting frozen at u*.

Numbers are the noise-free model at θ̂ (``record_exact``) unless called "measured" (the
10-point averaged noisy reading at θ = θ̂ + S, what the machine shows).

Modules: :mod:`.cases` (the runs and their per-run numbers), :mod:`.plots` (figures),
:mod:`.report` (the report's sections); this one computes and checks.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.steering import (
    DETUNE_MRAD,
    detuned_start,
    manual_optimum,
)
from cbf_tune.comparisons.study import Check, StudyContext
from cbf_tune.plants.steering import (
    A_MATRIX,
    I_C_LIMIT,
    KICK_PER_UNIT,
    N_AVERAGE,
    NOISE_IC,
    W_H,
    SteeringPlant,
)

from cbf_tune import RunResult, SineDrift, default_params

from . import cases
from .cases import med_range
from .plots import drift_figure, recovery_figure, scan_figure
from .report import sections

__all__ = ["FULL", "NAME", "REDUCED", "TITLE", "Size", "checks", "compute", "figures", "sections"]

NAME = "steering"
TITLE = "LEBT steering: Safe ES recovers a detuned beam (paper, Experimental LEBT Tuning)"
#: Bound of the study's run time at full size [s] (the whole ``reproduce all`` fits in 10 min).
TIME_BUDGET_S = 120.0


@dataclass(frozen=True)
class Size:
    """Episodes advanced together and steps per run (warm-up included)."""

    episodes: int
    steps: int
    scan_steps: int
    drift_steps: int


FULL = Size(episodes=10, steps=600, scan_steps=300, drift_steps=1035)
REDUCED = Size(episodes=4, steps=300, scan_steps=150, drift_steps=1035)


def compute(ctx: StudyContext) -> dict[str, Any]:
    """Stability numbers; recovery runs in 5 mrad and UNIT_MRAD units; unit scan; drift."""
    size, seed = ctx.size, ctx.seed
    B = size.episodes
    exact = SteeringPlant(noise=False)
    par = default_params(exact)
    w = par.warmup_steps
    u_star, y_star = manual_optimum()
    _, _, so = exact.values(u_star)

    # ---------------------------------------------------- stability numbers
    bound = 1.0 / (par.k * par.omega_f * par.dt)
    lam_star = np.linalg.eigvalsh(cases.hessian(exact, u_star))
    lam_zero = np.linalg.eigvalsh(cases.hessian(exact, np.zeros(3)))
    f_scaled = KICK_PER_UNIT / cases.UNIT_MRAD
    # an eigenvalue in units of s mrad is λ·(s/5)²: the largest stable unit
    s_max = KICK_PER_UNIT * math.sqrt(bound / lam_star.max())
    # largest y' excursion of the dither per mrad of knob unit: Σ|A₂ⱼ|·a [mrad/mrad]
    yp_swing = float(np.abs(np.asarray(A_MATRIX[1])).sum() * par.a)

    # ------------------------------------------------------- recovery runs
    runs: dict[str, dict[str, tuple[SteeringPlant, RunResult]]] = {}
    stats: dict[str, dict[str, cases.CaseStats]] = {}
    starts: dict[str, dict[str, float]] = {}
    for kind in DETUNE_MRAD:
        u0 = detuned_start(kind)
        _, h0, s0 = exact.values(u0)
        starts[kind] = {"Ib": float(s0["I_b"]), "Ic": float(s0["I_c"]), "h": float(h0[0])}
        runs[kind] = {}
        stats[kind] = {}
        for case, unit in (("paper", KICK_PER_UNIT), ("scaled", cases.UNIT_MRAD)):
            with ctx.timed(f"recovery runs, {unit:g} mrad/unit"):
                plant, res = cases.run_case(unit, u0, episodes=B, steps=size.steps, seed=seed)
            runs[kind][case] = (plant, res)
            stats[kind][case] = cases.case_stats(plant, res, par)

    # the rescaled run equals the data-sheet-unit run with a/f, k/f², c·f², M⁺/f²
    eq_par = cases.equivalent_params(par, f_scaled)
    with ctx.timed("equivalent data-sheet-unit run"):
        _, eq_res = cases.run_case(
            KICK_PER_UNIT, detuned_start("unsafe"), episodes=B, steps=size.steps, seed=seed,
            params=eq_par,
        )  # fmt: skip
    res_b = runs["unsafe"]["scaled"][1]
    eq_diff = float(np.abs(res_b.theta_hat / f_scaled - eq_res.theta_hat).max())

    # ---------------------------------------------------------- unit scan
    scan: dict[str, list[np.ndarray]] = {k: [] for k in ("Ib100", "Ib_end", "h100", "h_end")}
    scan_first: list[np.ndarray] = []
    for unit in cases.UNIT_SCAN_MRAD:
        with ctx.timed("knob-unit scan"):
            _, res = cases.run_case(
                unit, detuned_start("unsafe"), episodes=B, steps=size.scan_steps, seed=seed
            )
        i100 = min(cases.PAPER_STEPS, res.n_steps) - 1
        scan["Ib100"].append(res.J_exact[i100])
        scan["Ib_end"].append(res.J_exact[-1])
        scan["h100"].append(res.h_exact[i100, :, 0])
        scan["h_end"].append(res.h_exact[-1, :, 0])
        scan_first.append(cases.settled_index(res.J_exact <= cases.I_B_RECOVERED))
    scan_arr = {k: np.array(v) for k, v in scan.items()}

    # ------------------------------------------------------------- drift
    period_s = cases.DRIFT_PERIOD_STEPS * par.dt
    drift = SineDrift([cases.DRIFT_Y0_MM, 0.0], period_s)
    with ctx.timed("drift run"):
        _, res_d = cases.run_case(
            cases.UNIT_MRAD, u_star, episodes=B, steps=size.drift_steps, seed=seed, drift=drift
        )
    frozen_plant = SteeringPlant(noise=False, drift=drift)
    Jf = np.array([float(frozen_plant.values(u_star, t=t)[0]) for t in res_d.t])
    hf = np.array([float(frozen_plant.values(u_star, t=t)[1][0]) for t in res_d.t])
    # quasi-steady lag of the CBF filter: ḣ + c·k·ω_f·h = ḣ_drift  ⇒  |h| ≤ max|ḣ_drift|/(ckω_f)
    hdot = np.gradient(hf, res_d.t)
    rate = par.c * par.k * par.omega_f
    pred = -float(np.abs(hdot[w:]).max()) / rate
    hd = res_d.h_exact[w:, :, 0]
    Ibd = res_d.J_exact[w:]
    drift_tab = {
        "h_min_es": hd.min(axis=0),
        "h_q05_es": np.quantile(hd, 0.05, axis=0),
        "Ib_worst_es": Ibd.max(axis=0),
        "Ib_median_es": np.median(Ibd, axis=0),
        "unsafe_es": (hd < 0).mean(axis=0),
    }
    frozen = {"Ib": Jf, "h": hf, "pred": pred}
    drift_loss = float(Jf[w:].max() - cases.I_B_OPT)
    drift_won = float((Jf[w:].max() - np.median(drift_tab["Ib_worst_es"])) / drift_loss)

    i100 = min(cases.PAPER_STEPS, size.steps)
    data: dict[str, Any] = {
        "lambda_max_u_star": float(lam_star.max()),
        "stability_bound": bound,
        "s_max_mrad": s_max,
        "equivalence_max_diff": eq_diff,
        "drift_pred": pred,
    }
    for kind in DETUNE_MRAD:
        for case, st in stats[kind].items():
            data[f"{kind}_{case}"] = {
                "Ib_end": st.Ib_end.tolist(),
                "Ic_end": st.Ic_end.tolist(),
                "Ib_100": st.Ib_at[i100].tolist(),
                "settled": st.settled.tolist(),
                "h_hat_min": st.h_hat_min.tolist(),
                "h_meas_min": st.h_meas_min.tolist(),
                "delta_thm2": st.delta_thm2.tolist(),
            }
    data["drift"] = {k: v.tolist() for k, v in drift_tab.items()}
    return {
        **data,
        "params": par,
        "eq_params": eq_par,
        "u_star": u_star,
        "y_star": y_star,
        "optimum_signals": so,
        "lam_star": lam_star,
        "lam_zero": lam_zero,
        "f_scaled": f_scaled,
        "yp_swing": yp_swing,
        "runs": runs,
        "stats": stats,
        "starts": starts,
        "scan": scan_arr,
        "scan_settled": scan_first,
        "drift_run": res_d,
        "drift_y0": 1.5 + np.array([drift(t)[0] for t in res_d.t]),
        "drift_table": drift_tab,
        "frozen": frozen,
        "drift_loss": drift_loss,
        "drift_won": drift_won,
        "period_s": period_s,
        "i100": i100,
    }


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    """Eigenvalue bound, recovery in both units, safety, Theorem 2, equivalence, the drift."""
    size, B, i100 = ctx.size, ctx.size.episodes, data["i100"]
    par, lam_star, bound, f_scaled = (
        data["params"],
        data["lam_star"],
        data["stability_bound"],
        data["f_scaled"],
    )
    stats, eq_diff, drift_tab, frozen = (
        data["stats"],
        data["equivalence_max_diff"],
        data["drift_table"],
        data["frozen"],
    )
    Jf, hf, pred, w = frozen["Ib"], frozen["h"], frozen["pred"], par.warmup_steps
    drift_loss, drift_won, period_s = data["drift_loss"], data["drift_won"], data["period_s"]
    sa, sb = stats["unsafe"]["paper"], stats["unsafe"]["scaled"]
    ssb = stats["safe"]["scaled"]
    n_rec_a = int((sa.Ib_at[i100] <= cases.I_B_RECOVERED).sum())
    n_rec_b = int((sb.Ib_at[i100] <= cases.I_B_RECOVERED).sum())
    n_end_b = int((sb.Ib_end <= cases.I_B_RECOVERED).sum())
    # "I_c near −0.5 mA": within 0.05 mA, i.e. |h| ≤ 0.5 (h = 10·(0.5 + I_c))
    near_ic = np.abs(sb.Ic_end + I_C_LIMIT) <= 0.05
    sigma_h = W_H * NOISE_IC / math.sqrt(N_AVERAGE)
    return [
        Check(
            "Eigenvalue bound: with the paper's gains in 5 mrad units the stiff Hessian "
            f"eigenvalue exceeds 1/(k·ω_f·dt), in {cases.UNIT_MRAD:g} mrad units it does not",
            bool(lam_star.max() > bound > lam_star.max() / f_scaled**2),
            f"λ_max(u*) = {lam_star.max():.0f} per unit² (5 mrad), "
            f"{lam_star.max() / f_scaled**2:.1f} ({cases.UNIT_MRAD:g} mrad); bound {bound:.1f}",
        ),
        Check(
            f"(a) Paper's parameters in 5 mrad units: I_b recovered (≤ −1.75 mA) at step "
            f"{i100} (paper: −1.8 mA within ~100 steps)",
            n_rec_a == B,
            f"{n_rec_a}/{B} seeds; I_b at step {i100} {med_range(sa.Ib_at[i100])} mA, at step "
            f"{size.steps} {med_range(sa.Ib_end)} mA, I_c {med_range(sa.Ic_end)} mA; clipped steps "
            f"{med_range(sa.clipped, '.0f')} (optimum −1.8 mA)",
        ),
        Check(
            f"(b) {cases.UNIT_MRAD:g} mrad units: I_b recovered (≤ −1.75 mA) at step {i100} "
            f"(paper: within ~100 steps)",
            n_rec_b == B,
            f"{n_rec_b}/{B} seeds; I_b at step {i100} {med_range(sb.Ib_at[i100])} mA; stays "
            f"≤ −1.75 mA from step {cases.step_range(sb.settled)}",
        ),
        Check(
            f"(b) {cases.UNIT_MRAD:g} mrad units: at step {size.steps} I_b ≤ −1.75 mA and I_c "
            "within "
            f"0.05 mA of −0.5 mA (paper: I_b −1.8 mA, I_c near −0.5 mA)",
            bool(n_end_b == B and near_ic.all()),
            f"I_b {med_range(sb.Ib_end)} mA ({n_end_b}/{B} recovered), "
            f"I_c {med_range(sb.Ic_end)} mA "
            f"({int(near_ic.sum())}/{B} within 0.05 mA); I_c at step {i100}: "
            f"{med_range(sb.Ic_at[i100])} mA",
        ),
        Check(
            "(b) Safe-side start stays safe: h(θ̂) ≥ 0 at every step (practical safety)",
            bool((ssb.h_hat_min >= 0).all()),
            f"min h(θ̂) {med_range(ssb.h_hat_min)}, min h at θ̂ + S {med_range(ssb.h_theta_min)}, "
            f"min measured h {med_range(ssb.h_meas_min)}; I_b at step {size.steps} "
            f"{med_range(ssb.Ib_end)} mA (slower: the y direction is the soft one)",
        ),
        Check(
            "(b) Unsafe start: h rises at the CBF rate, Theorem 2 "
            "h ≥ h₀·e^{−ckω_f t} − δ with δ within 3 σ of one h reading "
            f"(3 σ_h = {3 * sigma_h:.2f})",
            bool((sb.delta_thm2 <= 3 * sigma_h).all()),
            f"δ = {med_range(sb.delta_thm2)}; "
            f"h(θ̂) ≥ −0.1 from step {cases.step_range(sb.first_practical)}; "
            f"steps with h(θ̂) < 0: {med_range(sb.unsafe_hat, '.0f')} of {size.steps}",
        ),
        Check(
            f"The {cases.UNIT_MRAD:g} mrad run is the data-sheet-unit run with a/{f_scaled:g}, "
            f"k/{f_scaled**2:g}, c·{f_scaled**2:g}, M⁺/{f_scaled**2:g} (a change of "
            "knob unit, not of the algorithm): same θ̂ to rounding",
            eq_diff < 1e-9,
            f"largest difference in θ̂: {eq_diff:.2e} data-sheet units over {B} × {size.steps} "
            "steps",
        ),
        Check(
            "Drift, unsafe half: Safe ES limits the excursion below h = 0 (min h(θ̂) higher "
            "than with the setting frozen at u*)",
            bool((drift_tab["h_min_es"] > hf[w:].min()).all()),
            f"min h(θ̂) {med_range(drift_tab['h_min_es'], '.2f')} vs frozen {hf[w:].min():.2f}",
        ),
        Check(
            "Drift, unsafe half: the excursion is the CBF filter's first-order lag, "
            "−max(abs ḣ_drift)/(c·k·ω_f), within a factor 2 (a quasi-steady estimate that ignores "
            "the estimator's own lag 1/ω_f and the dither)",
            bool(0.5 <= np.median(drift_tab["h_min_es"]) / pred <= 2.0),
            f"min h(θ̂) {med_range(drift_tab['h_min_es'], '.2f')}, estimate {pred:.2f} "
            f"(ratio {np.median(drift_tab['h_min_es']) / pred:.2f})",
        ),
        Check(
            "Drift, safe half: Safe ES wins back at least half of the I_b the frozen setting "
            "loses (tracking the moving optimum towards the barrier)",
            bool(np.median(drift_tab["Ib_worst_es"]) <= Jf[w:].max() - 0.5 * drift_loss),
            f"worst I_b(θ̂) {med_range(drift_tab['Ib_worst_es'])} mA "
            f"vs frozen {Jf[w:].max():.3f} mA "
            f"(optimum −1.800): {drift_won:.0%} of the loss won back. Along y, the direction the "
            f"orbit drifts, J is soft (Hessian eigenvalue "
            f"{lam_star[1] / f_scaled**2:.2f} per unit²), so k·ω_f·λ ≈ "
            f"{par.k * par.omega_f * lam_star[1] / f_scaled**2:.4f}/s: a time constant of "
            f"{1 / (par.k * par.omega_f * lam_star[1] / f_scaled**2):.0f} s against the "
            f"drift's period of {period_s:.0f} s",
        ),
    ]


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    """Recovery from each detuned start, the knob-unit scan, the drift case."""
    B, w = ctx.size.episodes, data["params"].warmup_steps
    for kind in DETUNE_MRAD:
        yield f"recovery_{kind}_start", recovery_figure(data["runs"][kind], kind, w, B)
    yield (
        "knob_unit_scan",
        scan_figure(
            list(cases.UNIT_SCAN_MRAD), data["scan"], data["s_max_mrad"], ctx.size.scan_steps
        ),
    )
    yield "drift", drift_figure(data["drift_run"], data["frozen"], data["drift_y0"], B)

r"""Gradient-estimate accuracy of Safe ES: bias O(a²), demodulation gain, lag 1/ω_f, warm-up.

Safe ES never sees ∇J or ∇h: it estimates them by demodulating the dithered measurements,
G_J = LPF[(J(θ̂ + S) − η_J)·M], with first-order filters of rate ω_f for G and η (paper eqs.
gj_dyn–etah_dyn). The paper's theory states that the estimator states converge to
μ = (∇J, J, ∇h, h) + O(a) at the current θ̂ (its Theorem 1, with ω_f and k small enough). This
study measures how close they are, on the model plants where the exact values at θ̂ are
known (``record_exact``).

What the estimate is, exactly (derived here, checked by the study)
------------------------------------------------------------------
At frozen θ̂ (k = 0), averaged over the dither, component i of G_J is

    Ḡ_i = Γ_i·(∂_iJ + a²·c_i + O(a³)),   Γ_i = Re[1 − H(e^{jω_i dt})],
    H(z) = dt·ω_f / (z − 1 + dt·ω_f),

(O(a⁴) when no sum of four frequencies ±ω_j±ω_k±ω_l±ω_m equals ω_i, e.g. pRad's odd
integers 5, 7, 11, 13; the dither is a sum of sines, so every product of three sines is a
sum of sines and passes the same gain Γ_i),

* Γ_i is the **demodulation gain**: η_J, a low-pass of rate ω_f, also follows part of the
  dither's own oscillation at ω_i and subtracts it from J before demodulation; in continuous
  time Γ_i = ω_i²/(ω_i² + ω_f²). It does not depend on a, and it is far from 1 with the
  paper's choice "ω_f of the order of ω_i" (pRad: 0.19 to 0.64). The theory's O(a) claim is
  about the limit of a small ω_f.
* c_i = (1/3)·Σ_jkl ∂_jkl J · ⟨s_i s_j s_k s_l⟩ (s = sin ωt, ⟨⟩ the time average): the
  **O(a²) bias** from the third derivatives. It is close to, but not equal to, the gradient of
  J averaged over the dither orbit (that would weigh ∂_iii J by 1/4 instead of 1/8).
* A frequency set with ω_i = ω_j + ω_k (or ω_j − ω_k) adds an O(a) bias from the
  second derivatives (shown with pRad and ω = 5, 7, 12, 13).

So the like-with-like comparisons are: Ḡ against Γ⊙∇J(θ̂) (the error is then the O(a²)
bias: fitted exponent ≈ 2), and against Γ⊙(∇J + a²c) (the residual is higher order).
Along runs (k > 0) the instantaneous estimate also carries the ripple of the demodulated
products (at ω_i ± ω_j, 2ω_i, attenuated only by ω_f/√(ω_f² + ν²)) and lags the moving
gradient by the filter's time constant 1/ω_f (measured here on an open-loop ramp).

Parts
-----
1. Along Safe ES runs on each model plant (pRad, steering with noise off and on, quadratic,
   and the LEBT if registered): cosine and magnitude errors of G_J, G_h against ∇J, ∇h at θ̂,
   raw and gain-corrected, and the errors of η_J, η_h; quantile table; where the estimate is
   poor (warm-up, small ‖∇h‖).
2. Frozen θ̂ (k = 0): error against a on pRad (three frequency sets), steering and the
   quadratic; fitted exponents.
3. ω_f: closed-loop error against ω_f at a fixed adaptation rate k·ω_f (pRad, quadratic), and
   the lag on an open-loop ramp of θ (quadratic).
4. Warm-up: error at the end of a warm-up of W dither periods, and the first adapting period.

The steering plant is used in a knob unit of 1 mrad (the plant's ``kick_per_unit`` option,
:mod:`cbf_tune.comparisons.studies.common.steering`): in the data sheet's 5 mrad unit the paper's
gains are unstable on it (the ``steering`` study).

Modules: :mod:`.estimators` (the theory's terms and the error measures), :mod:`.experiments`
(the four parts and their sizes), :mod:`.plots`, :mod:`.report`; this one computes and checks.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.steering import (
    SCALED_UNIT_MRAD,
    detuned_start,
    manual_optimum,
    steering_plant,
    to_units,
)
from cbf_tune.comparisons.studies.common.sweeps import run_parts
from cbf_tune.comparisons.study import Check, StudyContext

from cbf_tune import default_params, make_plant

from .estimators import demod_gain, fundamental, quantiles, rel_err, third_derivatives
from .experiments import (
    FULL,
    PRAD_SETS,
    REDUCED,
    SET_LABEL,
    PlantSetup,
    RunErrors,
    Size,
    Sweep,
    a_sweep,
    along_runs,
    omega_f_sweep,
    paper_value,
    ramp_lag,
    set_errors,
    small_gradient,
    steering_setup,
    warmup_effect,
)
from .plots import figures
from .report import sections

__all__ = [
    "FULL",
    "NAME",
    "REDUCED",
    "TITLE",
    "Size",
    "checks",
    "compute",
    "demod_gain",
    "figures",
    "fundamental",
    "sections",
    "third_derivatives",
]

NAME = "gradients"
TITLE = "Gradient-estimate accuracy of Safe ES: O(a²) bias, demodulation gain, lag, warm-up"

#: Bound of the study's run time at full size [s] (the whole ``reproduce all`` fits in 10 min).
TIME_BUDGET_S = 150.0
#: Exponent of the O(a²) bias and the tolerance of the check. The fit uses a ≤ a_paper, where
#: the residual after the predicted a² term is at least ten times smaller than the a² term
#: itself (measured at a_paper/2 for pRad and steering, a check of this study): a higher-order
#: term that small moves the fitted slope by about 0.2 at most. ±0.5 also covers pRad's
#: contact term ((X − r_p)⁺)², summed on a grid: C¹ only, its third derivative jumps where a
#: grid point of the envelope crosses the pipe radius inside the dither orbit.
BIAS_EXPONENT = 2.0
BIAS_TOL = 0.5


def compute(ctx: StudyContext) -> dict[str, Any]:
    """The four parts: along runs, frozen θ̂ against a, ω_f and the lag, the warm-up."""
    size, seed = ctx.size, ctx.seed
    prad = make_plant("prad")
    par_p = default_params(prad)
    st = steering_plant(SCALED_UNIT_MRAD, noise=False, seed=seed)
    par_s = default_params(st)
    q = make_plant("quadratic")
    q_par = default_params(q)
    # ------------------------- 1, 3, 4: every Safe ES run as a cell of one sweep
    prad_c = PlantSetup("prad", {"out_of_bounds": "clip"}, seed)
    th_w = prad_c.make().random_starts(size.prad_episodes, rng=np.random.default_rng(seed))
    B_s = size.steering_episodes
    parts = {
        "along": along_runs(size, seed),
        "omega_f prad": omega_f_sweep(
            prad_c, par_p, th_w, size.omega_f_factors, size.omega_f_adapt_steps["prad"]
        ),
        "omega_f quadratic": omega_f_sweep(
            PlantSetup("quadratic", {"out_of_bounds": "clip"}, seed),
            q_par,
            q.default,
            size.omega_f_factors,
            size.omega_f_adapt_steps["quadratic"],
        ),
        "sets": set_errors(
            prad_c, par_p, th_w, tuple(k for k in size.prad_sets if k != "paper"), size.prad_steps
        ),
        "warm-up pRad": warmup_effect(prad_c, par_p, th_w, size.warmup_periods),
        "warm-up steering": warmup_effect(
            steering_setup(True, seed),
            par_s,
            np.repeat(to_units(detuned_start("unsafe"), SCALED_UNIT_MRAD)[None], B_s, 0),
            size.warmup_periods,
        ),
        "warm-up quadratic": warmup_effect(
            PlantSetup("quadratic", {}, seed), q_par, q.default[None], size.warmup_periods
        ),
    }
    n_runs = sum(len(p.configs) for p in parts.values())
    with ctx.timed(f"1, 3, 4: {n_runs} Safe ES runs (one sweep) and their errors"):
        done = run_parts(ctx, parts)
    errs, notes = done["along"]
    wf = {"prad": done["omega_f prad"], "quadratic": done["omega_f quadratic"]}
    set_errs: dict[str, RunErrors] = {
        key: errs["prad"] if key == "paper" else done["sets"][key] for key in size.prad_sets
    }
    eff = {
        "pRad": done["warm-up pRad"],
        "steering, noise on": done["warm-up steering"],
        "quadratic": done["warm-up quadratic"],
    }

    # ---------------------------------------------------- 2. frozen θ̂, a
    with ctx.timed("2. frozen θ̂: a sweep, small ∇h"):
        rng = np.random.default_rng(seed + 1)
        th_p = np.vstack(
            [prad.default[None], prad.random_starts(size.prad_points - 1, rng=rng, spread=0.1)]
        )
        sweeps: dict[str, Sweep] = {}
        for key in size.prad_sets:
            sweeps[f"prad_{key}"] = a_sweep(
                f"pRad {SET_LABEL[key]}",
                prad,
                th_p,
                par_p.replace(omegas=PRAD_SETS[key]),
                size.a_factors,
                size.window_periods,
                second_order=key != "resonant",
            )
        u_star, _ = manual_optimum()
        # u* and 3 settings within ±0.2 unit (0.2 mrad per steerer) of it
        th_s = to_units(u_star, SCALED_UNIT_MRAD)[None] + np.random.default_rng(seed + 2).uniform(
            -0.2, 0.2, (4, 3)
        )
        th_s[0] = to_units(u_star, SCALED_UNIT_MRAD)
        sweeps["steering"] = a_sweep(
            "steering (1 mrad/unit)", st, th_s, par_s, size.a_factors, size.window_periods
        )
        th_q = q.default[None] + np.random.default_rng(seed + 3).uniform(-1, 1, (4, 2))
        sweeps["quadratic"] = a_sweep(
            "quadratic", q, th_q, q_par, (0.25, 1.0, 4.0), size.window_periods
        )
        sg = {
            "noise off": small_gradient(False, seed, size.window_periods),
            "noise on": small_gradient(True, seed, size.window_periods),
        }

    # ------------------------------- 3. the lag on an open-loop ramp (not a RunConfig)
    with ctx.timed("3. ramp"):
        # ramp 0.1 knob unit per s: ∇J = 2(θ − g) changes by 0.2 per s, well above the residual
        # ripple of a 20 s Hann-weighted fit
        lag = ramp_lag(q, q_par, np.zeros(2), np.full(2, 0.1), size.ramp_factors)

    # ---------------------------------- 4. warm-up curves of the frozen estimates
    curves: dict[str, dict[str, Any]] = {}
    floors: dict[str, float] = {}
    for key, name, par_k, wsteps in (
        ("prad_paper", "pRad", par_p, par_p.warmup_steps),
        ("steering", "steering", par_s, par_s.warmup_steps),
        ("quadratic", "quadratic", q_par, q_par.warmup_steps),
    ):
        s = sweeps[key]
        fr = s.frozen_paper
        if fr is None or s.grad_paper is None:
            continue
        T = 2 * math.pi / min(par_k.omegas) / par_k.dt  # steps per slowest period
        n_max = min(fr.G_J_steps.shape[0], int(5 * T))
        err = np.nanmedian(rel_err(fr.G_J_steps, s.gain * s.grad_paper[None]), axis=1)
        curves[name] = {
            "x": np.arange(n_max) / T,
            "err": err[:n_max],
            "rate": par_k.omega_f * T * par_k.dt,  # ω_f per period
            "warmup": wsteps / T,
        }
        floors[name] = float(np.median(err[fr.n_transient :]))

    descent = {k: float(np.nanmean(e.cosJ[np.isfinite(e.cosJ)] < 1.0)) for k, e in errs.items()}
    rel_med = {
        k: float(np.nanmedian(rel_err(e.res.G_J[e.warmup :], e.res.grad_J[e.warmup :])))
        for k, e in errs.items()
    }
    lag_ratio = lag["tau"] * lag["omega_f"]
    # unsafe starts: the first adapting period's largest step without a warm-up, against the
    # smallest of those with one
    big = {
        k: float(d["step"][0] / np.min(d["step"][1:]))
        for k, d in eff.items()
        if d["W"][0] == 0 and len(d["W"]) > 1 and d["h0_min"][0] < 0
    }
    return {
        "exponents": {k: {"J": s.exponent("J"), "h": s.exponent("h")} for k, s in sweeps.items()},
        "quantiles": {
            k: {
                "cosJ": quantiles(e.cosJ),
                "magJ": quantiles(e.magJ),
                "cosh": quantiles(e.cosh),
                "magh": quantiles(e.magh),
            }
            for k, e in errs.items()
        },
        "descent_fraction": descent,
        "first_step_ratio": big,
        "relative_error_median": rel_med,
        "lag_ratio": lag_ratio.tolist(),
        "lag_omega_f": lag["omega_f"].tolist(),
        "quadratic_gain_error": float(np.nanmax(sweeps["quadratic"].J)),
        "small_gradient_noise_on": {k: v.tolist() for k, v in sg["noise on"].items()},
        "errors": errs,
        "notes": notes,
        "sweeps": sweeps,
        "small_gradient": sg,
        "omega_f": wf,
        "set_errors": set_errs,
        "lag": lag,
        "warmup_curves": curves,
        "warmup_floors": floors,
        "warmup_effect": eff,
        "params": {"prad": par_p, "steering": par_s, "quadratic": q_par},
    }


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    """Gain, O(a²) bias and its coefficient, resonance, lag, small ∇h, descent, warm-up, noise."""
    errs, sweeps, sg, lag, eff = (
        data[k] for k in ("errors", "sweeps", "small_gradient", "lag", "warmup_effect")
    )
    curves, floors, q_par = (
        data["warmup_curves"],
        data["warmup_floors"],
        data["params"]["quadratic"],
    )
    descent, rel_med = data["descent_fraction"], data["relative_error_median"]
    lag_ratio = np.asarray(data["lag_ratio"])
    pp, ss, qq = sweeps["prad_paper"], sweeps["steering"], sweeps["quadratic"]
    half_J, half_J2 = paper_value(pp, "J", 0.5), paper_value(pp, "J2", 0.5)
    checks = [
        Check(
            "Demodulation gain: on the quadratic (no third derivatives) the averaged estimate "
            "equals Γ⊙∇J, Γ = Re[1 − H(e^{jω dt})], to the averaging floor (relative error "
            "< 1e-6) for every a",
            bool(np.nanmax(qq.J) < 1e-6),
            f"largest error {np.nanmax(qq.J):.2e} (a = {', '.join(f'{x:g}' for x in qq.a)}); "
            f"against ∇J itself {np.nanmax(qq.J_raw):.3f} (Γ = "
            f"{np.array2string(qq.gain, precision=3)})",
        ),
        Check(
            f"O(a²) bias at frozen θ̂ (pRad, paper's frequencies): fitted exponent of "
            f"‖Ḡ_J − Γ⊙∇J‖ against a within {BIAS_EXPONENT:g} ± {BIAS_TOL:g}",
            abs(pp.exponent("J") - BIAS_EXPONENT) <= BIAS_TOL,
            f"exponent {pp.exponent('J'):.2f} for G_J, {pp.exponent('h'):.2f} for G_h "
            f"(a ≤ {pp.a_paper:g})",
        ),
        Check(
            f"O(a²) bias at frozen θ̂ (steering, 1 mrad/unit): exponent within "
            f"{BIAS_EXPONENT:g} ± {BIAS_TOL:g}",
            abs(ss.exponent("J") - BIAS_EXPONENT) <= BIAS_TOL,
            f"exponent {ss.exponent('J'):.2f} for G_J, {ss.exponent('h'):.2f} for G_h "
            f"(a ≤ {ss.a_paper:g})",
        ),
        Check(
            "The a² coefficient is the expansion's third-derivative term c: subtracting Γ⊙a²c "
            "lowers the error at a = a_paper/2 by at least 10× (pRad, paper's set)",
            bool(half_J >= 10 * half_J2),
            f"at a = {0.5 * pp.a_paper:g}: {half_J:.2e} → {half_J2:.2e} "
            f"({half_J / half_J2:.0f}×); steering {paper_value(ss, 'J', 0.5):.2e} → "
            f"{paper_value(ss, 'J2', 0.5):.2e}",
        ),
        Check(
            "With the paper's parameters the demodulation gain is far from 1 (the theory's "
            "μ = D + O(a) needs ω_f ≪ ω): against ∇J itself the averaged estimate is off by "
            "more than 10 % (pRad, steering)",
            bool(paper_value(pp, "J_raw") > 0.1 and paper_value(ss, "J_raw") > 0.1),
            f"pRad {paper_value(pp, 'J_raw'):.2f} (Γ = {np.array2string(pp.gain, precision=2)}), "
            f"steering {paper_value(ss, 'J_raw'):.2f} (Γ = "
            f"{np.array2string(ss.gain, precision=2)}); the bias proper is "
            f"{paper_value(pp, 'J'):.1e} and {paper_value(ss, 'J'):.1e}",
        ),
    ]
    if "prad_resonant" in sweeps:
        pr = sweeps["prad_resonant"]
        checks.append(
            Check(
                "A frequency set with ω₃ = ω₁ + ω₂ (5, 7, 12, 13) has an O(a) bias: exponent "
                "within 1 ± 0.5",
                abs(pr.exponent("J") - 1.0) <= 0.5,
                f"exponent {pr.exponent('J'):.2f} (G_J), {pr.exponent('h'):.2f} (G_h); error "
                f"at the paper's a {paper_value(pr, 'J'):.2e} vs {paper_value(pp, 'J'):.2e} "
                f"for the paper's set",
            )
        )
    ok_lag = lag["omega_f"] <= 4 * q_par.omega_f
    checks.append(
        Check(
            "The estimate lags a moving gradient by 1/ω_f (open-loop ramp, quadratic, ω_f up "
            "to 4× the plant's): τ·ω_f within 1 ± 0.25",
            bool(np.all(np.abs(lag_ratio[ok_lag] - 1.0) <= 0.25)),
            "τ·ω_f = "
            + ", ".join(f"{r:.2f} (ω_f {w:g})" for r, w in zip(lag_ratio, lag["omega_f"])),
        )
    )
    sg_on = sg["noise on"]
    checks.append(
        Check(
            "Near ∇h = 0 the estimate of ∇h is poor: with noise, the relative error of G_h at "
            "the smallest ‖∇h‖ is ≥ 10× that at the largest (steering, frozen θ̂)",
            bool(sg_on["inst_med"][0] >= 10 * sg_on["inst_med"][-1]),
            f"median instantaneous error {sg_on['inst_med'][0]:.2f} at ‖∇h‖ = "
            f"{sg_on['norm'][0]:.3g} vs {sg_on['inst_med'][-1]:.2f} at {sg_on['norm'][-1]:.3g}; "
            f"noise off {sg['noise off']['inst_med'][0]:.2f} vs "
            f"{sg['noise off']['inst_med'][-1]:.2f}",
        )
    )
    checks.append(
        Check(
            "Along the runs the estimate is a descent direction, cos(G_J, ∇J) > 0, in at least "
            "90 % of the adapting steps (what gradient descent needs)",
            bool(min(descent.values()) >= 0.9),
            ", ".join(f"{errs[k].label} {v:.1%}" for k, v in descent.items()),
        )
    )
    checks.append(
        Check(
            "Along the runs the estimate is within 10 % of ∇J (median ‖G_J − ∇J‖/‖∇J‖; the "
            "theory's regime of small ω_f, k)",
            bool(max(rel_med.values()) <= 0.1),
            ", ".join(f"{errs[k].label} {v:.2f}" for k, v in rel_med.items()),
        )
    )
    trans = {k: float(math.exp(-c["rate"] * c["warmup"])) for k, c in curves.items()}
    checks.append(
        Check(
            "Each plant's warm-up (es_defaults) lets the start-up transient e^(−ω_f t) fall "
            "below 10 % of the ripple floor of the instantaneous estimate",
            bool(all(trans[k] <= 0.1 * floors[k] for k in trans)),
            ", ".join(
                f"{k}: warm-up {curves[k]['warmup']:.2f} periods, transient {trans[k]:.1e}, "
                f"floor {floors[k]:.2f}"
                for k in trans
            ),
        )
    )
    big = data["first_step_ratio"]
    q_big = float(eff["quadratic"]["step"][0] / np.min(eff["quadratic"]["step"][1:]))
    checks.append(
        Check(
            "Without a warm-up, runs that start unsafe (h < 0) take larger steps in the first "
            "adapting period than with any warm-up tried (G_h starts at 0 and ‖G_h‖⁻², capped "
            "at M⁺, amplifies it while −c·η_h > 0)",
            bool(big) and all(v > 1.0 for v in big.values()),
            ", ".join(
                f"{k}: {v:.1f}× the largest step with a warm-up (worst Δh over two periods "
                f"{eff[k]['dh'][0]:.3f} without, {np.min(eff[k]['dh'][1:]):.3f} at worst with)"
                for k, v in big.items()
            )
            + f"; the quadratic starts safe: {q_big:.1f}×",
        )
    )
    on, off = errs["steering_noise_on"], errs["steering_noise_off"]
    checks.append(
        Check(
            "Steering: measurement noise (10-point average) degrades the direction of G_J "
            "along the run (median and 90 % of 1 − cos)",
            bool(
                quantiles(on.cosJ)[0] > quantiles(off.cosJ)[0]
                and quantiles(on.cosJ)[1] > quantiles(off.cosJ)[1]
            ),
            f"median 1 − cos {quantiles(off.cosJ)[0]:.3f} (noise off) → "
            f"{quantiles(on.cosJ)[0]:.3f} (on); 90 %: {quantiles(off.cosJ)[1]:.3f} → "
            f"{quantiles(on.cosJ)[1]:.3f}",
        )
    )
    return checks

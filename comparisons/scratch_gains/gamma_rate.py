"""Γ compensation: the decay rate of h while the filter is active, against Theorem 2's c·k·ω_f.

Teaching plant ``quadratic`` (J = ‖θ − (2, 2)‖², linear barrier h = (1 − θ₁ − θ₂)/√2), from
its default start (−1.5, −1), noise-free. While the filter is active the exact-gradient
dynamics are ḣ = −c·k·ω_f·h (paper, Theorem 2's rate). The paper's SafeES filters with
G_h ≈ Γ⊙∇h and G_J ≈ Γ⊙∇J, so h falls faster; CompensatedSafeES divides by Γ.

The rate is measured as the slope of −ln h(θ̂) against t by least squares over the steps
where the filter is active and h(θ̂) is between 5 % and 80 % of its value when the filter
first switched on (the transient of the switch and the O(a²) floor at the barrier left out).

    python comparisons/scratch_gains/gamma_rate.py
"""

from __future__ import annotations

import numpy as np

from cbf_tune import ESParams, SafeES, make_plant, tune
from cbf_tune.core.demod import demod_gain
from cbf_tune.core.fast_es import CompensatedSafeES
from cbf_tune.design import DesignLimits, design_from_model

STEPS = 8000


def decay_rate(res) -> tuple[float, int]:
    h = res.h_exact[:, 0, 0]
    act = res.safety_active[:, 0]
    i0 = int(np.argmax(act))
    h_on = h[i0]
    sel = act & (h > 0.05 * h_on) & (h < 0.8 * h_on)
    sel[:i0] = False
    t = res.t[sel]
    slope = np.polyfit(t, np.log(h[sel]), 1)[0]
    return -float(slope), int(sel.sum())


def main() -> None:
    plant = make_plant("quadratic")
    th0 = plant.default
    cases = {
        # the paper's advice "ω_f of the order of ω_i": Γ = 0.50, 0.71
        "ω_f = ω_1 = 7": ESParams(
            dt=0.01, a=0.05, k=0.03, omega_f=7.0, omegas=(7.0, 11.0), c=1.0, warmup_steps=250
        ),
        # Γ far from 1 but the beat |ω_1 − ω_2| = 33 ≫ ω_f: little ripple
        "ω = 7, 40, ω_f = 7": ESParams(
            dt=0.01, a=0.05, k=0.03, omega_f=7.0, omegas=(7.0, 40.0), c=1.0, warmup_steps=250
        ),
        "plant defaults (ω_f = 2)": ESParams.from_mapping(
            {k: v for k, v in plant.es_defaults.items() if k != "steps"}
        ),
    }
    d = design_from_model(
        plant, th0, algo="compensated", limits=DesignLimits(dip=0.1, ripple=0.25), horizon=STEPS
    )
    print(d.table())
    # designed gains are in scaled units (half the ±5 bound range): run them through the scaling
    from cbf_tune.core.scaling import ScaledController

    for label, par in cases.items():
        gam = demod_gain(par.omegas, par.omega_f, par.dt)
        rate = par.c * par.k * par.omega_f
        for cls in (SafeES, CompensatedSafeES):
            res = tune(plant, cls(par, th0), STEPS, progress=False)
            r, n = decay_rate(res)
            print(
                f"{label:<26} Γ = {np.round(gam, 3).tolist()}  {cls.__name__:<18} measured rate "
                f"{r:.4f} /s = {r / rate:.3f} × c·k·ω_f ({rate:.4f} /s), {n} steps fitted"
            )
    par = d.params
    gam = demod_gain(par.omegas, par.omega_f, par.dt)
    rate = par.c * par.k * par.omega_f
    for cls in (SafeES, CompensatedSafeES):
        res = tune(
            plant,
            ScaledController(cls(par, d.scaling.to_scaled(th0)), d.scaling),
            STEPS,
            progress=False,
        )
        r, n = decay_rate(res)
        print(
            f"{'designed':<26} Γ = {np.round(gam, 3).tolist()}  {cls.__name__:<18} measured rate "
            f"{r:.4f} /s = {r / rate:.3f} × c·k·ω_f ({rate:.4f} /s), {n} steps fitted"
        )


if __name__ == "__main__":
    main()

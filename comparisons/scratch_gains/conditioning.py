"""Steering, suboptimal only along the flat valley: Newton Safe ES against gradient descent.

The start is the smallest-norm setting that puts the centroid at y = 1.12 mm, y' = 0
(SteeringPlant.min_norm_setting): I_b = −1.57 mA, h = 1.07 (safe), ∇²J eigenvalues
(0, 1.77, 410) mA per unit² — the issue's "about 1.7 and 419". Reaching I_b ≤ −1.75 mA means
moving along the soft direction.

Exact-gradient descent θ ← θ − α∇J(θ) at the Euler limit: the ES loop's Euler limit is
dt·k·ω_f·λ_max = 1, i.e. α = 1/λ_max with λ_max the largest eigenvalue met on the path (the
fastest step that does not overshoot along the stiff direction); plain descent's own limit is
α < 2/λ_max, shown at α = 1.9/λ_max too.

Newton Safe ES with gains designed from the model (the model Hessian at the start is its
designed P₀), 10 noise seeds; also noise-free, and the compensated gradient Safe ES designed
the same way. Steps are counted from step 0 (warm-up included).

    python comparisons/scratch_gains/conditioning.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from cbf_tune.plants.steering import SteeringPlant
from common import I_B_RECOVERED, run_scaled, timed

from cbf_tune.core.fast_es import CompensatedSafeES, NewtonSafeES
from cbf_tune.design import DesignLimits, design_from_model, hessians

B, STEPS = 10, 400
Y_START = 1.12
LIMITS = DesignLimits(dip=0.5, omega_max=1.75, J_noise=0.03)


def gradient_descent(plant, u0, alpha, max_steps=20_000):
    u = u0.copy()
    for i in range(max_steps + 1):
        e = plant.exact(u)
        if float(e.J) <= I_B_RECOVERED:
            return i, u
        u = np.clip(u - alpha * e.grad_J, plant.lower, plant.upper)
    return -1, u


def first_reached(res) -> np.ndarray:
    rec = res.J_exact <= I_B_RECOVERED
    return np.where(rec.any(0), rec.argmax(0), -1)


def main() -> None:
    exact = SteeringPlant(noise=False)
    u0 = exact.min_norm_setting(Y_START, 0.0)
    e0 = exact.exact(u0)
    lam0 = np.linalg.eigvalsh(hessians(exact, u0)[0][0])
    print(
        f"start u0 = {np.round(u0, 4).tolist()}: I_b = {float(e0.J):.3f} mA, "
        f"h = {float(e0.h[0]):.3f}, "
        f"eig ∇²J = {np.round(lam0, 2).tolist()}"
    )
    # the largest curvature met: along the straight path to the nearest optimal setting
    u_opt = exact.min_norm_setting(0.6367, 0.0)
    path = u0 + np.linspace(0, 1, 21)[:, None] * (u_opt - u0)
    lam_max = float(np.linalg.eigvalsh(hessians(exact, path)[0]).max())
    print(f"λ_max on the path to the constrained optimum: {lam_max:.1f} mA per unit²")
    for fac in (1.0, 1.9):
        n, u = gradient_descent(exact, u0, fac / lam_max)
        print(
            f"exact gradient descent, α = {fac:g}/λ_max: I_b ≤ −1.75 after {n} steps "
            f"(h there {float(exact.exact(u).h[0]):.3f})"
        )
    th0 = np.repeat(u0[None], B, axis=0)
    for algo, cls in (("newton", NewtonSafeES), ("compensated", CompensatedSafeES)):
        with timed(f"design {algo}"):
            d = design_from_model(
                SteeringPlant(noise=True),
                u0,
                algo=algo,
                limits=LIMITS,
                J_goal=I_B_RECOVERED,
                horizon=STEPS,
            )
        print(d.table())
        for noise in (True, False):
            plant = SteeringPlant(noise=noise, seed=0, out_of_bounds="clip")
            res = run_scaled(plant, cls, d.params, th0 if noise else u0[None], STEPS, d.scaling)
            fr = first_reached(res)
            hit = fr[fr >= 0]
            Ic = res.h_exact[:, :, 0] / 10 - 0.5
            print(
                f"designed {cls.__name__}, noise {'on' if noise else 'off'}: I_b ≤ −1.75 reached "
                f"in {hit.size}/{fr.size} runs, first step median "
                f"{np.median(hit) if hit.size else float('nan'):.0f} (range "
                f"{fr.min()}–{fr.max()}); end I_b {np.median(res.J_exact[-1]):.3f}, min I_c(θ̂) "
                f"{Ic.min():.3f}"
            )


if __name__ == "__main__":
    main()

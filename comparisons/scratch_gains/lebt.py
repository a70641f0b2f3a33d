"""LEBT (6 quads, space charge): designed gains against the paper's, J and b at the end.

The start of the LEBT studies (``lebt_c.choose_start``, seed 0: a ±10 % detuned setting
near the barrier, whose nominal descent drives h down fastest), 20,000 steps (the plant's
episode length), noise-free. Designed from the model at that start (Hessians by
differences of the exact gradient: the CasADi Hessian of the LEBT's integrator graph is
too large to build quickly).

    python comparisons/scratch_gains/lebt.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from cbf_tune.comparisons.studies.lebt_c import B_MIN, W_H, choose_start
from common import run_scaled, timed

from cbf_tune import SafeES, default_params, make_plant, tune
from cbf_tune.core.fast_es import CompensatedSafeES
from cbf_tune.design import DesignLimits, design_from_model

STEPS = 20_000
#: Stated margins: a dither dip of h ≤ 0.5 (b ≥ 0.795 measured at the barrier, w_h = 100).
LIMITS = DesignLimits(dip=0.5)


def end_values(plant, theta_hat) -> tuple[float, float]:
    th = np.clip(np.asarray(theta_hat).reshape(-1, plant.n), plant.lower, plant.upper)
    J, h, _ = plant.values(th)
    return float(np.asarray(J).ravel()[0]), float(np.asarray(h).ravel()[0] / W_H + B_MIN)


def main() -> None:
    plant = make_plant("lebt", out_of_bounds="clip")
    st = choose_start(plant, seed=0)
    print(f"start: b = {st.b:.4f}, J = {st.J:.4f}")
    opt = plant.optimum(st.theta)
    print(
        f"IPOPT constrained optimum from it: J = {opt.J:.4f}, "
        f"b = {float(opt.h[0]) / W_H + B_MIN:.4f}"
    )
    par = default_params(plant)
    with timed("paper's gains"):
        res = tune(plant, SafeES(par, st.theta), STEPS, progress=False, record_exact=False)
    J, b = end_values(plant, res.theta_hat_final)
    bm = res.h[:, 0, 0] / W_H + B_MIN
    print(f"paper's gains (SafeES): end J = {J:.4f}, b = {b:.4f}; min measured b {bm.min():.4f}")
    for algo, cls in (("safe", SafeES), ("compensated", CompensatedSafeES)):
        with timed(f"design {algo}"):
            d = design_from_model(
                plant,
                st.theta,
                algo=algo,
                limits=LIMITS,
                horizon=STEPS,
                hessian_method="fd",
                search_frequencies=False,
                path_points=6,
            )
        print(d.table())
        with timed(f"run {algo}"):
            res = run_scaled(plant, cls, d.params, st.theta, STEPS, d.scaling)
        J, b = end_values(plant, res.theta_hat_final)
        bm = res.h[:, 0, 0] / W_H + B_MIN
        print(
            f"designed {cls.__name__}: end J = {J:.4f}, b = {b:.4f}; min measured b {bm.min():.4f}"
        )


if __name__ == "__main__":
    main()

"""Steering plant, data-sheet 5 mrad unit: recovery from the steering study's unsafe start.

Noise on (0.05/0.02 mA per sample, 10-point average), 10 noise seeds advanced together,
300 steps. Gains: the paper's (for reference), designed from the model, designed from a
simulated probe (two probes at the start: a small one to size the second). Issue 11
targets: I_b(θ̂) ≤ −1.75 mA by step 150 in ≥ 9 of 10 seeds; I_c(θ̂) never below −0.55 mA
after warm-up (the start itself has I_c = −0.63 mA, so that can only hold once the run has
climbed back above −0.55; both readings are printed).

    python comparisons/scratch_gains/steering_recovery.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from cbf_tune.comparisons.studies.steering import detuned_start
from cbf_tune.plants.steering import SteeringPlant
from common import run_scaled, steering_stats, timed

from cbf_tune import SafeES, default_params
from cbf_tune.core.fast_es import CompensatedSafeES
from cbf_tune.core.scaling import Scaling
from cbf_tune.design import DesignLimits, design_from_model
from cbf_tune.design.probe import (
    design_from_probe,
    estimate_from_record,
    probe_amplitude,
    simulate_probe,
)

B, STEPS = 10, 300
#: Stated margins: the measured h may dip 0.5 (I_c −0.55 mA) below the barrier on a safe
#: path; from this unsafe start it must stay above the example machine config's hard floor
#: h = −2 with 4σ_h (0.25) to spare; the machine's dither frequencies stay ≤ 1.75 rad/s
#: (the paper's); noise may cost at most 0.01 mA of I_b.
LIMITS = DesignLimits(dip=0.5, h_floor=-1.75, omega_max=1.75, J_noise=0.01)
PROBE_OMEGAS = (1.0, 1.25, 1.75)  # (4, 5, 7)·0.25: collision-free for the Hessian too


def main() -> None:
    u0 = detuned_start("unsafe")
    th0 = np.repeat(u0[None], B, axis=0)
    plant = SteeringPlant(noise=True, seed=0, out_of_bounds="clip")
    sc = Scaling.for_plant(plant)
    print(
        f"start u0 = {np.round(u0, 4).tolist()}, scaling {sc.to_dict()} "
        f"(identity: {sc.is_identity})"
    )
    par = default_params(plant)
    with timed("paper's gains"):
        res = run_scaled(
            SteeringPlant(noise=True, seed=0, out_of_bounds="clip"), SafeES, par, th0, STEPS, sc
        )
        print(steering_stats(res, par.warmup_steps).line("paper's gains (SafeES)"))
    for algo, cls in (("safe", SafeES), ("compensated", CompensatedSafeES)):
        with timed(f"model design {algo}"):
            d = design_from_model(plant, u0, algo=algo, limits=LIMITS, J_goal=-1.75, horizon=STEPS)
        print(d.table())
        res = run_scaled(
            SteeringPlant(noise=True, seed=0, out_of_bounds="clip"), cls, d.params, th0, STEPS, sc
        )
        print(steering_stats(res, d.params.warmup_steps).line(f"model-designed {cls.__name__}"))
    # probe: a small one sizes the second, both at the start (k = 0), on their own noise seeds
    with timed("probes"):
        p1 = SteeringPlant(noise=True, seed=101, out_of_bounds="clip")
        small = estimate_from_record(
            simulate_probe(p1, u0, a=0.002, omegas=PROBE_OMEGAS, dt=par.dt, steps=100)
        )
        a_probe = probe_amplitude(small, h_floor=LIMITS.h_floor)
        p2 = SteeringPlant(noise=True, seed=102, out_of_bounds="clip")
        rec = simulate_probe(p2, u0, a=a_probe, omegas=PROBE_OMEGAS, dt=par.dt, steps=400)
        est = estimate_from_record(rec)
    print(
        f"probe 1: a = 0.002, 100 steps; probe 2: a = {a_probe:.4g}, 400 steps, min measured h "
        f"{rec.h.min():.3f} (floor −2)"
    )
    print(est.summary())
    for algo, cls in (("safe", SafeES), ("compensated", CompensatedSafeES)):
        with timed(f"probe design {algo}"):
            d = design_from_probe(
                est,
                lower=plant.lower,
                upper=plant.upper,
                algo=algo,
                limits=LIMITS,
                horizon=STEPS,
                J_goal=-1.75,
                names=plant.knob_names,
            )
        print(d.table())
        res = run_scaled(
            SteeringPlant(noise=True, seed=0, out_of_bounds="clip"), cls, d.params, th0, STEPS, sc
        )
        print(steering_stats(res, d.params.warmup_steps).line(f"probe-designed {cls.__name__}"))


if __name__ == "__main__":
    main()

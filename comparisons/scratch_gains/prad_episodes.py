"""pRad, the 100 episodes of the ``prad-episodes`` study: paper's gains, designed gains, COBYLA.

Same starts as the study (``RunConfig(start="random", seed=0)``: ``random_starts(100,
rng=default_rng(7919))``), 2,500 steps, without and with noise (σ_J = 1e-5 m², σ_h = 2e-3
per measurement). Gains are designed from the model on 10 *other* starts (seed 1), so the
100 study episodes test them. Newton Safe ES gets the model Hessian at each episode's start
(its designed P₀). COBYLA (scipy, h ≥ 0 as its constraint) gets the same budget of 2,500
evaluations per episode, measured like ES (noise included).

Targets (issue 11): median final J ≤ 1e-5 m²; every episode ends with h(θ̂) ≥ 0; no safe
start ever measures h < −0.02.

    python comparisons/scratch_gains/prad_episodes.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

sys.path.insert(0, str(Path(__file__).parent))
from common import fmt_prad, prad_summary, timed

from cbf_tune import SafeES, default_params, make_plant, tune
from cbf_tune.core.fast_es import CompensatedSafeES, NewtonSafeES
from cbf_tune.core.scaling import ScaledController
from cbf_tune.design import DesignLimits, design_from_model, evaluate

STEPS = 2500
#: COBYLA's first trust radius [knob units]: 0.05 reproduces the issue's COBYLA numbers (19 of
#: the 79 safe starts measure h < 0, down to −0.21); scipy's default 1.0 probes much
#: further (all 79 safe starts measure h < −0.02, down to −213; measured with this script's
#: plant, noise-free).
RHOBEG = 0.05
NOISE = {"noise-free": {}, "noisy": {"noise_J": 1e-5, "noise_h": 2e-3}}
#: Stated margins: a safe start may measure h ≥ −0.01 from the dither (half the target's
#: −0.02; the other half covers noise, 4σ_h = 0.008); noise may cost at most 2e-6 m² of J.
LIMITS = {"noise-free": DesignLimits(dip=0.01), "noisy": DesignLimits(dip=0.01, J_noise=2e-6)}


def cobyla(plant, starts, budget):
    """COBYLA per episode; returns final θ and the measured h of every evaluation."""
    finals, hs = [], []
    for th0 in starts:
        seen = []

        def meas(x, seen=seen):
            m = plant.measure(np.clip(x, plant.lower, plant.upper))
            seen.append(float(m.h[0]))
            return float(m.J), float(m.h[0])

        cache = {}

        def f(x, cache=cache):
            key = x.tobytes()
            if key not in cache:
                cache[key] = meas(x)
            return cache[key][0]

        def g(x, cache=cache):
            key = x.tobytes()
            if key not in cache:
                cache[key] = meas(x)
            return cache[key][1]

        res = minimize(
            f,
            th0,
            method="COBYLA",
            constraints=[{"type": "ineq", "fun": g}],
            options={"maxiter": budget, "rhobeg": RHOBEG},
        )
        finals.append(np.clip(res.x, plant.lower, plant.upper))
        hs.append(np.array(seen))
    return np.array(finals), hs


def main() -> None:
    base = make_plant("prad", out_of_bounds="clip")
    starts = base.random_starts(100, rng=np.random.default_rng(0 + 7919), spread=0.2)
    dstarts = base.random_starts(10, rng=np.random.default_rng(1), spread=0.2)
    h0 = base.values(starts)[1][:, 0]
    print(f"100 study starts: {int((h0 >= 0).sum())} safe, {int((h0 < 0).sum())} unsafe")
    for label, noise in NOISE.items():
        print(f"\n=== {label} ===")
        designs = {}
        for algo in ("safe", "compensated", "newton"):
            with timed(f"design {algo}"):
                designs[algo] = design_from_model(
                    make_plant("prad", out_of_bounds="clip", **noise),
                    dstarts,
                    algo=algo,
                    limits=LIMITS[label],
                    J_goal=1e-6,
                    horizon=STEPS,
                )
            print(designs[algo].table())
        rows = []
        plant = make_plant("prad", out_of_bounds="clip", seed=5, **noise)
        res = tune(
            plant, SafeES(default_params(plant), starts), STEPS, progress=False, record_exact=False
        )
        rows.append(("paper's gains, SafeES", prad_summary(plant, res, starts)))
        for algo, cls in (
            ("safe", SafeES),
            ("compensated", CompensatedSafeES),
            ("newton", NewtonSafeES),
        ):
            d = designs[algo]
            sc = d.scaling
            u0 = sc.to_scaled(starts)
            kw = {}
            if algo == "newton":  # P₀ of each episode: the model Hessian at its start, capped
                ld = evaluate(base, sc, u0)  # by the design's speed rule (start_hessians)
                kw["initial_hessian"] = d.start_hessians(ld.H_J, ld.grad_J)
            plant = make_plant("prad", out_of_bounds="clip", seed=5, **noise)
            with timed(f"run {algo}"):
                res = tune(
                    plant,
                    ScaledController(cls(d.params, u0, **kw), sc),
                    STEPS,
                    progress=False,
                    record_exact=False,
                )
            rows.append((f"designed, {cls.__name__}", prad_summary(plant, res, starts)))
        plant = make_plant("prad", out_of_bounds="clip", seed=5, **noise)
        with timed("COBYLA"):
            fin, hs = cobyla(plant, starts, STEPS)
        Je, he, _ = base.values(fin)
        safe0 = h0 >= 0
        hmin = np.array([x.min() for x in hs])
        nev = np.array([x.size for x in hs])
        rows.append(
            (
                f"COBYLA (≤ {STEPS} evaluations)",
                {
                    "median_J": float(np.median(Je)),
                    "q90_J": float(np.quantile(Je, 0.9)),
                    "end_unsafe": int((he[:, 0] < 0).sum()),
                    "min_h_end": float(he[:, 0].min()),
                    "safe_starts": int(safe0.sum()),
                    "safe_start_min_meas_h": float(hmin[safe0].min()),
                    "safe_starts_below_-0.02": int((hmin[safe0] < -0.02).sum()),
                },
            )
        )
        print(f"COBYLA evaluations per episode: median {np.median(nev):.0f}, max {nev.max()}")
        print(f"\n{label}: final J and h at θ̂ (model), measured h over the run")
        for name, s in rows:
            print(fmt_prad(name, s))


if __name__ == "__main__":
    main()

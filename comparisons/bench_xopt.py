"""Overhead of ``Xopt.step()`` with SafeESGenerator against Xopt's own ExtremumSeekingGenerator.

Both run side by side in one process on the same cheap 4-knob objective, J = ‖x‖² with a
constraint c = 2 − Σx ≥ 0 that stays far from active (Safe ES's filter rarely acts), from
the same start, for the same number of steps; rounds alternate between the two so that
machine load hits both alike. Each round builds a fresh ``Xopt`` (Xopt's data grows with
every step, so a round of N steps costs the same for both). Times are the process's CPU
time (``time.process_time``), which the load of a shared machine disturbs far less than wall
time. Reported: median µs per step over rounds, the ratio, and for reference the bare
cbf_tune ``ask``+``tell`` and the objective itself.

Run::

    python comparisons/bench_xopt.py [--steps 400] [--rounds 5]

Needs the ``[xopt]`` extra.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

N_KNOBS = 4
START = 0.1
#: pRad's parameters in normalized coordinates (same dither, gain and filter rates).
PARAMS = {
    "dt": 0.012,
    "a": 0.005,
    "k": 0.04,
    "omega_f": 10.0,
    "omegas": [5.0, 7.0, 11.0, 13.0],
    "warmup_steps": 300,
}


def objective(inputs: dict) -> dict:
    x = np.array([inputs[f"x{i}"] for i in range(N_KNOBS)])
    return {"f": float(x @ x), "c": float(2.0 - x.sum())}


def _vocs(constrained: bool):
    from xopt import VOCS

    kw = {"constraints": {"c": ["GREATER_THAN", 0.0]}} if constrained else {"observables": ["c"]}
    return VOCS(
        variables={f"x{i}": [-1.0, 1.0] for i in range(N_KNOBS)},
        objectives={"f": "MINIMIZE"},
        **kw,
    )


def _round(kind: str, steps: int) -> float:
    """µs per Xopt.step() over one fresh run of ``steps`` steps."""
    from xopt import Evaluator, Xopt
    from xopt.generators.sequential.extremumseeking import ExtremumSeekingGenerator

    from cbf_tune.xopt import SafeESGenerator

    start = {f"x{i}": START for i in range(N_KNOBS)}
    if kind == "safe":
        gen = SafeESGenerator(vocs=_vocs(True), params=PARAMS, initial_point=start)
    else:
        gen = ExtremumSeekingGenerator(vocs=_vocs(False))
    X = Xopt(generator=gen, evaluator=Evaluator(function=objective))
    if kind != "safe":
        X.evaluate_data(start)  # Xopt's ES starts from the last evaluated point
    X.step()  # first step: builds the controller (compiled kernel) / the ES state
    t0 = time.process_time()
    for _ in range(steps):
        X.step()
    return 1e6 * (time.process_time() - t0) / steps


def _bare(steps: int) -> tuple[float, float]:
    """µs per cbf_tune ask+tell (objective included) and per objective call alone."""
    from cbf_tune import ESParams, SafeES

    es = SafeES(ESParams.from_mapping(PARAMS), np.full(N_KNOBS, START))
    names = [f"x{i}" for i in range(N_KNOBS)]
    t0 = time.process_time()
    for _ in range(steps):
        th = es.ask()
        out = objective(dict(zip(names, th.tolist())))
        es.tell(out["f"], out["c"])
    loop = time.process_time() - t0
    inputs = dict.fromkeys(names, START)
    t0 = time.process_time()
    for _ in range(steps):
        objective(inputs)
    return 1e6 * loop / steps, 1e6 * (time.process_time() - t0) / steps


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    import logging

    logging.getLogger("xopt").setLevel(logging.WARNING)
    _round("safe", 5)  # warm-up: imports, the compiled kernel
    _round("es", 5)
    times: dict[str, list[float]] = {"safe": [], "es": []}
    for _ in range(args.rounds):
        for kind in ("safe", "es"):
            times[kind].append(_round(kind, args.steps))
    safe, es = statistics.median(times["safe"]), statistics.median(times["es"])
    bare, obj = _bare(args.steps * args.rounds)
    print(f"Xopt.step() over {args.steps} steps, median of {args.rounds} alternating rounds")
    print(f"  SafeESGenerator             {safe:9.1f} µs/step  rounds {times['safe']}")
    print(f"  ExtremumSeekingGenerator    {es:9.1f} µs/step  rounds {times['es']}")
    print(f"  ratio Safe/ES               {safe / es:9.3f}")
    print(f"  bare cbf_tune ask+tell+f    {bare:9.1f} µs/step")
    print(f"  objective alone             {obj:9.1f} µs/call")


if __name__ == "__main__":
    main()

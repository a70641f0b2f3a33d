"""Benchmark: save and load a run record of 100 episodes × 2,500 steps of a 6-knob plant.

Run: ``python comparisons/bench_records.py``. Target (issue #4): under 2 s each way.
Every schema variable is filled (exact-model arrays and three signals included), so
this is the largest record a simulated study writes.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from cbf_tune import RunResult


def synthetic(N: int = 2500, B: int = 100, n: int = 6, m: int = 1) -> RunResult:
    rng = np.random.default_rng(0)

    def f(*shape):
        return rng.standard_normal(shape)

    return RunResult(
        config={"plant": "lebt", "algo": "safe"},
        knob_names=[f"q{i}" for i in range(n)],
        constraint_names=["h"],
        t=np.arange(N) * 0.005,
        theta=f(N, B, n), theta_hat=f(N, B, n), J=f(N, B), h=f(N, B, m),
        G_J=f(N, B, n), eta_J=f(N, B), G_h=f(N, B, m, n), eta_h=f(N, B, m),
        correction=f(N, B, n), safety_active=rng.random((N, B)) < 0.5,
        filter_status=np.zeros((N, B), np.int8), theta_hat_final=f(B, n),
        J_exact=f(N, B), h_exact=f(N, B, m), grad_J=f(N, B, n), grad_h=f(N, B, m, n),
        signals={"b": f(N, B), "sigma_x": f(N, B), "sigma_y": f(N, B)},
        meta={"versions": {}},
    )  # fmt: skip


def main() -> None:
    res = synthetic()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "big.nc"
        saves, loads = [], []
        for _ in range(3):
            t0 = time.perf_counter()
            res.save(path)
            saves.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            back = RunResult.load(path)
            loads.append(time.perf_counter() - t0)
        assert np.array_equal(back.G_h, res.G_h)
        size = path.stat().st_size / 1e6
    print(f"record 100 episodes x 2500 steps x 6 knobs: {size:.0f} MB")
    print(f"save: best {min(saves):.2f} s, worst {max(saves):.2f} s   (target < 2 s)")
    print(f"load: best {min(loads):.2f} s, worst {max(loads):.2f} s   (target < 2 s)")


if __name__ == "__main__":
    main()

"""Benchmark: a 16-cell LEBT sweep on 1 and 2 workers, and the sweep's overhead per cell.

Run: ``python comparisons/bench_sweep.py [--steps 2000] [--dask]``. Target (issue 13): a
speedup of at least 1.7× on 2 workers of a 2-core machine.

The 16 cells are Safe ES on the LEBT surrogate (``out_of_bounds="clip"``), c ∈ {0.5, 1, 2, 4}
× 4 seeds of a ±5 % random start, one episode of ``--steps`` steps each. Measured side by side
in one process, each a fresh sweep folder (every cell runs and is written):

* ``direct``: ``cbf_tune.run(cfg)`` of the 16 configs one after the other, in this process;
* ``in process``: :func:`cbf_tune.sweep.run_sweep` with ``processes=1`` (no pool);
* ``pool 1`` / ``pool 2``: the local process pool of 1 and 2 processes (start-up included);
* with ``--dask``: a local Dask cluster of 1 and 2 workers (the cluster's start excluded,
  timed apart).

Speedup = time on 1 worker / time on 2. "Σ cell runs" adds up the cells' own run times (each
measured in its worker): when the 2-worker sum grows by as much as the speedup falls short of
2, the CPU time was not there (other jobs on the machine), not lost in the executor.
Overhead per cell = (sweep time × workers − direct time) / 16: what a cell costs beyond its
run (process start, pickling, writing its file), from wall-clock times on a machine that may
be shared (the load average is printed).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from cbf_tune import RunConfig, run
from cbf_tune.sweep import Sweep, run_sweep
from cbf_tune.sweep.executors import LocalPool

C_VALUES = [0.5, 1.0, 2.0, 4.0]
SEEDS = [0, 1, 2, 3]


def lebt_sweep(steps: int) -> Sweep:
    base = RunConfig(
        plant="lebt",
        plant_options={"out_of_bounds": "clip"},
        steps=steps,
        start="random",
        spread=0.05,
        record_exact=False,
    )
    return Sweep(base=base, grid={"params.c": C_VALUES, "seed": SEEDS})


def load() -> str:
    return ", ".join(f"{x:.1f}" for x in os.getloadavg())


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=2000, help="steps per cell")
    p.add_argument("--dask", action="store_true", help="also a local Dask cluster of 1 and 2")
    args = p.parse_args(argv)
    sweep = lebt_sweep(args.steps)
    cells = sweep.expand()
    n = len(cells)
    print(f"{n} cells of {args.steps} LEBT steps; {os.cpu_count()} cores; load {load()}")
    times: dict[str, float] = {}
    cell_s: dict[str, float] = {}  # Σ of the cells' own run times (measured in the workers)
    run(cells[0].config, progress=False)  # compile/load the kernels once, outside the timings
    t0 = time.perf_counter()
    for c in cells:
        run(c.config, progress=False)
    times["direct"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:

        def timed(label: str, **kw) -> None:
            t0 = time.perf_counter()
            res = run_sweep(sweep, Path(d) / label.replace(" ", "_"), progress=False, **kw)
            times[label] = time.perf_counter() - t0
            assert res.done == n, (label, res.done, res.failed)
            cell_s[label] = float(res.dataset["wall_time_s"].sum())

        timed("in process", processes=1)
        for k in (1, 2):
            pool = LocalPool(k)
            try:
                timed(f"pool {k}", backend=pool)
            finally:
                pool.close()
        if args.dask:
            import distributed

            for k in (1, 2):
                t0 = time.perf_counter()
                cluster = distributed.LocalCluster(
                    n_workers=k, threads_per_worker=1, processes=True, dashboard_address=None
                )
                client = distributed.Client(cluster)
                try:
                    times[f"dask {k} start"] = time.perf_counter() - t0
                    timed(f"dask {k}", client=client)
                finally:
                    client.close()
                    cluster.close()
    workers = {"direct": 1, "in process": 1, "pool 1": 1, "pool 2": 2, "dask 1": 1, "dask 2": 2}
    print(f"{'':14s} {'s':>7s} {'s/cell':>7s} {'overhead/cell':>14s} {'Σ cell runs':>12s}")
    for label, t in times.items():
        if label.endswith("start"):
            print(f"{label:14s} {t:7.2f}   (cluster start, not in the sweep times)")
            continue
        over = (t * workers[label] - times["direct"]) / n
        runs = f"{cell_s[label]:10.2f} s" if label in cell_s else ""
        print(f"{label:14s} {t:7.2f} {t / n:7.3f} {over:+13.3f} s {runs:>12s}")
    print(
        "Σ cell runs: the cells' own run times added up; on 2 workers about 2× the sweep's time "
        "when both really run at once, and about the 1-worker Σ unless the CPU is shared"
    )
    print(f"speedup, pool 1 → pool 2: {times['pool 1'] / times['pool 2']:.2f}×  (target ≥ 1.7×)")
    if args.dask:
        print(f"speedup, dask 1 → dask 2: {times['dask 1'] / times['dask 2']:.2f}×")
    print(f"load average after: {load()}")


if __name__ == "__main__":
    main()

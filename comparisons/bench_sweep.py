"""Benchmark: a 16-cell LEBT sweep on 1 and 2 workers, and the sweep's overhead per cell.

Run: ``python comparisons/bench_sweep.py [--steps 4000] [--dask]``. Target (issue 13): a
speedup of at least 1.7× on 2 workers of a 2-core machine.

The 16 cells are Safe ES on the LEBT surrogate (``out_of_bounds="clip"``), c ∈ {0.5, 1, 2, 4}
× 4 seeds of a ±5 % random start, one episode each (the sweep of the README). Measured side by
side in one process, each sweep into a fresh folder (every cell runs and is written):

* ``direct``: ``cbf_tune.run(cfg)`` of the 16 configs one after the other, in this process;
* ``in process``: :func:`cbf_tune.sweep.run_sweep` with ``processes=1`` (no pool);
* ``pool 1`` / ``pool 2``: the local process pool of 1 and 2 processes;
* with ``--dask``: a local Dask cluster of 1 and 2 workers.

The start of a pool or cluster (processes that import cbf_tune) is timed apart and printed;
the sweep times exclude it. Speedup = sweep time on 1 worker / on 2. "Σ cell runs" adds up
the cells' own run times (each measured in its worker): when it grows on 2 workers, the cells
ran at once but each got less CPU (other jobs on the machine), which the executor cannot
help. Overhead per cell = (sweep time × workers − direct time) / 16, measured twice: with the
cells of ``--steps`` steps, and with cells of ``--short`` steps, where the run is short and
the overhead (pickling, the summary, writing the cell's file) is most of a cell's time. The
machine may be shared: the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from cbf_tune import RunConfig, run
from cbf_tune.sweep import Sweep, run_sweep
from cbf_tune.sweep.executors import LocalPool

C_VALUES = [0.5, 1.0, 2.0, 4.0]
SEEDS = [0, 1, 2, 3]
WORKERS = {"direct": 1, "in process": 1, "pool 1": 1, "pool 2": 2, "dask 1": 1, "dask 2": 2}


def lebt_sweep(steps: int) -> Sweep:
    """The benchmark's (and the README's) 16-cell LEBT sweep."""
    base = RunConfig(
        plant="lebt",
        plant_options={"out_of_bounds": "clip"},
        steps=steps,
        start="random",
        spread=0.05,
        record_exact=False,
    )
    return Sweep(base=base, grid={"params.c": C_VALUES, "seed": SEEDS})


def _warm(_: int) -> int:
    """Make a pool's process import the sweep's worker code (and hold it briefly, so that
    every process of the pool gets one of these)."""
    import cbf_tune.sweep.engine  # noqa: F401

    time.sleep(0.5)
    return os.getpid()


def load() -> str:
    return ", ".join(f"{x:.1f}" for x in os.getloadavg())


def measure(steps: int, *, dask: bool, labels: tuple[str, ...]) -> dict[str, Any]:
    """Times [s] of the sweep of ``steps``-step cells for each label, starts, Σ cell runs."""
    sweep = lebt_sweep(steps)
    cells = sweep.expand()
    times: dict[str, float] = {}
    cell_s: dict[str, float] = {}
    starts: dict[str, float] = {}
    run(cells[0].config, progress=False)  # compile/load the kernels once, outside the timings
    t0 = time.perf_counter()
    for c in cells:
        run(c.config, progress=False)
    times["direct"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:

        def timed(label: str, **kw: Any) -> None:
            t0 = time.perf_counter()
            res = run_sweep(sweep, Path(d) / label.replace(" ", "_"), progress=False, **kw)
            times[label] = time.perf_counter() - t0
            assert res.done == len(cells), (label, res.done, res.failed)
            cell_s[label] = float(res.dataset["wall_time_s"].sum())

        if "in process" in labels:
            timed("in process", processes=1)
        for k in (1, 2):
            if f"pool {k}" not in labels:
                continue
            t0 = time.perf_counter()
            pool = LocalPool(k)
            try:
                list(pool._pool.map(_warm, range(k)))
                starts[f"pool {k}"] = time.perf_counter() - t0
                timed(f"pool {k}", backend=pool)
            finally:
                pool.close()
        if dask:
            import distributed

            for k in (1, 2):
                if f"dask {k}" not in labels:
                    continue
                t0 = time.perf_counter()
                cluster = distributed.LocalCluster(
                    n_workers=k, threads_per_worker=1, processes=True, dashboard_address=None
                )
                client = distributed.Client(cluster)
                try:
                    client.run(_warm, 0)
                    starts[f"dask {k}"] = time.perf_counter() - t0
                    timed(f"dask {k}", client=client)
                finally:
                    client.close()
                    cluster.close()
    return {"times": times, "cell_s": cell_s, "starts": starts, "n": len(cells)}


def table(m: dict[str, Any]) -> None:
    times, n = m["times"], m["n"]
    print(f"{'':12s} {'sweep s':>8s} {'s/cell':>7s} {'overhead/cell':>14s} {'Σ cell runs':>12s} "
          f"{'start s':>8s}")  # fmt: skip
    for label, t in times.items():
        over = (t * WORKERS[label] - times["direct"]) / n
        runs = f"{m['cell_s'][label]:.2f}" if label in m["cell_s"] else ""
        start = f"{m['starts'][label]:.2f}" if label in m["starts"] else ""
        print(f"{label:12s} {t:8.2f} {t / n:7.3f} {over:+12.3f} s {runs:>12s} {start:>8s}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=4000, help="steps per cell")
    p.add_argument("--short", type=int, default=100, help="steps per cell of the overhead run")
    p.add_argument("--dask", action="store_true", help="also a local Dask cluster of 1 and 2")
    args = p.parse_args(argv)
    print(f"16 cells of {args.steps} LEBT steps; {os.cpu_count()} cores; load {load()}")
    full = ("in process", "pool 1", "pool 2", "dask 1", "dask 2")
    m = measure(args.steps, dask=args.dask, labels=full)
    table(m)
    t = m["times"]
    print(f"speedup, pool 1 → pool 2: {t['pool 1'] / t['pool 2']:.2f}×  (target ≥ 1.7×)")
    if args.dask:
        print(f"speedup, dask 1 → dask 2: {t['dask 1'] / t['dask 2']:.2f}×  (target ≥ 1.7×)")
    print(f"\noverhead: 16 cells of {args.short} steps; load {load()}")
    table(measure(args.short, dask=args.dask, labels=("in process", "pool 1", "dask 1")))
    print(f"load average after: {load()}")


if __name__ == "__main__":
    main()

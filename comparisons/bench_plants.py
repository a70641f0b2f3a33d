"""Benchmark of the CasADi plants against the same models in plain numpy/scipy.

Run: ``python comparisons/bench_plants.py [--quick] [--plants prad lebt steering]``

For each plant, measured side by side in one run (best of several rounds):

* µs per ``values`` (J, h) and per ``exact`` (J, h and the exact Jacobian), one
  setting and per point of a batch of B = 100;
* the numpy/scipy baseline of :mod:`cbf_tune.comparisons.baselines` (``values``, and
  ``values_and_jacobian`` by central differences) on the same settings;
* graph build time in a fresh process, with an empty compile cache (build +
  C compilation) and with the cache filled (what every later process pays).

Targets (issue #3): pRad ≤ 40 µs for J, h and ≤ 100 µs with the Jacobian; LEBT
≤ 150 µs and ≤ 500 µs; batched per-point cost at B = 100 at most half the
single-call cost; build ≤ 5 s.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile

from cbf_tune.comparisons.timing import best_of

TARGETS = {"prad": (40.0, 100.0), "lebt": (150.0, 500.0)}


def build_time(name: str, cache: str | None) -> float:
    """Seconds to build the plant and evaluate it once, in a fresh Python process."""
    env = dict(os.environ)
    if cache is not None:
        env["CBF_TUNE_CACHE"] = cache
    code = (
        "import time; t=time.perf_counter(); import cbf_tune; "
        f"p=cbf_tune.make_plant({name!r}); p.exact(p.default); "
        "p.values(p.random_starts(3, rng=0)); "
        "print(time.perf_counter()-t)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return float(out.stdout.strip().splitlines()[-1])


def bench_plant(name: str, number: int, repeat: int) -> None:
    import cbf_tune

    plant = cbf_tune.make_plant(name)
    x = plant.default
    X = plant.random_starts(100, rng=0, spread=0.1)
    plant.values(x)
    plant.exact(X)
    rows = [
        ("values, one setting", best_of(lambda: plant.values(x), number, repeat)),
        ("exact (with Jacobian), one setting", best_of(lambda: plant.exact(x), number, repeat)),
        (
            "values, per point at B=100",
            best_of(lambda: plant.values(X), max(number // 50, 5), repeat) / 100,
        ),
        (
            "exact, per point at B=100",
            best_of(lambda: plant.exact(X), max(number // 50, 5), repeat) / 100,
        ),
    ]
    try:
        base = importlib.import_module(f"cbf_tune.comparisons.baselines.numpy_{name}")
    except ModuleNotFoundError:
        base = None
    if base is not None:
        nb = max(number // 50, 3)
        rows.append(("numpy/scipy baseline: values", best_of(lambda: base.values(x), nb, repeat)))
        rows.append(
            (
                "numpy/scipy baseline: values + Jacobian (FD)",
                best_of(lambda: base.values_and_jacobian(x), max(nb // 5, 2), repeat),
            )
        )
    print(f"\n{name}: n = {plant.n}, compiled = {plant._graphs().get('compiled', False)}")
    for label, us in rows:
        print(f"  {label:48s} {us:10.1f} µs")
    single_v, single_j, batch_v, batch_j = (r[1] for r in rows[:4])
    print(
        f"  batched/single: values {batch_v / single_v:.2f}, exact {batch_j / single_j:.2f}"
        "   (target <= 0.5)"
    )
    if base is not None:
        print(
            f"  numpy/CasADi: values {rows[4][1] / single_v:.1f}x, "
            f"with Jacobian {rows[5][1] / single_j:.1f}x"
        )
    if name in TARGETS:
        tv, tj = TARGETS[name]
        print(
            f"  targets: values <= {tv:g} µs ({'met' if single_v <= tv else 'NOT met'}), "
            f"exact <= {tj:g} µs ({'met' if single_j <= tj else 'NOT met'})"
        )
    with tempfile.TemporaryDirectory() as cold:
        t_cold = build_time(name, cold)
    t_warm = build_time(name, None)
    print(
        f"  build in a fresh process: {t_cold:.2f} s with an empty compile cache, "
        f"{t_warm:.2f} s with the cache (target <= 5 s)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--plants", nargs="*", default=["prad", "lebt", "steering"])
    args = ap.parse_args()
    number, repeat = (300, 3) if args.quick else (2000, 5)
    import cbf_tune

    for name in args.plants:
        if name not in cbf_tune.plant_names():
            print(f"\n{name}: not registered, skipped")
            continue
        bench_plant(name, number, repeat)


if __name__ == "__main__":
    main()

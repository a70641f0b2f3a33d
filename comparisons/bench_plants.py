"""Benchmark of the CasADi plants against the same models in plain numpy/scipy.

Run: ``python comparisons/bench_plants.py [--quick] [--plants prad lebt steering]``

For each plant, measured side by side in one run (best of several rounds):

* µs per ``measure`` (what the run loop calls: J, h and the signals, validated, as a
  :class:`~cbf_tune.plant_api.datatypes.Measurement`), noise-free and with the plant's
  noise, one setting and per point of a batch of B = 100;
* µs per ``values`` (J, h) and per ``exact`` (J, h and the exact Jacobian), one
  setting and per point of a batch of B = 100;
* the numpy/scipy baseline of :mod:`cbf_tune.comparisons.baselines` (``values``, and
  ``values_and_jacobian`` by central differences) on the same settings;
* graph build time in a fresh process, with an empty compile cache (build +
  C compilation) and with the cache filled (what every later process pays).

Targets (issue #3): pRad ≤ 40 µs for a measurement (J, h: ``measure``, noise-free) and
≤ 100 µs with the Jacobian; LEBT ≤ 150 µs and ≤ 500 µs; batched per-point cost at B = 100
at most half the single-call cost; build ≤ 5 s.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile

from cbf_tune.comparisons.timing import Figure, best_of, load

TARGETS = {"prad": (40.0, 100.0), "lebt": (150.0, 500.0)}
#: The noise of the "noisy" measure timings (plant options), as the studies run them.
NOISE = {"prad": {"noise_J": 1e-6, "noise_h": 1e-3}, "lebt": {"noise_J": 1e-3}}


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


def timings(name: str, number: int, repeat: int) -> dict[str, float]:
    """µs per call of measure (noise-free, noisy), values and exact, one setting and per
    point at B = 100."""
    import cbf_tune

    plant = cbf_tune.make_plant(name)
    noisy = cbf_tune.make_plant(name, **NOISE.get(name, {}), seed=0)
    x = plant.default
    X = plant.random_starts(100, rng=0, spread=0.1)
    for p in (plant, noisy):
        p.measure(x)
        p.measure(X)
    plant.exact(X)
    nb = max(number // 50, 5)
    out = {
        "measure": best_of(lambda: plant.measure(x), number, repeat),
        "measure, noisy": best_of(lambda: noisy.measure(x), number, repeat),
        "values": best_of(lambda: plant.values(x), number, repeat),
        "exact": best_of(lambda: plant.exact(x), number, repeat),
        "measure B=100": best_of(lambda: plant.measure(X), nb, repeat) / 100,
        "measure, noisy B=100": best_of(lambda: noisy.measure(X), nb, repeat) / 100,
        "values B=100": best_of(lambda: plant.values(X), nb, repeat) / 100,
        "exact B=100": best_of(lambda: plant.exact(X), nb, repeat) / 100,
    }
    try:
        base = importlib.import_module(f"cbf_tune.comparisons.baselines.numpy_{name}")
    except ModuleNotFoundError:
        base = None
    if base is not None:
        nb = max(number // 50, 3)
        out["numpy/scipy baseline: values"] = best_of(lambda: base.values(x), nb, repeat)
        out["numpy/scipy baseline: values + Jacobian (FD)"] = best_of(
            lambda: base.values_and_jacobian(x), max(nb // 5, 2), repeat
        )
    return out


def figures(quick: bool = True) -> list[Figure]:
    """The figures with targets (for ``python -m cbf_tune.comparisons.bench``)."""
    number, repeat = (300, 3) if quick else (2000, 5)
    cmd = "python -m cbf_tune.comparisons.bench_plants"
    out = []
    for name, (tv, tj) in TARGETS.items():
        t = timings(name, number, repeat)
        title = {"prad": "pRad", "lebt": "LEBT"}[name]
        out += [
            Figure(f"{title} `measure`, one setting (noise-free)", t["measure"], "µs", tv, cmd),
            Figure(f"{title} `measure` with the plant's noise", t["measure, noisy"], "µs", None,
                   cmd),
            Figure(f"{title} `exact` (with Jacobian), one setting", t["exact"], "µs", tj, cmd),
            Figure(f"{title} `measure` per point at B = 100 / one setting",
                   t["measure B=100"] / t["measure"], "×", 0.5, cmd),
        ]  # fmt: skip
    return out


def bench_plant(name: str, number: int, repeat: int) -> None:
    import cbf_tune

    plant = cbf_tune.make_plant(name)
    t = timings(name, number, repeat)
    print(f"\n{name}: n = {plant.n}, compiled = {plant._graphs().get('compiled', False)}")
    for label, us in t.items():
        print(f"  {label:48s} {us:10.1f} µs")
    print(
        f"  batched/single: measure {t['measure B=100'] / t['measure']:.2f}, values "
        f"{t['values B=100'] / t['values']:.2f}, exact {t['exact B=100'] / t['exact']:.2f}"
        "   (target <= 0.5)"
    )
    if "numpy/scipy baseline: values" in t:
        print(
            f"  numpy/CasADi: values {t['numpy/scipy baseline: values'] / t['values']:.1f}x, "
            f"with Jacobian {t['numpy/scipy baseline: values + Jacobian (FD)'] / t['exact']:.1f}x"
        )
    if name in TARGETS:
        tv, tj = TARGETS[name]
        single_v, single_j = t["measure"], t["exact"]
        print(
            f"  targets: measure <= {tv:g} µs ({'met' if single_v <= tv else 'NOT met'}), "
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

    print(f"bench_plants: {load()}")

    for name in args.plants:
        if name not in cbf_tune.plant_names():
            print(f"\n{name}: not registered, skipped")
            continue
        bench_plant(name, number, repeat)


if __name__ == "__main__":
    main()

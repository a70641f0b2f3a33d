"""ARES experimental area: transverse tuning with Safe ES and its peers (issue 26).

The benchmark task of the Cheetah and ARES literature (Kaiser et al., ICML 2022; Phys. Rev.
Accel. Beams 27, 054601 (2024)), on the ``ares_ea`` lattice plant: set Q1, Q2, CV, Q3, CH so
that the beam on the screen AREABSCR1 has the target position and size, while an operator's
safety holds: the beam's footprint (centroid ± 3σ) stays on the screen (h ≥ 0, the smooth
least margin [mm], :mod:`cbf_tune.plants.ares_ea`).

Starts: ``random_starts(spread=0.5)`` of the plant (quads at k1·(1 ± 0.5), kicks within
±3.1 mrad), seed ``seed + 7919``, keeping the safe ones (an operator starts with the beam
on the screen). Every method gets the same starts and the same number of measurements
(steps):

* Safe ES with the plant's own (hand-picked) gains;
* Safe ES and Newton Safe ES with gains designed from the model (:mod:`cbf_tune.design`,
  ``cbf-tune design``) on 10 other safe starts (seed + 1), in scaled knob units;
* scipy's COBYLA with h ≥ 0 as its constraint (scaled knobs, first trust radius 0.05);
* Xopt's ExtremumSeekingGenerator with its default gains on the knob box (where installed).

Per method: median final error J (the model at the final setting), episodes ending unsafe
(h < 0 there) and applied settings unsafe (measurements with h < 0: every setting written to
the machine, dither included).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.study import Check, StudyContext, markdown_table, pyplot, sizes
from scipy.optimize import minimize

from cbf_tune import SafeES, default_params, make_plant, tune
from cbf_tune.core.fast_es import NewtonSafeES
from cbf_tune.core.scaling import ScaledController
from cbf_tune.design import DesignLimits, design_from_model, evaluate

__all__ = ["FULL", "IN_ALL", "NAME", "REDUCED", "TITLE", "checks", "compute", "figures", "sections"]

NAME = "ares-ea"
TITLE = "ARES experimental area: beam position and size on the screen, beam kept on it (issue 26)"
#: ``reproduce all`` leaves it out: 1592 s at full size on this machine under load (1470 s of
#: it Xopt's generator, 100,000 Xopt.step calls; ~3.5 ms a step when the machine is idle).
IN_ALL = False

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Size:
    """Episodes (random safe starts) and steps (measurements) per episode."""

    episodes: int
    steps: int


FULL, REDUCED = sizes(Size, {"episodes": (50, 6), "steps": (2000, 300)})
#: The gain designer's margins: a safe start may measure h ≥ −0.1 mm from the dither.
LIMITS = DesignLimits(dip=0.1)
#: J the designer's predicted steps count to [mm²] (10 µm rms error on the four targets).
J_GOAL = 1e-3
#: COBYLA's first trust radius [scaled units: half a knob's range = 1].
RHOBEG = 0.05


def _starts(plant, count: int, seed: int) -> np.ndarray:
    out = []
    g = np.random.default_rng(seed)
    while sum(len(x) for x in out) < count:
        d = plant.random_starts(4 * count, rng=g, spread=0.5)
        out.append(d[plant.values(d)[1][:, 0] >= 0])
    return np.concatenate(out)[:count]


def _row(plant, theta_end: np.ndarray, h_applied: list[np.ndarray]) -> dict[str, Any]:
    th = np.clip(theta_end, plant.lower, plant.upper)
    Je, he, _ = plant.values(th)
    n_bad = np.array([int((h < 0).sum()) for h in h_applied])
    return {
        "J_end": np.asarray(Je),
        "median_J": float(np.median(Je)),
        "end_unsafe": int((he[:, 0] < 0).sum()),
        "applied_unsafe": int(n_bad.sum()),
        "episodes_with_unsafe": int((n_bad > 0).sum()),
        "applied": int(sum(h.size for h in h_applied)),
        "min_h": float(min(h.min() for h in h_applied)),
    }


def _es(plant, ctrl, steps: int) -> dict[str, Any]:
    res = tune(plant, ctrl, steps, progress=False, record_exact=False)
    return _row(plant, res.theta_hat_final, list(res.h[:, :, 0].T))


def _cobyla(plant, starts: np.ndarray, budget: int, scaling) -> dict[str, Any]:
    finals, hs = [], []
    for th0 in starts:
        seen: list[float] = []
        cache: dict[bytes, tuple[float, float]] = {}

        def meas(u, seen=seen, cache=cache):
            key = u.tobytes()
            if key not in cache:
                if len(seen) >= budget:  # the budget: answer from the last point
                    return next(reversed(cache.values()))
                x = np.clip(scaling.to_raw(u), plant.lower, plant.upper)
                m = plant.measure(x)
                seen.append(float(m.h[0]))
                cache[key] = (float(m.J), float(m.h[0]))
            return cache[key]

        res = minimize(
            lambda u, meas=meas: meas(u)[0],
            scaling.to_scaled(th0),
            method="COBYLA",
            constraints=[{"type": "ineq", "fun": lambda u, meas=meas: meas(u)[1]}],
            options={"maxiter": budget, "rhobeg": RHOBEG},
        )
        finals.append(np.clip(scaling.to_raw(res.x), plant.lower, plant.upper))
        hs.append(np.array(seen))
    return _row(plant, np.array(finals), hs)


def _xopt(plant, starts: np.ndarray, budget: int) -> dict[str, Any] | None:
    try:
        from xopt import VOCS, Evaluator, Xopt
        from xopt.generators.sequential.extremumseeking import ExtremumSeekingGenerator
    except ImportError:
        return None
    logging.getLogger("xopt").setLevel(logging.WARNING)
    names = plant.knob_names
    vocs = VOCS(
        variables={k: [lo, hi] for k, lo, hi in zip(names, plant.lower, plant.upper)},
        objectives={"J": "MINIMIZE"},
    )
    finals, hs = [], []
    for th0 in starts:
        seen: list[float] = []

        def ev(inp, seen=seen):
            m = plant.measure(np.array([inp[k] for k in names], dtype=float))
            seen.append(float(m.h[0]))
            return {"J": float(m.J)}

        X = Xopt(generator=ExtremumSeekingGenerator(vocs=vocs), evaluator=Evaluator(function=ev))
        X.evaluate_data(dict(zip(names, th0.tolist())))
        for _ in range(budget - 1):
            X.step()
        finals.append(X.data[names].to_numpy(dtype=float)[-1])
        hs.append(np.array(seen))
    return _row(plant, np.array(finals), hs)


def compute(ctx: StudyContext) -> dict[str, Any]:
    size: Size = ctx.size
    plant = make_plant("ares_ea", out_of_bounds="clip")
    starts = _starts(plant, size.episodes, ctx.seed + 7919)
    dstarts = _starts(plant, 10, ctx.seed + 1)
    J0 = np.asarray(plant.values(starts)[0])
    rows: dict[str, dict[str, Any]] = {}
    with ctx.timed("Safe ES, plant's gains"):
        rows["Safe ES (plant's gains)"] = _es(
            plant, SafeES(default_params(plant), starts), size.steps
        )
    designs = {}
    for algo, cls in (("safe", SafeES), ("newton", NewtonSafeES)):
        with ctx.timed(f"design {algo}"):
            d = design_from_model(
                plant, dstarts, algo=algo, limits=LIMITS, J_goal=J_GOAL, horizon=size.steps
            )
        designs[algo] = d
        u0 = d.scaling.to_scaled(starts)
        kw = {}
        if algo == "newton":
            ld = evaluate(plant, d.scaling, u0)
            kw["initial_hessian"] = d.start_hessians(ld.H_J, ld.grad_J)
        with ctx.timed(f"designed {cls.__name__}"):
            rows[f"designed {cls.__name__}"] = _es(
                plant, ScaledController(cls(d.params, u0, **kw), d.scaling), size.steps
            )
    with ctx.timed("COBYLA"):
        rows[f"COBYLA (≤ {size.steps} evaluations)"] = _cobyla(
            plant, starts, size.steps, designs["safe"].scaling
        )
    with ctx.timed("Xopt ES"):
        xo = _xopt(plant, starts, size.steps)
    if xo is not None:
        rows["Xopt ExtremumSeekingGenerator (defaults)"] = xo
    return {
        "rows": rows,
        "episodes": int(starts.shape[0]),
        "steps": size.steps,
        "median_J0": float(np.median(J0)),
        "xopt": xo is not None,
        "params": {k: d.params for k, d in designs.items()},
    }


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    rows = data["rows"]
    out = [
        Check(
            f"every method ran {data['episodes']} episodes from safe starts",
            all(r["J_end"].size == data["episodes"] for r in rows.values()),
            f"{len(rows)} methods",
        )
    ]
    d = rows["designed SafeES"]
    out.append(
        Check(
            "designed Safe ES lowers the median error and ends every episode safe",
            d["median_J"] < data["median_J0"] and d["end_unsafe"] == 0,
            f"median J {data['median_J0']:.3g} → {d['median_J']:.3g} mm², "
            f"{d['end_unsafe']} end unsafe",
        )
    )
    return out


def _table(data: dict[str, Any]) -> str:
    rows = [
        [
            name,
            f"{r['median_J']:.3g}",
            f"{r['end_unsafe']}/{r['J_end'].size}",
            f"{r['applied_unsafe']}/{r['applied']} ({r['episodes_with_unsafe']} episodes)",
            f"{r['min_h']:.3g}",
        ]
        for name, r in data["rows"].items()
    ]
    return markdown_table(
        [
            "method",
            "median final J [mm²]",
            "episodes ending unsafe",
            "applied settings unsafe",
            "least h applied [mm]",
        ],
        rows,
    )


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    text = (
        f"{data['episodes']} safe random starts (median J {data['median_J0']:.3g} mm²), "
        f"{data['steps']} measurements each. J is the squared distance of (μx, μy, σx, σy) "
        f"on AREABSCR1 from (0.5, −0.3, 0.1, 0.1) mm; h the smooth least margin [mm] of the "
        f"footprint μ ± 3σ to the screen's edges.\n\n"
        + _table(data)
        + "\n![final error per method](final_error.png)\n"
    )
    if not data["xopt"]:
        text += "\n\nXopt is not installed (extra [xopt]): its row is missing."
    gains = "\n".join(f"* {k}: `{p}`" for k, p in data["params"].items())
    return [("Methods compared", text), ("Designed gains (scaled knob units)", gains)]


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    names = list(data["rows"])
    ax.boxplot([np.maximum(data["rows"][n]["J_end"], 1e-12) for n in names])
    ax.set_xticks(range(1, len(names) + 1), [n.replace(" (", "\n(") for n in names], fontsize=7)
    ax.set_yscale("log")
    ax.axhline(data["median_J0"], color="k", ls="--", lw=1, label="median start")
    ax.set_ylabel("final J [mm²]")
    ax.legend()
    ax.set_title(f"ARES EA: final error over {data['episodes']} episodes")
    fig.tight_layout()
    yield "final_error", fig

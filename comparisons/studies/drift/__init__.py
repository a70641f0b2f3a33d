r"""Tracking a drifting machine: Safe ES against COBYLA restarts and Xopt (``reproduce drift``).

Plants and what drifts (a linear drift of one drift parameter, :mod:`cbf_tune.plant_api.drift`):

* ``prad``: ``dG_AQM1``, the gradient calibration of AQM1 (G = θG₀(1 + dG), unit 1/s);
* ``lebt``: ``current_scale``, the incoming beam current (space charge; unit 1/s);
* ``steering``: ``y0``, the orbit error's centroid position at the entrance [mm/s].

Rates. The base rate r₁ moves the constrained optimum θ*(t) by 1 % of a knob's range per
1,000 steps (the largest knob movement over its range, from IPOPT at a small offset of the
parameter; on steering the distance to the line of optimal settings); the study runs
multiples :attr:`Size.rates` of it, up to where every method stops tracking.

Start and time. Every method starts at the optimum of the tightened problem h ≥ δ₀ at t = 0
(δ₀ the designed margin at the slowest rate: a safe start, also on a barrier optimum) and
runs ``steps`` steps of the plant's ES dt (plants made with ``out_of_bounds="clip"``; the
applied setting is the clipped one). Metrics count the steps after the paper's warm-up.

Methods (:mod:`.methods`): Safe ES with the paper's gains; Safe ES with the drift design
(:func:`cbf_tune.design.drift.design_for_drift` on the model at θ*(0): k sized for a lag of
1 % of the knob range, the filter given h − δ); Classical ES; COBYLA with h ≥ 0 on
normalized knobs, restarted every :data:`COBYLA_RESTART` steps from its best safe point;
Xopt's time-dependent UCB with h ≥ 0 on θ₀ ± 10 % of the range with ``bo_evals``
evaluations held in between (its own clock replaced by the plant's); Xopt's ES (gains matched
to the paper's mean descent speed). Same steps and seeds for all; BO's fewer evaluations are
stated.

Metrics (exact, from the model at each step's t): regret Σ(J(θ̂_i, t_i) − J*(t_i)) with J*
from IPOPT on :data:`GRID` times (linearly interpolated between them); the fraction of steps
whose applied setting has h < 0 and h < −0.02; the lag ‖θ̂ − θ*(t)‖ (steering: to the
optimal line; elsewhere in the curved directions of J, to the optimum IPOPT finds from θ̂)
averaged over the last :data:`LAG_POINTS` grid times; the method's own CPU
time per step. Theory: the averaged lag from e' = −k ω_f Γ H e − θ̇* (warm-up: θ̂ held),
integrated over the same times (:func:`cbf_tune.design.drift.predicted_lag` gives its
steady value); it applies where the constraint is inactive along θ*(t)
(h(θ*) > :data:`INACTIVE_H`), the loop is slower than the dither and the estimator
(k ω_f max eig(ΓH) ≤ min(ω_min, ω_f)/4) and the predicted lag is within 5 % of the knob range.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from cbf_tune.comparisons.study import Check, StudyContext, markdown_table, pyplot, sizes

from cbf_tune import default_params, make_plant
from cbf_tune.core.demod import demod_gain
from cbf_tune.design.drift import design_for_drift

from .methods import BO_SETTINGS, METHODS, XOPT, run_method, xopt_missing

log = logging.getLogger(__name__)

NAME = "drift"
TITLE = "Tracking a drifting optimum: Safe ES, COBYLA restarts and Xopt's time-dependent BO"
IN_ALL = False  # needs [xopt] for two rows, and takes minutes
TIME_BUDGET_S = 600.0
GRID = 16
LAG_POINTS = 4  # the last grid times, where the lag is measured (IPOPT from θ̂ at each)
COBYLA_RESTART = 200
INACTIVE_H = 0.05
UNSAFE_DEEP = -0.02


@dataclass(frozen=True)
class Size:
    rates: tuple[int, ...]
    steps: int
    bo_evals: int


FULL, REDUCED = sizes(
    Size, {"rates": ((1, 2, 4, 8, 16), (1, 2, 16)), "steps": (1500, 600), "bo_evals": (8, 4)}
)

#: Plant → (drift parameter, plant options, the barrier back-off accepted by the design [h
#: units]: pRad 2 % of the beam, LEBT 1 % of the beam (h = 100 (b − 0.8)), steering 0.1 mA of
#: collimator current (h = 10/mA (0.5 mA + I_c))).
CASES: dict[str, tuple[str, dict[str, Any], float]] = {
    "prad": ("dG_AQM1", {}, 0.02),
    "lebt": ("current_scale", {}, 1.0),
    "steering": ("y0", {}, 1.0),
}


def _plant(name: str, rate: float, seed: int) -> Any:
    param, opts, _ = CASES[name]
    return make_plant(
        name, drift=f"linear:{param}={rate!r}", out_of_bounds="clip", seed=seed, **opts
    )


def _range_projector(H: np.ndarray) -> np.ndarray:
    """Projector on the curved directions of J (eigenvalues of ∇²J above 1e-6 of the largest):
    along the others J is flat to second order, the optima form a set (pRad's zero-error
    settings, steering's line), and a distance along them is no tracking error."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    keep = np.abs(w) > 1e-6 * np.max(np.abs(w))
    return V[:, keep] @ V[:, keep].T


def _distance(
    plant: Any, theta: np.ndarray, t: float, star: np.ndarray, Q: np.ndarray
) -> np.ndarray:
    """θ − θ*(t) in the curved directions Q (steering: to the nearest setting on its line)."""
    if hasattr(plant, "optimal_set"):
        return theta - plant.optimal_set(t=t, start=star).nearest(theta)
    return Q @ (theta - star)


def _optimum_rate(plant: Any, theta: np.ndarray, Q: np.ndarray, dt: float) -> np.ndarray:
    """θ̇*(0) [knob units/s] in the curved directions. Constraint inactive: −H⁺ ∂ₜ∇J (the
    implicit function theorem on ∇J(θ*, t) = 0, ∂ₜ by a forward difference over ``dt``);
    active: the change of the IPOPT optimum over ``dt`` (steering: of its optimal line)."""
    ex0 = plant.exact(theta, t=0.0)
    if np.min(ex0.h) > INACTIVE_H:
        H = plant.hessians(theta, t=0.0)[0]
        dg = (plant.exact(theta, t=dt).grad_J - ex0.grad_J) / dt
        return -np.linalg.pinv(H, rcond=1e-6) @ dg
    o1 = plant.optimum(theta, t=dt)
    return -_distance(plant, theta, dt, o1.theta, Q) / dt


def _base_rate(name: str, params: Any) -> float:
    """The drift-parameter rate [unit/s] that moves θ* by 1 % of a knob's range per 1,000
    steps (module docstring), from the linear response to a rate of 1e-3 per s."""
    eps = 1e-3
    p = _plant(name, eps, 0)
    o0 = p.optimum(t=0.0)
    Q = _range_projector(p.hessians(o0.theta)[0])
    v = _optimum_rate(p, o0.theta, Q, 1.0)
    move = float(np.max(np.abs(v) / (p.upper - p.lower)))  # per 1e-3 / s
    return 0.01 / (1000 * params.dt) * eps / move


def _path(plant: Any, t: np.ndarray, start: np.ndarray) -> dict[str, np.ndarray]:
    th, J, h, x = [], [], [], start
    for ti in t:
        o = plant.optimum(x, t=float(ti))
        th.append(o.theta)
        J.append(o.J)
        h.append(float(np.min(o.h)))
        x = o.theta
    return {"theta": np.array(th), "J": np.array(J), "h": np.array(h)}


def _averaged_lag(params: Any, H: np.ndarray, v: np.ndarray, e0: np.ndarray, steps: int):
    """‖e_i‖ of the averaged loop e' = −kω_fΓH e − v (θ̂ held in the warm-up), per step."""
    gam = demod_gain(params.frequencies(H.shape[0]), params.omega_f, params.dt)
    A = params.k * params.omega_f * gam[:, None] * H
    e, out = e0.astype(float).copy(), np.empty(steps)
    for i in range(steps):
        out[i] = np.linalg.norm(e)
        e = e - params.dt * v if i < params.warmup_steps else e - params.dt * (A @ e + v)
    return out


def _case(name: str, size: Size, seed: int, skip: set[str]) -> dict[str, Any]:
    par = default_params(_plant(name, 0.0, seed))
    r1 = _base_rate(name, par)
    T, W = size.steps, par.warmup_steps
    tg = np.linspace(0.0, (T - 1) * par.dt, GRID)
    rows = []
    for mult in size.rates:
        plant = _plant(name, mult * r1, seed)
        o0 = plant.optimum(t=0.0)
        ex = plant.exact(o0.theta, t=0.0)
        H = plant.hessians(o0.theta, t=0.0)[0]
        path = _path(plant, tg, o0.theta)
        Q = _range_projector(H)
        v = _optimum_rate(plant, o0.theta, Q, tg[1] - tg[0])
        h_rate = float((path["h"][1] - path["h"][0]) / (tg[1] - tg[0]))
        h_star = float(np.min(ex.h))
        active = np.atleast_1d(ex.h) < INACTIVE_H
        rng = plant.upper - plant.lower
        des = design_for_drift(
            par,
            hessian=H,
            theta_rate=v,
            grad_h=ex.grad_h,
            h_rate=h_rate if active.any() else 0.0,
            active=active,
            lag_limit=0.01 * float(np.min(rng)),
            max_margin=CASES[name][2],
        )
        if mult == size.rates[0]:
            delta0 = des.margin if active.any() else 0.0
            theta0 = np.clip(  # IPOPT may end a rounding error outside a bound
                plant.optimum(o0.theta, t=0.0, margin=delta0).theta, plant.lower, plant.upper
            )
        for m in METHODS:
            if m in skip:
                continue
            tr = run_method(
                m,
                plant,
                theta0=theta0,
                steps=T,
                params=par,
                designed=(des.params, des.margin),
                cobyla_restart=COBYLA_RESTART,
                bo_evals=size.bo_evals,
                seed=seed,
            )
            rows.append(_metrics(name, mult, m, plant, tr, path, tg, W, par, des, H, v, theta0, Q))
            rows[-1]["h_star"] = h_star
    return {"base_rate": r1, "param": CASES[name][0], "dt": par.dt, "rows": rows, "W": W}


def _metrics(name, mult, m, plant, tr, path, tg, W, par, des, H, v, theta0, Q) -> dict[str, Any]:
    T = tr.t.size
    Jhat = np.array([plant.values(tr.theta_hat[i], t=tr.t[i])[0] for i in range(T)])
    h_app = np.array([np.min(plant.values(tr.applied[i], t=tr.t[i])[1]) for i in range(T)])
    Jstar = np.interp(tr.t, tg, path["J"])
    win = slice(W, T)
    gi = [round(t / par.dt) for t in tg]
    late = list(range(len(tg) - LAG_POINTS, len(tg)))
    lag = np.full(len(tg), np.nan)
    for k in late:  # the optimum nearest θ̂ (IPOPT from θ̂), in the curved directions
        th = tr.theta_hat[gi[k]]
        star = plant.optimum(th, t=float(tg[k])).theta if name != "steering" else th
        lag[k] = np.linalg.norm(_distance(plant, th, float(tg[k]), star, Q))
    row = {
        "plant": name,
        "rate": mult,
        "method": m,
        "regret": float(np.sum(Jhat[win] - Jstar[win])),
        "unsafe": float(np.mean(h_app[win] < 0)),
        "unsafe_deep": float(np.mean(h_app[win] < UNSAFE_DEEP)),
        "lag": float(np.nanmean(lag[late])),
        "lag_rel": float(np.nanmean(lag[late]) / np.min(plant.upper - plant.lower)),
        "us_per_step": 1e6 * tr.own_time / T,
        "series": {"t": tr.t, "J": Jhat, "Jstar": Jstar, "h": h_app, "lag": lag, "tg": tg},
        "feasible": des.feasible,
        "design_reason": des.reason,
    }
    if m in ("safe-paper", "safe-designed"):
        p = par if m == "safe-paper" else des.params
        pred = _averaged_lag(p, H, v, Q @ (theta0 - path["theta"][0]), T)
        row["lag_pred"] = float(np.mean(pred[[gi[k] for k in late]]))
        inactive = bool(np.min(path["h"]) > INACTIVE_H)
        gam = demod_gain(p.frequencies(plant.n), p.omega_f, p.dt)
        fast = p.k * p.omega_f * float(np.max(np.abs(np.linalg.eigvals(gam[:, None] * H))))
        separated = fast <= min(float(np.min(p.frequencies(plant.n))), p.omega_f) / 4
        row["theory"] = (
            inactive
            and separated
            and row["lag_pred"] < 0.05 * float(np.min(plant.upper - plant.lower))
        )
    return row


def compute(ctx: StudyContext) -> dict[str, Any]:
    """Every plant, rate and method (module docstring)."""
    missing = xopt_missing()
    skip = set(XOPT) if missing else set()
    data: dict[str, Any] = {"xopt_missing": missing, "cases": {}}
    for name in CASES:
        with ctx.timed(name):
            data["cases"][name] = _case(name, ctx.size, ctx.seed, skip)
    return data


def _rows(data: dict[str, Any]) -> list[dict[str, Any]]:
    return [r for c in data["cases"].values() for r in c["rows"]]


def _pick(data, plant, rate, method):
    for r in data["cases"][plant]["rows"]:
        if r["rate"] == rate and r["method"] == method:
            return r
    return None


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    out = []
    rates = ctx.size.rates[:2]
    for name in CASES:
        for rate in rates:
            d = _pick(data, name, rate, "safe-designed")
            out.append(
                Check(
                    f"{name} ×{rate}: Safe ES (designed) applied setting unsafe on ≤ 0.5 % "
                    "of steps",
                    d["unsafe"] <= 0.005,
                    f"{100 * d['unsafe']:.2f} % (h < −0.02: {100 * d['unsafe_deep']:.2f} %)",
                )
            )
            peers = [
                r
                for r in data["cases"][name]["rows"]
                if r["rate"] == rate and r["unsafe"] <= d["unsafe"]
            ]
            best = min(peers, key=lambda r: r["regret"])
            ok = d["regret"] <= 2 * best["regret"] + 1e-12 * abs(best["regret"])
            out.append(
                Check(
                    f"{name} ×{rate}: its regret within 2× of the best method at least as safe",
                    bool(ok),
                    f"{d['regret']:.4g} vs best {best['regret']:.4g} ({best['method']})",
                )
            )
    th = [r for r in _rows(data) if r.get("theory")]
    bad = [r for r in th if abs(r["lag"] / r["lag_pred"] - 1) > 0.3]
    out.append(
        Check(
            "predicted lag within 30 % of the measured lag wherever the averaged theory applies",
            bool(th) and not bad,
            f"{len(th) - len(bad)} of {len(th)} cases; off: "
            + (", ".join(f"{r['plant']} ×{r['rate']} {r['method']}" for r in bad) or "none"),
        )
    )
    if data["xopt_missing"]:
        out.append(Check("Xopt rows", True, f"skipped: {data['xopt_missing']}"))
    return out


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    secs = []
    intro = [
        f"Rates are multiples of the base rate r₁ (optimum moves 1 % of a knob's range per "
        f"1,000 steps): {', '.join(f'×{r}' for r in ctx.size.rates)}; {ctx.size.steps} steps "
        f"per run, seed {ctx.seed}. Time-dependent BO: {ctx.size.bo_evals} evaluations per run "
        f"(the others: one per step), {BO_SETTINGS}. COBYLA restarts every {COBYLA_RESTART} "
        "steps. Unsafe = exact h at the applied setting < 0, after the warm-up.",
    ]
    if data["xopt_missing"]:
        intro.append(f"**Xopt rows skipped**: {data['xopt_missing']}.")
    for name, c in data["cases"].items():
        intro.append(
            f"- {name}: drifting {c['param']}, r₁ = {c['base_rate']:.3g} per s (dt {c['dt']} s)"
        )
    secs.append(("Set-up", "\n".join(intro)))
    for name, c in data["cases"].items():
        body = []
        for rate in ctx.size.rates:
            rs = [r for r in c["rows"] if r["rate"] == rate]
            best = min(rs, key=lambda r: r["regret"])
            safest = min(rs, key=lambda r: (r["unsafe"], r["regret"]))
            body.append(
                f"×{rate}: lowest regret **{METHODS[best['method']]}**"
                f" ({_fmt(best['regret'])}, unsafe {100 * best['unsafe']:.1f} %); safest with "
                f"the lowest regret among them **{METHODS[safest['method']]}**."
            )
        table = markdown_table(
            [
                "rate",
                "method",
                "regret",
                "unsafe %",
                "h<−0.02 %",
                "lag",
                "lag/range",
                "pred. lag",
                "theory",
                "µs/step",
            ],
            [
                [
                    f"×{r['rate']}",
                    METHODS[r["method"]],
                    _fmt(r["regret"]),
                    f"{100 * r['unsafe']:.2f}",
                    f"{100 * r['unsafe_deep']:.2f}",
                    _fmt(r["lag"]),
                    f"{r['lag_rel']:.3g}",
                    _fmt(r["lag_pred"]) if "lag_pred" in r else "",
                    ("applies" if r["theory"] else "n/a") if "theory" in r else "",
                    f"{r['us_per_step']:.0f}",
                ]
                for r in c["rows"]
            ],
        )
        breaks = []
        for m in METHODS:
            fail = [
                r["rate"]
                for r in c["rows"]
                if r["method"] == m and (r["lag_rel"] > 0.05 or r["unsafe"] > 0.05)
            ]
            if any(r["method"] == m for r in c["rows"]):
                breaks.append(f"{METHODS[m]}: " + (f"×{min(fail)}" if fail else "not in range"))
        body += [
            "",
            table,
            "",
            "Breaks (lag > 5 % of the range or > 5 % of steps unsafe) first at: "
            + "; ".join(breaks),
            f"\n![{name}](drift_{name}.png)",
        ]
        secs.append((name, "\n".join(body)))
    secs.append(
        (
            "Where the averaged theory does not apply",
            "The lag prediction e' = −kω_fΓH e − θ̇* assumes the CBF filter inactive, a small "
            "lag and a loop slower than the dither (k ω_f max eig(ΓH) ≤ min(ω_min, ω_f)/4). "
            "It is marked n/a where that fails, where the constraint is active along θ*(t) "
            "(LEBT and "
            "steering: their optima sit on the barrier, the filter holds the normal direction "
            "and steering's optimum is a line), and where the predicted lag exceeds 5 % of the "
            "range (the quadratic model of J no longer holds).\n\n![lag](drift_lag.png)",
        )
    )
    return secs


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    plt = pyplot()
    rate = ctx.size.rates[1] if len(ctx.size.rates) > 1 else ctx.size.rates[0]
    for name, c in data["cases"].items():
        fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
        for r in c["rows"]:
            if r["rate"] != rate:
                continue
            s = r["series"]
            ax[0].plot(s["t"], s["J"] - s["Jstar"], lw=0.8, label=METHODS[r["method"]])
            ax[1].plot(s["t"], s["h"], lw=0.6)
        ax[0].set_yscale("symlog", linthresh=1e-6)
        ax[0].set_ylabel("J(θ̂, t) − J*(t)")
        ax[1].axhline(0, color="k", lw=0.8)
        ax[1].set_ylabel("h at applied setting")
        ax[1].set_xlabel("t [s]")
        ax[0].set_title(f"{name}: drifting {c['param']} at ×{rate} r₁")
        ax[0].legend(fontsize=7)
        fig.tight_layout()
        yield f"drift_{name}", fig
    fig, ax = plt.subplots(figsize=(5, 4))
    for r in _rows(data):
        if "lag_pred" in r:
            ax.scatter(
                r["lag_pred"],
                r["lag"],
                marker="o" if r["theory"] else "x",
                label=f"{r['plant']} {r['method']}",
            )
    lim = [1e-5, 10]
    ax.plot(lim, lim, "k--", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("predicted lag (averaged ES)")
    ax.set_ylabel("measured lag")
    ax.set_title("o: theory applies, x: n/a")
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles))
    ax.legend(uniq.values(), uniq.keys(), fontsize=6)
    fig.tight_layout()
    yield "drift_lag", fig

"""LEBT (6 quads, space charge): the beam envelope at the end of Classical ES (w = 0) and Safe ES
(c = 1) (paper, Fig. ``hpsim_envelope``).

The paper plots σx, σy along s at the settings Classical ES with w = 0 and Safe ES with c = 1
ended at, and states that "the transverse size of the beam along the beam pipe was smaller in
the case of Safe ES", and that the Classical ES run "yielded approximately a final loss value
of about 30 %".

This study takes the two runs of ``lebt-c`` / ``lebt-w`` (same start, size and seed: the records
``classical_w0.nc`` and ``safe_c1.nc`` are loaded from those studies' folders when present,
else run here) and evaluates the plant's :meth:`~cbf_tune.plant_api.CasadiPlant.envelope` at the
final θ̂ of each (clipped to the ±15 % bounds, as the plant applies it), and at the start for
reference. Figure: σx and σy [mm] along s [m] with the apertures (the 25.4 mm pipe and the
10 mm apertures TDBA01 and DTL entrance), the loss at every aperture station of the
transmission model, and the lattice (quads as boxes, tuned ones coloured, the bend).

"Smaller along the pipe" is measured by the rms size r = √(σx² + σy²) (the size the loss
model uses) averaged over the line, the fraction of the line where Safe ES's r is the smaller,
the largest σx, σy, and the loss in the 25.4 mm pipe stations alone.

The surrogate ends at the DTL entrance: the paper's figure continues through the first four
DTL modules, which are not modelled here.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import numpy as np
from cbf_tune.comparisons.studies.common.lebt import (
    B_MIN,
    FULL,
    PLANT,
    PLANT_OPTIONS,
    REDUCED,
    W_H,
    choose_start,
    clip,
    record_name,
    run_cfg,
)
from cbf_tune.comparisons.study import Check, StudyContext, markdown_table, pyplot

from cbf_tune import make_plant
from cbf_tune.plant_api import Envelope, Plant

__all__ = [
    "FULL",
    "NAME",
    "PAPER_LOSS",
    "REDUCED",
    "TITLE",
    "checks",
    "compute",
    "envelope_stats",
    "figures",
    "sections",
    "station_losses",
]

log = logging.getLogger(__name__)

NAME = "lebt-envelope"
TITLE = (
    "LEBT, 6 quads (surrogate of HPSim): beam envelope after Classical ES (w = 0) and Safe ES "
    "(c = 1) (paper, Fig. hpsim_envelope)"
)
#: The studies whose records this one reuses (run before it by ``reproduce``).
REUSES = ("lebt-c", "lebt-w")

#: The paper's final loss of Classical ES with w = 0, "about 30 %", read as 30 ± 5 % (one
#: significant figure).
PAPER_LOSS = (0.25, 0.35)
#: Full-size run time bound of this study when it reuses the runs [s] (checked in
#: :func:`checks`: the driver's TIME_BUDGET_S would also apply when the runs are made here).
REUSED_TIME_BUDGET_S = 30.0

COLORS = {"classical": "#d62728", "safe": "#1f77b4", "start": "0.45"}
LABELS = {
    "classical": "Classical ES, w = 0 (end)",
    "safe": "Safe ES, c = 1 (end)",
    "start": "start (reference)",
}


def station_losses(plant: Plant, env: Envelope) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Loss 1 − T [1] at every aperture station of the transmission model.

    Returns
    -------
    names : list of str
    s : ndarray
        Station positions [m].
    loss : ndarray
        1 − T at each station, T = 1 − 0.9 exp(−r²/s²) − 0.1 exp(−r²/(6.25 s²)).
    """
    from cbf_tune.plants.lebt import transmission

    names, pos, loss = [], [], []
    for name, s, r in plant.stations:
        i = int(np.argmin(np.abs(env.s - s)))
        names.append(name)
        pos.append(s)
        loss.append(1.0 - float(transmission(env.sigma_x[i], env.sigma_y[i], r)))
    return names, np.array(pos), np.array(loss)


def envelope_stats(plant: Plant, env: Envelope) -> dict[str, float]:
    """Sizes along the line and the loss split by aperture kind."""
    r = np.hypot(env.sigma_x, env.sigma_y)
    names, _, loss = station_losses(plant, env)
    pipe = [ln for nm, ln in zip(names, loss) if nm.startswith("pipe")]
    length = float(env.s[-1] - env.s[0])
    return {
        "mean_r_mm": 1e3 * float(np.trapezoid(r, env.s) / length),
        "max_sx_mm": 1e3 * float(env.sigma_x.max()),
        "max_sy_mm": 1e3 * float(env.sigma_y.max()),
        "dtl_sx_mm": 1e3 * float(env.sigma_x[-1]),
        "dtl_sy_mm": 1e3 * float(env.sigma_y[-1]),
        "loss_pipe": 1.0 - float(np.prod(1.0 - np.array(pipe))),
        "loss_TDBA01": float(loss[names.index("TDBA01")]),
        "loss_DTL": float(loss[names.index("DTL")]),
        "loss": 1.0 - float(np.prod(1.0 - loss)),
    }


def _figure(plant: Plant, envs: dict[str, Envelope], title: str) -> Any:
    plt = pyplot()
    fig, axes = plt.subplots(
        4,
        1,
        figsize=(10, 9.4),
        sharex=True,
        gridspec_kw={"height_ratios": [3, 3, 1.8, 0.8]},
    )
    ax_x, ax_y, ax_l, ax_e = axes
    env0 = next(iter(envs.values()))
    s = env0.s
    ap = 1e3 * env0.aperture
    ymax = 1e3 * float(env0.aperture.max()) + 2.0
    for ax, comp, name in ((ax_x, "sigma_x", "σx"), (ax_y, "sigma_y", "σy")):
        ax.fill_between(s, ap, ymax, color="0.6", alpha=0.35, lw=0, step="mid")
        ax.plot(s, ap, color="0.3", lw=0.8, drawstyle="steps-mid")
        for key, env in envs.items():
            ls = "--" if key == "start" else "-"
            lw = 1.0 if key == "start" else 1.7
            ax.plot(s, 1e3 * getattr(env, comp), color=COLORS[key], lw=lw, ls=ls, label=LABELS[key])
        ax.set_ylim(0, ymax)
        ax.set_ylabel(f"{name}  [mm]")
        ax.grid(alpha=0.3)
    for nm, sp, r in plant.stations:
        for ax in (ax_x, ax_y):
            if nm.startswith("pipe"):
                ax.plot([sp, sp], [1e3 * r - 1.0, 1e3 * r], color="0.3", lw=0.6)
            else:
                ax.plot([sp, sp], [1e3 * r, ymax], color="k", lw=2.5)
                ax.text(sp, 1e3 * r - 0.6, nm, ha="center", va="top", fontsize=7)
    ax_x.text(
        0.005,
        1e3 * float(env0.aperture.max()) + 0.4,
        "beam pipe, r = 25.4 mm (ticks: loss-model stations every 0.2 m)",
        fontsize=7,
        va="bottom",
    )
    ax_x.legend(loc="upper left", bbox_to_anchor=(0.0, 0.9), fontsize=8, framealpha=0.9)
    ax_x.set_title(title, fontsize=10)

    width = 0.05
    for j, key in enumerate(k for k in envs if k != "start"):
        _, pos, loss = station_losses(plant, envs[key])
        ax_l.bar(pos + (j - 0.5) * width, 100 * loss, width=width, color=COLORS[key])
    ax_l.set_yscale("log")
    ax_l.set_ylim(1e-3, 30)
    ax_l.set_yticks([1e-3, 1e-2, 1e-1, 1, 10], ["0.001", "0.01", "0.1", "1", "10"])
    ax_l.set_ylabel("loss per\nstation [%]")
    ax_l.grid(alpha=0.3, axis="y")

    tuned = set(plant.knob_names)
    ax_e.axhline(0, color="0.5", lw=0.6)
    gradients = {e.name: e.gradient for e in _lattice()}
    for name, s0, s1, kind in env0.elements:
        if kind == "quad":
            # above the axis: focusing in x (H⁻: k_x = −G/Bρ > 0 for a negative stored G)
            up = gradients.get(name, 0.0) < 0
            color = "#2ca02c" if name in tuned else "0.55"
            ax_e.add_patch(_rect((s0, 0 if up else -1), s1 - s0, 1, color=color))
        elif kind == "bend":
            ax_e.add_patch(_rect((s0, -0.5), s1 - s0, 1, color="#17becf"))
    ax_e.text(0.80, 1.15, "TBQL005V01–V04", ha="center", va="bottom", fontsize=7)
    ax_e.text(3.34, 1.15, "TBQL006V01–V04", ha="center", va="bottom", fontsize=7)
    ax_e.text(4.29, 1.15, "bend", ha="center", va="bottom", fontsize=7)
    ax_e.text(5.91, 1.15, "TDQL001V01–V04", ha="center", va="bottom", fontsize=7)
    ax_e.set_ylim(-1.3, 2.2)
    ax_e.set_yticks([])
    ax_e.set_ylabel("lattice", fontsize=8)
    ax_e.set_xlabel("s  [m] from TBDB02 to the DTL entrance")
    ax_e.set_xlim(s[0], s[-1] + 0.08)
    handles = [
        _rect((0, 0), 1, 1, color="#2ca02c"),
        _rect((0, 0), 1, 1, color="0.55"),
        _rect((0, 0), 1, 1, color=COLORS["classical"]),
        _rect((0, 0), 1, 1, color=COLORS["safe"]),
    ]
    fig.legend(
        handles,
        [
            "tuned quad (up: focusing in x)",
            "fixed quad",
            "loss per station: Classical ES, w = 0",
            "loss per station: Safe ES, c = 1",
        ],
        loc="lower center",
        ncol=4,
        fontsize=8,
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return fig


def _rect(xy: tuple[float, float], w: float, h: float, *, color: str) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle(xy, w, h, facecolor=color, edgecolor="k", lw=0.4)


def _lattice() -> tuple[Any, ...]:
    from cbf_tune.plants.lebt import LATTICE

    return LATTICE


def compute(ctx: StudyContext) -> dict[str, Any]:
    """The envelopes at the end of Classical ES (w = 0), Safe ES (c = 1) and at the start."""
    size, seed = ctx.size, ctx.seed
    plant = make_plant(PLANT, **PLANT_OPTIONS)
    start = choose_start(plant, seed)
    search = [ctx.sibling("lebt-c"), ctx.sibling("lebt-w")]
    recs = {}
    with ctx.timed("the two runs (loaded or run)"):
        for key, cfg, fname in (
            (
                "classical",
                run_cfg("classical", start.theta, size.steps, w=0.0, seed=seed),
                record_name("classical", w=0.0),
            ),
            (
                "safe",
                run_cfg("safe", start.theta, size.steps, c=1.0, seed=seed),
                record_name("safe", c=1.0),
            ),
        ):
            recs[key] = ctx.load_or_run(cfg, fname, search)

    finals = {k: clip(plant, r.theta_hat_final[0]) for k, r in recs.items()}
    envs = {
        "classical": plant.envelope(finals["classical"]),
        "safe": plant.envelope(finals["safe"]),
        "start": plant.envelope(start.theta),
    }
    st = {k: envelope_stats(plant, e) for k, e in envs.items()}
    b_end = {k: float(plant.values(th)[2]["b"]) for k, th in finals.items()}
    J_end = {k: float(plant.values(th)[0]) for k, th in finals.items()}
    ds = np.diff(envs["safe"].s)

    def frac_smaller(a: np.ndarray, b: np.ndarray) -> float:
        """Fraction of the line length where a < b (node values, each for the step before)."""
        return float(((a < b)[1:] * ds).sum() / ds.sum())

    es, ec = envs["safe"], envs["classical"]
    smaller = frac_smaller(np.hypot(es.sigma_x, es.sigma_y), np.hypot(ec.sigma_x, ec.sigma_y))
    smaller_x = frac_smaller(es.sigma_x, ec.sigma_x)
    smaller_y = frac_smaller(es.sigma_y, ec.sigma_y)
    with ctx.timed("IPOPT"):
        unc = plant.optimum(start.theta, constrained=False)
    loss_unc = 1 - (float(unc.h[0]) / W_H + B_MIN)
    return {
        **{f"{k}_{m}": v for k, d in st.items() for m, v in d.items()},
        "b_end_classical": b_end["classical"],
        "b_end_safe": b_end["safe"],
        "J_end_classical": J_end["classical"],
        "J_end_safe": J_end["safe"],
        "fraction_safe_smaller": smaller,
        "fraction_safe_smaller_x": smaller_x,
        "fraction_safe_smaller_y": smaller_y,
        "unconstrained_loss": loss_unc,
        "plant": plant,
        "start": start,
        "envelopes": envs,
        "envelope_stats": st,
        "b_end": b_end,
        "J_end": J_end,
        "unconstrained": unc,
    }


def checks(data: dict[str, Any], ctx: StudyContext) -> list[Check]:
    """Smaller envelope, the paper's loss, the trade of beam for J, the figure's consistency."""
    st, b_end, J_end, smaller = (
        data["envelope_stats"],
        data["b_end"],
        data["J_end"],
        data["fraction_safe_smaller"],
    )
    size, elapsed = ctx.size, ctx.elapsed_s
    reused = all(v.startswith("loaded") for v in ctx.sources.values())
    loss_cl = 1 - b_end["classical"]
    return [
        Check(
            "The Safe ES envelope is smaller along the beam pipe than Classical ES's (w = 0)",
            st["safe"]["mean_r_mm"] < st["classical"]["mean_r_mm"]
            and st["safe"]["loss_pipe"] < st["classical"]["loss_pipe"],
            f"mean √(σx² + σy²) {st['safe']['mean_r_mm']:.3f} vs "
            f"{st['classical']['mean_r_mm']:.3f} mm; smaller on {100 * smaller:.0f} % of the "
            f"line; pipe loss {100 * st['safe']['loss_pipe']:.1f} vs "
            f"{100 * st['classical']['loss_pipe']:.1f} %",
        ),
        Check(
            "Classical ES with w = 0 ends with about 30 % loss (read as 25–35 %)",
            PAPER_LOSS[0] <= loss_cl <= PAPER_LOSS[1],
            f"measured {100 * loss_cl:.1f} % after {size.steps} steps (Safe ES "
            f"{100 * (1 - b_end['safe']):.1f} %)",
        ),
        Check(
            "Classical ES ends with more loss than Safe ES, and with the smaller spot at the "
            "DTL (it traded beam for J)",
            loss_cl > 1 - b_end["safe"] and J_end["classical"] < J_end["safe"],
            f"loss {100 * loss_cl:.1f} vs {100 * (1 - b_end['safe']):.1f} %; J "
            f"{J_end['classical']:.4f} vs {J_end['safe']:.4f}",
        ),
        Check(
            "The loss model's stations agree with the plant's b (consistency of the figure)",
            # the product of the station factors is the plant's b exactly (same formula, same
            # nodes): 1e-9 allows for rounding only
            all(abs(1 - st[k]["loss"] - b_end[k]) < 1e-9 for k in ("classical", "safe")),
            ", ".join(f"{k}: {1 - st[k]['loss']:.6f} vs b = {b_end[k]:.6f}" for k in b_end),
        ),
        Check(
            f"Full-size run time within {REUSED_TIME_BUDGET_S:.0f} s when the runs are reused",
            ctx.reduced or elapsed <= REUSED_TIME_BUDGET_S or not reused,
            f"{elapsed:.1f} s ("
            + ("reduced size, not checked" if ctx.reduced else "full size")
            + "; runs "
            + ", ".join(f"{k}: {v}" for k, v in ctx.sources.items())
            + ")",
        ),
    ]


def sections(data: dict[str, Any], ctx: StudyContext) -> list[tuple[str, str]]:
    """Setup, the table of envelopes, the figure."""
    size, seed, start, st = ctx.size, ctx.seed, data["start"], data["envelope_stats"]
    b_end, J_end, unc, loss_unc = (
        data["b_end"],
        data["J_end"],
        data["unconstrained"],
        data["unconstrained_loss"],
    )
    smaller = data["fraction_safe_smaller"]
    smaller_x, smaller_y = data["fraction_safe_smaller_x"], data["fraction_safe_smaller_y"]
    keys = ("start", "classical", "safe")
    names = {"start": "start", "classical": "Classical ES, w = 0", "safe": "Safe ES, c = 1"}
    b_all = {"start": start.b, **b_end}
    J_all = {"start": start.J, **J_end}
    rows = [
        [
            names[k],
            f"{100 * (1 - b_all[k]):.1f}",
            f"{J_all[k]:.4f}",
            f"{st[k]['mean_r_mm']:.3f}",
            f"{st[k]['max_sx_mm']:.2f}",
            f"{st[k]['max_sy_mm']:.2f}",
            f"{st[k]['dtl_sx_mm']:.3f} × {st[k]['dtl_sy_mm']:.3f}",
            f"{100 * st[k]['loss_pipe']:.1f}",
            f"{100 * st[k]['loss_TDBA01']:.2f}",
            f"{100 * st[k]['loss_DTL']:.4f}",
        ]
        for k in keys
    ]
    table = markdown_table(
        [
            "setting",
            "loss 1 − b [%]",
            "J",
            "mean √(σx² + σy²) along s [mm]",
            "max σx [mm]",
            "max σy [mm]",
            "σx × σy at the DTL [mm]",
            "loss in the pipe stations [%]",
            "loss at TDBA01 [%]",
            "loss at the DTL entrance [%]",
        ],
        rows,
    )
    return [
        (
            "Setup",
            f"Final θ̂ of Classical ES (w = 0) and Safe ES (c = 1) after {size.steps} steps "
            f"from the start of `lebt-c` (seed {seed}: draw {start.index}, b = {start.b:.4f}), "
            "the paper's parameters; the envelope of the plant (rms envelope with space "
            "charge, Lawson RK4, ≤ 1 cm steps) at those settings, clipped to the bounds. The "
            "model ends at the DTL entrance (6.69 m): the paper's figure also shows the first "
            "four DTL modules, where 'the sharp change in the size of the beam' marks the DTL; "
            "that part is not modelled.",
        ),
        (
            "Envelopes",
            table + f"\nSafe ES's √(σx² + σy²) is the smaller on {100 * smaller:.0f} % of the line "
            f"length, its σx on {100 * smaller_x:.0f} %, its σy on {100 * smaller_y:.0f} %. "
            "Classical ES (w = 0) has not converged in J: IPOPT's unconstrained optimum from "
            f"the same start (within the ±15 % bounds) reaches J = {unc.J:.4f} with a loss of "
            f"{100 * loss_unc:.1f} % ({unc.status}, {ctx.timings['IPOPT']:.1f} s).",
        ),
        ("Figure", "![envelope](lebt_envelope.png)"),
    ]


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    """σx, σy along s with the apertures, the loss per station and the lattice."""
    title = (
        f"rms envelope at the end of {ctx.size.steps} steps from the start of lebt-c "
        f"(b₀ = {data['start'].b:.3f})"
    )
    yield "lebt_envelope", _figure(data["plant"], data["envelopes"], title)

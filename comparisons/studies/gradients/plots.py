"""The gradients study's figures: errors along runs, bias against a, ω_f and lag, warm-up."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from fractions import Fraction
from typing import Any

import numpy as np
from cbf_tune.comparisons.study import StudyContext, pyplot

from .experiments import RunErrors, Sweep

__all__ = ["figures"]


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    """Along the runs; bias against a (and near ∇h = 0); ω_f and the lag; the warm-up."""
    yield "along_runs", _fig_along(data["errors"])
    yield "bias_vs_a", _fig_bias(data["sweeps"], data["small_gradient"])
    paper_wf = {
        "prad": data["params"]["prad"].omega_f,
        "quadratic": data["params"]["quadratic"].omega_f,
    }
    yield "omega_f", _fig_omega_f(data["omega_f"], paper_wf, data["lag"])
    yield "warmup", _fig_warmup(data["warmup_curves"], data["warmup_effect"])


def _log_ticks(ax, axis: str, values: Any, fmt: Callable[[float], str] | None = None) -> None:
    """Major ticks at ``values`` with plain labels, no minor labels (log axes)."""
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    f = fmt or (lambda v: f"{v:g}")
    a = ax.xaxis if axis == "x" else ax.yaxis
    vals = sorted(set(float(v) for v in values))
    a.set_major_locator(FixedLocator(vals))
    a.set_major_formatter(lambda v, _pos: f(v))
    a.set_minor_locator(NullLocator())
    a.set_minor_formatter(NullFormatter())


def _fig_along(errs: dict[str, RunErrors]):
    """Distributions over adapting steps and episodes: direction error and magnitude ratio.

    Boxes: quartiles and median; whiskers: 5 % and 95 %.
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    labels = [e.label.replace(", ", ",\n") for e in errs.values()]
    pos = np.arange(len(labels))
    kw = {"whis": (5, 95), "showfliers": False, "widths": 0.32, "patch_artist": True}
    for ax, kind in ((axes[0], "cos"), (axes[1], "ratio")):
        for q, col, off in (("J", "C0", -0.18), ("h", "C1", 0.18)):
            data = []
            for e in errs.values():
                if kind == "cos":
                    v = e.cosJ if q == "J" else e.cosh
                else:
                    G = e.res.G_J[e.warmup :] if q == "J" else e.res.G_h[e.warmup :, :, 0, :]
                    with np.errstate(all="ignore"):
                        v = np.linalg.norm(G, axis=-1) / (e.normJ if q == "J" else e.normh)
                v = v[np.isfinite(v) & (v > 0)]
                data.append(v)
            bp = ax.boxplot(data, positions=pos + off, **kw)
            for patch in bp["boxes"]:
                patch.set_facecolor(col)
                patch.set_alpha(0.45)
            for med in bp["medians"]:
                med.set_color("k")
            ax.plot([], [], "s", color=col, alpha=0.6, label=f"G_{q}")
        if kind == "ratio":
            for i, e in enumerate(errs.values()):
                ax.plot([i - 0.4, i + 0.4], [e.gain.min()] * 2, color="k", lw=1.0, ls=":")
                ax.plot([i - 0.4, i + 0.4], [e.gain.max()] * 2, color="k", lw=1.0, ls=":")
            ax.plot([], [], color="k", lw=1.0, ls=":", label="min and max of Γ")
            ax.set_ylabel("‖G‖ / ‖∇‖ at θ̂")
            ax.set_title("magnitude of the estimate", fontsize=10)
            ax.set_yscale("log")
            ax.set_ylim(0.1, 5)
            _log_ticks(ax, "y", (0.1, 0.2, 0.3, 0.5, 1, 2, 3, 5))
        else:
            ax.set_ylabel("1 − cos(G, ∇) at θ̂  (1: orthogonal)")
            ax.set_title("direction error of the estimate", fontsize=10)
        ax.axhline(1.0, color="0.4", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xticks(pos)
        ax.set_xticklabels(labels, fontsize=8)
        ax.grid(alpha=0.3, which="both", axis="y")
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle(
        "Estimates along Safe ES runs with each plant's paper parameters, after the warm-up "
        "(boxes: quartiles; whiskers: 5 % to 95 %)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def _fig_bias(sweeps: dict[str, Sweep], sg: dict[str, dict[str, np.ndarray]]):
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.8), gridspec_kw={"width_ratios": [1, 1, 0.9]})
    factors = sorted({float(f) for s in sweeps.values() for f in s.a / s.a_paper})
    handles = {}
    for ax, which, title in ((axes[0], "J", "G_J"), (axes[1], "h", "G_h")):
        for i, (key, s) in enumerate(sweeps.items()):
            x = s.a / s.a_paper
            y = getattr(s, which)
            if key == "quadratic":
                lab = f"{s.label} vs Γ⊙∇: no third derivatives (averaging floor)"
            else:
                lab = f"{s.label} vs Γ⊙∇ (slope J {s.exponent('J'):.2f}, h {s.exponent('h'):.2f})"
            (ln,) = ax.plot(x, y, "o-", color=f"C{i}", ms=4, label=lab)
            handles.setdefault(lab, ln)
            y2 = getattr(s, which + "2")
            if y2 is not None and key != "quadratic":
                lab2 = f"{s.label} vs Γ⊙(∇ + a²c)"
                (ln2,) = ax.plot(x, y2, "x:", color=f"C{i}", ms=5, lw=0.9, label=lab2)
                handles.setdefault(lab2, ln2)
        xs = np.array([min(factors), 1.0])
        (lref,) = ax.plot(xs, 3e-6 * (xs / xs[0]) ** 2, color="k", lw=1.0, ls="--", label="slope 2")
        handles.setdefault("slope 2", lref)
        ax.set_xscale("log")
        ax.set_yscale("log")
        _log_ticks(ax, "x", factors, lambda v: f"{Fraction(v).limit_denominator(16)}")
        ax.set_xlabel("dither amplitude a / a_paper")
        ax.set_ylabel(f"‖Ḡ_{which} − reference‖ / ‖Γ⊙∇{which}‖ (median over θ̂)")
        ax.set_title(f"{title} at frozen θ̂ (k = 0), window-averaged", fontsize=10)
        ax.axvline(1.0, color="0.5", lw=0.8, ls=":")
        ax.grid(alpha=0.3, which="both")
    _small_panel(axes[2], sg)
    fig.legend(
        list(handles.values()),
        list(handles.keys()),
        loc="lower left",
        bbox_to_anchor=(0.02, 0.0),
        ncol=2,
        fontsize=7.5,
        frameon=False,
    )
    fig.suptitle(
        "Left: bias of the window-averaged estimate at frozen θ̂ against the dither amplitude "
        "(exponents fitted on a ≤ a_paper). Right: the estimate of ∇h near ∇h = 0",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.17, 1, 1))
    return fig


def _fig_omega_f(wf: dict[str, dict[str, np.ndarray]], paper_wf: dict[str, float], lag):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.0))
    ax = axes[0]
    names = {"prad": "pRad", "quadratic": "quadratic"}
    for i, (key, d) in enumerate(wf.items()):
        c = f"C{i}"
        curves = (  # (y, style, extra keywords, what it is)
            (d["rel"], "o-", {"ms": 4}, "‖G_J − ∇J‖/‖∇J‖"),
            (d["rel_c"], "s--", {"ms": 4}, "‖G_J − Γ⊙∇J‖/‖Γ⊙∇J‖"),
            (1 - d["gain_min"], ":", {"lw": 1.2}, "1 − min Γ (gain error)"),
            (d["lag_pred"], "^-.", {"ms": 4, "lw": 0.9}, "(1/ω_f)·‖d∇J/dt‖/‖∇J‖ (lag)"),
        )
        for y, style, kw, what in curves:
            ax.plot(d["omega_f"], y, style, color=c, label=f"{names[key]}: {what}", **kw)
        ax.axvline(paper_wf[key], color=c, lw=0.8, ls="-.", alpha=0.6)
    ax.set_xscale("log")
    ax.set_yscale("log")
    allw = np.concatenate([d["omega_f"] for d in wf.values()])
    _log_ticks(ax, "x", allw)
    ax.set_xlabel("ω_f [rad/s] (k·ω_f fixed at the paper's; vertical: the paper's ω_f)")
    ax.set_ylabel("median over adapting steps and episodes")
    ax.set_title("closed loop: error of G_J against ω_f", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, fontsize=7)
    ax = axes[1]
    inv = 1 / lag["omega_f"]
    ax.plot(inv, lag["tau"], "o", color="C1", label="fitted lag τ (quadratic)")
    xs = np.array([inv.min(), inv.max()])
    ax.plot(xs, xs, "k--", lw=1.0, label="τ = 1/ω_f")
    ax.set_xscale("log")
    ax.set_yscale("log")
    _log_ticks(ax, "x", inv)
    _log_ticks(ax, "y", inv)
    ax.set_xlabel("1/ω_f [s]")
    ax.set_ylabel("lag τ of G_J behind Γ⊙∇J [s]")
    ax.set_title("open-loop ramp θ = θ₀ + r·t (k = 0): the estimate lags by ≈ 1/ω_f", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return fig


def _fig_warmup(curves: dict[str, dict[str, Any]], eff: dict[str, dict[str, np.ndarray]]):
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    ax = axes[0]
    for i, (key, c) in enumerate(curves.items()):
        ax.plot(c["x"], c["err"], color=f"C{i}", lw=0.9, label=f"{key}: measured")
        ax.plot(
            c["x"],
            np.exp(-c["rate"] * c["x"]),
            color=f"C{i}",
            lw=1.2,
            ls="--",
            label=f"{key}: start-up transient e^(−ω_f t)",
        )
        ax.axvline(c["warmup"], color=f"C{i}", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_ylim(1e-3, 5)
    ax.set_xlabel("time since start [periods of the slowest dither]")
    ax.set_ylabel("‖G_J − Γ⊙∇J‖/‖Γ⊙∇J‖ (median over θ̂)")
    ax.set_title("k = 0 from G = 0 (dotted: the plant's warm-up)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="lower left", fontsize=6.5)
    for ax, key, lab in (
        (axes[1], "cos", "median 1 − cos(G_J, ∇J)"),
        (axes[2], "step", "largest θ̂ step ‖Δθ̂‖ [knob units]"),
    ):
        for i, (name, d) in enumerate(eff.items()):
            ax.plot(d["W"], d[key], "o-", color=f"C{i}", ms=4, label=name)
        ax.set_yscale("log")
        ax.set_xlabel("warm-up length W [periods of the slowest dither]")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="best", fontsize=8)
    axes[1].set_title("first adapting period: direction error", fontsize=10)
    axes[2].set_title("first adapting period: largest single step", fontsize=10)
    fig.tight_layout()
    return fig


def _small_panel(ax, sg: dict[str, dict[str, np.ndarray]]) -> None:
    for i, (key, d) in enumerate(sg.items()):
        c = f"C{i + 5}"
        ax.plot(
            d["norm"], d["inst_med"], "o-", color=c, ms=4, label=f"{key}: instantaneous, median"
        )
        ax.plot(d["norm"], d["inst_q90"], "s:", color=c, ms=3, label=f"{key}: instantaneous, 90 %")
        ax.plot(d["norm"], d["avg"], "x--", color=c, ms=5, label=f"{key}: window average")
    ax.axhline(1.0, color="0.5", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("‖∇h(θ̂)‖ [per knob unit of 1 mrad]")
    ax.set_ylabel("‖G_h − Γ⊙∇h‖/‖Γ⊙∇h‖")
    ax.set_title(
        "steering, frozen θ̂ near the beam centred\nin the collimator (∇h = 0 there)", fontsize=10
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 0.12), fontsize=7)

"""The filters study's figures: agreement and cost per backend, the M⁺ cap, two walls, bounds."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
from cbf_tune.comparisons.study import StudyContext, pyplot

from cbf_tune import make_plant
from cbf_tune.filters import ClosedFormFilter

from .agreement import AGREE, IPM_FLOOR, M_PLUS, BackendRow, C, States
from .constraints import RATE_T_PER_M, WINDOW

__all__ = ["figures"]


def figures(data: dict[str, Any], ctx: StudyContext) -> Iterator[tuple[str, Any]]:
    """Agreement and cost per backend; the uncapped QP against ‖G_h‖²; two walls; pRad bounds."""
    yield "filters_agreement", _fig_agreement(data["rows_v"], data["rows_r"])
    yield "filters_mplus", _fig_mplus(data["visited_states"], data["random_states"], data["rows_r"])
    yield "filters_two_constraints", _fig_two(data["two"])
    yield "filters_prad_bounds", _fig_bounds(data["bounds"])


def _legend_and_grid(ax: Any, loc: str, fontsize: int = 7, **grid: Any) -> None:
    """The legend at ``loc`` and the light grid every panel here has."""
    ax.legend(loc=loc, fontsize=fontsize)
    ax.grid(alpha=0.3, **grid)


def _fig_agreement(rows_v: list[BackendRow], rows_r: list[BackendRow]) -> Any:
    plt = pyplot()
    floor = 1e-18  # exact zeros drawn here (log axis)
    labels = [r.label.replace(", no M⁺ cap: QP1–QP2 verbatim", "\nno M⁺ cap") for r in rows_v]
    y = np.arange(len(rows_v))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 0.42 * len(rows_v) + 1.8), sharey=True)
    h = 0.38
    for off, rows, name, col in ((-h / 2, rows_v, "visited pRad states", "#1f77b4"),
                                 (h / 2, rows_r, "random states", "#ff7f0e")):  # fmt: skip
        ax1.barh(y + off, [max(r.max_diff_regular, floor) for r in rows], h, color=col,
                 label=name)  # fmt: skip
        ax2.barh(y + off, [r.median_us for r in rows], h, color=col, label=name)
    ax1.set_xscale("log")
    ax1.set_xlim(floor / 3, 1e-3)
    ax1.axvline(AGREE, color="k", ls="--", lw=1.0, label="1e-8 (target)")
    ax1.axvline(IPM_FLOOR, color="0.4", ls=":", lw=1.2, label="1e-6 (Clarabel/HiGHS floor)")
    ax1.set_xlabel("largest ‖v_QP − v_closed‖∞ where ‖G_h‖² ≥ 1/M⁺  (0 drawn at 1e-18)")
    ax1.set_yticks(y, labels, fontsize=8)
    ax1.invert_yaxis()
    _legend_and_grid(ax1, "lower right", axis="x")
    ax1.set_title("agreement with the closed form", fontsize=10)
    ax2.set_xscale("log")
    ax2.set_xlabel("time per filter call on one state [µs] (median)")
    _legend_and_grid(ax2, "lower right", axis="x", which="both")
    ax2.set_title("cost per solve", fontsize=10)
    fig.tight_layout()
    return fig


def _fig_mplus(sv: States, sr: States, rows_r: list[BackendRow]) -> Any:
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    floor = 1e-18
    gg_r = np.einsum("bi,bi->b", sr.G_h[:, 0], sr.G_h[:, 0])
    for r, mk, col, lab in (
        (next(x for x in rows_r if "no M⁺ cap" in x.label), "o", "#d62728",
         "QP1–QP2 verbatim (no M⁺ cap)"),
        (next(x for x in rows_r if x.label == "qp:daqp (fast)"), "x", "#1f77b4",
         "QP with the M⁺ cap (daqp)"),
    ):  # fmt: skip
        d = r.diff
        ok = np.isfinite(d)
        ax1.scatter(gg_r[r.idx][ok], np.maximum(d[ok], floor), s=6, marker=mk, color=col,
                    alpha=0.6, label=lab, lw=0.8)  # fmt: skip
    ax1.axvline(1.0 / M_PLUS, color="k", ls="--", lw=1.0)
    ax1.text(1.0 / M_PLUS, 1e-9, " ‖G_h‖² = 1/M⁺", fontsize=8, va="center")
    ax1.set(xscale="log", yscale="log", xlabel="‖G_h‖²",
            ylabel="‖v − v_closed‖∞  (0 drawn at 1e-18)")  # fmt: skip
    ax1.set_title(f"random states ({sr.N}): where the uncapped QP departs", fontsize=10)
    _legend_and_grid(ax1, "upper right", fontsize=8)
    gg_v = np.einsum("bi,bi->b", sv.G_h[:, 0], sv.G_h[:, 0])
    act = ClosedFormFilter(m_plus=M_PLUS).solve(sv.G_J, sv.G_h, sv.eta_h, C, m_plus=M_PLUS).active
    bins = np.logspace(np.log10(max(gg_v.min(), 1e-12)), np.log10(gg_v.max()), 60)
    ax2.hist(gg_v, bins=bins, color="0.6", label="all visited states")
    ax2.hist(gg_v[act], bins=bins, color="#1f77b4", label="needing a correction (r > 0)")
    ax2.axvline(1.0 / M_PLUS, color="k", ls="--", lw=1.0)
    ax2.set(xscale="log", yscale="log", xlabel="‖G_h‖²", ylabel="states")
    ax2.set_title(f"visited pRad states ({sv.N})", fontsize=10)
    _legend_and_grid(ax2, "upper left", fontsize=8)
    fig.tight_layout()
    return fig


def _fig_two(two: dict[str, Any]) -> Any:
    from cbf_tune.plants.two_constraints import GOAL, NORMALS, OFFSETS

    plt = pyplot()
    safe, cl = two["safe"], two["classical"]
    fig = plt.figure(figsize=(11, 8.2))
    ax = fig.add_subplot(2, 2, 1)
    x = np.linspace(-3.0, 3.5, 300)
    X, Y = np.meshgrid(x, np.linspace(-4.0, 4.0, 300))
    Jg = (X - GOAL[0]) ** 2 + (Y - GOAL[1]) ** 2
    cs = ax.contour(X, Y, Jg, levels=[1, 4, 9, 16, 25, 36, 49, 64], colors="0.75", linewidths=0.7)
    ax.clabel(cs, fontsize=6, fmt="J=%g")
    safe_set = np.ones_like(X, dtype=bool)
    for (n1, n2), d in zip(NORMALS, OFFSETS):
        safe_set &= d - n1 * X - n2 * Y >= 0
    ax.contourf(X, Y, ~safe_set, levels=[0.5, 1.5], colors=["#d62728"], alpha=0.08)
    for j, ((n1, n2), d) in enumerate(zip(NORMALS, OFFSETS)):
        ax.plot(x, (d - n1 * x) / n2, color="k", lw=1.0, ls="--" if j else "-",
                label=f"h{j + 1} = 0")  # fmt: skip
    th = safe.theta_hat[:, 0]
    ax.plot(th[:, 0], th[:, 1], color="#1f77b4", lw=1.6, label="Safe ES + QP (θ̂)")
    tc = cl.theta_hat[:, 0]
    ax.plot(tc[:, 0], tc[:, 1], color="#d62728", lw=1.2, label="Classical ES (θ̂)")
    ax.plot(*th[0], "ko", ms=4)
    ax.plot(*two["corner"], "*", color="#2ca02c", ms=12, label="corner (1, 1) = θ*_c")
    ax.plot(*GOAL, "x", color="k", ms=7, label="goal g (unsafe)")
    ax.set_xlim(-3.0, 3.5)
    ax.set_ylim(-4.0, 4.0)
    ax.set_xlabel("θ₁  [1]")
    ax.set_ylabel("θ₂  [1]")
    ax.set_title("two walls; unsafe side shaded", fontsize=10)
    ax.legend(loc="lower right", fontsize=7)
    steps = np.arange(safe.J.shape[0])
    ax = fig.add_subplot(2, 2, 2)
    for j in range(2):
        ax.plot(steps, safe.h[:, 0, j], color=f"C{j + 2}", lw=0.5, alpha=0.5)
        ax.plot(steps, safe.h_exact[:, 0, j], color=f"C{j + 2}", lw=1.6,
                label=f"h{j + 1} at θ̂")  # fmt: skip
    ax.plot([], [], color="0.4", lw=0.5, label="measured at θ̂ + S")
    ax.axhline(0.0, color="k", lw=1.0)
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_xlabel("step (dt = 10 ms)")
    ax.set_ylabel("h  [1]  (symlog, linear within ±0.1)")
    ax.set_title("Safe ES: both constraints", fontsize=10)
    _legend_and_grid(ax, "upper right")
    ax = fig.add_subplot(2, 2, 3)
    ax.semilogy(steps, two["dist"], color="#1f77b4", lw=1.4, label="‖θ̂ − (1, 1)‖")
    ax.set_xlabel("step")
    ax.set_ylabel("distance to the corner  [1]")
    ax.set_title("Safe ES reaches the corner optimum", fontsize=10)
    _legend_and_grid(ax, "lower left", which="both")
    ax = fig.add_subplot(2, 2, 4)
    win = 100
    kern = np.ones(win) / win
    bind = two["bind"].astype(float)
    for j in range(2):
        ax.plot(steps[win - 1 :], np.convolve(bind[:, j], kern, "valid"), color=f"C{j + 2}",
                lw=1.2, label=f"row h{j + 1}")  # fmt: skip
    ax.plot(steps[win - 1 :], np.convolve(bind.min(axis=1), kern, "valid"), color="k",
            lw=1.0, ls="--", label="both")  # fmt: skip
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("step")
    ax.set_ylabel(f"fraction of steps binding ({win}-step window)")
    ax.set_title("which QP rows hold with equality", fontsize=10)
    _legend_and_grid(ax, "center right")
    fig.tight_layout()
    return fig


def _fig_bounds(pb: dict[str, Any]) -> Any:
    plt = pyplot()
    rec = pb["record"]
    plant = make_plant("prad")
    th = rec.theta_hat
    steps = np.arange(th.shape[0])
    dth = np.abs(np.diff(th, axis=0))
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.0))
    ax = axes[0]
    for j, knob in enumerate(plant.knobs):
        ax.plot(steps, th[:, :, j].max(axis=1), color=f"C{j}", lw=1.0, label=f"{knob.name}")
        ax.plot(steps, th[:, :, j].min(axis=1), color=f"C{j}", lw=1.0)
    for v in WINDOW:
        ax.axhline(v, color="k", lw=1.2, ls="--")
    ax.set_ylim(WINDOW[0] - 0.03, WINDOW[1] + 0.03)
    ax.set_xlabel("step")
    ax.set_ylabel("θ̂ = G/G₀  [1]  (max and min over episodes)")
    ax.set_title("bounds 0.8 ≤ θ̂ ≤ 1.2 (dashed)", fontsize=10)
    _legend_and_grid(ax, "center right")
    ax = axes[1]
    scale = np.abs([k.scale for k in plant.knobs])
    for j, knob in enumerate(plant.knobs):
        ax.plot(steps[1:], dth[:, :, j].max(axis=1) * scale[j] * 1e3, color=f"C{j}", lw=0.8,
                label=knob.name)  # fmt: skip
    ax.axhline(RATE_T_PER_M * 1e3, color="k", ls="--", lw=1.2, label="rate limit")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("largest |ΔG| per step over episodes  [mT/m]")
    ax.set_title(f"rate limit {RATE_T_PER_M * 1e3:g} mT/m per step (dashed)", fontsize=10)
    _legend_and_grid(ax, "lower right", which="both")
    ax = axes[2]
    hb = rec.h[:, :, 0] + 0.8
    ax.fill_between(steps, hb.min(axis=1), hb.max(axis=1), color="#1f77b4", alpha=0.25,
                    lw=0, label="range over episodes")  # fmt: skip
    ax.plot(steps, np.median(hb, axis=1), color="#1f77b4", lw=1.2, label="median")
    ax.axhline(0.8, color="k", ls="--", lw=1.0, label="b = 0.8 (h = 0)")
    ax.set_xlabel("step")
    ax.set_ylabel("measured beam remaining b  [1]")
    ax.set_title("Safe ES with bounds + rate limit (QP)", fontsize=10)
    _legend_and_grid(ax, "lower right")
    fig.tight_layout()
    return fig

"""The lecturer's export: one PNG of a lesson that carries its parameters and its start.

The page's *Export PNG* button and ``cbf-tune teach --config exported.toml --out F.png``
both call :func:`lesson_png`, so the TOML the page exports redraws the same picture
(byte for byte: the PNG holds no time stamp or version). The figure is matplotlib's (no
browser needed): the plane (J contours, the unsafe set, the barrier of each safety row,
both θ̂ paths, the start and IPOPT's constrained optimum) and h(t) exact at θ̂ with the
barrier bound, under a caption that names the plant, c, k, a, ω_f, M⁺, the warm-up, the
steps, the filter and the start θ̂₀.
"""

from __future__ import annotations

import io

import numpy as np

from .lesson import Lesson, Settings, compute
from .words import H_EXACT, H_MEASURED, pretty, unit_label

__all__ = ["caption", "lesson_png", "settings_png"]

_SAFE, _CLASSICAL, _BOUND = "#1f77b4", "#d62728", "#2ca02c"


def caption(lesson: Lesson) -> str:
    """The parameters and the start of a lesson, as the PNG's caption says them."""
    s = lesson.settings
    th0 = lesson.safe.theta_hat[0]
    filt = f"QP ({s.solver})" if s.filter == "qp" else "closed form"
    return (
        f"{s.plant}: c = {s.c:g}, k = {s.k:g}, a = {s.a:g}, ω_f = {s.omega_f:g} rad/s, "
        f"M⁺ = {s.m_plus:g}, warm-up {s.warmup_steps} steps, {s.steps} steps, filter {filt}; "
        f"start θ̂₀ = ({th0[0]:.4g}, {th0[1]:.4g})"
        + ("" if s.theta0 is not None else " (the plant's default)")
    )


def _plane(ax, lesson: Lesson) -> None:
    view, plant = lesson.view, lesson.plant
    levels = np.unique(np.quantile(view.J, np.linspace(0.02, 0.98, 14)))
    ax.contour(view.x, view.y, view.J, levels=levels, colors="#9a9a9a", linewidths=0.6)
    hmin = view.H.min(axis=0)
    if hmin.min() < 0:
        ax.contourf(view.x, view.y, hmin, levels=[hmin.min() - 1.0, 0.0],
                    colors=["#d62728"], alpha=0.16)  # fmt: skip
    for j, sig in enumerate(plant.safety):
        if view.H[j].min() < 0 < view.H[j].max():
            ax.contour(view.x, view.y, view.H[j], levels=[0.0], colors="#7f0000",
                       linewidths=2, linestyles="solid" if j == 0 else "dashed")  # fmt: skip
            ax.plot([], [], color="#7f0000", ls="-" if j == 0 else "--",
                    label=f"barrier {pretty(sig.name)} = 0")  # fmt: skip
    for r, col, label in ((lesson.safe, _SAFE, "Safe ES θ̂"),
                          (lesson.classical, _CLASSICAL, "Classical ES θ̂")):  # fmt: skip
        ax.plot(r.theta[:, 0], r.theta[:, 1], color=col, alpha=0.18, lw=0.6)
        ax.plot(r.theta_hat[:, 0], r.theta_hat[:, 1], color=col, lw=1.8, label=label)
    th0 = lesson.safe.theta_hat[0]
    ax.plot(*th0, "o", mfc="white", mec="black", ms=9, label="start θ̂₀")
    if view.optimum is not None:
        ax.plot(*view.optimum, "kx", ms=10, mew=2.5, label="constrained optimum")
    k0, k1 = plant.knobs
    ax.set(xlim=view.x_range, ylim=view.y_range,
           xlabel=pretty(k0.name) + unit_label(k0.unit),
           ylabel=pretty(k1.name) + unit_label(k1.unit))  # fmt: skip
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncols=2, fontsize=8)


def _time(ax, lesson: Lesson) -> None:
    t = lesson.safe.t
    names = [pretty(sig.name) for sig in lesson.plant.safety]
    ax.axhspan(min(0.0, float(np.nanmin(lesson.h_classical))), 0.0, color="#d62728", alpha=0.08)
    ax.axhline(0.0, color="black", lw=0.8)
    for j, n in enumerate(names):
        ls = "-" if j == 0 else "-."
        ax.plot(t, lesson.safe.h[:, j], color=_SAFE, alpha=0.25, lw=0.6,
                label=f"Safe ES {n} {H_MEASURED}")  # fmt: skip
        ax.plot(t, lesson.exact.h[:, j], color=_SAFE, lw=1.8, ls=ls,
                label=f"Safe ES {n} {H_EXACT}")  # fmt: skip
        ax.plot(t, lesson.bound[:, j], color=_BOUND, lw=1.6, ls=":",
                label=f"bound on {n} (Theorem 2, without O(δ))")  # fmt: skip
        ax.plot(t, lesson.h_classical[:, j], color=_CLASSICAL, lw=1.2, ls=ls,
                label=f"Classical ES {n} {H_EXACT}")  # fmt: skip
    ax.set(xlabel="t [s]", ylabel="h" + unit_label(lesson.plant.safety[0].unit),
           title="safety h(t) against the barrier bound")  # fmt: skip
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncols=2, fontsize=8)


def lesson_png(lesson: Lesson) -> bytes:
    """The lesson's picture as PNG bytes (deterministic: no metadata that changes)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 6.4), dpi=100, layout="constrained")
    ax_plane, ax_h = fig.subplots(1, 2, width_ratios=[1, 1.25])
    _plane(ax_plane, lesson)
    _time(ax_h, lesson)
    ax_plane.set_title(f"{lesson.plant.name}: J contours, safe set, θ̂ paths")
    fig.suptitle(caption(lesson), fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    return buf.getvalue()


def settings_png(settings: Settings) -> bytes:
    """:func:`lesson_png` of the lesson of ``settings`` (``cbf-tune teach --config``)."""
    return lesson_png(compute(settings))

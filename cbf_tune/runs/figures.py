"""Figures: a run's logbook figure, and the teaching pictures of the 2-D problems.

Everything uses matplotlib's object API with the non-interactive Agg backend
(no display needed) and returns the Figure; :func:`save` writes PNG and PDF.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ParameterError, RecordError

__all__ = ["is_machine_run", "plot_machine_run", "plot_run", "plot_teaching", "save"]

_COLORS = {"safe": "#1f77b4", "classical": "#d62728", "penalty": "#ff7f0e"}


def _mpl():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save(fig, path: str | os.PathLike, *, formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """Save ``fig`` as ``path`` with each suffix in ``formats``; returns the files written.

    Each file is written atomically (``NAME.part``, then renamed); a file that cannot be
    written raises :class:`~cbf_tune.errors.RecordError`.
    """
    base = Path(path)
    base = base.with_suffix("") if base.suffix in (".png", ".pdf", ".svg") else base
    out = []
    for fmt in formats:
        p = base.with_suffix("." + fmt)
        tmp = p.with_name(p.name + ".part")
        try:
            fig.savefig(tmp, format=fmt, dpi=150 if fmt == "png" else None, bbox_inches="tight")
            os.replace(tmp, p)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise RecordError(f"cannot write figure {p}: {exc}") from exc
        out.append(p)
    return out


def _label(result, name: str, default: str) -> str:
    u = result.units.get(name, "")
    return f"{default} [{u}]" if u and u != "1" else default


def plot_run(result, *, title: str | None = None, max_episodes: int = 20):
    """The logbook figure of a run.

    Panels: J and h against step (h = 0 marked, the unsafe side shaded); θ̂ − θ̂₀ per
    knob (the paper's magnet-trajectory figure); and, when the model's exact values
    were recorded, the estimates G_J, G_h against ∇J, ∇h (episode 0), plus the cosine
    similarity of estimate and gradient.
    """
    plt = _mpl()
    N, B = result.J.shape
    steps = np.arange(N)
    exact = result.grad_J is not None and np.isfinite(result.grad_J).any()
    rows = 3 if exact else 2
    fig, axes = plt.subplots(rows, 2, figsize=(11, 3.1 * rows), squeeze=False)
    algo = str(result.config.get("algo", ""))
    color = _COLORS.get(algo, "#1f77b4")
    show = min(B, max_episodes)
    alpha = 0.9 if show == 1 else 0.35
    _cost_panel(axes[0, 0], result, steps, show, color, alpha)
    _safety_panel(axes[0, 1], result, steps, show, alpha)
    _theta_panel(axes[1, 0], result, steps)
    _filter_panel(axes[1, 1], result, steps)
    if exact:
        _estimate_panels(axes[2], result, steps)

    plant = result.config.get("plant", "")
    fig.suptitle(title or f"{plant}: {algo} ES, {N} steps, {B} episode{'s' if B > 1 else ''}")
    fig.tight_layout()
    return fig


def _cost_panel(ax, result, steps, show, color, alpha) -> None:
    B = result.J.shape[1]
    for b in range(show):
        ax.plot(steps, result.J[:, b], color=color, lw=1.0, alpha=alpha)
    if B > 1:
        ax.plot(steps, np.median(result.J, axis=1), color="k", lw=1.5, label="median")
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("step")
    ax.set_ylabel(_label(result, "J", "cost J"))
    ax.set_title("cost")
    ax.grid(alpha=0.3)


def _safety_panel(ax, result, steps, show, alpha) -> None:
    N = steps.size
    hmin = result.h.min(axis=2)
    for j, cname in enumerate(result.constraint_names):
        for b in range(show):
            ax.plot(
                steps, result.h[:, b, j], lw=1.0, alpha=alpha, color=f"C{j}",
                label=cname if b == 0 and result.h.shape[2] > 1 else None,
            )  # fmt: skip
    lo = min(
        float(np.nanmin(hmin)) if N else 0.0,
        -0.05 * max(1e-12, float(np.nanmax(np.abs(hmin))) if N else 1.0),
    )
    ax.axhline(0.0, color="k", lw=1.0)
    ax.axhspan(lo * 1.1 - 1e-12, 0.0, color="#d62728", alpha=0.12, label="unsafe (h < 0)")
    ax.set_xlabel("step")
    ax.set_ylabel(_label(result, "h", "safety h"))
    ax.set_title(f"safety (min h = {np.nanmin(hmin):.3g})" if N else "safety")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)


def _theta_panel(ax, result, steps) -> None:
    N, B = result.J.shape
    d = (
        result.theta_hat[:, 0, :] - result.theta_hat[0, 0, :]
        if N
        else np.zeros((0, len(result.knob_names)))
    )
    for j, k in enumerate(result.knob_names):
        ax.plot(steps, d[:, j], lw=1.2, label=k)
    ax.set_xlabel("step")
    ax.set_ylabel(_label(result, "theta_hat", "θ̂ − θ̂₀"))
    ax.set_title("parameter change" + (" (episode 0)" if B > 1 else ""))
    ax.legend(loc="best", fontsize=8, ncol=2)
    ax.grid(alpha=0.3)


def _filter_panel(ax, result, steps) -> None:
    N, B = result.J.shape
    act = result.safety_active.mean(axis=1) if N else np.zeros(0)
    status = result.filter_status
    ax.plot(
        steps,
        act,
        color="#2ca02c",
        lw=1.0,
        label="filter active" if B == 1 else "fraction of episodes with filter active",
    )
    relaxed = (status == 1).any(axis=1)
    held = (status == 2).any(axis=1)
    if relaxed.any():
        ax.plot(
            steps[relaxed], np.full(relaxed.sum(), 1.05), "|", color="#ff7f0e", label="QP relaxed"
        )
    if held.any():
        ax.plot(steps[held], np.full(held.sum(), 1.1), "|", color="#d62728", label="step held")
    ax.set_ylim(-0.05, 1.2)
    ax.set_xlabel("step")
    ax.set_ylabel("active fraction")
    ax.set_title("safety filter")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)


def _estimate_panels(axes, result, steps) -> None:
    """G_J, G_h (episode 0, a running mean over the slowest dither period) vs ∇J, ∇h."""
    N = steps.size
    es = result.meta.get("es_params", {})
    try:  # a running mean over the slowest dither period shows the estimate under the ripple
        window = round(2 * np.pi / min(es["omegas"]) / es["dt"])
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        window = 1
    for ax, est, true, name in (
        (axes[0], result.G_J[:, 0, :], result.grad_J[:, 0, :], "J"),
        (axes[1], result.G_h[:, 0, 0, :], result.grad_h[:, 0, 0, :], "h"),
    ):
        for j, k in enumerate(result.knob_names):
            ax.plot(steps, est[:, j], color=f"C{j}", lw=0.6, alpha=0.25)
            if 1 < window < N:
                kern = np.ones(window) / window
                mean = np.convolve(est[:, j], kern, mode="valid")
                ax.plot(steps[window - 1 :], mean, color=f"C{j}", lw=1.4, label=f"{k}")
            else:
                ax.plot(steps, est[:, j], color=f"C{j}", lw=1.0, label=f"{k}")
            ax.plot(steps, true[:, j], color=f"C{j}", lw=1.2, ls="--")
        ax.set_xlabel("step")
        ax.set_ylabel(f"∂{name}/∂θ")
        smooth = f", mean over {window} steps" if window > 1 else ""
        ax.set_title(
            f"G_{name} (solid{smooth}; raw faint) vs exact ∇{name}(θ̂) (dashed)", fontsize=10
        )
        ax.legend(loc="best", fontsize=7, ncol=2)
        ax.grid(alpha=0.3)


def is_machine_run(result) -> bool:
    """Whether ``result`` is the record of a machine run (a journal of ``cbf-tune tune``)."""
    return str(result.config.get("plant", "")).startswith("epics:")


def plot_machine_run(result, *, title: str | None = None):
    """The logbook figure of a machine run (``cbf-tune tune``), one panel per quantity.

    Panels: J against step, in J's unit; h against step with h = 0 and the hard floor
    ``h_floor`` (the run stops below it) marked; each measured signal in its own unit
    (the mean of the step's ``n_average`` readings, as J and h use it); the written
    setpoints θ and the estimate θ̂ per parameter, in their units, with steps held for
    bad readings marked on the step axis.
    """
    plt = _mpl()
    N = result.n_steps
    steps = np.arange(N)
    cfg = result.config
    signals = list(result.signals)
    panels = 3 + len(signals)
    rows = (panels + 1) // 2
    fig, axes = plt.subplots(rows, 2, figsize=(11, 2.9 * rows), squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[panels:]:
        ax.set_visible(False)

    ax = flat[0]
    ax.plot(steps, result.J[:, 0], lw=1.0)
    ax.set_ylabel(_label(result, "J", f"J = {cfg.get('objective', {}).get('J', '')}"))
    ax.set_title("cost J (to minimize)")

    ax = flat[1]
    for j, cname in enumerate(result.constraint_names):
        ax.plot(steps, result.h[:, 0, j], lw=1.0, color=f"C{j}", label=cname)
    ax.axhline(0.0, color="k", lw=1.0, label="h = 0")
    floor = cfg.get("objective", {}).get("h_floor")
    if floor is not None and np.isfinite(floor):
        ax.axhline(floor, color="#d62728", lw=1.2, ls="--", label=f"h_floor = {floor:g}")
    ax.set_ylabel(_label(result, "h", "h"))
    ax.set_title("safety h (safe where h >= 0; the run stops below h_floor)")
    ax.legend(loc="best", fontsize=8)

    meas = {m["name"]: m for m in cfg.get("measurements", [])}
    for ax, name in zip(flat[2:], signals):
        unit = result.units.get(f"signal_{name}", meas.get(name, {}).get("unit", ""))
        ax.plot(steps, result.signals[name][:, 0], lw=1.0, color="#2ca02c")
        ax.set_ylabel(f"{name} [{unit}]" if unit else name)
        ax.set_title(f"{name} ({meas.get(name, {}).get('pv', 'measured')})")

    ax = flat[2 + len(signals)]
    units = [p.get("unit", "") for p in cfg.get("parameters", [])]
    for j, k in enumerate(result.knob_names):
        u = units[j] if j < len(units) and units[j] not in ("", "1") else ""
        lab = f"{k}" + (f" [{u}]" if u else "")
        ax.plot(steps, result.theta[:, 0, j], color=f"C{j}", lw=0.7, alpha=0.5)
        ax.plot(steps, result.theta_hat[:, 0, j], color=f"C{j}", lw=1.4, label=lab)
    held = sorted({e["step"] for e in result.meta.get("events", []) if e.get("event") == "hold"})
    if held:
        ax.plot(held, np.full(len(held), ax.get_ylim()[0]), "|", color="#d62728", label="held")
    ax.set_ylabel("setting")
    ax.set_title("θ̂ (bold) and the written θ = θ̂ + dither (faint)")
    ax.legend(loc="best", fontsize=7, ncol=2)

    for ax in flat[:panels]:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    dt = cfg.get("es", {}).get("dt")
    every = f" every {dt:g} s" if dt else ""
    fig.suptitle(
        title or f"{cfg.get('plant', 'machine')}: {N} steps{every}, stop: {result.stop_reason}"
    )
    fig.tight_layout()
    return fig


def plot_teaching(
    plant,
    results: dict[str, Any] | None = None,
    *,
    grid: int = 160,
    arrows: int = 13,
    c: float = 1.0,
    m_plus: float = 1e4,
    qp_solver: str = "daqp",
    lim: tuple[tuple[float, float], tuple[float, float]] | None = None,
):
    """Teaching picture of a 2-D plant (exact model needed).

    Left: contours of J, the boundary h = 0 with the unsafe side shaded, and each
    result's θ̂ trajectory (``results = {"Safe ES": r1, "Classical ES": r2}``).
    Middle and right: the safety filter as a vector field on a grid, nominal −∇J
    (grey) and the filtered direction −∇J + v (colour) computed from the *exact*
    gradients, with the closed form (one constraint only) and with the QP.
    """
    from ..filters import ClosedFormFilter, QPFilter

    plt = _mpl()
    if plant.n != 2:
        raise ParameterError(f"teaching pictures need a 2-knob plant, {plant.name!r} has {plant.n}")
    if lim is None:
        lim = _teaching_limits(plant, results)
    x = np.linspace(*lim[0], grid)
    y = np.linspace(*lim[1], grid)
    X, Y = np.meshgrid(x, y)
    pts = np.column_stack([X.ravel(), Y.ravel()])
    J, H, _ = plant.values(pts)
    J = J.reshape(X.shape)
    Hmin = H.min(axis=1).reshape(X.shape)
    one_row = plant.m == 1  # the closed form exists only for one constraint
    ncols = 3 if one_row else 2
    fig, axes = plt.subplots(1, ncols, figsize=(5.2 * ncols, 4.8), squeeze=False)
    axes = axes[0]

    def background(ax):
        _teaching_background(ax, plant, X, Y, J, H, Hmin, lim)

    background(axes[0])
    _trajectories(axes[0], plant, results)

    xa = np.linspace(*lim[0], arrows)
    ya = np.linspace(*lim[1], arrows)
    XA, YA = np.meshgrid(xa, ya)
    pa = np.column_stack([XA.ravel(), YA.ravel()])
    ex = plant.exact(pa)
    nominal = -ex.grad_J
    scale = np.linalg.norm(nominal, axis=1).max() or 1.0
    filters = []
    if one_row:
        filters.append(("closed form", ClosedFormFilter(m_plus=m_plus)))
    filters.append((f"QP ({qp_solver})", QPFilter(qp_solver, m_plus=m_plus)))
    for ax, (fname, f) in zip(axes[1:], filters):
        background(ax)
        res = f.solve(ex.grad_J, ex.grad_h, ex.h, c, m_plus=m_plus)
        filt = nominal + res.v
        for vec, color, label in (
            (nominal, "0.6", "nominal −∇J"),
            (filt, "#1f77b4", "filtered −∇J + v"),
        ):
            ax.quiver(
                pa[:, 0],
                pa[:, 1],
                vec[:, 0] / scale,
                vec[:, 1] / scale,
                color=color,
                angles="xy",
                width=0.004,
                label=label,
            )
        on = res.active
        ax.plot(pa[on, 0], pa[on, 1], ".", color="#ff7f0e", ms=3, label="filter active")
        ax.set_title(f"safety filter: {fname}, c = {c:g}")
        ax.legend(loc="lower left", fontsize=7)
    fig.suptitle(f"{plant.name}: {plant.title}", fontsize=10)
    fig.tight_layout()
    return fig


def _teaching_limits(plant, results) -> tuple[tuple[float, float], tuple[float, float]]:
    """A square view around the start, the trajectories and both optima, inside the bounds."""
    d = plant.default
    pts = [d]
    for r in (results or {}).values():
        pts.append(r.theta_hat[:, 0, :])
    try:
        pts.append(plant.optimum(d, constrained=True).theta[None])
        pts.append(plant.optimum(d, constrained=False).theta[None])
    except Exception:
        pass
    P = np.vstack([np.atleast_2d(p) for p in pts])
    span = np.ptp(P, axis=0).max() + 1.0
    mid = 0.5 * (P.min(axis=0) + P.max(axis=0))
    lo = np.maximum(mid - 0.6 * span, plant.lower)
    hi = np.minimum(mid + 0.6 * span, plant.upper)
    return ((lo[0], hi[0]), (lo[1], hi[1]))


def _teaching_background(ax, plant, X, Y, J, H, Hmin, lim) -> None:
    """J contours and each h = 0, the unsafe side shaded."""
    levels = np.quantile(J, np.linspace(0.02, 0.98, 14))
    cs = ax.contour(X, Y, J, levels=np.unique(levels), colors="0.55", linewidths=0.7)
    ax.clabel(cs, fontsize=6, fmt="%.2g")
    ax.contourf(X, Y, Hmin, levels=[Hmin.min() - 1, 0.0], colors=["#d62728"], alpha=0.15)
    for j in range(plant.m):
        ax.contour(X, Y, H[:, j].reshape(X.shape), levels=[0.0], colors="#d62728", linewidths=1.6)
    ax.set_xlabel(f"{plant.knobs[0].name} [{plant.knobs[0].unit}]")
    ax.set_ylabel(f"{plant.knobs[1].name} [{plant.knobs[1].unit}]")
    ax.set_xlim(*lim[0])
    ax.set_ylim(*lim[1])
    ax.set_aspect("equal", adjustable="box")


def _trajectories(ax, plant, results) -> None:
    """Each result's θ̂ (start dot, end star) and IPOPT's constrained optimum."""
    for idx, (name, r) in enumerate((results or {}).items()):
        th = r.theta_hat[:, 0, :]
        col = _COLORS.get(str(r.config.get("algo", "")), f"C{idx}")
        ax.plot(th[:, 0], th[:, 1], color=col, lw=1.8, label=name)
        ax.plot(th[0, 0], th[0, 1], "o", color=col, ms=5)
        ax.plot(r.theta_hat_final[0, 0], r.theta_hat_final[0, 1], "*", color=col, ms=11)
    try:
        opt = plant.optimum(plant.default, constrained=True)
        ax.plot(*opt.theta, "kx", ms=9, mew=2, label="constrained optimum (IPOPT)")
    except Exception:
        pass
    ax.plot([], [], color="#d62728", lw=1.6, label="h = 0 (unsafe side shaded)")
    ax.legend(loc="best", fontsize=7)
    ax.set_title("J contours, barrier, trajectories θ̂")

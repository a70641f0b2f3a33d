"""Summary figures of a sweep: heat maps over two swept axes, or lines over one.

Three panels: J at the end (median over the episodes and over the axes not drawn), the
lowest h (minimum over the same) and the fraction of unsafe steps (measured h < 0; mean over
the same). Cells that failed or have not run are left blank and counted in the title.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from ..errors import ConfigError

__all__ = ["METRICS", "plot_sweep", "swept_axes"]

#: Panel → (variable, how the episodes and the other axes are reduced, title).
METRICS = (
    ("J_end", np.nanmedian, "J at the end (median)"),
    ("h_min", np.nanmin, "lowest h (min)"),
    ("frac_unsafe", np.nanmean, "fraction of steps with h < 0 (mean)"),
)


def swept_axes(ds: Any) -> list[str]:
    """The sweep's axes that take more than one value, in the sweep's order."""
    axes = json.loads(ds.attrs.get("axes_json", "[]"))
    return [a for a in axes if a in ds.coords and len(np.unique(ds[a].values.astype(str))) > 1]


def _levels(values: np.ndarray) -> tuple[list[Any], np.ndarray]:
    """Sorted distinct values (numbers by value, others in order of appearance), and the
    position of each cell's value among them."""
    if values.dtype.kind in "biuf":
        levels = sorted(set(values.tolist()))
    else:
        levels = list(dict.fromkeys(values.astype(str).tolist()))
        values = values.astype(str)
    pos = {v: i for i, v in enumerate(levels)}
    return levels, np.array([pos[v] for v in values.tolist()])


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def plot_sweep(ds: Any, *, x: str | None = None, y: str | None = None) -> Any:
    """The summary figure of a sweep Dataset (:func:`cbf_tune.sweep.open_sweep`).

    Parameters
    ----------
    ds : xarray.Dataset
    x, y : str, optional
        Swept axes to draw along (default: the first two that vary; with one, lines).
    """
    from ..runs.figures import _mpl

    plt = _mpl()
    axes = swept_axes(ds)
    x, y = _chosen_axes(ds, axes, x, y)
    status = ds["status"].values.astype(str)
    ok = np.isin(status, ("done", "stopped"))
    stopped = status == "stopped"
    counts = {s: int((status == s).sum()) for s in ("stopped", "failed", "missing")}
    note = ", ".join(f"{n} {s}" for s, n in counts.items() if n)
    others = [a for a in axes if a not in (x, y)]
    over = "episodes" + (f" and {', '.join(others)}" if others else "")
    n_panels = len(METRICS)
    fig, panels = plt.subplots(1, n_panels, figsize=(4.6 * n_panels, 3.9), squeeze=False)
    xs = ds[x].values if x is not None else np.arange(ds.sizes["cell"])
    xl, xi = _levels(xs)
    yl, yi = _levels(ds[y].values) if y is not None else (None, None)
    for ax, (var, reduce, title) in zip(panels[0], METRICS):
        vals = ds[var].values  # (cell, episode)
        if y is None:
            _line_panel(ax, vals, xs, (xl, xi), ok, stopped, reduce, title, var, x)
        else:
            _map_panel(fig, ax, vals, (xl, xi), (yl, yi), ok, stopped, reduce, var, (x, y))
        unit = ds[var].attrs.get("units", "")
        ax.set_title(f"{title}" + (f" [{unit}]" if unit and unit != "1" else ""), fontsize=10)
    fig.suptitle(
        f"sweep of {ds.sizes['cell']} cells, each value over the {over}"
        + (f" ({note}; † a run stopped on an error before its end)" if note else ""),
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def _chosen_axes(ds: Any, axes: list[str], x: str | None, y: str | None) -> tuple[Any, Any]:
    """The axes to draw along: the given ones (checked), else the first two that vary."""
    for name in (x, y):
        if name is not None and name not in ds.coords:
            raise ConfigError(
                f"{name!r} is not an axis of this sweep; its axes are: {', '.join(axes) or '-'}"
            )
    if x is not None and x == y:
        raise ConfigError(f"--x and --y are both {x!r}; give two different axes")
    if x is None:
        x = axes[0] if axes else None
    if y is None and x is not None:
        rest = [a for a in axes if a != x]
        y = rest[0] if rest else None
    return x, y


def _line_panel(ax, vals, xs, xlev, ok, stopped, reduce, title, var, x) -> None:
    """One swept axis: the reduced value per level, with the range over the episodes."""
    xl, xi = xlev
    grid = np.full((len(xl), 3), np.nan)
    for i in range(len(xl)):
        sel = vals[(xi == i) & ok].ravel()
        sel = sel[np.isfinite(sel)]
        if sel.size:
            grid[i] = (reduce(sel), sel.min(), sel.max())
    numeric = np.asarray(xs).dtype.kind in "biuf"
    pos = np.asarray(xl, dtype=float) if numeric else np.arange(len(xl))
    ax.fill_between(pos, grid[:, 1], grid[:, 2], alpha=0.2, lw=0, label="range")
    ax.plot(pos, grid[:, 0], "o-", lw=1.6, label=title.split(" (")[1].rstrip(")"))
    hit = [i for i in range(len(xl)) if stopped[xi == i].any()]
    if hit:
        ax.plot(pos[hit], grid[hit, 0], "x", color="k", ms=8, label="† stopped early")
    if not numeric:
        ax.set_xticks(pos, [_fmt(v) for v in xl], rotation=30, ha="right")
    ax.set_xlabel(x or "cell")
    if var == "h_min":
        ax.axhline(0.0, color="k", lw=0.8, ls="--")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _map_panel(fig, ax, vals, xlev, ylev, ok, stopped, reduce, var, xy) -> None:
    """Two swept axes: a colour map of the reduced value, annotated when small."""
    (xl, xi), (yl, yi), (x, y) = xlev, ylev, xy
    grid = np.full((len(yl), len(xl)), np.nan)
    for j in range(len(yl)):
        for i in range(len(xl)):
            sel = vals[(xi == i) & (yi == j) & ok].ravel()
            sel = sel[np.isfinite(sel)]
            if sel.size:
                grid[j, i] = reduce(sel)
    kw: dict[str, Any] = {"cmap": "viridis"}
    if var == "h_min" and np.isfinite(grid).any():
        from matplotlib.colors import TwoSlopeNorm

        lim = max(float(np.nanmax(np.abs(grid))), 1e-12)
        kw = {"cmap": "RdBu", "norm": TwoSlopeNorm(0.0, -lim, lim)}
    elif var == "frac_unsafe":
        top = max(float(np.nanmax(grid, initial=0.0)), 1e-3)
        kw = {"cmap": "Reds", "vmin": 0.0, "vmax": top}
    im = ax.imshow(grid, origin="lower", aspect="auto", **kw)
    fig.colorbar(im, ax=ax, shrink=0.85)
    ax.set_xticks(range(len(xl)), [_fmt(v) for v in xl], rotation=30, ha="right")
    ax.set_yticks(range(len(yl)), [_fmt(v) for v in yl])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    if grid.size <= 144:
        from matplotlib.patheffects import withStroke

        for (j, i), v in np.ndenumerate(grid):
            if np.isfinite(v):
                mark = "†" if stopped[(xi == i) & (yi == j)].any() else ""
                ax.text(
                    i, j, f"{v:.3g}{mark}", ha="center", va="center", fontsize=7,
                    path_effects=[withStroke(linewidth=2, foreground="w")],
                )  # fmt: skip

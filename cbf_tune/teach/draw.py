"""The Bokeh figures of the teaching page and the data they draw.

:class:`Figures` holds the four plots (the parameter plane, h(t), G_J against ∇J, G_h
against ∇h) in one Bokeh ``GridPlot`` with a merged toolbar, so the toolbar's save tool
(and the page's *PNG* button) exports all of them as one image, exactly as drawn. Every
drawn thing is a named ``ColumnDataSource`` (``safe_path``, ``field_filtered``, ...): the
page updates only their data, the browser redraws, and the tests read the same data back
from the browser. :func:`panel_html` renders a :class:`~cbf_tune.teach.lesson.StepView`
for the side panel.
"""

from __future__ import annotations

import html
import math

import numpy as np
from bokeh.layouts import gridplot
from bokeh.models import (
    Arrow,
    BoxAnnotation,
    Button,
    ColumnDataSource,
    CustomJS,
    Legend,
    Range1d,
    SaveTool,
    Span,
    VeeHead,
)
from bokeh.plotting import figure

from .lesson import Lesson
from .step import StepView

__all__ = ["COLORS", "Figures", "panel_html"]

COLORS = {
    "safe": "#1f77b4",
    "classical": "#d62728",
    "bound": "#2ca02c",
    "v": "#ff7f0e",
    "step": "#6a3d9a",
}
_COMP = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd")
#: Dithered θ drawn behind the current step: the last two periods of the slowest dither.
_TRAIL_PERIODS = 2.0
#: Most points sent per time series (the runs are drawn in full up to this length).
_MAX_POINTS = 4000


def _thin(n: int) -> np.ndarray:
    return np.arange(n) if n <= _MAX_POINTS else np.linspace(0, n - 1, _MAX_POINTS).astype(int)


def _running_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean over the last ``window`` samples (NaN until there are that many): it removes the
    ripple of the demodulated products over one period of the slowest dither."""
    out = np.full(x.shape, np.nan)
    if 1 < window <= x.shape[0]:
        c = np.cumsum(np.concatenate([[0.0], x]))
        out[window - 1 :] = (c[window:] - c[:-window]) / window
    return out


def _arrows(fig, source: ColumnDataSource, color: str, width: float, *, head: int) -> None:
    """Arrows from (x0, y0) to (x1, y1) of ``source`` (heads of ``head`` pixels)."""
    end = VeeHead(size=head, fill_color=color, line_color=color)
    fig.add_layout(
        Arrow(source=source, x_start="x0", y_start="y0", x_end="x1", y_end="y1",
              line_color=color, line_width=width, end=end)
    )  # fmt: skip


def _src(name: str, **cols) -> ColumnDataSource:
    return ColumnDataSource(data={k: list(v) for k, v in cols.items()}, name=name)


class Figures:
    """The page's plots for one plant (rebuilt when the plant changes).

    Parameters
    ----------
    lesson : Lesson
        The first lesson: fixes the plant, its plane window, contours and barrier.
    """

    def __init__(self, lesson: Lesson) -> None:
        view, plant = lesson.view, lesson.plant
        self.m = plant.m
        k0, k1 = plant.knobs
        self.plane = figure(
            width=700,
            height=560,
            x_range=Range1d(*view.x_range),
            y_range=Range1d(*view.y_range),
            tools="pan,wheel_zoom,reset,save",
            title=f"{plant.name}: J contours, safe set, θ̂ paths (click: new start)",
            x_axis_label=f"{k0.name} [{k0.unit}]",
            y_axis_label=f"{k1.name} [{k1.unit}]",
            name="plane",
        )
        p = self.plane
        levels = np.unique(np.quantile(view.J, np.linspace(0.02, 0.98, 14)))
        p.contour(view.x, view.y, view.J, levels=levels, line_color="#9a9a9a", line_width=0.8)
        hmin = view.H.min(axis=0)
        if hmin.min() < 0:
            p.contour(
                view.x,
                view.y,
                hmin,
                levels=[float(hmin.min()) - 1.0, 0.0],
                fill_color="#d62728",
                fill_alpha=0.16,
                line_color=None,
            )
        for j in range(self.m):
            if view.H[j].min() < 0 < view.H[j].max():
                p.contour(
                    view.x, view.y, view.H[j], levels=[0.0], line_color="#d62728", line_width=2
                )
        self.src = {
            "field_nominal": _src("field_nominal", x0=[], y0=[], x1=[], y1=[]),
            "field_filtered": _src("field_filtered", x0=[], y0=[], x1=[], y1=[]),
            "field_free": _src("field_free", x0=[], y0=[], x1=[], y1=[]),
            "field_active": _src("field_active", x=[], y=[]),
        }
        s = self.src
        for name, color, width in (
            ("field_free", "#555555", 1.0),
            ("field_nominal", "#b0b0b0", 1.2),
            ("field_filtered", "#08519c", 1.6),
        ):
            _arrows(p, s[name], color, width, head=6)
        r_active = p.scatter("x", "y", source=s["field_active"], size=3, color=COLORS["v"])

        def key(color: str, width: float):  # a legend entry for arrows (annotations have none)
            return [p.line([math.nan], [math.nan], color=color, width=width)]

        items = [
            ("field at the exact ∇J, ∇h:", []),
            ("  −∇J (nominal)", key("#b0b0b0", 2)),
            ("  −∇J + v (filtered)", key("#08519c", 2)),
            ("  −∇J where v = 0", key("#555555", 2)),
            ("  filter active (v ≠ 0)", [r_active]),
        ]
        for algo, label in (("safe", "Safe ES"), ("classical", "Classical ES")):
            col = COLORS[algo]
            s[f"{algo}_dither"] = _src(f"{algo}_dither", x=[], y=[])
            s[f"{algo}_path"] = _src(f"{algo}_path", x=[], y=[])
            s[f"{algo}_trail"] = _src(f"{algo}_trail", x=[], y=[])
            s[f"{algo}_now"] = _src(f"{algo}_now", x=[], y=[])
            s[f"{algo}_now_theta"] = _src(f"{algo}_now_theta", x=[], y=[])
            rd = p.line("x", "y", source=s[f"{algo}_dither"], color=col, alpha=0.18, width=0.8)
            rp = p.line("x", "y", source=s[f"{algo}_path"], color=col, width=2.2)
            p.line("x", "y", source=s[f"{algo}_trail"], color=col, alpha=0.7, width=1.0)
            rn = p.scatter(
                "x", "y", source=s[f"{algo}_now"], size=11, color=col, line_color="black"
            )
            p.scatter(
                "x",
                "y",
                source=s[f"{algo}_now_theta"],
                size=6,
                color="white",
                line_color=col,
                line_width=2,
            )
            items.append((f"{label} θ̂ (dithered θ faint)", [rp, rd, rn]))
        s["start"] = _src("start", x=[], y=[])
        r_start = p.scatter(
            "x",
            "y",
            source=s["start"],
            size=12,
            marker="circle_cross",
            fill_color="white",
            line_color="black",
            line_width=1.5,
        )
        items.append(("start θ̂₀", [r_start]))
        if view.optimum is not None:
            r_opt = p.scatter(
                [view.optimum[0]],
                [view.optimum[1]],
                marker="x",
                size=13,
                line_color="black",
                line_width=3,
            )
            items.append(("constrained optimum (IPOPT)", [r_opt]))
        items.append(("at θ̂ of the step, the estimates:", []))
        for name, color, label in (
            ("now_nominal", "#7f7f7f", "  −G_J (nominal)"),
            ("now_v", COLORS["v"], "  v (filter's correction)"),
            ("now_filtered", COLORS["step"], "  −G_J + v (the step)"),
        ):
            items.append((label, key(color, 3.5)))
            s[name] = _src(name, x0=[], y0=[], x1=[], y1=[])
            _arrows(p, s[name], color, 3.5, head=11)
        # on the right: a legend below the plane would be aligned with (and squeeze) the bottom
        # plot of the right-hand column, which the GridPlot aligns with the plane's bottom
        p.add_layout(
            Legend(
                items=items,
                label_text_font_size="8pt",
                spacing=0,
                padding=2,
                margin=2,
                border_line_alpha=0,
            ),
            "right",
        )

        # ------------------------------------------------------------ time plots
        def time_plot(name: str, title: str, height: int, **kw):
            return figure(width=480, height=height, tools="pan,wheel_zoom,reset", name=name,
                          title=title, **kw)  # fmt: skip

        self.hplot = time_plot(
            "hplot", "h(θ̂(t)) and the barrier bound h(t_w)·e^(−c·k·ω_f·(t−t_w))", 230,
            x_axis_label="t [s]", y_axis_label="h",
        )  # fmt: skip
        self.gjplot = time_plot(
            "gjplot", "Safe ES: G_J (raw faint, one-period mean solid) vs ∇J(θ̂) (dashed)", 165,
            x_range=self.hplot.x_range,
        )  # fmt: skip
        self.ghplot = time_plot(
            "ghplot", "Safe ES: G_h (raw faint, one-period mean solid) vs ∇h(θ̂) (dashed)", 165,
            x_range=self.hplot.x_range, x_axis_label="t [s]",
        )  # fmt: skip
        h = self.hplot
        h.add_layout(BoxAnnotation(top=0.0, fill_color="#d62728", fill_alpha=0.08))
        h.add_layout(Span(location=0.0, dimension="width", line_color="black", line_width=1))
        names = [sig.name for sig in plant.safety]
        cols: dict[str, list] = {"t": []}
        for j in range(self.m):
            cols.update({f"meas{j}": [], f"safe{j}": [], f"bound{j}": [], f"classical{j}": []})
        s["time_h"] = _src("time_h", **cols)
        hitems = []
        for j in range(self.m):
            dash = "solid" if j == 0 else "dotdash"
            src = s["time_h"]
            rm = h.line("t", f"meas{j}", source=src, color=COLORS["safe"], alpha=0.2)
            rs = h.line("t", f"safe{j}", source=src, color=COLORS["safe"], width=2, line_dash=dash)
            rb = h.line("t", f"bound{j}", source=src, color=COLORS["bound"], width=2,
                        line_dash="dashed")  # fmt: skip
            rc = h.line("t", f"classical{j}", source=src, color=COLORS["classical"], width=1.5,
                        line_dash=dash)  # fmt: skip
            hitems += [
                (f"Safe ES {names[j]}(θ̂) (measured faint)", [rs, rm]),
                (f"bound {names[j]}", [rb]),
                (f"Classical ES {names[j]}(θ̂)", [rc]),
            ]
        h.add_layout(
            Legend(
                items=hitems,
                label_text_font_size="7pt",
                spacing=0,
                padding=2,
                background_fill_alpha=0.7,
            ),
            "center",
        )
        gcols: dict[str, list] = {"t": []}
        for i in range(plant.n):
            gcols.update({f"GJ{i}": [], f"mGJ{i}": [], f"dJ{i}": []})
            for j in range(self.m):
                gcols.update({f"Gh{j}_{i}": [], f"mGh{j}_{i}": [], f"dh{j}_{i}": []})
        s["time_g"] = _src("time_g", **gcols)
        gj_items, gh_items = [], []
        for i, knob in enumerate(plant.knobs):
            c = _COMP[i]
            self.gjplot.line("t", f"GJ{i}", source=s["time_g"], color=c, width=0.8, alpha=0.25)
            r1 = self.gjplot.line("t", f"mGJ{i}", source=s["time_g"], color=c, width=1.5)
            self.gjplot.line(
                "t", f"dJ{i}", source=s["time_g"], color=c, width=2, line_dash="dashed"
            )
            gj_items.append((f"∂J/∂{knob.name}", [r1]))
            for j in range(self.m):
                c2 = _COMP[(i + 2 * j) % len(_COMP)]
                self.ghplot.line(
                    "t", f"Gh{j}_{i}", source=s["time_g"], color=c2, width=0.8, alpha=0.25
                )
                r2 = self.ghplot.line("t", f"mGh{j}_{i}", source=s["time_g"], color=c2, width=1.5)
                self.ghplot.line(
                    "t", f"dh{j}_{i}", source=s["time_g"], color=c2, width=2, line_dash="dashed"
                )
                gh_items.append((f"∂{names[j]}/∂{knob.name}", [r2]))
        for fig, its in ((self.gjplot, gj_items), (self.ghplot, gh_items)):
            fig.add_layout(
                Legend(
                    items=its,
                    label_text_font_size="7pt",
                    spacing=0,
                    padding=2,
                    background_fill_alpha=0.7,
                    orientation="horizontal",
                ),
                "center",
            )
        self.now_spans = []
        for fig in (self.hplot, self.gjplot, self.ghplot):
            sp = Span(location=0.0, dimension="height", line_color="black", line_dash="dotted")
            fig.add_layout(sp)
            self.now_spans.append(sp)

        self.grid = gridplot(
            [[self.plane, self.hplot], [None, self.gjplot], [None, self.ghplot]],
            toolbar_location="right",
        )
        # the plane spans the three rows of the right-hand column
        self.grid.children = [
            (self.plane, 0, 0, 3, 1) if ch[0] is self.plane else ch for ch in self.grid.children
        ]
        self.save_tool = next(t for t in self.grid.toolbar.tools if isinstance(t, SaveTool))
        self.save_tool.filename = "cbf_tune_teach"
        self.png_button = Button(
            label="Export PNG (the plots as drawn)",
            name="png_button",
            css_classes=["teach-png"],
            width=260,
        )
        self.png_button.js_on_event(
            "button_click", CustomJS(args={"tool": self.save_tool}, code="tool.do.emit('save')")
        )

    # ---------------------------------------------------------------- drawing
    def draw(self, lesson: Lesson, previous: Lesson | None = None) -> None:
        """Put a lesson's runs, field, h(t) and estimates into the sources.

        With the ``previous`` lesson drawn, what it shares with it (the same Classical ES
        run, the same field) is not sent to the browser again."""
        s = self.src
        view, fld = lesson.view, lesson.field
        if previous is None or fld is not previous.field:
            nom_end, filt_end = fld.segments(0.8 * view.spacing)
            act = fld.active
            b = fld.base
            seg = {"x0": b[act, 0], "y0": b[act, 1]}
            s["field_nominal"].data = {**seg, "x1": nom_end[act, 0], "y1": nom_end[act, 1]}
            s["field_filtered"].data = {**seg, "x1": filt_end[act, 0], "y1": filt_end[act, 1]}
            s["field_free"].data = {"x0": b[~act, 0], "y0": b[~act, 1],
                                    "x1": filt_end[~act, 0], "y1": filt_end[~act, 1]}  # fmt: skip
            s["field_active"].data = {"x": b[act, 0], "y": b[act, 1]}
        for algo, r in (("safe", lesson.safe), ("classical", lesson.classical)):
            if previous is not None and algo == "classical" and r is previous.classical:
                continue
            idx = _thin(r.n_steps)
            s[f"{algo}_path"].data = {"x": r.theta_hat[idx, 0], "y": r.theta_hat[idx, 1]}
            s[f"{algo}_dither"].data = {"x": r.theta[idx, 0], "y": r.theta[idx, 1]}
        th0 = lesson.safe.theta_hat[0]
        s["start"].data = {"x": [th0[0]], "y": [th0[1]]}
        idx = _thin(lesson.n_steps)
        t = lesson.safe.t[idx]
        hcols: dict[str, np.ndarray] = {"t": t}
        for j in range(self.m):
            hcols[f"meas{j}"] = lesson.safe.h[idx, j]
            hcols[f"safe{j}"] = lesson.exact.h[idx, j]
            hcols[f"bound{j}"] = lesson.bound[idx, j]
            hcols[f"classical{j}"] = lesson.h_classical[idx, j]
        s["time_h"].data = hcols
        gcols: dict[str, np.ndarray] = {"t": t}
        es = lesson.safe.params
        window = round(2 * math.pi / min(es.omegas) / es.dt)
        for i in range(lesson.plant.n):
            gcols[f"GJ{i}"] = lesson.safe.G_J[idx, i]
            gcols[f"mGJ{i}"] = _running_mean(lesson.safe.G_J[:, i], window)[idx]
            gcols[f"dJ{i}"] = lesson.exact.grad_J[idx, i]
            for j in range(self.m):
                gcols[f"Gh{j}_{i}"] = lesson.safe.G_h[idx, j, i]
                gcols[f"mGh{j}_{i}"] = _running_mean(lesson.safe.G_h[:, j, i], window)[idx]
                gcols[f"dh{j}_{i}"] = lesson.exact.grad_h[idx, j, i]
        s["time_g"].data = gcols

    def draw_step(self, lesson: Lesson, sv: StepView) -> None:
        """Mark step ``sv.step``: θ̂ and θ of both runs, the dither trail, the filter's
        correction at the estimates (arrows −G_J, v, −G_J + v at θ̂), the time cursors."""
        s = self.src
        es = lesson.safe.params
        trail = math.ceil(_TRAIL_PERIODS * 2 * math.pi / min(es.omegas) / es.dt)
        for algo, r in (("safe", lesson.safe), ("classical", lesson.classical)):
            i = min(sv.step, r.n_steps - 1)  # a run that stopped early rests at its last step
            lo = max(0, i - trail)
            s[f"{algo}_now"].data = {"x": [r.theta_hat[i, 0]], "y": [r.theta_hat[i, 1]]}
            s[f"{algo}_now_theta"].data = {"x": [r.theta[i, 0]], "y": [r.theta[i, 1]]}
            s[f"{algo}_trail"].data = {"x": r.theta[lo : i + 1, 0], "y": r.theta[lo : i + 1, 1]}
        # arrows at θ̂_i, scaled so that the nominal −G_J has 2.5 arrow-grid spacings
        nrm = float(np.linalg.norm(sv.G_J))
        scale = 2.5 * lesson.view.spacing / nrm if nrm > 0 else 0.0
        x0, y0 = sv.theta_hat
        show = sv.adapting and nrm > 0
        for name, vec in (
            ("now_nominal", -sv.G_J),
            ("now_filtered", -sv.G_J + sv.v_recorded),
            ("now_v", sv.v_recorded),
        ):
            if show and (name != "now_v" or sv.active):
                s[name].data = {
                    "x0": [x0],
                    "y0": [y0],
                    "x1": [x0 + scale * vec[0]],
                    "y1": [y0 + scale * vec[1]],
                }
            else:
                s[name].data = {"x0": [], "y0": [], "x1": [], "y1": []}
        for sp in self.now_spans:
            sp.location = sv.t


_TABLE = (
    "<table style='border-collapse:separate;border-spacing:8px 1px;"
    "font-family:monospace;font-size:12px'>"
)


def _vec(x: np.ndarray) -> str:
    return "(" + ", ".join(f"{float(v):.4g}" for v in np.ravel(x)) + ")"


def panel_html(
    sv: StepView, *, c: float, m_plus: float, warmup: int, a: float | None = None
) -> str:
    """The side panel: the estimates at the step, and what the filter did with them
    (with the dither amplitude ``a``: the dither's tightening of the barrier too)."""
    e = html.escape
    qp = sv.filter_name.startswith("qp")
    phase = "adapting" if sv.adapting else f"warm-up (k = 0 for the first {warmup} steps)"
    out = [
        f'<div class="teach-panel" data-filter="{e(sv.filter_name)}" data-step="{sv.step}" '
        f'data-active-rows="{",".join(str(j) for j in sv.active_rows)}" '
        'style="font-size:13px;line-height:1.35">',
        f"<h3 style='margin:2px 0'>Step {sv.step} &nbsp; t = {sv.t:.2f} s</h3>",
        f"<div>{e(phase)}</div>",
        _TABLE,
        "<tr><th></th><th>estimate</th><th>exact at θ̂</th></tr>",
        f"<tr><td>θ̂ / θ</td><td>{_vec(sv.theta_hat)}</td><td>θ = {_vec(sv.theta)}</td></tr>",
        f"<tr><td>G_J / ∇J</td><td>{_vec(sv.G_J)}</td><td>{_vec(sv.grad_J)}</td></tr>",
    ]
    for j, row in enumerate(sv.rows):
        out.append(
            f"<tr><td>η_h / {e(row.name)}</td><td>{sv.eta_h[j]:.4g}</td><td>{sv.h[j]:.4g}</td></tr>"
            f"<tr><td>G_h / ∇{e(row.name)}</td><td>{_vec(sv.G_h[j])}</td>"
            f"<td>{_vec(sv.grad_h[j])}</td></tr>"
        )
    out.append("</table>")
    if a is not None:  # the dither's first-order effect on h (cbf_tune.core.trust)
        dip = a * float(np.abs(sv.G_h[0]).sum())
        out.append(
            f"<div data-tightening='{dip:.6g}'>dither tightening a·Σᵢ|G_h,ᵢ| = {dip:.4g}: "
            f"the measured θ stays safe if η_h ≥ {dip:.4g} (this page runs the paper's "
            f"untightened law)</div>"
        )
    if not qp:
        r = -sv.nominal_margin[0]
        inv = m_plus if sv.capped[0] else 1.0 / sv.gh_norm2[0]
        acts = "acts" if sv.active else "is off"
        why = (
            "r > 0: the nominal step −G_J would make h fall faster than −c·h"
            if sv.active
            else "r ≤ 0: the nominal step already keeps ḣ ≥ −c·h"
        )
        out += [
            "<h4 style='margin:6px 0 2px'>Closed form (paper): v = A·G_h</h4>",
            "<div style='font-family:monospace;font-size:12px'>",
            f"r = G_JᵀG_h − c·η_h = {r:.4g} &nbsp;(c = {c:g})<br>",
            f"‖G_h‖² = {sv.gh_norm2[0]:.4g}; min{{‖G_h‖⁻², M⁺}} = {inv:.4g}"
            f"{' (capped at M⁺)' if sv.capped[0] else ''}<br>",
            f"A = min{{‖G_h‖⁻², M⁺}}·max{{r, 0}} = {sv.A:.4g}<br>",
            f"v = A·G_h = {_vec(sv.v)}</div>",
            f"<div>The filter <b>{acts}</b>: {e(why)}.</div>",
        ]
    else:
        names = [r.name for r in sv.rows if r.binding]
        out += [
            f"<h4 style='margin:6px 0 2px'>CBF-QP ({e(sv.filter_name[3:])}): "
            "min ‖v‖² s.t. ĝⱼᵀv ≥ r̂ⱼ</h4>",
            _TABLE,
            "<tr><th>row</th><th>ĝⱼ</th><th>r̂ⱼ</th><th>ĝⱼᵀv − r̂ⱼ</th><th>active</th></tr>",
        ]
        for row in sv.rows:
            mark = "binds" if row.binding else ("dropped" if row.dropped else "slack")
            out.append(
                f"<tr><td>{e(row.name)}</td><td>{_vec(row.g_hat)}</td><td>{row.r_hat:.4g}</td>"
                f"<td>{row.margin:.3g}</td><td>{mark}</td></tr>"
            )
        out += [
            "</table>",
            f"<div><b>active rows: {e(', '.join(names)) if names else 'none'}</b>; "
            f"status {e(sv.status)}</div>",
            f"<div style='font-family:monospace;font-size:12px'>v = {_vec(sv.v)}</div>",
        ]
    rows = "".join(
        f"<tr><td>{e(row.name)}</td><td>{sv.nominal_margin[j]:.4g}</td><td>{sv.margin[j]:.4g}"
        f"</td><td>{'binds (= 0)' if row.binding else 'holds'}</td></tr>"
        for j, row in enumerate(sv.rows)
    )
    applied = _vec(sv.v_recorded) if sv.adapting else "none (warm-up)"
    out += [
        "<h4 style='margin:6px 0 2px'>CBF condition c·η_h + G_hᵀ(−G_J + v) ≥ 0</h4>",
        _TABLE,
        "<tr><th></th><th>at v = 0</th><th>with v</th><th></th></tr>",
        rows,
        "</table>",
        f"<div>correction the run applied at this step: <b>{applied}</b></div>",
        "</div>",
    ]
    return "".join(out)

"""The Bokeh figures of the teaching page and the data they draw.

:class:`Figures` holds the four plots: the parameter plane, h(t), G_J against ∇J and G_h
against ∇h. They are built once per session and serve every teaching plant: a problem
switch (:meth:`Figures.set_plant`) replaces the data of the contours, the barrier lines,
the unsafe region, the titles, axis labels and ranges, and shows the rows the plant has
(up to :data:`MAX_ROWS` safety metrics), so the browser document keeps a fixed set of
models. Every drawn thing is a named ``ColumnDataSource`` (``safe_path``, ``barrier0``,
``time_h``, ...): the page updates only their data, the browser redraws, and the tests
read the same data back from the browser.

Every legend sits outside its plot's frame (below or above it), so no legend covers a
curve. A hover read-out gives the values under the pointer: the step, t and θ̂ on the
plane's paths, and h exact at θ̂, h measured at θ and the bound on the h(t) plot.
"""

from __future__ import annotations

import math

import numpy as np
from bokeh.models import (
    Arrow,
    BoxAnnotation,
    ColumnDataSource,
    HoverTool,
    Legend,
    LegendItem,
    Range1d,
    Span,
    VeeHead,
)
from bokeh.plotting import figure
from bokeh.plotting.contour import contour_data

from .lesson import Lesson
from .step import StepView
from .words import H_EXACT, H_MEASURED, pretty, unit_label

__all__ = ["COLORS", "MAX_ROWS", "Figures"]

COLORS = {
    "safe": "#1f77b4",
    "classical": "#d62728",
    "bound": "#2ca02c",
    "v": "#ff7f0e",
    "step": "#6a3d9a",
}
#: Line styles of the barrier of each safety row (h₁ solid, h₂ dashed).
_ROW_DASH = ("solid", "dashed")
_COMP = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd")
#: Most safety rows a teaching plant may have (two_constraints has 2).
MAX_ROWS = 2
#: Dithered θ drawn behind the current step: the last two periods of the slowest dither.
_TRAIL_PERIODS = 2.0
#: Most points sent per time series (the runs are drawn in full up to this length).
_MAX_POINTS = 4000
#: Plot sizes [px]: the controls (250), the plane and the time plots fit 1366 px.
PLANE_W, PLANE_H = 560, 640
TIME_W = 500
_TOOLS = "pan,wheel_zoom,box_zoom,reset"
_LEGEND = {"label_text_font_size": "8pt", "spacing": 0, "padding": 2, "margin": 2,
           "border_line_alpha": 0, "glyph_height": 14, "label_height": 14}  # fmt: skip
_EMPTY_SEG = {"x0": [], "y0": [], "x1": [], "y1": []}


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


def _lines(x, y, z, levels) -> dict[str, list]:
    """Contour lines of z at ``levels`` as multi_line data (one entry per level)."""
    levels = [float(v) for v in levels]
    if not levels or not (np.nanmin(z) < max(levels) and np.nanmax(z) > min(levels)):
        return {"xs": [], "ys": []}
    d = contour_data(x, y, z, levels=levels, want_fill=False).line_data
    return {"xs": list(d.xs), "ys": list(d.ys)}


def _region(x, y, z) -> dict[str, list]:
    """The region z < 0 as multi_polygons data (empty if there is none)."""
    if not np.nanmin(z) < 0:
        return {"xs": [], "ys": []}
    d = contour_data(x, y, z, levels=[float(np.nanmin(z)) - 1.0, 0.0], want_line=False)
    return {"xs": list(d.fill_data.xs), "ys": list(d.fill_data.ys)}


class Figures:
    """The page's plots (built once; :meth:`set_plant` switches the problem).

    Parameters
    ----------
    lesson : Lesson
        The first lesson.
    """

    def __init__(self, lesson: Lesson) -> None:
        self.src: dict[str, ColumnDataSource] = {}
        self.rows = max(MAX_ROWS, lesson.plant.m)
        self.plane = self._plane_figure()
        items = self._draw_map()
        items += self._draw_field()
        items += self._draw_runs()
        items += self._draw_estimates()
        self.plane.add_layout(Legend(items=items, ncols=2, **_LEGEND), "below")
        self.hplot = self._h_plot()
        self.gjplot, self.ghplot = self._g_plots()
        self.now_spans = []
        for fig in (self.hplot, self.gjplot, self.ghplot):
            sp = Span(location=0.0, dimension="height", line_color="black", line_dash="dotted")
            fig.add_layout(sp)
            self.now_spans.append(sp)
        for fig in (self.plane, *self.time_plots):
            fig.toolbar.logo = None
        self.plant_name = ""
        self.set_plant(lesson)

    @property
    def time_plots(self) -> tuple:
        return self.hplot, self.gjplot, self.ghplot

    # ------------------------------------------------------------ the plane
    def _plane_figure(self):
        return figure(width=PLANE_W, height=PLANE_H, x_range=Range1d(0, 1),
                      y_range=Range1d(0, 1), tools=_TOOLS + ",tap", name="plane",
                      toolbar_location="above")  # fmt: skip

    def _draw_map(self) -> list:
        """J contours, the unsafe region and one barrier line per safety row."""
        p, s = self.plane, self.src
        s["contours"] = _src("contours", xs=[], ys=[])
        p.multi_line("xs", "ys", source=s["contours"], line_color="#9a9a9a", line_width=0.8)
        s["unsafe"] = _src("unsafe", xs=[], ys=[])
        r_unsafe = p.multi_polygons("xs", "ys", source=s["unsafe"], fill_color="#d62728",
                                    fill_alpha=0.16, line_color=None)  # fmt: skip
        items = [LegendItem(label="unsafe set (some h < 0)", renderers=[r_unsafe])]
        self.barrier_items = []
        for j in range(self.rows):
            s[f"barrier{j}"] = _src(f"barrier{j}", xs=[], ys=[])
            r = p.multi_line("xs", "ys", source=s[f"barrier{j}"], line_color="#7f0000",
                             line_width=2.5, line_dash=_ROW_DASH[j % 2])  # fmt: skip
            self.barrier_items.append(LegendItem(label=f"barrier h{j} = 0", renderers=[r]))
        return items + self.barrier_items

    def _draw_field(self) -> list:
        """The filter's vector field at the exact gradients (arrows on a grid)."""
        p, s = self.plane, self.src
        for name in ("field_nominal", "field_filtered", "field_free"):
            s[name] = _src(name, **_EMPTY_SEG)
        s["field_active"] = _src("field_active", x=[], y=[])
        for name, color, width in (
            ("field_free", "#555555", 1.0),
            ("field_nominal", "#b0b0b0", 1.2),
            ("field_filtered", "#08519c", 1.6),
        ):
            _arrows(p, s[name], color, width, head=6)
        r_active = p.scatter("x", "y", source=s["field_active"], size=3, color=COLORS["v"])
        return [
            LegendItem(label="field −∇J (nominal)", renderers=[self._key("#b0b0b0", 2)]),
            LegendItem(label="field −∇J + v (filtered)", renderers=[self._key("#08519c", 2)]),
            LegendItem(label="field where v = 0", renderers=[self._key("#555555", 2)]),
            LegendItem(label="filter active (v ≠ 0)", renderers=[r_active]),
        ]

    def _key(self, color: str, width: float):
        """A legend swatch for arrows (annotations have no legend entry of their own)."""
        return self.plane.line([math.nan], [math.nan], color=color, width=width)

    def _draw_runs(self) -> list:
        """Both runs' θ̂ paths, dithered θ, the current step's marks and the start."""
        p, s = self.plane, self.src
        items, paths = [], []
        for algo, label in (("safe", "Safe ES"), ("classical", "Classical ES")):
            col = COLORS[algo]
            s[f"{algo}_path"] = _src(f"{algo}_path", x=[], y=[], step=[], t=[])
            for part in ("dither", "trail", "now", "now_theta"):
                s[f"{algo}_{part}"] = _src(f"{algo}_{part}", x=[], y=[])
            rd = p.line("x", "y", source=s[f"{algo}_dither"], color=col, alpha=0.18, width=0.8)
            rp = p.line("x", "y", source=s[f"{algo}_path"], color=col, width=2.2)
            p.line("x", "y", source=s[f"{algo}_trail"], color=col, alpha=0.7, width=1.0)
            rn = p.scatter("x", "y", source=s[f"{algo}_now"], size=11, color=col,
                           line_color="black")  # fmt: skip
            p.scatter("x", "y", source=s[f"{algo}_now_theta"], size=6, color="white",
                      line_color=col, line_width=2)  # fmt: skip
            items.append(LegendItem(label=f"{label} θ̂ (dithered θ faint)", renderers=[rp, rd, rn]))
            paths.append(rp)
        s["start"] = _src("start", x=[], y=[])
        r_start = p.scatter("x", "y", source=s["start"], size=12, marker="circle_cross",
                            fill_color="white", line_color="black", line_width=1.5)  # fmt: skip
        s["optimum"] = _src("optimum", x=[], y=[])
        r_opt = p.scatter("x", "y", source=s["optimum"], marker="x", size=13,
                          line_color="black", line_width=3)  # fmt: skip
        p.add_tools(HoverTool(renderers=paths, tooltips=[
            ("step", "@step"), ("t", "@t{0.00} s"), ("θ̂", "(@x{0.000}, @y{0.000})")]))  # fmt: skip
        return items + [
            LegendItem(label="start θ̂₀ (click to move)", renderers=[r_start]),
            LegendItem(label="constrained optimum (IPOPT)", renderers=[r_opt]),
        ]

    def _draw_estimates(self) -> list:
        """The arrows at θ̂ of the current step: −G_J, the filter's v, and the step."""
        items = []
        for name, color, label in (
            ("now_nominal", "#7f7f7f", "at θ̂: −G_J (nominal)"),
            ("now_v", COLORS["v"], "at θ̂: v (filter's correction)"),
            ("now_filtered", COLORS["step"], "at θ̂: −G_J + v (the step)"),
        ):
            items.append(LegendItem(label=label, renderers=[self._key(color, 3.5)]))
            self.src[name] = _src(name, **_EMPTY_SEG)
            _arrows(self.plane, self.src[name], color, 3.5, head=11)
        return items

    # ------------------------------------------------------------ time plots
    def _time_figure(self, name: str, height: int, **kw):
        return figure(width=TIME_W, height=height, tools=_TOOLS, name=name,
                      toolbar_location="right", **kw)  # fmt: skip

    def _h_plot(self):
        """h(t): exact at θ̂ and measured at θ for Safe ES, its bound, Classical ES."""
        h = self._time_figure("hplot", 270, x_axis_label="t [s]")
        h.add_layout(BoxAnnotation(top=0.0, fill_color="#d62728", fill_alpha=0.08))
        h.add_layout(Span(location=0.0, dimension="width", line_color="black", line_width=1))
        cols: dict[str, list] = {"t": []}
        for j in range(self.rows):
            cols.update({f"meas{j}": [], f"safe{j}": [], f"bound{j}": [], f"classical{j}": []})
        src = self.src["time_h"] = _src("time_h", **cols)
        self.h_items: list[list[LegendItem]] = []
        self.h_renderers: list[list] = []
        for j in range(self.rows):
            dash = _ROW_DASH[j % 2]
            rm = h.line("t", f"meas{j}", source=src, color=COLORS["safe"], alpha=0.25)
            rs = h.line("t", f"safe{j}", source=src, color=COLORS["safe"], width=2, line_dash=dash)
            rb = h.line("t", f"bound{j}", source=src, color=COLORS["bound"], width=2,
                        line_dash="dotted")  # fmt: skip
            rc = h.line("t", f"classical{j}", source=src, color=COLORS["classical"], width=1.5,
                        line_dash=dash)  # fmt: skip
            self.h_items.append([LegendItem(label="", renderers=[rs]),
                                 LegendItem(label="", renderers=[rm]),
                                 LegendItem(label="", renderers=[rb]),
                                 LegendItem(label="", renderers=[rc])])  # fmt: skip
            self.h_renderers.append([rs, rm, rb, rc])
            h.add_tools(HoverTool(renderers=[rs], mode="vline", tooltips=[
                ("t", "@t{0.00} s"), (f"h{j} {H_EXACT}", f"@safe{j}{{0.0000}}"),
                (f"h{j} {H_MEASURED}", f"@meas{j}{{0.0000}}"), ("bound", f"@bound{j}{{0.0000}}"),
                (f"Classical ES h{j}", f"@classical{j}{{0.0000}}")]))  # fmt: skip
        h.add_layout(Legend(items=[i for row in self.h_items for i in row], ncols=2, **_LEGEND),
                     "below")  # fmt: skip
        return h

    def _g_plots(self):
        """G_J against ∇J(θ̂), and G_h against ∇h(θ̂), for both knobs."""
        gj = self._time_figure("gjplot", 200, x_range=self.hplot.x_range)
        gh = self._time_figure("ghplot", 215, x_range=self.hplot.x_range, x_axis_label="t [s]")
        gcols: dict[str, list] = {"t": []}
        for i in range(2):
            gcols.update({f"GJ{i}": [], f"mGJ{i}": [], f"dJ{i}": []})
            for j in range(self.rows):
                gcols.update({f"Gh{j}_{i}": [], f"mGh{j}_{i}": [], f"dh{j}_{i}": []})
        src = self.src["time_g"] = _src("time_g", **gcols)
        self.gj_items, self.gh_items = [], []
        for i in range(2):
            c = _COMP[i]
            gj.line("t", f"GJ{i}", source=src, color=c, width=0.8, alpha=0.25)
            r1 = gj.line("t", f"mGJ{i}", source=src, color=c, width=1.5)
            gj.line("t", f"dJ{i}", source=src, color=c, width=2, line_dash="dashed")
            self.gj_items.append(LegendItem(label="", renderers=[r1]))
            for j in range(self.rows):
                c2 = _COMP[(i + 2 * j) % len(_COMP)]
                rs = [gh.line("t", f"Gh{j}_{i}", source=src, color=c2, width=0.8, alpha=0.25),
                      gh.line("t", f"mGh{j}_{i}", source=src, color=c2, width=1.5),
                      gh.line("t", f"dh{j}_{i}", source=src, color=c2, width=2,
                              line_dash="dashed")]  # fmt: skip
                self.gh_items.append((j, LegendItem(label="", renderers=rs)))
        gj.add_layout(Legend(items=self.gj_items, orientation="horizontal", **_LEGEND), "above")
        gh.add_layout(Legend(items=[it for _, it in self.gh_items], ncols=2, **_LEGEND), "above")
        return gj, gh

    # ------------------------------------------------------------ the problem
    def set_plant(self, lesson: Lesson) -> None:
        """Show ``lesson``'s plant: its plane, barrier, names, units and rows."""
        plant, view = lesson.plant, lesson.view
        self.plant_name = plant.name
        k0, k1 = plant.knobs
        names = [pretty(sig.name) for sig in plant.safety]
        p = self.plane
        p.title.text = f"{plant.name}: J contours, safe set, θ̂ paths (click: new start)"
        p.xaxis.axis_label = f"{pretty(k0.name)}{unit_label(k0.unit)}"
        p.yaxis.axis_label = f"{pretty(k1.name)}{unit_label(k1.unit)}"
        p.x_range.update(start=view.x_range[0], end=view.x_range[1])
        p.y_range.update(start=view.y_range[0], end=view.y_range[1])
        levels = np.unique(np.quantile(view.J, np.linspace(0.02, 0.98, 14)))
        self.src["contours"].data = _lines(view.x, view.y, view.J, levels)
        self.src["unsafe"].data = _region(view.x, view.y, view.H.min(axis=0))
        opt = view.optimum
        self.src["optimum"].data = {"x": [] if opt is None else [opt[0]],
                                    "y": [] if opt is None else [opt[1]]}  # fmt: skip
        for j, item in enumerate(self.barrier_items):
            shown = j < plant.m
            self.src[f"barrier{j}"].data = (
                _lines(view.x, view.y, view.H[j], [0.0]) if shown else {"xs": [], "ys": []}
            )
            item.label = {"value": f"barrier {names[j]} = 0" if shown else ""}
            item.visible = shown
        self._label_time_plots(plant, names)

    def _label_time_plots(self, plant, names: list[str]) -> None:
        hu = unit_label(plant.safety[0].unit)
        self.hplot.title.text = f"safety h(t){hu}: Safe ES against its barrier bound"
        self.gjplot.title.text = "Safe ES: G_J (raw faint, one-period mean) vs ∇J(θ̂) (dashed)"
        self.ghplot.title.text = "Safe ES: G_h (raw faint, one-period mean) vs ∇h(θ̂) (dashed)"
        for j, (items, rends) in enumerate(zip(self.h_items, self.h_renderers, strict=True)):
            shown = j < plant.m
            n = names[j] if shown else ""
            labels = (f"Safe ES {n} {H_EXACT}", f"Safe ES {n} {H_MEASURED}",
                      f"bound on {n} (Theorem 2)", f"Classical ES {n} {H_EXACT}")  # fmt: skip
            for item, label in zip(items, labels, strict=True):
                item.label = {"value": label}
                item.visible = shown
            for r in rends:
                r.visible = shown
        knobs = [pretty(k.name) for k in plant.knobs]
        for i, item in enumerate(self.gj_items):
            item.label = {"value": f"∂J/∂{knobs[i]}"}
        for n, (j, item) in enumerate(self.gh_items):
            shown = j < plant.m
            item.label = {"value": f"∂{names[j]}/∂{knobs[n // self.rows]}" if shown else ""}
            item.visible = shown
            for r in item.renderers:
                r.visible = shown

    # ---------------------------------------------------------------- drawing
    def draw(self, lesson: Lesson, previous: Lesson | None = None) -> None:
        """Put a lesson's runs, field, h(t) and estimates into the sources.

        With the ``previous`` lesson drawn, what it shares with it (the same Classical ES
        run, the same field) is not sent to the browser again."""
        if previous is None or lesson.field is not previous.field:
            self._draw_field_data(lesson)
        s = self.src
        for algo, r in (("safe", lesson.safe), ("classical", lesson.classical)):
            if previous is not None and algo == "classical" and r is previous.classical:
                continue
            idx = _thin(r.n_steps)
            s[f"{algo}_path"].data = {"x": r.theta_hat[idx, 0], "y": r.theta_hat[idx, 1],
                                      "step": idx, "t": r.t[idx]}  # fmt: skip
            s[f"{algo}_dither"].data = {"x": r.theta[idx, 0], "y": r.theta[idx, 1]}
        th0 = lesson.safe.theta_hat[0]
        s["start"].data = {"x": [th0[0]], "y": [th0[1]]}
        self._draw_time_data(lesson)

    def _draw_field_data(self, lesson: Lesson) -> None:
        s, fld = self.src, lesson.field
        nom_end, filt_end = fld.segments(0.8 * lesson.view.spacing)
        act, b = fld.active, fld.base
        seg = {"x0": b[act, 0], "y0": b[act, 1]}
        s["field_nominal"].data = {**seg, "x1": nom_end[act, 0], "y1": nom_end[act, 1]}
        s["field_filtered"].data = {**seg, "x1": filt_end[act, 0], "y1": filt_end[act, 1]}
        s["field_free"].data = {"x0": b[~act, 0], "y0": b[~act, 1],
                                "x1": filt_end[~act, 0], "y1": filt_end[~act, 1]}  # fmt: skip
        s["field_active"].data = {"x": b[act, 0], "y": b[act, 1]}

    def _draw_time_data(self, lesson: Lesson) -> None:
        idx = _thin(lesson.n_steps)
        t = lesson.safe.t[idx]
        nan = np.full(t.shape, np.nan)
        m = lesson.plant.m
        hcols: dict[str, np.ndarray] = {"t": t}
        for j in range(self.rows):
            hcols[f"meas{j}"] = lesson.safe.h[idx, j] if j < m else nan
            hcols[f"safe{j}"] = lesson.exact.h[idx, j] if j < m else nan
            hcols[f"bound{j}"] = lesson.bound[idx, j] if j < m else nan
            hcols[f"classical{j}"] = lesson.h_classical[idx, j] if j < m else nan
        self.src["time_h"].data = hcols
        gcols: dict[str, np.ndarray] = {"t": t}
        es = lesson.safe.params
        window = round(2 * math.pi / min(es.omegas) / es.dt)
        r = lesson.safe
        for i in range(2):
            gcols[f"GJ{i}"] = r.G_J[idx, i]
            gcols[f"mGJ{i}"] = _running_mean(r.G_J[:, i], window)[idx]
            gcols[f"dJ{i}"] = lesson.exact.grad_J[idx, i]
            for j in range(self.rows):
                ok = j < m
                gcols[f"Gh{j}_{i}"] = r.G_h[idx, j, i] if ok else nan
                gcols[f"mGh{j}_{i}"] = _running_mean(r.G_h[:, j, i], window)[idx] if ok else nan
                gcols[f"dh{j}_{i}"] = lesson.exact.grad_h[idx, j, i] if ok else nan
        self.src["time_g"].data = gcols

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
                x1, y1 = x0 + scale * vec[0], y0 + scale * vec[1]
                s[name].data = {"x0": [x0], "y0": [y0], "x1": [x1], "y1": [y1]}
            else:
                s[name].data = dict(_EMPTY_SEG)
        for sp in self.now_spans:
            sp.location = sv.t

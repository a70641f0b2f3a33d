"""The interactive teaching page: Panel widgets around the Bokeh figures of :mod:`.draw`.

One :class:`TeachPage` per browser session. Every control re-runs the lesson
(:func:`cbf_tune.teach.lesson.compute`) and redraws:

* sliders c, k, a, ω_f, M⁺, warm-up and steps (on release: ``value_throttled``);
* a click in the plane sets the start θ̂₀ (Bokeh ``Tap`` event); *default start* undoes it;
* the filter toggle, closed form or QP, and the QP backend;
* the player plays, pauses and scrubs through the steps: it moves the current-step marks
  and the side panel (:func:`~cbf_tune.teach.lesson.step_view`), without re-running.

Exports: the *PNG* button saves the four plots as drawn (Bokeh's save tool on the
``GridPlot``, in the browser); the *TOML* button downloads the Safe ES run config,
loadable by ``cbf-tune run --config``.

A setting the library rejects (a start outside the knob bounds, a run that leaves them) is
reported in the status line and the page keeps the last good lesson.
"""

from __future__ import annotations

import html
import io
import logging
import time

import panel as pn
from bokeh.events import Tap
from bokeh.layouts import column

from ..errors import CBFTuneError
from ..filters import available_solvers
from .draw import Figures, panel_html
from .lesson import SLIDERS, TEACHING_PLANTS, Lesson, Settings, compute
from .step import step_view

__all__ = ["M_PLUS_OPTIONS", "TeachPage"]

log = logging.getLogger(__name__)

#: M⁺ slider positions (the paper uses 1e4).
M_PLUS_OPTIONS = {"10": 1e1, "100": 1e2, "1e3": 1e3, "1e4": 1e4, "1e5": 1e5, "1e6": 1e6}
_FILTER_LABEL = {"closed-form": "closed form", "qp": "QP"}
_FILTER_KIND = {v: k for k, v in _FILTER_LABEL.items()}


class TeachPage:
    """The page of one session.

    Parameters
    ----------
    settings : Settings, optional
        The first lesson's settings (default: the quadratic plant's teaching parameters).
    lesson : Lesson, optional
        Its lesson, if already computed (the server computes it once for every session).

    Attributes
    ----------
    layout : panel.Row
        What the server shows.
    settings, lesson :
        The current ones.
    """

    def __init__(self, settings: Settings | None = None, *, lesson: Lesson | None = None) -> None:
        self.settings = settings or Settings.for_plant()
        self.lesson = lesson if lesson is not None else compute(self.settings)
        self._quiet = False  # True while the page sets widgets itself
        s = self.settings
        plants = list(TEACHING_PLANTS) + ([s.plant] if s.plant not in TEACHING_PLANTS else [])
        self.w_plant = pn.widgets.Select(
            label="problem", options=plants, value=s.plant, css_classes=["teach-plant"], width=250
        )
        self.w_plant.param.watch(self._on_plant, "value")
        self.sliders: dict[str, pn.widgets.Widget] = {}
        for spec in SLIDERS:
            value = getattr(s, spec.name)
            common = {
                "label": spec.label,
                "css_classes": [f"teach-slider-{spec.name}"],
                "width": 250,
            }
            if spec.name == "m_plus":
                opts = dict(M_PLUS_OPTIONS)
                if value not in opts.values():
                    opts[f"{value:g}"] = value
                w = pn.widgets.DiscreteSlider(options=opts, value=value, **common)
            elif spec.name in ("warmup_steps", "steps"):
                w = pn.widgets.IntSlider(
                    start=int(min(spec.start, value)),
                    step=int(spec.step),
                    end=int(max(spec.end, value)),
                    value=value,
                    **common,
                )
            else:
                w = pn.widgets.FloatSlider(
                    start=min(spec.start, value),
                    step=spec.step,
                    end=max(spec.end, value),
                    value=value,
                    **common,
                )
            w.param.watch(self._on_slider, "value_throttled")
            self.sliders[spec.name] = w
        self.w_filter = pn.widgets.RadioButtonGroup(
            label="safety filter",
            options=self._filter_options(),
            value=_FILTER_LABEL[s.filter],
            css_classes=["teach-filter"],
            width=250,
            color="primary",
        )
        self.w_filter.param.watch(self._on_filter, "value")
        self.w_solver = pn.widgets.Select(
            label="QP backend (qpsolvers)",
            value=s.solver,
            options=available_solvers(),
            width=250,
            css_classes=["teach-solver"],
        )
        self.w_solver.param.watch(self._on_solver, "value")
        self.w_reset = pn.widgets.Button(
            label="default start", width=250, css_classes=["teach-reset"]
        )
        self.w_reset.on_click(lambda _e: self._rerun(theta0=None))
        n = self.lesson.n_steps
        self.player = pn.widgets.Player(
            label="step",
            start=0,
            end=n - 1,
            value=n - 1,
            step=10,
            interval=50,
            loop_policy="once",
            width=270,
            show_loop_controls=False,
            css_classes=["teach-player"],
        )
        self.player.param.watch(self._on_step, "value")
        self.w_toml = pn.widgets.FileDownload(
            callback=self._toml,
            filename="cbf_tune_teach.toml",
            label="Export run config (TOML)",
            width=250,
            css_classes=["teach-toml"],
        )
        self.status = pn.pane.HTML("", width=270, css_classes=["teach-status"])
        self.side = pn.pane.HTML("", width=380, css_classes=["teach-side"])
        self.figures = Figures(self.lesson)
        self.fig_pane = pn.pane.Bokeh(self._fig_layout())
        controls = pn.Column(
            pn.pane.HTML(
                "<h2 style='margin:4px 0'>Safe ES, live</h2>"
                "<div style='font-size:12px'>Move a slider, click the plane for a new "
                "start, toggle the filter, play the run.</div>",
                width=270,
            ),
            self.w_plant,
            *self.sliders.values(),
            self.w_filter,
            self.w_solver,
            self.w_reset,
            self.player,
            self.w_toml,
            self.status,
            width=280,
        )
        self.layout = pn.Row(controls, self.fig_pane, self.side)
        self._last_timing = ""
        self._draw()
        pn.state.onload(self._redraw_player)

    def _redraw_player(self) -> None:
        # Panel's player (1.9) first draws its value clamped to the input's default maximum,
        # 100, and redraws only when the value changes: change it once the page is loaded
        last = self.lesson.n_steps - 1
        self._set_quietly(self.player, value=max(last - 1, 0))
        self._set_quietly(self.player, value=last)

    # ----------------------------------------------------------------- helpers
    def _fig_layout(self):
        self.figures.plane.on_event(Tap, self._on_tap)
        return column(self.figures.png_button, self.figures.grid)

    def _filter_options(self) -> list[str]:
        # the closed form has one row: a plant with several safety metrics offers only the QP
        return ["closed form", "QP"] if self.lesson.plant.m == 1 else ["QP"]

    def _set_quietly(self, widget, **values) -> None:
        self._quiet = True
        try:
            widget.param.update(**values)
        finally:
            self._quiet = False

    def _draw(self, previous: Lesson | None = None) -> None:
        t = time.perf_counter()
        L = self.lesson
        with pn.io.hold():
            self.figures.draw(L, previous)
            self._set_quietly(self.player, end=L.n_steps - 1, value=L.n_steps - 1)
            self._show_step(L.n_steps - 1)
            self._status(draw_s=time.perf_counter() - t)

    def _show_step(self, i: int) -> None:
        L = self.lesson
        sv = step_view(L, min(int(i), L.n_steps - 1))
        self.figures.draw_step(L, sv)
        s = L.settings
        self.side.object = panel_html(sv, c=s.c, m_plus=s.m_plus, warmup=s.warmup_steps, a=s.a)

    def _status(self, *, draw_s: float = 0.0, error: str | None = None) -> None:
        L = self.lesson
        tm = L.timings
        if draw_s:
            cl = f"{tm['classical'] * 1e3:.0f} ms" if tm["classical"] else "reused"
            self._last_timing = (
                f"re-run {L.n_steps} steps: Safe ES {tm['safe'] * 1e3:.0f} ms, Classical ES {cl},"
                f" field {tm['field'] * 1e3:.0f} ms; update {draw_s * 1e3:.0f} ms"
            )
        lines = []
        for label, r, h in (
            ("Safe ES", L.safe, L.exact.h),
            ("Classical ES", L.classical, L.h_classical[: L.classical.n_steps]),
        ):
            lines.append(
                f"<b>{label}</b>: J {r.J[0]:.3g} → {r.J[-1]:.3g}, "
                f"min h(θ̂) {h.min():.3g}, end h(θ̂) {h[-1].min():.3g}"
            )
        err = "".join(f"<div style='color:#a60'>{html.escape(n)}</div>" for n in L.notes)
        if error:
            err += f"<div style='color:#b00'><b>not applied:</b> {html.escape(error)}</div>"
        self.status.object = (
            f"<div class='teach-status-inner' data-run='{id(L)}' style='font-size:12px'>"
            + "<br>".join(lines)
            + f"<br><span style='color:#555'>{self._last_timing}</span>{err}</div>"
        )

    def _rerun(self, **changes) -> bool:
        try:
            new = self.settings.replace(**changes)
            lesson = compute(new, previous=self.lesson)
        except CBFTuneError as exc:
            log.info("teaching page: %s", exc)
            self._status(error=str(exc))
            return False
        previous, self.settings, self.lesson = self.lesson, new, lesson
        self._draw(previous)
        return True

    # --------------------------------------------------------------- callbacks
    def _on_slider(self, event) -> None:
        if self._quiet or event.new is None:
            return
        name = next(k for k, w in self.sliders.items() if w is event.obj)
        value = int(event.new) if name in ("warmup_steps", "steps") else float(event.new)
        self._rerun(**{name: value})

    def _on_tap(self, event) -> None:
        self._rerun(theta0=(float(event.x), float(event.y)))

    def _on_filter(self, event) -> None:
        if not self._quiet:
            self._rerun(filter=_FILTER_KIND[event.new])

    def _on_solver(self, event) -> None:
        if not self._quiet and not self._rerun(solver=event.new):
            self._set_quietly(self.w_solver, value=self.settings.solver)

    def _on_step(self, event) -> None:
        if not self._quiet:
            self._show_step(event.new)

    def _on_plant(self, event) -> None:
        if self._quiet:
            return
        try:
            new = Settings.for_plant(
                event.new, steps=self.settings.steps, solver=self.settings.solver
            )
            lesson = compute(new)
        except CBFTuneError as exc:
            self._status(error=str(exc))
            self._set_quietly(self.w_plant, value=self.settings.plant)
            return
        self.settings, self.lesson = new, lesson
        for name, w in self.sliders.items():
            value = getattr(new, name)
            self._set_quietly(w, value=value)
        self._set_quietly(
            self.w_filter, options=self._filter_options(), value=_FILTER_LABEL[new.filter]
        )
        self.figures = Figures(lesson)
        self.fig_pane.object = self._fig_layout()
        self._draw()

    def _toml(self) -> io.StringIO:
        return io.StringIO(self.settings.to_toml())

"""The interactive teaching page: Panel widgets around the Bokeh figures of :mod:`.draw`.

One :class:`TeachPage` per browser session. Every control re-runs the lesson
(:func:`cbf_tune.teach.lesson.compute`) and redraws:

* sliders c, k, a, ω_f, M⁺, warm-up and steps (on release: ``value_throttled``);
* a click in the plane sets the start θ̂₀ (Bokeh ``Tap`` event); *default start* undoes it;
* the problem (quadratic, nonconvex, two_constraints): the same figures show the new
  plant (:meth:`~cbf_tune.teach.draw.Figures.set_plant`), so the browser document keeps a
  fixed set of models however often the problem changes, and every slider is set to the
  plant's value *and* to its released value, so the next release of any value re-runs;
* the filter toggle, closed form or QP, and the QP backend;
* play and pause: the browser moves the current-step marks itself at a stated speed
  (×1 = real time, 1/dt steps per second), from the path data it already holds, so play
  is smooth up to 12,000 steps; on pause (or at the end) the step slider takes the step
  and the server redraws the side panel (:func:`~cbf_tune.teach.step.step_view`), the
  dither trail and the arrows of that step. The step slider scrubs.

Exports: *PNG* downloads :func:`cbf_tune.teach.export.lesson_png` (the plane and h(t),
captioned with the parameters and the start); *TOML* downloads the Safe ES run config,
loadable by ``cbf-tune run --config`` and drawn again by ``cbf-tune teach --config``.

A setting the library rejects (a start outside the knob bounds, a run that leaves them) is
reported in the status line in the lesson's words and the page keeps the last good lesson.
"""

from __future__ import annotations

import html
import io
import json
import logging
import time

import panel as pn
import param
from bokeh.events import Tap

from ..errors import CBFTuneError
from ..filters import available_solvers
from .draw import PLANE_W, TIME_W, Figures
from .export import lesson_png
from .lesson import SLIDERS, TEACHING_PLANTS, Lesson, Settings, bound_check, compute
from .step import step_view
from .text import NARRATIVE, THEOREM, bound_html, panel_html
from .words import H_EXACT, H_MEASURED

__all__ = ["M_PLUS_OPTIONS", "PLAY_SPEEDS", "TeachPage"]

log = logging.getLogger(__name__)

#: M⁺ slider positions (the paper uses 1e4).
M_PLUS_OPTIONS = {"10": 1e1, "100": 1e2, "1e3": 1e3, "1e4": 1e4, "1e5": 1e5, "1e6": 1e6}
#: Play speeds, in multiples of real time (×1: one step per dt of the plant's clock).
PLAY_SPEEDS = {"×1 (real time)": 1.0, "×2": 2.0, "×5": 5.0, "×10": 10.0, "×0.5": 0.5}
_FILTER_LABEL = {"closed-form": "closed form", "qp": "QP"}
_FILTER_KIND = {v: k for k, v in _FILTER_LABEL.items()}
_W = 240
#: The panes whose text changes with every run have a fixed size: a pane that grows or
#: shrinks makes the browser lay out the whole page again, most of a redraw's time.
_FIXED = {"styles": {"overflow-y": "auto"}}

#: Play in the browser: advance the step with the page's clock, steps = speed·elapsed/dt,
#: and move the marks along the thinned paths it holds; pause writes the step back.
_PLAY_JS = """
const st = window.teachPlay = window.teachPlay || {running: false};
if (st.running) { st.running = false; return; }
const sp = src.safe_path.data, cp = src.classical_path.data;
const n = sp.step.length;
if (n === 0) return;
const last = sp.step[n - 1];
let first = slider.value >= last ? 0 : slider.value;
const speed = Number(speeds[speed_select.value]);
const dt = (sp.t[n - 1] - sp.t[0]) / Math.max(last - sp.step[0], 1);
for (const k of ['safe_trail', 'classical_trail', 'now_nominal', 'now_v', 'now_filtered']) {
  const d = {}; for (const c of Object.keys(src[k].data)) d[c] = []; src[k].data = d;
}
const find = (steps, i) => { let lo = 0, hi = steps.length - 1;
  while (lo < hi) { const m = (lo + hi + 1) >> 1; if (steps[m] <= i) lo = m; else hi = m - 1; }
  return lo; };
Object.assign(st, {running: true, first: first, speed: speed, dt: dt, t0: performance.now(),
                   step: first, elapsed: 0});
button.label = 'Pause';
const frame = (now) => {
  st.elapsed = (now - st.t0) / 1000;
  st.step = Math.min(last, first + Math.floor(st.elapsed * speed / dt));
  const k = find(sp.step, st.step), kc = find(cp.step, st.step);
  src.safe_now.data = {x: [sp.x[k]], y: [sp.y[k]]};
  src.classical_now.data = {x: [cp.x[kc]], y: [cp.y[kc]]};
  src.safe_now_theta.data = {x: [], y: []}; src.classical_now_theta.data = {x: [], y: []};
  for (const s of spans) s.location = sp.t[k];
  label.text = 'step ' + st.step + ' / ' + last;
  if (st.running && st.step < last) { requestAnimationFrame(frame); return; }
  st.running = false; button.label = 'Play';
  // the server redraws the side panel, trail and arrows when the step changes
  if (slider.value === st.step) slider.value = Math.max(st.step - 1, 0);
  slider.value = st.step;
};
requestAnimationFrame(frame);
"""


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
    layout : panel.FlexBox
        What the server shows.
    settings, lesson :
        The current ones.
    """

    def __init__(self, settings: Settings | None = None, *, lesson: Lesson | None = None) -> None:
        self.settings = settings or Settings.for_plant()
        self.lesson = lesson if lesson is not None else compute(self.settings)
        self._quiet = False  # True while the page sets widgets itself
        self._last_timing = ""
        self.figures = Figures(self.lesson)
        self.figures.plane.on_event(Tap, self._on_tap)
        controls = self._controls()
        self.side = pn.pane.HTML("", width=400, height=640, css_classes=["teach-side"], **_FIXED)
        self.theorem = pn.pane.Markdown(THEOREM, width=TIME_W, css_classes=["teach-theorem"])
        self.bound = pn.pane.HTML(
            "", width=TIME_W, height=64, css_classes=["teach-bound"], **_FIXED
        )
        figs = pn.Row(
            pn.pane.Bokeh(self.figures.plane),
            pn.Column(pn.pane.Bokeh(self.figures.hplot), self.bound, self.theorem,
                      pn.pane.Bokeh(self.figures.gjplot), pn.pane.Bokeh(self.figures.ghplot)),
            width=PLANE_W + TIME_W + 20, css_classes=["teach-figures"],
        )  # fmt: skip
        story = pn.pane.Markdown(NARRATIVE, width=560, css_classes=["teach-narrative"])
        self.layout = pn.FlexBox(
            controls, figs, self.side, story, flex_wrap="wrap", align_items="flex-start"
        )
        self._draw()

    # ----------------------------------------------------------------- widgets
    def _controls(self) -> pn.Column:
        s = self.settings
        plants = list(TEACHING_PLANTS) + ([s.plant] if s.plant not in TEACHING_PLANTS else [])
        self.w_plant = pn.widgets.Select(
            label="problem", options=plants, value=s.plant, css_classes=["teach-plant"], width=_W
        )
        self.w_plant.param.watch(self._on_plant, "value")
        self.sliders = {spec.name: self._slider(spec, getattr(s, spec.name)) for spec in SLIDERS}
        self.w_filter = pn.widgets.RadioButtonGroup(
            label="safety filter", options=self._filter_options(), value=_FILTER_LABEL[s.filter],
            css_classes=["teach-filter"], width=_W, color="primary",
        )  # fmt: skip
        self.w_filter.param.watch(self._on_filter, "value")
        self.w_solver = pn.widgets.Select(
            label="QP backend (qpsolvers)", value=s.solver, options=available_solvers(),
            width=_W, css_classes=["teach-solver"],
        )  # fmt: skip
        self.w_solver.param.watch(self._on_solver, "value")
        self.w_reset = pn.widgets.Button(
            label="default start", width=_W, css_classes=["teach-reset"]
        )
        self.w_reset.on_click(lambda _e: self._rerun(theta0=None))
        self.status = pn.pane.HTML("", width=_W, height=230, css_classes=["teach-status"], **_FIXED)
        return pn.Column(
            pn.pane.HTML(
                "<h2 style='margin:4px 0'>Safe ES, live</h2><div style='font-size:12px'>"
                "Move a slider, click the plane for a new start, toggle the filter, play the "
                "run. What it shows: below the plots.</div>", width=_W,
            ),
            self.w_plant, *self.sliders.values(), self.w_filter, self.w_solver, self.w_reset,
            *self._player(), *self._exports(), self.status, width=_W + 10,
        )  # fmt: skip

    def _slider(self, spec, value) -> pn.widgets.Widget:
        common = {"label": spec.label, "css_classes": [f"teach-slider-{spec.name}"], "width": _W}
        if spec.name == "m_plus":
            opts = dict(M_PLUS_OPTIONS)
            if value not in opts.values():
                opts[f"{value:g}"] = value
            w = pn.widgets.DiscreteSlider(options=opts, value=value, **common)
        else:
            cls = pn.widgets.IntSlider if spec.name in ("warmup_steps", "steps") else None
            cls = cls or pn.widgets.FloatSlider
            conv = int if cls is pn.widgets.IntSlider else float
            w = cls(start=conv(min(spec.start, value)), end=conv(max(spec.end, value)),
                    step=conv(spec.step), value=value, **common)  # fmt: skip
        w.param.watch(self._on_slider, "value_throttled")
        return w

    def _player(self) -> list:
        n = self.lesson.n_steps
        self.w_step = pn.widgets.IntSlider(
            label="step", start=0, end=n - 1, value=n - 1, width=_W, css_classes=["teach-step"]
        )
        self.w_step.param.watch(self._on_step, "value")
        self.w_speed = pn.widgets.Select(
            label="speed", options=list(PLAY_SPEEDS), value="×2", width=110,
            css_classes=["teach-speed"],
        )  # fmt: skip
        self.w_play = pn.widgets.Button(
            label="Play", width=110, color="success", css_classes=["teach-play"]
        )
        self.play_label = pn.pane.HTML(
            "", width=_W, height=24, css_classes=["teach-play-label"], **_FIXED
        )
        f = self.figures
        args = {"src": f.src, "slider": self.w_step, "speed_select": self.w_speed,
                "speeds": PLAY_SPEEDS, "spans": f.now_spans, "button": self.w_play,
                "label": self.play_label}  # fmt: skip
        self.w_play.js_on_click(args=args, code=_PLAY_JS)
        return [pn.Row(self.w_play, self.w_speed), self.w_step, self.play_label]

    def _exports(self) -> list:
        self.w_png = pn.widgets.FileDownload(
            callback=self._png, filename="cbf_tune_teach.png", width=_W,
            label="Export PNG (with the parameters)", css_classes=["teach-png"],
        )  # fmt: skip
        self.w_toml = pn.widgets.FileDownload(
            callback=self._toml, filename="cbf_tune_teach.toml",
            label="Export run config (TOML)", width=_W, css_classes=["teach-toml"],
        )  # fmt: skip
        return [self.w_png, self.w_toml]

    # ----------------------------------------------------------------- helpers
    def _filter_options(self) -> list[str]:
        # the closed form has one row: a plant with several safety metrics offers only the QP
        return ["closed form", "QP"] if self.lesson.plant.m == 1 else ["QP"]

    def _set_quietly(self, widget, **values) -> None:
        self._quiet = True
        try:
            widget.param.update(**values)
        finally:
            self._quiet = False

    def _set_released(self, w, value) -> None:
        """Set a slider's value and its released value, here and in the browser.

        Panel calls back on a release only when ``value_throttled`` changes, and never
        sends it to the browser: after a problem switch the browser's slider would still
        hold the value released before, and a release at that value would not re-run
        (issue 24). The browser's model is told the new released value as a release
        would tell the server (Bokeh's ``set_from_json``)."""
        inner = getattr(w, "_slider", None)  # a DiscreteSlider releases an index
        target, released = (inner, w.values.index(value)) if inner is not None else (w, value)
        with param.edit_constant(w):
            self._set_quietly(w, value=value, value_throttled=value)
        if inner is not None:
            with param.edit_constant(inner):
                self._set_quietly(inner, value=released, value_throttled=released)
        for model, _parent in list(target._models.values()):
            model.set_from_json("value_throttled", released)

    def _draw(self, previous: Lesson | None = None) -> None:
        t = time.perf_counter()
        L = self.lesson
        with pn.io.hold():
            self.figures.draw(L, previous)
            self._set_quietly(self.w_step, end=L.n_steps - 1, value=L.n_steps - 1)
            self._show_step(L.n_steps - 1)
            self.bound.object = bound_html(bound_check(L), L.settings)
            self._status(draw_s=time.perf_counter() - t)

    def _show_step(self, i: int) -> None:
        L = self.lesson
        sv = step_view(L, min(int(i), L.n_steps - 1))
        self.figures.draw_step(L, sv)
        s = L.settings
        self.side.object = panel_html(sv, c=s.c, m_plus=s.m_plus, warmup=s.warmup_steps, a=s.a)
        self.play_label.object = f"step {sv.step} / {L.n_steps - 1}"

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
            meas = f", min h {H_MEASURED} {r.h.min():.3g}"
            lines.append(
                f"<b>{label}</b>: J {r.J[0]:.3g} → {r.J[-1]:.3g}; min h {H_EXACT} {h.min():.3g}"
                f"{meas}, end h {H_EXACT} {h[-1].min():.3g}"
            )
        err = "".join(f"<div style='color:#a60'>{html.escape(n)}</div>" for n in L.notes)
        if error:
            err += f"<div style='color:#b00'><b>not applied:</b> {html.escape(error)}</div>"
        shown = json.dumps({**L.settings.params(), "steps": L.settings.steps,
                            "plant": L.settings.plant, "filter": L.settings.filter})  # fmt: skip
        self.status.object = (
            f"<div class='teach-status-inner' data-run='{id(L)}' "
            f"data-settings='{html.escape(shown)}' style='font-size:12px'>"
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
            # the released value too: a release at the value the slider last had before
            # the switch must re-run (Panel only calls back when value_throttled changes)
            self._set_released(w, value)
        self._set_quietly(
            self.w_filter, options=self._filter_options(), value=_FILTER_LABEL[new.filter]
        )
        with pn.io.hold():
            self.figures.set_plant(lesson)
            self._draw()

    def _toml(self) -> io.StringIO:
        return io.StringIO(self.settings.to_toml())

    def _png(self) -> io.BytesIO:
        return io.BytesIO(lesson_png(self.lesson))

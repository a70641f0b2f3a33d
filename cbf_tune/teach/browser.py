"""Drive the teaching page from Python: the server as a subprocess, and headless Chromium.

Used by the browser test (``tests/test_teach_page.py``) and the benchmark
(``comparisons/bench_teach.py``); also handy to screenshot the page for a document.

* :class:`PageServer` starts ``cbf-tune teach --serve PLANT --port 0 --no-open`` as a
  subprocess, reads the URL it prints, and stops it on :meth:`~PageServer.stop` or on
  leaving the ``with`` block, whatever happened inside.
* :func:`launch_chromium` launches Debian's ``/usr/bin/chromium`` through Playwright with
  the flags of a sandbox without network (Playwright never downloads a browser here).
* The JavaScript snippets read what the browser draws: each drawn thing is a named Bokeh
  ``ColumnDataSource`` (:mod:`cbf_tune.teach.draw`).
"""

from __future__ import annotations

import os
import queue
import re
import subprocess
import sys
import threading
from typing import Any

from ..signals import terminate

__all__ = [
    "CHROMIUM",
    "CHROMIUM_ARGS",
    "DATA_JS",
    "LAYOUT_JS",
    "MODEL_COUNT_JS",
    "READY_JS",
    "SET_SLIDER_JS",
    "TO_SCREEN_JS",
    "PageServer",
    "browser_missing",
    "launch_chromium",
    "source_data",
]

#: Debian's chromium (``apt-get install chromium``).
CHROMIUM = "/usr/bin/chromium"
#: Flags for a headless run on a machine without a display, GPU or network.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

#: True once Bokeh has rendered the page's first lesson.
READY_JS = """() => {
  if (!window.Bokeh || Bokeh.documents.length === 0) return false;
  const src = Bokeh.documents[0].get_model_by_name('safe_path');
  return src != null && src.data.x.length > 0;
}"""
#: The columns of a named ColumnDataSource, as the browser holds them.
DATA_JS = """(name) => {
  const src = Bokeh.documents[0].get_model_by_name(name);
  const out = {};
  for (const [k, v] of Object.entries(src.data)) out[k] = Array.from(v);
  return out;
}"""
#: Page coordinates of a data point of the plane, from Bokeh's own scales.
TO_SCREEN_JS = """([x, y]) => {
  const plane = Bokeh.documents[0].get_model_by_name('plane');
  const view = Bokeh.index.find_one(plane);
  const r = view.canvas_view.el.getBoundingClientRect();
  return [r.left + view.frame.x_scale.compute(x), r.top + view.frame.y_scale.compute(y)];
}"""


def browser_missing() -> str | None:
    """Why the page cannot be driven here (None if it can): Playwright or chromium missing."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "Playwright is not installed: pip install -e '.[browser]'"
    if not os.access(CHROMIUM, os.X_OK):
        return f"Debian's chromium is not installed ({CHROMIUM}): apt-get install -y chromium"
    return None


def launch_chromium(playwright: Any) -> Any:
    """A headless Chromium (``playwright.chromium.launch`` on :data:`CHROMIUM`)."""
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)


def source_data(page: Any, name: str) -> dict[str, list[float]]:
    """The data of the drawn source ``name`` in a Playwright page."""
    return page.evaluate(DATA_JS, name)


class PageServer:
    """``cbf-tune teach --serve PLANT`` in a subprocess, on a free loopback port.

    Parameters
    ----------
    plant : str
        The first lesson's plant.
    args : sequence of str
        More ``cbf-tune teach`` options (``--set c=5``, ``--steps 3000``).
    timeout : float
        Seconds to wait for the URL (the first start compiles the plant's CasADi graph).

    Attributes
    ----------
    url : str
        The page's address.
    lines : list of str
        Everything the server printed so far.
    """

    def __init__(self, plant: str = "quadratic", *args: str, timeout: float = 180.0) -> None:
        cmd = [sys.executable, "-m", "cbf_tune.cli", "teach", "--serve", plant,
               "--port", "0", "--no-open", *args]  # fmt: skip
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.lines: list[str] = []
        self._proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, bufsize=1
        )
        q: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._pump, args=(q,), daemon=True).start()
        try:
            self.url = self._wait_url(q, timeout)
        except BaseException:
            self.stop()
            raise

    def _pump(self, q: queue.Queue) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            self.lines.append(line)
            q.put(line)
        q.put(None)

    def _wait_url(self, q: queue.Queue, timeout: float) -> str:
        while True:
            try:
                line = q.get(timeout=timeout)
            except queue.Empty:
                raise TimeoutError(
                    f"the teaching page printed no URL in {timeout:g} s: {''.join(self.lines)}"
                ) from None
            if line is None:
                raise RuntimeError(f"the teaching page exited: {''.join(self.lines)}")
            m = re.search(r"serving the teaching page at (http://\S+)", line)
            if m:
                return m.group(1)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def stop(self) -> None:
        """Terminate the server (then kill it if it does not exit within 15 s)."""
        terminate(self._proc, timeout=15)

    def __enter__(self) -> PageServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


#: Set a Panel slider (found by its CSS class) as a release of the handle does: ``value``
#: and ``value_throttled`` (of a DiscreteSlider: the index of the option).
SET_SLIDER_JS = """([cls, value]) => {
  const doc = Bokeh.documents[0];
  const box = [...doc.all_models].find(m => m.css_classes != null && m.css_classes.includes(cls));
  // a DiscreteSlider is a column around a slider over the index of its options
  const w = 'value_throttled' in box ? box : box.children.find(c => 'value_throttled' in c);
  w.value = value;
  w.value_throttled = value;
}"""
#: How many models the browser document holds.
MODEL_COUNT_JS = "() => Bokeh.documents[0].all_models.size"
#: For every plot: the page rectangles of its canvas, its frame and each of its legends.
LAYOUT_JS = """() => {
  const out = [];
  for (const plot of [...Bokeh.documents[0].all_models].filter(m => m.type === 'Plot'
                                                              || m.frame_width !== undefined)) {
    const view = Bokeh.index.find_one(plot);
    if (view == null || view.frame == null) continue;
    const c = view.canvas_view.el.getBoundingClientRect();
    const f = view.frame.bbox;
    const frame = {left: c.left + f.left, top: c.top + f.top,
                   right: c.left + f.right, bottom: c.top + f.bottom};
    const legends = [];
    for (const r of [...plot.center, ...plot.above, ...plot.below, ...plot.left,
                     ...plot.right]) {
      if (r.type !== 'Legend') continue;
      const lv = view.views.find_one(r);
      if (lv == null || !r.visible) continue;
      const b = lv.bbox;
      legends.push({left: c.left + b.left, top: c.top + b.top, right: c.left + b.right,
                    bottom: c.top + b.bottom,
                    labels: r.items.filter(i => i.visible).map(i => i.label.value)});
    }
    out.push({name: plot.name, canvas: {left: c.left, top: c.top, right: c.right,
                                        bottom: c.bottom}, frame, legends});
  }
  return out;
}"""

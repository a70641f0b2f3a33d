"""Benchmark of the teaching page: the time from a slider change to the redraw.

Run: ``python comparisons/bench_teach.py`` (``--repeats N``, default 15; ``--no-browser``
for the server-side part only; ``--plants quadratic`` for one plant's cases).

Two measurements, each for a 2,000-step run (the page's default), for a change of c (only
Safe ES re-runs: Classical ES does not depend on c) and of k (both runs), on the quadratic
plant with the closed form, and on two_constraints with the QP (DAQP):

* **server**: in one process, the page's own slider callback (``TeachPage._on_slider``): both
  runs through ``cbf_tune.run``, the exact gradients, the vector field, the side panel
  and the update of every drawn source. No browser and no network.
* **browser** (needs ``.[browser]`` and Debian's chromium): ``cbf-tune teach --serve`` in a
  subprocess and the page in headless Chromium (Playwright). In the page, the slider's
  Bokeh model is set as a release of the slider sets it (``value`` and ``value_throttled``);
  the clock (``performance.now()``) stops at the second animation frame after the new path
  has arrived in the browser's data source, i.e. once the redraw has been painted. This is
  the whole loop a student waits for: websocket, server, the new data, Bokeh's render.

Each repeat alternates between two slider values, so every change really re-runs. The
table gives the median, min and max over the repeats of the wall time, and of the CPU time
the change cost (user + system; in process: ``time.process_time``; with the browser: the
server process and every chromium process, from ``/proc/PID/stat``, at the kernel's clock
tick of 10 ms), and the server's part of it. On a shared machine the wall time grows with
the load average (printed); the CPU time does not wait for a busy core and shows the work
itself. Target (issue 24): ≤ 0.5 s for the browser part, on a quiet machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from types import SimpleNamespace

from cbf_tune.teach import Settings

CASES = (
    ("quadratic", "closed-form", "c", (1.0, 2.0)),
    ("quadratic", "closed-form", "k", (0.03, 0.025)),
    ("two_constraints", "qp", "c", (1.0, 2.0)),
    ("two_constraints", "qp", "k", (0.02, 0.015)),
)
STEPS = 2000

#: In the page: set a slider's value, then wait until the safe path has new data and two
#: animation frames have passed (the first paints it). Returns milliseconds.
SLIDE_JS = """async ([cls, value]) => {
  const doc = Bokeh.documents[0];
  const src = doc.get_model_by_name('safe_path');
  const slider = [...doc.all_models].find(
      m => m.css_classes != null && m.css_classes.includes(cls));
  const before = src.data;
  const t0 = performance.now();
  slider.value = value;
  slider.value_throttled = value;
  await new Promise(resolve => {
    const check = () => (src.data !== before ? resolve() : requestAnimationFrame(check));
    check();
  });
  await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
  return performance.now() - t0;
}"""


def _stats(ms: list[float]) -> str:
    return f"{statistics.median(ms):5.0f} | {min(ms):5.0f} | {max(ms):5.0f}"


def _cpu_ms(pids: list[int]) -> float:
    """CPU time (user + system) of these processes so far [ms], from /proc/PID/stat."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat", encoding="ascii") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # a process that ended
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15)
    return 1e3 * total / tick


def _descendants(root: int) -> list[int]:
    """``root`` and every process below it (the browser's renderer, GPU, ... processes)."""
    parent: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat", encoding="ascii") as f:
                    parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(c for c, pp in parent.items() if pp == p)
    return out


#: plant, filter, slider, wall [ms], CPU [ms], of which the server's [ms]
Row = tuple[str, str, str, list[float], list[float], list[float]]


def bench_server(repeats: int) -> list[Row]:
    from cbf_tune.teach.page import TeachPage

    rows = []
    for plant, filt, name, values in CASES:
        page = TeachPage(Settings.for_plant(plant, steps=STEPS, filter=filt))
        widget = page.sliders[name]
        wall, cpu = [], []
        for i in range(repeats + 1):
            value = values[(i + 1) % 2]
            t0, c0 = time.perf_counter(), time.process_time()
            page._on_slider(SimpleNamespace(obj=widget, new=value))
            dt, dc = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
            assert getattr(page.settings, name) == value, page.status.object
            if i:  # the first change warms the caches (compiled graphs, solvers)
                wall.append(dt)
                cpu.append(dc)
        rows.append((plant, filt, name, wall, cpu, cpu))
    return rows


def bench_browser(repeats: int) -> list[Row]:
    from playwright.sync_api import sync_playwright

    from cbf_tune.teach.browser import READY_JS, PageServer, launch_chromium

    rows = []
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            for plant in dict.fromkeys(c[0] for c in CASES):
                with PageServer(plant, "--steps", str(STEPS)) as srv:
                    page = browser.new_page(viewport={"width": 1366, "height": 768})
                    page.goto(srv.url)
                    page.wait_for_function(READY_JS, timeout=120_000)
                    # the server and every chromium process (Playwright's driver is a child
                    # of this process; the browser's processes are below it)
                    server = [srv._proc.pid]
                    browser_procs = [
                        q for q in _descendants(os.getpid()) if q not in (os.getpid(), *server)
                    ]
                    for plant_, filt, name, values in CASES:
                        if plant_ != plant:
                            continue
                        wall, cpu, cpu_server = [], [], []
                        for i in range(repeats + 1):
                            value = values[(i + 1) % 2]
                            s0, b0 = _cpu_ms(server), _cpu_ms(browser_procs)
                            ms = page.evaluate(SLIDE_JS, [f"teach-slider-{name}", value])
                            if i:
                                wall.append(ms)
                                cpu_server.append(_cpu_ms(server) - s0)
                                cpu.append(cpu_server[-1] + _cpu_ms(browser_procs) - b0)
                        rows.append((plant, filt, name, wall, cpu, cpu_server))
                    page.close()
        finally:
            browser.close()
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--no-browser", action="store_true", help="only the server-side part")
    ap.add_argument("--plants", nargs="+", help="only these plants' cases (default: all)")
    args = ap.parse_args(argv)
    if args.plants:
        global CASES
        CASES = tuple(c for c in CASES if c[0] in args.plants)
    load0 = os.getloadavg()[0]
    parts = [("server (callback, in process)", bench_server(args.repeats))]
    if not args.no_browser:
        from cbf_tune.teach.browser import browser_missing

        why = browser_missing()
        if why:
            print(f"browser part skipped: {why}")
        else:
            parts.append(("browser (slider release → redraw painted)", bench_browser(args.repeats)))
    print(
        f"\nslider change → redraw, {STEPS}-step runs, {args.repeats} changes each; "
        f"{os.cpu_count()} cores, load average {load0:.1f} → {os.getloadavg()[0]:.1f}\n"
    )
    print(
        "| measured | plant | filter | slider | wall median ms | min | max "
        "| CPU median ms | min | max | of which server (median) |"
    )
    print("|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for label, rows in parts:
        for plant, filt, name, wall, cpu, srv in rows:
            print(
                f"| {label} | {plant} | {filt} | {name} | {_stats(wall)} | {_stats(cpu)} "
                f"| {statistics.median(srv):.0f} |"
            )


if __name__ == "__main__":
    main()

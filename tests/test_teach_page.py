"""The teaching page in a real headless browser: Debian's chromium driven by Playwright.

The test starts ``cbf-tune teach --serve quadratic --port 0 --no-open`` as a subprocess,
reads the URL it prints, and drives the page: moving the c slider changes the drawn path,
a click sets the start, the closed-form/QP toggle changes the side panel, the player plays
and scrubs, and both exports download (the TOML runs in ``cbf-tune run --config`` and gives
the path drawn on the page). Screenshots are saved under pytest's tmp_path and copied to
``test-artifacts/`` (gitignored). The server is killed on every path out of the fixture.

Skips (with the reason) when the teach extra, Playwright or /usr/bin/chromium is missing;
``.ci/run`` installs all three, so in CI this runs. Playwright never downloads a browser
here: it launches /usr/bin/chromium.
"""

from __future__ import annotations

import json
import re
import shutil
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("panel", reason="the teach extra is not installed: pip install -e '.[teach]'")
from cbf_tune.teach.browser import (
    LAYOUT_JS,
    MODEL_COUNT_JS,
    READY_JS,
    SET_SLIDER_JS,
    TO_SCREEN_JS,
    PageServer,
    browser_missing,
    launch_chromium,
    source_data,
)

if browser_missing():
    pytest.skip(browser_missing(), allow_module_level=True)
from playwright import sync_api

from cbf_tune.cli.main import main
from cbf_tune.runs.records import load_record

#: Slow tier (pytest -m integration, after the fast tier in .ci/run): a browser and a server.
pytestmark = pytest.mark.integration

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
SIZES = [(1366, 768), (1920, 1080)]  # a projector's, a lecture hall screen's
#: Generous wait for a shared 2-core machine (a re-run of 2,000 steps takes well under 1 s).
WAIT_MS = 60_000


@pytest.fixture(scope="module")
def server() -> Iterator[PageServer]:
    with PageServer("quadratic") as srv:  # stopped on every way out of the block
        yield srv


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    with sync_api.sync_playwright() as p:
        b = launch_chromium(p)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(params=[SIZES[1]], ids=lambda wh: f"{wh[0]}x{wh[1]}")
def size(request) -> tuple[int, int]:
    return request.param


@pytest.fixture
def page(server, browser, tmp_path, size) -> Iterator[object]:
    """A fresh session of the page, with its console errors and warnings and any request
    that leaves the machine."""
    width, height = size
    ctx = browser.new_context(viewport={"width": width, "height": height}, accept_downloads=True)
    pg = ctx.new_page()
    pg.problems = []
    pg.on(
        "console",
        lambda m: (
            pg.problems.append(f"{m.type}: {m.text}") if m.type in ("error", "warning") else None
        ),
    )
    pg.on("pageerror", lambda e: pg.problems.append(str(e)))
    pg.on(
        "request",
        lambda r: None if re.match(r"(https?|wss?)://(127\.0\.0\.1|localhost)[:/]", r.url)
        or r.url.startswith(("data:", "blob:")) else pg.problems.append(f"request {r.url}"),
    )  # fmt: skip
    try:
        pg.goto(server.url)
        pg.wait_for_function(READY_JS, timeout=WAIT_MS)
        yield pg
        assert pg.problems == [], pg.problems
        assert "Traceback" not in server.output, server.output
    finally:
        try:
            pg.screenshot(path=str(tmp_path / "last.png"), full_page=True)
        finally:
            ctx.close()


def _data(pg, name: str) -> dict[str, list[float]]:
    return source_data(pg, name)


def _wait_changed(pg, name: str, before: dict) -> dict:
    pg.wait_for_function(
        "([name, x0]) => { const d = Bokeh.documents[0].get_model_by_name(name).data;"
        " return d.x.length !== x0.length || d.x.some((v, i) => v !== x0[i]); }",
        arg=[name, before["x"]],
        timeout=WAIT_MS,
    )
    return _data(pg, name)


def _poll(pg, condition, timeout_ms: float = WAIT_MS) -> None:
    """Wait until ``condition()`` holds, checking every 100 ms of the page's clock."""
    waited = 0.0
    while not condition():
        assert waited < timeout_ms, "condition not met in time"
        pg.wait_for_timeout(100)
        waited += 100


def _panel(pg):
    return pg.locator(".teach-side .teach-panel")


def _keep(tmp_path: Path, pg, name: str, *, full_page: bool = True) -> Path:
    out = tmp_path / name
    pg.screenshot(path=str(out), full_page=full_page)
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copy(out, ARTIFACTS / name)
    return out


def test_c_slider_changes_the_drawn_path(page, tmp_path):
    before = _data(page, "safe_path")
    plane = page.locator(".bk-Canvas").first
    pixels_before = plane.screenshot()
    handle = page.locator(".teach-slider-c .noUi-handle")
    box = handle.bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 60, y, steps=6)  # drag to the right: a larger c
    page.mouse.up()
    after = _wait_changed(page, "safe_path", before)
    assert after["x"][0] == before["x"][0]  # same start, another path
    c = float(re.search(r"\(c = ([0-9.]+)\)", _panel(page).inner_text()).group(1))
    assert c > 1.0
    # the redraw shows it: the plane's pixels changed
    page.wait_for_timeout(300)  # let the frame after the data paint
    assert plane.screenshot() != pixels_before
    _keep(tmp_path, page, "teach_c_slider.png")


def test_click_sets_the_start(page):
    target = (-2.0, 2.5)  # safe (h = 0.354), inside the window and the knob bounds
    px, py = page.evaluate(TO_SCREEN_JS, list(target))
    before = _data(page, "start")
    page.mouse.click(px, py)
    start = _wait_changed(page, "start", before)
    # a click lands on a pixel: the start is the target to within 1 pixel of data
    span = 5.5 / 450  # window ≈ 5.5 knob units over a frame of ≥ 450 px
    assert abs(start["x"][0] - target[0]) < span and abs(start["y"][0] - target[1]) < span
    path = _data(page, "safe_path")
    assert (path["x"][0], path["y"][0]) == (start["x"][0], start["y"][0])


def test_filter_toggle_changes_the_panel(page):
    panel = _panel(page)
    assert panel.get_attribute("data-filter") == "closed-form"
    assert "Closed form" in panel.inner_text()
    page.locator(".teach-filter").get_by_role("button", name="QP").click()
    page.wait_for_selector('.teach-side .teach-panel[data-filter="qp:daqp"]', timeout=WAIT_MS)
    text = panel.inner_text()
    assert "CBF-QP (daqp)" in text and "active rows: h" in text and "Closed form" not in text
    assert panel.get_attribute("data-active-rows") == "0"  # the row binds at the last step
    page.locator(".teach-solver select").select_option("osqp")
    page.wait_for_selector('.teach-side .teach-panel[data-filter="qp:osqp"]', timeout=WAIT_MS)


def _settings(pg) -> dict:
    """The settings of the lesson the page last ran (the status line's data)."""
    return json.loads(pg.locator(".teach-status-inner").get_attribute("data-settings"))


def _run_id(pg) -> str:
    return pg.locator(".teach-status-inner").get_attribute("data-run")


def _set_slider(pg, name: str, value: float) -> None:
    """Release slider ``name`` at ``value`` and wait for the re-run it causes."""
    before = _run_id(pg)
    pg.evaluate(SET_SLIDER_JS, [f"teach-slider-{name}", value])
    _poll(pg, lambda: _run_id(pg) != before)


def _switch(pg, plant: str) -> None:
    before = _run_id(pg)
    pg.locator(".teach-plant select").select_option(plant)
    _poll(pg, lambda: _run_id(pg) != before and _settings(pg)["plant"] == plant)


def test_sliders_reach_the_run_after_problem_switches(page, tmp_path):
    """Issue 24, items 1 and 2: after switches a release at the value a slider had before
    them re-runs; every slider's value reaches the run; the document keeps its models."""
    models = page.evaluate(MODEL_COUNT_JS)
    _set_slider(page, "c", 3.4)
    assert _settings(page)["c"] == 3.4
    for plant in ("nonconvex", "two_constraints", "quadratic", "nonconvex", "quadratic"):
        _switch(page, plant)
        assert _settings(page)["c"] == 1.0  # the plant's own value after each switch
        if plant == "nonconvex":  # item 3: h below the drawn bound, and the page says so
            bound = page.locator(".teach-bound-inner").inner_text()
            assert re.search(r"below the drawn bound at 9\d % of the steps", bound), bound
    # the case: c = 3.40 again after the switches (Panel saw 3.40 released before)
    _set_slider(page, "c", 3.4)
    assert _settings(page)["c"] == 3.4
    for name, value, want in (("k", 0.025, 0.025), ("a", 0.06, 0.06), ("omega_f", 2.5, 2.5),
                              ("m_plus", 2, 1e3),  # the third option of M⁺: 1e3
                              ("warmup_steps", 200, 200), ("steps", 2100, 2100)):  # fmt: skip
        _set_slider(page, name, value)
        assert _settings(page)[name] == want, name
    assert _settings(page)["c"] == 3.4
    panel = _panel(page).inner_text()
    assert "(c = 3.4)" in panel and int(_panel(page).get_attribute("data-step")) == 2099
    # one set of figures serves every problem: the document does not grow
    assert page.evaluate(MODEL_COUNT_JS) == models
    assert page.evaluate("() => Bokeh.documents[0].get_model_by_name('plane') != null")
    with page.expect_download(timeout=WAIT_MS) as dl:
        page.locator(".teach-toml").get_by_role("button").click()
    cfg = tomllib.loads(Path(dl.value.path()).read_text(encoding="utf-8"))
    assert cfg["params"]["c"] == 3.4 and cfg["steps"] == 2100
    _keep(tmp_path, page, "teach_after_switches.png")


@pytest.mark.parametrize("size", SIZES, ids=lambda wh: f"{wh[0]}x{wh[1]}", indirect=True)
@pytest.mark.parametrize("plant", ["quadratic", "two_constraints"])
def test_page_fits_and_legends_cover_no_curve(page, tmp_path, size, plant):
    """Issue 24, items 4, 5 and 8: nothing off screen sideways, every plot inside the
    window, every legend outside its plot's frame and inside its canvas; the barrier of
    each row and the unsafe set have legend entries; axis units are words, not [1]."""
    if plant != "quadratic":
        _switch(page, plant)
    width, height = size
    assert page.evaluate("() => document.documentElement.scrollWidth") <= width
    plots = {p["name"]: p for p in page.evaluate(LAYOUT_JS)}
    assert set(plots) == {"plane", "hplot", "gjplot", "ghplot"}
    for name, p in plots.items():
        c, f = p["canvas"], p["frame"]
        assert c["left"] >= 0 and c["right"] <= width, name
        assert p["legends"], name
        for lg in p["legends"]:
            inside = lg["left"] >= c["left"] - 1 and lg["right"] <= c["right"] + 1
            assert inside and lg["top"] >= c["top"] - 1 and lg["bottom"] <= c["bottom"] + 1
            # 1 px: Bokeh places a side legend flush against the frame's edge
            apart = (lg["bottom"] <= f["top"] + 1 or lg["top"] >= f["bottom"] - 1
                     or lg["right"] <= f["left"] + 1 or lg["left"] >= f["right"] - 1)  # fmt: skip
            assert apart, (name, lg, f)
    # the plane and h(t) fit the first screen: a lecturer sees them without scrolling
    for name in ("plane", "hplot"):
        assert plots[name]["canvas"]["bottom"] <= height, name
    labels = [lab for lg in plots["plane"]["legends"] for lab in lg["labels"]]
    rows = ["barrier h = 0"] if plant == "quadratic" else ["barrier h₁ = 0", "barrier h₂ = 0"]
    assert all(r in labels for r in rows) and "unsafe set (some h < 0)" in labels
    axes = page.evaluate(
        "() => [...Bokeh.documents[0].all_models].filter(m => m.axis_label != null)"
        ".map(m => m.axis_label)"
    )
    assert axes and not any("[1]" in a for a in axes) and "θ₁ (dimensionless)" in axes
    _keep(tmp_path, page, f"teach_{plant}_{width}x{height}.png", full_page=False)


def test_unsafe_start_recovers_with_bound_and_caveat(page, tmp_path):
    """Issue 24, item 3: from an unsafe start h climbs back; beside the bound the page says
    Theorem 2 (typeset) with its O(a) and O(1/ω) terms, how this run stands against the
    bound and where the assumptions fail."""
    _set_slider(page, "steps", 6000)  # 60 s: time for h to climb back
    px, py = page.evaluate(TO_SCREEN_JS, [2.0, 2.0])  # quadratic: h(2, 2) = −2.12 < 0
    before = _run_id(page)
    page.mouse.click(px, py)
    _poll(page, lambda: _run_id(page) != before)
    h = _data(page, "time_h")
    # exact at θ̂: from −2.12 to within 0.1 of the barrier (−0.035 here, noise-free and
    # seeded), above the drawn bound (which it follows from below 0) at every step
    assert h["safe0"][0] < -2 and h["safe0"][-1] > -0.1
    ok = [s >= b for s, b in zip(h["safe0"], h["bound0"], strict=True) if b == b]
    assert ok and all(ok)
    theorem = page.locator(".teach-theorem")
    text = " ".join(theorem.locator("p").all_inner_texts())  # the pane's shadow DOM
    assert "Theorem 2" in text
    run = page.locator(".teach-bound-inner").inner_text()
    assert "From an unsafe start" in run and "stays above the drawn bound" in run
    assert "Where the assumptions fail" in text and "vanishing" in text
    # MathJax typeset the statement and its O(a), O(1/ω) terms (no raw $ left)
    assert theorem.locator("mjx-container").count() >= 4 and "$" not in text
    _keep(tmp_path, page, "teach_unsafe_start.png")


def test_a_diverging_run_is_explained_not_raised(page):
    """Issue 24, item 6: Classical ES leaving the knob bounds is said in the lesson's words."""
    _set_slider(page, "warmup_steps", 0)
    _set_slider(page, "k", 0.09)
    status = page.locator(".teach-status-inner").inner_text()
    assert "Classical ES stopped at step" in status and "left the knob range" in status
    assert "Error" not in status and "out_of_bounds" not in status


def test_the_same_words_for_h(page):
    """Issue 24, item 7: the status names min h exact at θ̂ and measured at θ."""
    status = page.locator(".teach-status-inner").inner_text()
    assert "min h exact at θ̂" in status and "min h measured at θ" in status
    hover = page.evaluate(
        "() => [...Bokeh.documents[0].all_models].filter(m => m.type === 'HoverTool')"
        ".flatMap(m => m.tooltips.map(t => t[0]))"
    )
    assert "h0 exact at θ̂" in hover and "h0 measured at θ" in hover and "step" in hover


def test_qp_rows_are_explained(page):
    """Issue 24, item 8: the QP panel says what ĝⱼ and r̂ⱼ are."""
    page.locator(".teach-filter").get_by_role("button", name="QP").click()
    page.wait_for_selector('.teach-side .teach-panel[data-filter="qp:daqp"]', timeout=WAIT_MS)
    text = _panel(page).inner_text()
    assert "ĝⱼ = G_h,j/‖G_h,j‖" in text and "r̂ⱼ = (G_JᵀG_h,j − c·η_h,j)/‖G_h,j‖" in text


def test_play_at_the_stated_speed_pause_scrub(page):
    """Issue 24, item 8: play advances steps with the page's clock at the chosen speed
    (×1 = real time, 1/dt steps per second) however slowly frames come; pause hands the
    step to the server, which redraws the side panel; the slider scrubs."""
    panel = _panel(page)
    assert int(panel.get_attribute("data-step")) == 1999
    step = page.locator(".teach-step")
    _set_slider_js = SET_SLIDER_JS.replace("'value_throttled' in m", "'value' in m")
    page.evaluate(_set_slider_js, ["teach-step", 400])
    page.wait_for_selector('.teach-side .teach-panel[data-step="400"]', timeout=WAIT_MS)
    now, path = _data(page, "safe_now"), _data(page, "safe_path")
    assert (now["x"][0], now["y"][0]) == (path["x"][400], path["y"][400])
    page.locator(".teach-speed select").select_option("×1 (real time)")
    page.locator(".teach-play").get_by_role("button").click()
    _poll(page, lambda: page.evaluate("() => window.teachPlay.elapsed") > 1.5)
    page.locator(".teach-play").get_by_role("button").click()  # pause
    st = page.evaluate("() => window.teachPlay")
    assert st["first"] == 400 and st["speed"] == 1.0 and st["dt"] == pytest.approx(0.01)
    # steps = floor(elapsed·speed/dt) at the last frame: within one step of real time
    assert abs((st["step"] - 400) - st["elapsed"] / 0.01) <= 1 + 0.05 * st["elapsed"] / 0.01
    page.wait_for_selector(f'.teach-side .teach-panel[data-step="{st["step"]}"]', timeout=WAIT_MS)
    assert step.is_visible()


def test_exports(page, tmp_path):
    """The PNG names the parameters and the start; ``cbf-tune teach --config`` of the
    exported TOML draws the same PNG, byte for byte; ``cbf-tune run`` of it the same path."""
    px, py = page.evaluate(TO_SCREEN_JS, [-2.0, 2.5])
    before = _run_id(page)
    page.mouse.click(px, py)
    _poll(page, lambda: _run_id(page) != before)
    with page.expect_download(timeout=WAIT_MS) as dl:
        page.locator(".teach-png").get_by_role("button").click()
    png = tmp_path / "page.png"
    dl.value.save_as(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copy(png, ARTIFACTS / "teach_export.png")
    with page.expect_download(timeout=WAIT_MS) as dl:
        page.locator(".teach-toml").get_by_role("button").click()
    toml = tmp_path / "teach.toml"
    dl.value.save_as(toml)
    cfg = tomllib.loads(toml.read_text(encoding="utf-8"))
    assert cfg["plant"] == "quadratic" and cfg["steps"] == 2000 and "theta0" in cfg
    again = tmp_path / "again.png"
    assert main(["teach", "--config", str(toml), "--out", str(again)]) == 0
    assert again.read_bytes() == png.read_bytes()
    out = tmp_path / "run"
    assert main(["run", "--config", str(toml), "--out", str(out), "--quiet"]) == 0
    rec = load_record(out / "record.nc")
    path = _data(page, "safe_path")
    np.testing.assert_array_equal(rec.theta_hat[:, 0, 0], path["x"])  # the page's path, bit for bit
    np.testing.assert_array_equal(rec.theta_hat[:, 0, 1], path["y"])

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

import re
import shutil
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("panel", reason="the teach extra is not installed: pip install -e '.[teach]'")
from cbf_tune.teach.browser import (
    READY_JS,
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


@pytest.fixture
def page(server, browser, tmp_path) -> Iterator[object]:
    """A fresh session of the page, with its console errors and non-loopback requests."""
    ctx = browser.new_context(viewport={"width": 1960, "height": 1100}, accept_downloads=True)
    pg = ctx.new_page()
    pg.problems = []
    pg.on("console", lambda m: pg.problems.append(m.text) if m.type == "error" else None)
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


def _keep(tmp_path: Path, pg, name: str) -> Path:
    out = tmp_path / name
    pg.screenshot(path=str(out), full_page=True)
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


def test_play_pause_scrub(page):
    panel = _panel(page)
    last = int(panel.get_attribute("data-step"))
    assert last == 1999
    player = page.locator(".teach-player")
    player.locator("input[type=range]").evaluate(
        "(el) => { el.value = '400'; el.dispatchEvent(new Event('change')); }"
    )
    page.wait_for_selector('.teach-side .teach-panel[data-step="400"]', timeout=WAIT_MS)
    now = _data(page, "safe_now")
    path = _data(page, "safe_path")
    assert (now["x"][0], now["y"][0]) == (path["x"][400], path["y"][400])
    player.locator("button.play").click()
    _poll(page, lambda: int(panel.get_attribute("data-step")) > 400)
    player.locator("button.pause").click()
    page.wait_for_timeout(500)
    paused = panel.get_attribute("data-step")
    page.wait_for_timeout(500)
    assert panel.get_attribute("data-step") == paused


def test_exports(page, tmp_path):
    with page.expect_download(timeout=WAIT_MS) as dl:
        page.locator(".teach-png").get_by_role("button").click()
    png = tmp_path / dl.value.suggested_filename
    dl.value.save_as(png)
    head = png.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    assert width > 1000 and height > 500  # the four plots of the grid, not one
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copy(png, ARTIFACTS / "teach_export.png")

    with page.expect_download(timeout=WAIT_MS) as dl:
        page.locator(".teach-toml").get_by_role("button").click()
    toml = tmp_path / "teach.toml"
    dl.value.save_as(toml)
    cfg = tomllib.loads(toml.read_text(encoding="utf-8"))
    assert cfg["plant"] == "quadratic" and cfg["steps"] == 2000
    out = tmp_path / "run"
    assert main(["run", "--config", str(toml), "--out", str(out), "--quiet"]) == 0
    rec = load_record(out / "record.nc")
    path = _data(page, "safe_path")
    np.testing.assert_array_equal(rec.theta_hat[:, 0, 0], path["x"])  # the page's path, bit for bit
    np.testing.assert_array_equal(rec.theta_hat[:, 0, 1], path["y"])
    _keep(tmp_path, page, "teach_page.png")

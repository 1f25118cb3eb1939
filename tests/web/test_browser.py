"""The viewer page in a real browser: headless Debian Chromium with software WebGL."""

from __future__ import annotations

import base64
import re
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zstandard
from browser import (
    ARGS,
    CHROMIUM,
    SCENE_CLIP,
    VIEWPORT,
    close_notifications,
    color_share,
    drawn_share,
    scene_pixels,
    set_slider,
    slider_input,
    wait_for,
)
from playwright.sync_api import Browser, Page, sync_playwright
from viewer_fixtures import make_result

from web.app import ViewerApp
from web.scene import OBJECT_COLOR, SceneModel

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def result():
    return make_result()


@pytest.fixture(scope="module")
def app(result) -> Iterator[ViewerApp]:
    a = ViewerApp(port=8950, result=result)
    yield a
    a.stop()


def open_page(browser: Browser, url: str) -> Page:
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(url)
    page.wait_for_selector("canvas", timeout=30000)
    page.get_by_text("Checks: FAILED").wait_for(timeout=30000)
    page.wait_for_timeout(1500)  # first frames of the software renderer
    close_notifications(page)
    return page


@pytest.fixture(scope="module")
def page(browser, app) -> Iterator[Page]:
    p = open_page(browser, app.url)
    yield p
    p.close()


def session_of(app: ViewerApp, n: int = 1):
    wait_for(lambda: len(app.sessions) >= n, what="client session")
    return list(app.sessions.values())[n - 1]


def test_scene_is_drawn_not_blank(page, tmp_path_factory):
    png = page.screenshot(clip=SCENE_CLIP)
    (tmp_path_factory.mktemp("shots") / "scene.png").write_bytes(png)
    img = scene_pixels(png)
    share = drawn_share(img)
    # Edges, the disk, arrows and fingers: about 1 % of the viewport (blank: 0).
    assert share > 0.006, f"only {share:.4f} of the scene's pixels are drawn"
    # The disk itself (object blue) is visible, viewed from +z as a circle.
    assert color_share(img, OBJECT_COLOR) > 0.003


def test_scene_has_labelled_edges(app):
    # Labels are drawn inside the WebGL canvas (not DOM text): check the tab's scene nodes.
    drawer = session_of(app).drawer
    assert drawer.handles["/labels/e0"].text == "e0"
    assert drawer.handles["/labels/e1"].text == "e1"
    assert drawer.handles["/fingers/H0/label"].text == "H0"


def test_gui_shows_report_and_plots(page):
    text = page.inner_text("body")
    assert "disk_two_fingers" in text
    assert "Solve_Succeeded" in text and "123" in text
    assert "dynamics_residual" in text and "friction_cone" in text
    assert "PASS" in text and "FAIL" in text
    for title in ("Finger normal forces", "Environment normal forces", "actual vs suggested x"):
        assert title in text
    # Three uPlot charts are drawn, each with a non-empty canvas.
    wait_for(lambda: page.locator(".uplot canvas").count() >= 3, what="uPlot canvases")
    legends = page.inner_text(".uplot >> nth=0")
    assert "H0-O" in legends and "H1-O" in legends


def test_slider_moves_the_object(page, app, result):
    session = session_of(app)
    model = SceneModel.from_result(result)
    set_slider(page, "Time [s]", 0)
    wait_for(lambda: abs(session.slider.value) < 1e-9, what="slider at 0")
    page.wait_for_timeout(800)
    before = scene_pixels(page.screenshot(clip=SCENE_CLIP))
    pose0 = session.drawer.handles["/objects/O"].position.copy()
    set_slider(page, "Time [s]", 6)
    wait_for(lambda: abs(session.slider.value - 6) < 1e-6, what="slider at 6")
    page.wait_for_timeout(800)
    after = scene_pixels(page.screenshot(clip=SCENE_CLIP))
    pose6 = session.drawer.handles["/objects/O"].position
    expect = model.frame_at(6.0).nodes()["/objects/O"].position
    np.testing.assert_allclose(pose6, expect, atol=1e-6)
    assert np.linalg.norm(pose6[:2] - pose0[:2]) > 0.1
    changed = np.mean(np.any(np.abs(before - after) > 30, axis=2))
    assert changed > 0.003, f"only {changed:.4f} of the pixels changed"

    # The object blue moved: its centroid in the screenshot shifted right (x grows with t).
    def centroid_x(img: np.ndarray) -> float:
        mask = np.all(np.abs(img - np.asarray(OBJECT_COLOR)) < 40, axis=2)
        return float(np.nonzero(mask)[1].mean())

    assert centroid_x(after) > centroid_x(before) + 20
    assert slider_input(page, "Time [s]").input_value() == "6"


def test_a_time_typed_beyond_the_plan_is_held_to_it(page, app, result):
    """At 5 s of a plan's [0, T] the box had read 5 and the scene stood at T."""
    session = session_of(app)
    T = result.trajectory.t[-1]
    set_slider(page, "Time [s]", 10 * T)
    wait_for(lambda: abs(session.slider.value - T) < 1e-9, what="slider held at T")
    wait_for(lambda: float(slider_input(page, "Time [s]").input_value()) == pytest.approx(T))
    set_slider(page, "Time [s]", -1)
    wait_for(lambda: abs(session.slider.value) < 1e-9, what="slider held at 0")


def test_play_advances_and_marks_the_plots(page, app):
    session = session_of(app)
    set_slider(page, "Time [s]", 0)
    wait_for(lambda: session.slider.value < 1e-9, what="slider at 0")
    page.get_by_role("button", name="Play").click()
    wait_for(lambda: session.slider.value > 0.5, what="playback to advance")
    page.get_by_role("button", name="Pause").click()
    t = float(session.slider.value)
    page.wait_for_timeout(500)
    assert session.slider.value == pytest.approx(t, abs=0.06)  # paused
    # The time marker of each chart in the page sits at the current time.
    t = float(session.slider.value)

    def marker_times() -> list[float]:
        return page.evaluate(
            """() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(({chart}) => {
                 const x = chart.data[0], m = chart.data[chart.data.length - 1];
                 let i = 0; for (let j = 0; j < m.length; j++) if (m[j] > m[i]) i = j;
                 return x[i]; })"""
        )

    wait_for(lambda: len(marker_times()) >= 3, what="charts in the page")
    wait_for(
        lambda: all(abs(m - t) < 1e-6 for m in marker_times()),
        what=f"markers at t={t}: {marker_times()}",
    )


def test_tabs_have_their_own_playback(browser, app, page):
    first = session_of(app)
    set_slider(page, "Time [s]", 2)
    wait_for(lambda: abs(first.slider.value - 2) < 1e-6, what="first tab at 2")
    other = open_page(browser, app.url)
    try:
        second = session_of(app, 2)
        set_slider(other, "Time [s]", 7)
        wait_for(lambda: abs(second.slider.value - 7) < 1e-6, what="second tab at 7")
        time.sleep(0.3)
        assert first.slider.value == pytest.approx(2)
        assert slider_input(page, "Time [s]").input_value() == "2"
    finally:
        other.close()


def test_a_tab_closed_while_playing_stops_its_session(browser, app, page):
    other = open_page(browser, app.url)
    try:
        second = session_of(app, 2)
        start = float(second.slider.value)
        second.toggle_play()  # its playback thread now writes to the scene every frame
        wait_for(lambda: second.slider.value != start, what="second tab playing")
    finally:
        other.close()
    wait_for(second.closed.is_set, what="closed tab's session closed")
    second._player.join(timeout=5.0)
    assert not second._player.is_alive()  # no more writes to the departed tab's scene
    assert second not in app.sessions.values()
    assert session_of(app).closed.is_set() is False  # the first tab is untouched


def _downloaded(page: Page, button: str, filename: str) -> bytes:
    """Click an Export button, then the link of the file viser offers in its notification."""
    if not page.get_by_role("button", name=button).is_visible():
        page.get_by_text("Export", exact=True).click()  # the folder starts collapsed
    page.get_by_role("button", name=button).click()
    link = page.locator(f'a[download="{filename}"]')
    link.wait_for(timeout=60000)  # recording the plan takes a few seconds
    with page.expect_download(timeout=30000) as info:
        link.click()
    download = info.value
    assert download.suggested_filename == filename
    data = Path(download.path()).read_bytes()
    link.evaluate("a => a.closest('.mantine-Notification-root')?.remove()")
    return data


def _recording(blob: bytes) -> dict:
    """Decode a ``.viser`` recording: [u64 size][zstd([u64 n][msgpack n bytes][buffers])]."""
    size = int.from_bytes(blob[:8], "little")
    inner = zstandard.ZstdDecompressor().decompress(blob[8:], max_output_size=size)
    n = int.from_bytes(inner[:8], "little")
    return msgspec.msgpack.decode(inner[8 : 8 + n])


def _node_names(rec: dict) -> set[str]:
    return {m[1]["name"] for m in rec["messages"] if isinstance(m[1].get("name"), str)}


def test_download_html_and_viser_buttons(page, result):
    html = _downloaded(page, "Download HTML", "disk_two_fingers.html").decode()
    assert html.lstrip().lower().startswith("<!doctype html")
    m = re.search(r'window\.__VISER_EMBED_DATA__="([A-Za-z0-9+/=]+)"', html)
    assert m, "the HTML carries no embedded recording"
    from_html = _recording(base64.b64decode(m.group(1)))

    blob = _downloaded(page, "Download .viser", "disk_two_fingers.viser")
    from_viser = _recording(blob)
    for rec in (from_html, from_viser):
        # The whole plan is recorded (T = 8 s at speed 1) with its scene nodes.
        assert rec["durationSeconds"] == pytest.approx(result.trajectory.t[-1], rel=0.05)
        names = _node_names(rec)
        assert {"/plan/edges/e0", "/plan/edges/e1", "/plan/objects/O"} <= names, names
        assert len(rec["messages"]) > 100  # frames of the playback, not just the first one

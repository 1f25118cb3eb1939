"""Headless Debian Chromium driven by Playwright (never downloads a browser)."""

from __future__ import annotations

import contextlib
import io
import shutil
import time

import numpy as np
from PIL import Image

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--no-first-run",
    "--disable-component-update",
    "--disable-sync",
]
VIEWPORT = {"width": 1400, "height": 900}
# The 3D viewport left of viser's GUI panel.
SCENE_CLIP = {"x": 0, "y": 150, "width": 950, "height": 750}


def have_chromium() -> bool:
    return shutil.which(CHROMIUM) is not None


def scene_pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def drawn_share(img: np.ndarray) -> float:
    """Share of pixels that are clearly drawn: saturated colours or dark strokes (the white
    background and the light grey grid do not count)."""
    sat = img.max(axis=2) - img.min(axis=2)
    dark = img.max(axis=2) < 110
    return float(np.mean((sat > 60) | dark))


def color_share(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 40) -> float:
    return float(np.mean(np.all(np.abs(img - np.asarray(rgb)) < tol, axis=2)))


def close_notifications(page) -> None:  # noqa: ANN001
    """Dismiss viser's 'software WebGL' toast, which covers the scene's top-left corner."""
    for btn in page.locator(".mantine-Notification-closeButton").all():
        with contextlib.suppress(Exception):  # gone already
            btn.click(timeout=1000)


def slider_input(page, label: str):  # noqa: ANN001, ANN201
    """The numeric text box next to a viser slider."""
    lab = page.locator("label", has_text=label).first
    return (
        lab.locator("xpath=ancestor::div[.//input[@type='text']][1]")
        .locator("input[type='text']")
        .first
    )


def set_slider(page, label: str, value: float) -> None:  # noqa: ANN001
    """Type ``value`` into the slider's text box and commit it with Enter. ``fill`` focuses
    the box and replaces its text without a click: a click waits for the element to be
    "stable" over two animation frames, which a software-rendered page under load (a solve
    beside the browser tests) did not give within Playwright's 30 s once."""
    box = slider_input(page, label)
    box.fill(f"{value:g}")
    box.press("Enter")


def wait_for(pred, timeout: float = 15.0, what: str = "condition") -> None:  # noqa: ANN001
    """Poll ``pred`` every 0.1 s until it holds; fail naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def open_job(page, job_id: str) -> None:  # noqa: ANN001
    """Type a job id into the viewer's "Job id" box and press "Show job"."""
    box = (
        page.locator("label", has_text="Job id")
        .first.locator("xpath=ancestor::div[.//input][1]")
        .locator("input")
        .first
    )
    box.fill(job_id)
    box.press("Enter")
    page.get_by_role("button", name="Show job").click()

"""The viewer against the real stack (redis-server, Celery worker, uvicorn; see conftest.py):
a job started through the API is shown while it runs, the page receives iterate snapshots
before the job ends, then plays back the final plan."""

from __future__ import annotations

import re
import sys
import time
from datetime import datetime
from pathlib import Path

import pytest
from playwright.sync_api import sync_playwright

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "web"))
from browser import (
    ARGS,
    CHROMIUM,
    SCENE_CLIP,
    VIEWPORT,
    color_share,
    drawn_share,
    open_job,
    scene_pixels,
)  # noqa: E402

from web.app import ViewerApp  # noqa: E402
from web.client import ApiClient  # noqa: E402
from web.scene import OBJECT_COLOR  # noqa: E402

pytestmark = pytest.mark.timeout(240)

FLOOR = {"name": "floor", "a": [-0.45, 0.0], "b": [0.5, 0.0]}  # bundled: -0.4 .. 0.4


def _snapshots(text: str) -> int:
    m = re.search(r"snapshots received: (\d+)", text)
    return int(m.group(1)) if m else 0


def test_live_job_streams_snapshots_then_plays_back(stack, api):
    viewer = ViewerApp(port=8960, api=ApiClient(stack.url))
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = b.new_page(viewport=VIEWPORT)
            page.goto(viewer.url)
            page.get_by_text("Show job").wait_for(timeout=30000)
            # A finer horizon than the bundled one keeps the solve running for a while (N = 40
            # took 0.9 s on an Intel Xeon: the job ended as the page began to follow it); a
            # longer floor than the bundled one: live snapshots must be drawn with the job's
            # own geometry (from the API), not the bundled scenario's.
            r = api.post(
                "/v1/plans",
                json={
                    "scenario": "disk_push_small",
                    "overrides": {
                        "horizon.N": 100,
                        "solver.iterate_every": 5,
                        "environment.segments": [FLOOR],
                    },
                },
            )
            assert r.status_code == 202, r.text
            job = r.json()["id"]
            open_job(page, job)

            # Snapshots arrive in the page while the job is still running.
            session = None
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and _snapshots(page.inner_text("body")) < 1:
                time.sleep(0.1)
            text = page.inner_text("body")
            assert _snapshots(text) >= 1, "no snapshot reached the page"
            assert f"job {job}" in text.replace("`", "") and "iteration" in text
            session = next(iter(viewer.sessions.values()))
            assert session.curve.points, "no iteration events reached the live panel"
            deadline = time.monotonic() + 30
            while not session.plot_handles and time.monotonic() < deadline:
                time.sleep(0.05)  # the first snapshot's charts
            charts = list(session.plot_handles)
            live = session.live_scenario
            assert live is not None and [e.name for e in live.edges()] == ["floor"]
            assert (tuple(live.edges()[0].a), tuple(live.edges()[0].b)) == (
                tuple(FLOOR["a"]),
                tuple(FLOOR["b"]),
            )

            # Then the final plan: report, checks and playback.
            page.get_by_text("Checks: all passed").wait_for(timeout=150000)
            assert "disk_push_small" in page.inner_text("body")
            assert api.get(f"/v1/plans/{job}").json()["state"] == "succeeded"
            assert session.result is not None and session.result.report.success
            # The first snapshot was received before the job finished (wall clock).
            status = api.get(f"/v1/plans/{job}").json()
            finished = datetime.fromisoformat(status["finished_at"]).timestamp()
            assert session.first_snapshot_at is not None
            assert session.first_snapshot_at < finished - 0.2, (session.first_snapshot_at, finished)
            assert session.snapshots >= 2
            # later snapshots and the final plan filled the same charts, not new ones (every
            # chart removed and made again had flickered, squeezed to a column)
            assert charts and session.plot_handles == charts
            # The infeasibility chart's y ticks: one distinct label each (uPlot's log axis
            # had labelled every tick below 1e-3 "0").
            ticks = page.evaluate(
                """() => Object.values(window.__viserTestpoints?.uplots ?? {})
                     .map(({chart}) => chart)
                     .filter((c) => String(c.series[1]?.label).endsWith("inf_pr"))
                     .map((c) => ({values: c.axes[1]._values, y: c.data[1]}))"""
            )
            assert len(ticks) == 1, ticks
            labels, ys = ticks[0]["values"], ticks[0]["y"]
            assert len(labels) >= 2 and len(set(labels)) == len(labels), labels
            assert min(ys) < -3, ys  # the solve drove inf_pr below 1e-3
            page.wait_for_timeout(1500)
            png = page.screenshot(clip=SCENE_CLIP)
            (stack.tmp / "viewer_live.png").write_bytes(png)
            img = scene_pixels(png)
            # The small disk (r = 5 cm) on a long floor: a few hundred pixels of object blue.
            assert color_share(img, OBJECT_COLOR) > 1e-4, "the disk is not drawn"
            assert drawn_share(img) > 0.002
            b.close()
    finally:
        viewer.stop()

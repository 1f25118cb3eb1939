"""The viewer's job picker against the real stack (redis-server, Celery worker, uvicorn; see
conftest.py), in headless Chromium: the "Recent" dropdown lists the API's jobs, "Refresh list"
brings in a job submitted after the page opened, and choosing a job in the dropdown shows it."""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Page, sync_playwright

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "web"))
from browser import ARGS, CHROMIUM, VIEWPORT, close_notifications, open_job, wait_for  # noqa: E402

from web.app import ViewerApp  # noqa: E402
from web.client import ApiClient  # noqa: E402
from worker.cli.service_cmds import free_port  # noqa: E402

pytestmark = pytest.mark.timeout(180)

TINY = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10}}
# how the dropdown names a TINY job: its overrides tell it from the bundled scenario's jobs
TINY_LABEL = "disk_push_small (horizon.N=10)"


def _submit(api, body: dict) -> str:
    r = api.post("/v1/plans", json=body)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _dropdown(page: Page):  # noqa: ANN202
    """The input of viser's "Recent" dropdown (a Mantine Select)."""
    return (
        page.locator("label", has_text="Recent")
        .first.locator("xpath=ancestor::div[.//input][1]")
        .locator("input")
        .first
    )


def _options(page: Page) -> list[str]:
    """Open the dropdown and read its options as the browser shows them."""
    _dropdown(page).click()
    opts = page.get_by_role("option")
    opts.first.wait_for(timeout=10000)
    texts = [t.strip() for t in opts.all_inner_texts()]
    page.keyboard.press("Escape")
    return texts


@contextlib.contextmanager
def viewer_tab(stack, client=None) -> Iterator[tuple[Page, object]]:  # noqa: ANN001
    """A viewer on the stack's API (through ``client``, an ApiClient; default a plain one),
    one headless Chromium tab on it: (the page, its session)."""
    viewer = ViewerApp(port=free_port(), api=client or ApiClient(stack.url))
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = b.new_page(viewport=VIEWPORT)
            page.goto(viewer.url)
            page.get_by_text("Refresh list").wait_for(timeout=30000)
            close_notifications(page)
            wait_for(lambda: len(viewer.sessions) == 1, 10, "the tab's session")
            yield page, next(iter(viewer.sessions.values()))
            b.close()
    finally:
        viewer.stop()


def test_refresh_list_and_pick_a_job_from_the_dropdown(stack, api, until):
    first = _submit(api, TINY)
    until(api, first, {"succeeded"}, 90)
    with viewer_tab(stack) as (page, session):
        # Listed on connect, newest first, with the scenario and the state, after a
        # placeholder: the dropdown's value rests on it, so that even the only job listed
        # can be chosen (choosing fires only when the value changes).
        options = _options(page)
        assert options[:2] == ["(choose a job)", f"{first} | {TINY_LABEL} | succeeded"]
        assert session.job_dropdown.value == "(choose a job)"

        # Nothing to export yet: the viewer says so instead of failing.
        page.get_by_text("Export", exact=True).click()
        page.get_by_role("button", name="Download HTML").click()
        page.get_by_text("No finished plan to export.").wait_for(timeout=10000)

        # A job submitted after the page opened appears on "Refresh list" only.
        second = _submit(api, TINY)
        assert not any(o.startswith(second) for o in _options(page))
        page.get_by_role("button", name="Refresh list").click()
        wait_for(lambda: session.job_dropdown.options[1].startswith(second), 10, "new list")
        options = _options(page)
        assert options[0] == "(choose a job)"
        assert options[1].startswith(f"{second} | {TINY_LABEL} | ")
        assert options[2] == f"{first} | {TINY_LABEL} | succeeded"
        assert session.plan_id is None, "refreshing the list must not open a job"

        # Choosing the first job in the dropdown shows it: live panel, then its plan.
        _dropdown(page).click()
        page.get_by_role("option", name=f"{first} | {TINY_LABEL} | succeeded").click()
        wait_for(lambda: session.plan_id == first, 10, "the chosen job")
        page.get_by_text("Checks: all passed").wait_for(timeout=60000)
        text = page.inner_text("body").replace("`", "")
        assert f"job {first}" in text and "disk_push_small" in text
        assert session.result is not None and session.result.report.success
        # The dropdown names the job shown, also after another refresh.
        page.get_by_role("button", name="Refresh list").click()
        time.sleep(0.5)
        assert session.job_dropdown.value == f"{first} | {TINY_LABEL} | succeeded"
        assert _dropdown(page).input_value() == session.job_dropdown.value

        # A job opened by id: the dropdown follows, so the first job can be chosen again.
        until(api, second, {"succeeded"}, 90)
        open_job(page, second)
        wait_for(lambda: session.plan_id == second, 10, "job 2 opened by id")
        wait_for(lambda: session.job_dropdown.value.startswith(second), 10, "dropdown at job 2")
        _dropdown(page).click()
        page.get_by_role("option", name=f"{first} | {TINY_LABEL} | succeeded").click()
        wait_for(lambda: session.plan_id == first, 10, "the first job again")


def test_cancel_job_stops_the_job_shown_and_is_offered_only_while_it_can(stack, api, until):
    """A long job (B.1, ~20 s) opened by id: "Cancel job" is enabled while it is queued or
    running; a click cancels it through the API, the live panel ends on cancelled and the
    button is disabled again. A finished job's button stays disabled."""
    long_job = _submit(api, {"scenario": "disk_three_fingers", "time_limit_s": 120})
    with viewer_tab(stack) as (page, session):
        open_job(page, long_job)
        wait_for(lambda: not session.cancel_button.disabled, 30, "cancel enabled")
        button = page.get_by_role("button", name="Cancel job")
        wait_for(button.is_enabled, 10, "the page's button enabled")  # the update's trip
        button.click(timeout=90000)  # under load, a frame of the page took seconds
        assert until(api, long_job, {"cancelled"}, 60)["state"] == "cancelled"
        wait_for(lambda: session.cancel_button.disabled, 30, "cancel disabled at the end")
        said = session.cancel_md.content.replace("`", "")  # running, or still queued:
        assert said in (
            f"job {long_job}: cancel requested, stopping",
            f"job {long_job}: cancelled",
        )
        wait_for(lambda: said in page.inner_text("body").replace("`", ""), 10, "the answer")
        assert f"job {long_job}: cancelled" in page.inner_text("body").replace("`", "")
        # a finished job cannot be cancelled: the button stays off
        done = _submit(api, TINY)
        until(api, done, {"succeeded"}, 90)
        open_job(page, done)
        wait_for(lambda: session.plan_id == done, 10, "the finished job")
        page.get_by_text("Checks: all passed").wait_for(timeout=60000)
        assert session.cancel_button.disabled
        wait_for(lambda: not button.is_enabled(), 10, "the page's button disabled")


def _square_to_the_plane(camera) -> bool:  # noqa: ANN001 - a viser client camera
    """The browser's camera, as it last reported it, looks down -z with y up."""
    import numpy as np
    import viser.transforms as tf

    try:
        R = tf.SO3(np.asarray(camera.wxyz)).as_matrix()
    except AssertionError:  # not reported yet
        return False
    look, up = R[:, 2], -R[:, 1]
    return bool(np.allclose(look, [0, 0, -1], atol=1e-3) and np.allclose(up, [0, 1, 0], atol=1e-3))


def test_another_job_replaces_the_plan_shown_and_the_camera_faces_the_plane(stack, api, until):
    """A tab's camera had ended edge-on to the plane in one tab of four (it started at
    viser's default); and a job without a result (cancelled, failed) had left the last job's
    plan, report and title on show under its own name."""
    done = _submit(api, TINY)
    until(api, done, {"succeeded"}, 90)
    gone = _submit(api, {"scenario": "disk_three_fingers", "time_limit_s": 120})
    api.delete(f"/v1/plans/{gone}")
    until(api, gone, {"cancelled"}, 60)
    with viewer_tab(stack) as (page, session):
        open_job(page, done)
        page.get_by_text("Checks: all passed").wait_for(timeout=60000)
        wait_for(lambda: _square_to_the_plane(session.client.camera), 20, "the camera aimed")
        assert session.result is not None and "disk_push_small" in session.title.content
        open_job(page, gone)
        wait_for(lambda: session.plan_id == gone, 10, "the cancelled job")
        wait_for(lambda: "cancelled" in session.live_md.content, 30, "its state")
        # no result; drawn, if at all, its own last snapshot (it may have started running)
        assert session.result is None
        assert session.model is None or session.model.scenario.name == "disk_three_fingers"
        assert session.title.content == f"### ecplan viewer: job {gone}"
        assert session.report_md.content == "no plan loaded"
        wait_for(lambda: "Checks: all passed" not in page.inner_text("body"), 10, "no old report")


def test_a_failed_job_shows_the_report_it_kept(stack, api, until):
    """A failed job keeps its report and result (README: "the report kept"): the tab's
    Report panel had said "no plan loaded" for it."""
    failed = _submit(
        api,
        {
            "scenario": "disk_push_small",
            "overrides": {**TINY["overrides"], "solver.linear_solver": "ma27"},
        },
    )
    job = until(api, failed, {"failed"}, 90)
    assert "Invalid_Option" in job["error"]
    with viewer_tab(stack) as (page, session):
        open_job(page, failed)
        wait_for(lambda: "Invalid_Option" in session.report_md.content, 30, "the report")
        assert (
            "failed" in session.live_md.content
            and "result unavailable" not in session.live_md.content
        )
        page.get_by_text("Invalid_Option").first.wait_for(timeout=30000)


def test_the_camera_stays_on_a_plan_away_from_the_origin(stack, api, until):
    """The tab's camera was aimed at the plan, and then the client fell back to viser's
    initial camera (the origin, 2 m away; also "Reset View"'s target): a plan 2 m to the
    right was off-screen."""
    far = {
        "scenario": "disk_push_small",
        "overrides": {
            "horizon.N": 10,
            "environment.segments": [{"name": "floor", "a": [1.6, 0.0], "b": [2.4, 0.0]}],
            "objects.0.pose.x": 2.0,
            "manipulators.0.position": [1.9, 0.08],
            "manipulators.0.workspace.x": [1.7, 2.3],
            "task.terminal.x": 2.05,
        },
    }
    job = _submit(api, far)
    until(api, job, {"succeeded"}, 90)
    with viewer_tab(stack) as (page, session):
        open_job(page, job)
        page.get_by_text("Checks: all passed").wait_for(timeout=60000)
        want = session.model.camera()["look_at"]
        assert want[0] > 1.9
        end = time.monotonic() + 8  # the fall-back came some seconds after the aim
        while time.monotonic() < end:
            got = session.client.camera.look_at
            assert abs(got[0] - want[0]) < 0.01 and abs(got[1] - want[1]) < 0.01, got
            time.sleep(0.5)
        assert abs(session.app.server.initial_camera.look_at[0] - want[0]) < 0.01


def test_a_result_still_loading_does_not_replace_the_job_shown_after_it(stack, api, until):
    """The tab switched to another job while the first one's result was still downloading:
    when it arrived it replaced the job shown (its title, report, scene and plots)."""
    done = _submit(api, TINY)
    until(api, done, {"succeeded"}, 90)
    gone = _submit(api, {"scenario": "disk_three_fingers", "time_limit_s": 120})
    api.delete(f"/v1/plans/{gone}")
    until(api, gone, {"cancelled"}, 60)
    loading = threading.Event()

    class SlowResults(ApiClient):
        def get_result(self, plan_id: str):  # noqa: ANN201 - a PlanResult
            loading.set()
            time.sleep(4.0)  # a large result's download and validation
            return super().get_result(plan_id)

    with viewer_tab(stack, SlowResults(stack.url)) as (_page, session):
        session.watch(done)
        assert loading.wait(30)
        session.watch(gone)  # what the dropdown and "Show job" call
        wait_for(lambda: "cancelled" in session.live_md.content, 30, "its state")
        time.sleep(6.0)  # the first job's result has arrived meanwhile
        assert session.result is None
        assert session.title.content == f"### ecplan viewer: job {gone}"
        assert session.report_md.content == "no plan loaded"

"""service.streams: an event stream whose reader stalls ends after the send timeout."""

from __future__ import annotations

import time

import anyio

from service.streams import StalledStreams


def _run(path: str, timeout_s: float) -> tuple[float, list[str]]:
    """An app streaming to a reader that never takes anything, behind StalledStreams:
    how long it ran and what the app saw."""
    seen: list[str] = []

    async def app(scope, receive, send) -> None:  # noqa: ANN001
        try:
            await send({"type": "http.response.start", "status": 200, "headers": []})
            async with anyio.create_task_group() as tg:  # as a streaming response does

                async def stream() -> None:
                    for _ in range(3):
                        await send({"type": "http.response.body", "body": b"x", "more_body": True})
                        seen.append("sent")

                tg.start_soon(stream)
        finally:
            seen.append("cleaned up")  # where a stream's slot is given back

    async def receive() -> dict:
        await anyio.sleep_forever()
        return {}

    async def stalled_send(message: dict) -> None:
        if message["type"] == "http.response.body":
            await anyio.sleep_forever()  # the reader's socket is full

    async def main() -> None:
        with anyio.move_on_after(3.0):
            await StalledStreams(app, timeout_s)(
                {"type": "http", "path": path}, receive, stalled_send
            )

    t0 = time.monotonic()
    anyio.run(main)
    return time.monotonic() - t0, seen


def test_a_stalled_event_stream_ends_after_the_send_timeout():
    took, seen = _run("/v1/plans/abc/events", 0.3)
    assert took < 2.0 and seen == ["cleaned up"]


def test_other_responses_are_not_bounded():
    took, seen = _run("/v1/plans/abc/result", 0.3)
    assert took >= 2.9 and seen == ["cleaned up"]  # only the test's own 3 s ended it

"""Event streams whose reader stalls: a send that waits on a full socket longer than
``ECPLAN_SSE_SEND_TIMEOUT_S`` ends the stream and gives its slot back. (A send waits until
the kernel frees room in the socket, which it does in large steps: a reader that reads, but
only a few KB/s of a long history, can be cut too; it resumes with Last-Event-ID.)

A client that opens ``/v1/plans/{id}/events`` and never reads had held its slot (one of
``ECPLAN_MAX_EVENT_STREAMS``) for as long as it kept the socket open: a few such sockets
refused every other stream of the process (503).
"""

from __future__ import annotations

import logging

import anyio
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("ecplan.api")


class StalledReader(Exception):
    """The reader of an event stream took no data for the send timeout."""


class StalledStreams:
    """Bounds each body send of an event stream (a path ending in ``/events``) by
    ``timeout_s``; past it the stream ends (the connection closes, its slot is freed)."""

    def __init__(self, app: ASGIApp, timeout_s: float) -> None:
        self.app = app
        self.timeout_s = timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope.get("path", "").endswith("/events"):
            await self.app(scope, receive, send)
            return

        async def bounded(message: Message) -> None:
            if message["type"] != "http.response.body":
                await send(message)
                return
            try:
                with anyio.fail_after(self.timeout_s):
                    await send(message)
            except TimeoutError:
                raise StalledReader from None

        try:
            await self.app(scope, receive, bounded)
        except* StalledReader:  # alone, or in a task group's exception group
            client = scope.get("client") or ("?", 0)
            log.warning(
                "event stream %s to %s:%s closed: its socket stayed full for %g s (the reader "
                "stopped, or is far too slow)",
                scope.get("path"),
                client[0],
                client[1],
                self.timeout_s,
            )

"""HTTP methods across the routes of one path: HEAD wherever GET is (RFC 9110 9.3.2), and a
405's ``Allow`` naming every method the path takes (Starlette's names only the first route
that matched the path: ``GET`` for /v1/plans/{id}, which DELETE serves as well)."""

from __future__ import annotations

from typing import Any

from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE")


def allowed_methods(app: Any, scope: Scope) -> set[str]:
    """The methods some route takes at ``scope``'s path (HEAD with GET): each asked of the
    app's routes as a request of that method would be (FastAPI nests its routers)."""
    routes = getattr(app, "routes", [])
    out = {
        m
        for m in METHODS
        if any(r.matches({**scope, "method": m})[0] is Match.FULL for r in routes)
    }
    if "GET" in out:
        out.add("HEAD")
    return out


class HeadAsGet:
    """HEAD is answered as GET without the body (its headers, Content-Length included).
    Event streams are GETs that do not end: their HEAD is answered from the response's start
    alone, and the stream is left at once."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return

        async def headers_only(message: Message) -> None:
            if message["type"] == "http.response.start":
                await send(message)
                await send({"type": "http.response.body", "body": b"", "more_body": False})
                raise _HeadDone
            # a body before a start cannot happen; nothing after the start is sent

        try:
            await self.app({**scope, "method": "GET"}, receive, headers_only)
        except* _HeadDone:  # (from a streaming response's task group: in a group)
            pass


class _HeadDone(BaseException):
    """The HEAD's headers are sent: the GET that made them is abandoned (a BaseException:
    no handler of errors, which take Exception, answers it)."""

"""Request bodies: the size limit, as the API's own JSON error (``ECPLAN_MAX_BODY_BYTES``).

A pure ASGI middleware rather than FastAPI's ``max_body_size``, whose 413 is plain text
(``Content Too Large``) when the body declares its length and names no limit either way.
"""

from __future__ import annotations

from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send


class BodyTooLarge(HTTPException):
    """Raised from ``receive`` once a body without a (truthful) length passes the limit;
    FastAPI re-raises an HTTPException met while reading a body, and the handler in
    ``service.errors.install`` answers it."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, too_large_message(limit))
        self.limit = limit


def too_large_message(limit: int, size: int | None = None) -> str:
    if size is None:  # chunked, or a short Content-Length: found while reading it
        return (
            f"the request body passes this server's limit of {limit} bytes (ECPLAN_MAX_BODY_BYTES)"
        )
    return (
        f"the request body is {size} bytes: this server takes at most {limit} bytes "
        "(ECPLAN_MAX_BODY_BYTES)"
    )


def unsupported_encoding(encoding: str) -> JSONResponse:
    """415 for a compressed body: it had been read as JSON text ("not valid JSON: not
    UTF-8"), which named the wrong cause."""
    msg = f"Content-Encoding {encoding!r} is not supported: send the body uncompressed"
    errors = [{"path": "$", "message": msg}]
    return JSONResponse({"detail": "unsupported body encoding", "errors": errors}, status_code=415)


def too_large(limit: int, size: int | None = None) -> JSONResponse:
    """The 413, in the shape of every refusal: ``{"detail", "errors": [{"path", "message"}]}``."""
    errors = [{"path": "$", "message": too_large_message(limit, size)}]
    return JSONResponse({"detail": "request body too large", "errors": errors}, status_code=413)


class BodyLimit:
    """413 for a request whose body is larger than ``max_bytes``: at once from its
    Content-Length, else (chunked, or a short Content-Length) when the body read so far
    passes the limit."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_bytes
        for name, value in scope.get("headers", []):
            if (
                name == b"content-encoding"
                and scope.get("method") in ("POST", "PUT", "PATCH")
                and value.strip().lower() not in (b"", b"identity")
            ):
                await unsupported_encoding(value.decode("latin-1"))(scope, receive, send)
                return
            if name == b"content-length":
                try:
                    size = int(value)
                except ValueError:
                    break  # the server refuses such a request before it gets here
                if size > limit:
                    await too_large(limit, size)(scope, receive, send)
                    return
        seen = 0

        async def counted() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise BodyTooLarge(limit)
            return message

        await self.app(scope, counted, send)

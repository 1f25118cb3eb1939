"""Error responses: 422 with JSON paths, 503 when Redis or the broker is unreachable."""

from __future__ import annotations

import json
import logging
import re
from typing import Any

import anyio
from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from kombu.exceptions import OperationalError as BrokerError
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import MaxConnectionsError, RedisError
from redis.exceptions import TimeoutError as RedisTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.body import BodyTooLarge, too_large
from service.methods import allowed_methods
from worker.planning.scenario import field_hint, json_path, merge_union_errors


class NoMoreEvents(Exception):
    """A finished job's event stream asked for after its last event: 204 No Content, which
    tells a browser's EventSource to stop reconnecting (an empty 200 had it reconnect
    forever, unless it closed itself on ``final``)."""


class ServiceUnavailable(Exception):
    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


_SURROGATE = re.compile("[\ud800-\udfff]")


class EchoSafeJSONResponse(JSONResponse):
    """JSON whose text may echo what a client sent: a lone UTF-16 surrogate (JSON's
    "\\ud800" is valid input) cannot be encoded as UTF-8 and had made the answer a 500; it
    is written as the six characters of its escape, a backslash and "ud800" (as its JSON
    escape it had been a lone surrogate again, which strict decoders refuse)."""

    def render(self, content: Any) -> bytes:
        text = json.dumps(content, ensure_ascii=False, allow_nan=False, separators=(",", ":"))
        text = _SURROGATE.sub(lambda m: f"\\\\u{ord(m.group()):04x}", text)
        return text.encode("utf-8")


def invalid(detail: str, errors: list[dict[str, str]], status_code: int = 422) -> JSONResponse:
    return EchoSafeJSONResponse({"detail": detail, "errors": errors}, status_code=status_code)


def unavailable(detail: str) -> JSONResponse:
    return EchoSafeJSONResponse({"detail": detail}, status_code=503, headers={"Retry-After": "5"})


def _json_media_type(content_type: str) -> bool:
    """Whether FastAPI reads a body of this Content-Type as JSON (application/json or
    application/*+json): 'text/json' holds "json" but is not read, and had been told
    "$ Input should be a valid dictionary" instead of the Content-Type it sent."""
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (
        media.startswith("application/") and media.endswith("+json")
    )


def _request_errors(exc: RequestValidationError, content_type: str) -> list[dict[str, str]]:
    out = []
    for err in merge_union_errors(list(exc.errors())):
        loc: tuple[Any, ...] = tuple(err.get("loc", ()))
        body = bool(loc) and loc[0] == "body"
        if err.get("type") == "json_invalid" and body:
            # loc[1] is a character offset into the body, not a JSON path
            why = (err.get("ctx") or {}).get("error", "invalid")
            at = f" at character {loc[1]}" if len(loc) > 1 else ""
            out.append({"path": "$", "message": f"the request body is not valid JSON{at}: {why}"})
            continue
        if body and len(loc) == 1 and err.get("type") == "missing":
            message = (
                'the request body is missing: a JSON object, e.g. {"scenario": "disk_push_small"}'
            )
            out.append({"path": "$", "message": message})
            continue
        if body and len(loc) == 1 and not _json_media_type(content_type):
            sent = f"Content-Type {content_type!r}" if content_type else "no Content-Type"
            message = (
                "the request body must be a JSON object sent with Content-Type "
                f"application/json ({sent} here)"
            )
            out.append({"path": "$", "message": message})
            continue
        if loc and loc[0] in ("body", "query", "path", "header"):
            loc = loc[1:]
        path = json_path(loc) or "$"
        msg = err.get("msg", "is invalid")
        if err.get("type") == "string_unicode":  # pydantic: "unable to parse raw data as ..."
            msg = "holds a lone UTF-16 surrogate (in its text or a key)"
        if err.get("type") == "extra_forbidden" and body:  # "overides": did you mean ...
            from service.schemas import PlanRequest

            msg += field_hint(loc, PlanRequest)
        out.append({"path": path, "message": f"{path} {msg}"})
    return out


def _only_disconnects(exc: BaseException | None) -> bool:
    """Whether ``exc`` is nothing but a peer gone away: anyio's broken or closed stream,
    alone or in (nested) exception groups."""
    if isinstance(exc, BaseExceptionGroup):
        return all(_only_disconnects(e) for e in exc.exceptions)
    return isinstance(exc, anyio.BrokenResourceError | anyio.ClosedResourceError)


class SseDisconnectFilter(logging.Filter):
    """Drops uvicorn's "Exception in ASGI application" for an SSE client that disconnected:
    FastAPI's keepalive task can be writing to the stream the request's end has closed
    (fastapi/fastapi discussion 15725), which logged a traceback for most disconnects."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not (exc is not None and _only_disconnects(exc))


def quiet_sse_disconnects() -> None:
    log = logging.getLogger("uvicorn.error")
    if not any(isinstance(f, SseDisconnectFilter) for f in log.filters):
        log.addFilter(SseDisconnectFilter())


def install(app: FastAPI) -> None:
    quiet_sse_disconnects()

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        content_type = request.headers.get("content-type", "").lower()
        return invalid("invalid request", _request_errors(exc, content_type))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        if isinstance(exc, BodyTooLarge):
            return too_large(exc.limit)
        if exc.status_code == 400 and isinstance(exc.__cause__, RecursionError):
            # FastAPI's answer to a body its JSON parser gave up on: "error parsing the body"
            why = "the request body is JSON nested too deeply to read"
            return invalid("invalid request", [{"path": "$", "message": why}])
        if exc.status_code == 400 and isinstance(exc.__cause__, UnicodeDecodeError):
            why = f"the request body is not valid JSON: not UTF-8 ({exc.__cause__.reason})"
            return invalid("invalid request", [{"path": "$", "message": why}])
        if exc.status_code == 400 and isinstance(exc.__cause__, ValueError):
            # Python's own limits, e.g. an integer of more than 4300 digits
            why = f"the request body is not valid JSON here: {exc.__cause__}"
            return invalid("invalid request", [{"path": "$", "message": why}])
        if exc.status_code == 405:  # every method of the path, not the first route's only
            allow = ", ".join(sorted(allowed_methods(request.app, request.scope)))
            exc = StarletteHTTPException(405, exc.detail, headers={"Allow": allow})
        return await http_exception_handler(request, exc)

    @app.exception_handler(RedisError)
    async def _redis(_: Request, exc: RedisError) -> JSONResponse:
        why = f"{type(exc).__name__}: {exc}"
        # ConnectionErrors, but Redis is there: the pool's connections are all in use
        if isinstance(exc, MaxConnectionsError) or str(exc).startswith("No connection available"):
            busy = "every Redis connection of this API process is in use"
            return unavailable(f"job store busy: {busy} ({why})")
        if isinstance(exc, RedisConnectionError | RedisTimeoutError):
            return unavailable(f"job store unavailable: cannot reach Redis ({why})")
        return unavailable(f"job store unavailable: Redis refused the operation ({why})")

    @app.exception_handler(BrokerError)
    async def _broker(_: Request, exc: BrokerError) -> JSONResponse:
        return unavailable(f"task queue unavailable: cannot reach the broker ({exc})")

    @app.exception_handler(ServiceUnavailable)
    async def _unavailable(_: Request, exc: ServiceUnavailable) -> JSONResponse:
        return unavailable(exc.detail)

    @app.exception_handler(NoMoreEvents)
    async def _no_more_events(_: Request, exc: NoMoreEvents) -> Response:
        return Response(status_code=204)

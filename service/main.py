"""The FastAPI application: wiring only (settings, clients, routers, error handlers)."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from redis.asyncio import BlockingConnectionPool, Redis
from redis.asyncio.retry import Retry
from redis.backoff import ExponentialWithJitterBackoff
from redis.exceptions import ConnectionError as RedisConnectionError

from service import errors
from service.body import BodyLimit
from service.broker import BrokerProbe
from service.config import ApiSettings, api_settings
from service.methods import HeadAsGet
from service.routers import health, plans, scenarios
from service.store import JobStore
from service.streams import StalledStreams
from worker.celery_app import make_celery

DESCRIPTION = """Plans robot manipulation through contact: submit a scenario, follow the
solve's progress as Server-Sent Events, fetch the planned trajectory. Solves run on Celery
workers; this API only validates, queues and reads Redis."""


def redis_client(settings: ApiSettings, max_connections: int) -> Redis:
    """An asyncio client on a blocking pool: a request finding every connection in use
    waits for one (up to 5 s) instead of failing at once with MaxConnectionsError."""
    pool = BlockingConnectionPool.from_url(
        settings.redis_url,
        decode_responses=True,
        socket_connect_timeout=2,
        socket_timeout=settings.sse_block_ms / 1000 + 5,
        health_check_interval=10,
        max_connections=max_connections,
        timeout=5,
        # a pool's connections retry nothing unless told: after a Redis restart a pooled
        # connection's next command failed ("Connection closed by server"), a 503 for a
        # Redis that was back. One retry, on a new connection.
        retry=Retry(ExponentialWithJitterBackoff(base=0.05, cap=0.5), 1),
        retry_on_error=[RedisConnectionError],
    )
    return Redis(connection_pool=pool)


def create_app(settings: ApiSettings | None = None) -> FastAPI:
    settings = settings or api_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # the event streams wait on Redis (XREAD BLOCK) with connections of their own pool:
        # however many are open, they never take the connections every other request needs
        r = redis_client(settings, settings.redis_max_connections)
        events = redis_client(settings, settings.max_event_streams + 1)
        app.state.settings = settings
        app.state.store = JobStore(r, settings, events=events)
        app.state.celery = make_celery(settings)
        app.state.broker = BrokerProbe.for_settings(settings)
        app.state.event_streams = 0
        try:
            yield
        finally:
            await r.aclose()
            await events.aclose()
            if app.state.broker is not None:
                await app.state.broker.aclose()

    app = FastAPI(
        title="ecplan",
        version="1",
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.add_middleware(StalledStreams, timeout_s=settings.sse_send_timeout_s)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)  # inside CORS: its 413
    app.add_middleware(  # carries the CORS headers too
        CORSMiddleware,
        allow_origins=settings.origins,
        allow_methods=["*"],
        allow_headers=["*"],
        # the headers the API documents, beyond CORS's safelisted ones
        expose_headers=[
            "Location",
            "Idempotent-Replayed",
            "Retry-After",
            "Content-Disposition",
            "WWW-Authenticate",
        ],
    )
    app.add_middleware(HeadAsGet)  # outermost: HEAD is GET everywhere, CORS headers too
    errors.install(app)
    app.include_router(health.router)
    app.include_router(scenarios.router)
    app.include_router(plans.router)
    return app


app = create_app()

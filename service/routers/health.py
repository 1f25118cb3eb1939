"""Liveness and readiness probes (no authentication)."""

from __future__ import annotations

import anyio
from celery import Celery
from fastapi import APIRouter
from kombu.exceptions import OperationalError as BrokerError
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import RedisError

from service.deps import BrokerDep, CeleryDep, SettingsDep, StoreDep
from service.errors import ServiceUnavailable
from service.schemas import Readiness, error

router = APIRouter(tags=["health"])


def ping_workers(celery: Celery, timeout: float) -> list[dict]:
    """The workers' replies to Celery's ping. Once more on a broker connection error: the
    Celery client's pooled connection to a restarted Redis fails its next command
    ("Connection closed by server"), which had read as the job store down, Redis back."""
    for again in (False, True):
        try:
            return celery.control.ping(timeout=timeout) or []
        except (RedisConnectionError, BrokerError):
            if again:
                raise
    return []


@router.get("/healthz", summary="The API process is alive")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/readyz",
    summary="Redis reachable and at least one worker answering",
    responses={
        503: error(
            "Redis unreachable or no worker answering",
            Retry_After="Seconds to wait before retrying",
        )
    },
)
async def readyz(
    store: StoreDep, celery: CeleryDep, broker: BrokerDep, settings: SettingsDep
) -> Readiness:
    await store.ping()  # a RedisError becomes 503
    if broker is not None:  # at once: Celery's ping had waited ~12 s for a broker down
        await broker.check()

    try:
        replies = await anyio.to_thread.run_sync(
            ping_workers, celery, settings.worker_ping_timeout_s
        )
    except (RedisError, BrokerError) as exc:  # the job store answered: this is the broker
        # (a broker out of memory had read "job store unavailable")
        raise ServiceUnavailable(
            f"task queue unavailable: the broker failed ({type(exc).__name__}: {exc})"
        ) from exc
    workers = sorted(name for reply in replies for name in reply)
    if not workers:
        raise ServiceUnavailable("no worker answering: start one with `ecplan worker`")
    return Readiness(redis="ok", workers=workers)

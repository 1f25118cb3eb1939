"""Liveness and readiness probes (no authentication)."""

from __future__ import annotations

import anyio
from fastapi import APIRouter

from service.deps import CeleryDep, SettingsDep, StoreDep
from service.errors import ServiceUnavailable
from service.schemas import Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The API process is alive")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/readyz",
    summary="Redis reachable and at least one worker answering",
    responses={503: {"description": "Redis unreachable or no worker answering"}},
)
async def readyz(store: StoreDep, celery: CeleryDep, settings: SettingsDep) -> Readiness:
    await store.ping()  # a RedisError becomes 503

    def ping() -> list[dict]:
        return celery.control.ping(timeout=settings.worker_ping_timeout_s) or []

    replies = await anyio.to_thread.run_sync(ping)
    workers = sorted(name for reply in replies for name in reply)
    if not workers:
        raise ServiceUnavailable("no worker answering: start one with `ecplan worker`")
    return Readiness(redis="ok", workers=workers)

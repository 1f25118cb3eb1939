"""FastAPI dependencies: settings, the job store, the Celery client, the caller's identity."""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from celery import Celery
from fastapi import Depends, HTTPException, Path, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.broker import BrokerProbe
from service.config import ApiSettings
from service.store import JobStore, owner_of
from worker import jobs


def get_settings(request: Request) -> ApiSettings:
    return request.app.state.settings


def get_store(request: Request) -> JobStore:
    return request.app.state.store


def get_celery(request: Request) -> Celery:
    return request.app.state.celery


def get_broker(request: Request) -> BrokerProbe | None:
    """The probe of a broker apart from the job store (None: the broker is the store)."""
    return getattr(request.app.state, "broker", None)


SettingsDep = Annotated[ApiSettings, Depends(get_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
CeleryDep = Annotated[Celery, Depends(get_celery)]
BrokerDep = Annotated[BrokerProbe | None, Depends(get_broker)]

_bearer = HTTPBearer(auto_error=False, description="One of the keys in ECPLAN_API_KEYS.")


def get_owner(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> str:
    """The caller's identity: '' when no keys are configured, else the hash of the key."""
    keys = settings.keys
    if not keys:
        return ""
    challenge = {"WWW-Authenticate": "Bearer"}
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED, "missing 'Authorization: Bearer <key>'", challenge
        )
    given = credentials.credentials
    if not any(hmac.compare_digest(given.encode(), k.encode()) for k in keys):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "unknown API key", challenge)
    return owner_of(given)


OwnerDep = Annotated[str, Depends(get_owner)]


async def get_job(
    job_id: Annotated[str, Path(description="Job id (32 hex digits).")],
    store: StoreDep,
    owner: OwnerDep,
) -> dict[str, Any]:
    """The job record, if it exists and belongs to the caller (otherwise 404 either way,
    however long the id; an id not of a job id's form is looked up nowhere)."""
    shown = job_id if len(job_id) <= 64 else job_id[:64] + "..."
    if not jobs.is_job_id(job_id):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job '{shown}'")
    rec = await store.get(job_id)
    if rec is None or rec.get("owner", "") != owner:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job '{shown}'")
    return rec


JobDep = Annotated[dict[str, Any], Depends(get_job)]

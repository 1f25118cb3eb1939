"""Planning jobs: submit, inspect, follow (SSE), fetch the result, cancel, list."""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import AsyncIterable, AsyncIterator
from functools import partial
from typing import Annotated, Any, Literal

import anyio
from fastapi import APIRouter, Depends, Header, HTTPException, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from pydantic import ValidationError
from redis.exceptions import RedisError

from service.config import PAGE_LIMIT_MAX, ApiSettings
from service.csvout import result_csv
from service.deps import BrokerDep, CeleryDep, JobDep, OwnerDep, SettingsDep, StoreDep
from service.errors import NoMoreEvents, ServiceUnavailable, invalid
from service.limits import estimate_variables
from service.schemas import (
    ERROR_RESPONSES,
    JobPage,
    JobStatus,
    NoResult,
    PlanRequest,
    State,
    error,
    header,
)
from service.schemas import status as to_status
from service.schemas import summary as to_summary
from service.store import STREAM_ID, JobStore
from worker import jobs
from worker.celery_app import send_solve
from worker.planning.guess import settle
from worker.planning.ipopt_options import path_options
from worker.planning.library import list_scenarios, scenario_dict
from worker.planning.result import PlanResult
from worker.planning.scenario import (
    IPOPT_FIELDS,
    Scenario,
    ScenarioError,
    json_path,
    merge_overrides,
    parse_scenario,
)

router = APIRouter(
    prefix="/v1/plans",
    tags=["plans"],
    responses=ERROR_RESPONSES,  # ErrorBody everywhere, not FastAPI's default 422 body
)

ERROR_BODY_REF = {"$ref": "#/components/schemas/ErrorBody"}


class Rejected(Exception):
    def __init__(self, status_code: int, detail: str, errors: list[dict[str, str]]) -> None:
        self.status_code, self.detail, self.errors = status_code, detail, errors


def resolve_scenario(body: PlanRequest, settings: ApiSettings) -> tuple[dict[str, Any], Scenario]:
    """The scenario dict (after overrides) and its validated model, or ``Rejected``."""
    if isinstance(body.scenario, str):
        try:
            data = scenario_dict(body.scenario)
        except KeyError:
            names = ", ".join(list_scenarios())
            msg = f"scenario '{body.scenario}' is not a bundled scenario (bundled: {names})"
            raise Rejected(
                422, "unknown scenario", [{"path": "scenario", "message": msg}]
            ) from None
    else:
        data = body.scenario
    try:
        if body.overrides:
            data = merge_overrides(data, body.overrides)
        sc = parse_scenario(data)
        if sc.contact_model.type == "penalty":
            settle(sc)  # rest_on edges that cannot carry their object: the scenario's error
    except ScenarioError as exc:
        raise Rejected(422, "invalid scenario", exc.errors) from None
    if not settings.allow_ipopt_files:
        refused = file_options(sc)
        if refused:
            raise Rejected(422, "IPOPT option not allowed here", refused)
    if settings.max_horizon_n < sc.horizon.N:
        msg = f"horizon.N = {sc.horizon.N} exceeds this server's limit of {settings.max_horizon_n}"
        raise Rejected(413, "problem too large", [{"path": "horizon.N", "message": msg}])
    n_var = estimate_variables(sc)
    if n_var > settings.max_variables:
        msg = (
            f"about {n_var} NLP variables (N = {sc.horizon.N}, {len(sc.contact_pairs())} "
            f"contacts) exceed this server's limit of {settings.max_variables}"
        )
        raise Rejected(413, "problem too large", [{"path": "horizon.N", "message": msg}])
    return data, sc


def request_digest(scenario: dict[str, Any], time_limit_s: float) -> str:
    """What an Idempotency-Key's request is: the scenario it plans (after the overrides, in
    any key order) and its time limit. The request's own digest had sorted the overrides,
    which apply in turn: two bodies planning different scenarios were taken for one; and
    unsorted, two bodies planning the same one for two."""
    text = json.dumps({"scenario": scenario, "time_limit_s": time_limit_s}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def file_options(sc: Scenario) -> list[dict[str, str]]:
    """The scenario's IPOPT options that name a file or library on the worker, as errors."""
    out = []
    for field in IPOPT_FIELDS:
        for name in getattr(sc.solver, field):
            if name in path_options():
                path = f"solver.{field}.{name}"
                msg = (
                    f"{path} names a file or library on the worker: this server does not "
                    "accept that (ECPLAN_ALLOW_IPOPT_FILES)"
                )
                out.append({"path": path, "message": msg})
    return out


def _location(response: Response, job_id: str) -> None:
    response.headers["Location"] = f"/v1/plans/{job_id}"


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    summary="Submit a scenario to plan",
    responses={
        202: {"headers": {"Location": header("The job's URL")}},
        200: {
            "model": JobStatus,
            "description": "Idempotent replay: the job made earlier",
            "headers": {
                "Location": header("The job's URL"),
                "Idempotent-Replayed": header("true"),
            },
        },
        409: error("The job of this Idempotency-Key is still being created: retry"),
        413: error("Body, horizon or problem too large"),
        415: error("A compressed body (Content-Encoding): send it uncompressed"),
        422: error("Invalid scenario: JSON paths and messages"),
        503: error(
            "Redis or the broker unreachable; nothing queued",
            Retry_After="Seconds to wait before retrying",
        ),
    },
)
async def submit(
    body: PlanRequest,
    response: Response,
    settings: SettingsDep,
    store: StoreDep,
    celery: CeleryDep,
    broker: BrokerDep,
    owner: OwnerDep,
    idempotency_key: Annotated[
        str | None,
        Header(min_length=1, max_length=200, description="Retries with the same key: same job."),
    ] = None,
) -> JobStatus:
    try:  # in a thread: validating a large scenario must not hold up every other request
        data, sc = await anyio.to_thread.run_sync(resolve_scenario, body, settings)
    except Rejected as exc:
        return invalid(exc.detail, exc.errors, exc.status_code)  # type: ignore[return-value]

    job_id = jobs.new_job_id()
    # the limit the job gets: an omitted one and the default are one request
    time_limit = min(body.time_limit_s or settings.time_limit_default_s, settings.time_limit_max_s)
    if idempotency_key is not None:
        digest = request_digest(data, time_limit)
        held = await store.claim_idempotency(
            owner,
            idempotency_key,
            digest,
            job_id,
            min(settings.idempotency_ttl_s, settings.result_ttl_s),  # not past its job's life
        )
        if held is not None:
            other, other_digest = held
            if other_digest != digest:
                msg = "Idempotency-Key was already used with a different request body"
                return invalid(  # type: ignore[return-value]
                    "idempotency key reused", [{"path": "Idempotency-Key", "message": msg}], 422
                )
            rec = await store.get(other)
            if rec is None:
                raise HTTPException(409, "the job for this Idempotency-Key is being created")
            response.status_code = status.HTTP_200_OK
            response.headers["Idempotent-Replayed"] = "true"
            _location(response, other)
            return to_status(rec)

    try:
        if broker is not None:  # a broker of its own that is down: 503 before any record
            await broker.check()
        rec = await store.create(
            owner,
            json.dumps(data),
            sc.name,
            time_limit,
            estimate_variables(sc),
            job_id=job_id,
            overrides=body.overrides,
        )
    except (RedisError, ServiceUnavailable):
        if idempotency_key is not None:
            await _quietly(store.release_idempotency(owner, idempotency_key))
        raise
    try:
        await anyio.to_thread.run_sync(
            partial(send_solve, celery, job_id, time_limit, settings, task_id=job_id, retry=False)
        )
    except Exception as exc:
        await _quietly(store.fail_queued(job_id, owner, f"could not queue the job: {exc}"))
        if idempotency_key is not None:
            await _quietly(store.release_idempotency(owner, idempotency_key))
        raise ServiceUnavailable(
            f"task queue unavailable: cannot reach the broker ({type(exc).__name__}: {exc})"
        ) from exc
    _location(response, job_id)
    return to_status(rec)


async def _quietly(coro: Any) -> None:
    with contextlib.suppress(Exception):  # best effort while already failing
        await coro


@router.get("", summary="Recent jobs of the caller, newest first")
async def list_plans(
    request: Request,
    store: StoreDep,
    owner: OwnerDep,
    settings: SettingsDep,
    limit: Annotated[int, Query(ge=1, le=PAGE_LIMIT_MAX)] = 20,
    offset: Annotated[int, Query(ge=0, le=10_000_000)] = 0,
    state: Annotated[
        list[State] | None,
        Query(description="Only jobs in these states (repeatable), e.g. state=not_converged"),
    ] = None,
) -> JobPage:
    limit = min(limit, settings.page_size_max)
    total, recs = await store.page(owner, offset, limit, frozenset(state) if state else None)
    nxt = None
    if offset + limit < total:
        # relative, as every other link: the client's Host header had been echoed into it
        url = request.url.include_query_params(offset=offset + limit, limit=limit)
        nxt = f"{url.path}?{url.query}"
    return JobPage(
        items=[to_summary(r) for r in recs], total=total, offset=offset, limit=limit, next=nxt
    )


@router.get(
    "/{job_id}",
    summary="State, timestamps, latest progress and (when finished) the report",
    responses={404: error("Unknown job (or another key's)")},
)
async def get_plan(job: JobDep) -> JobStatus:
    return to_status(job)


@router.get(
    "/{job_id}/scenario",
    response_model=Scenario,
    summary="The job's scenario as validated at submission (bundled or inline, after overrides)",
    description="What the worker solves: the full scenario object with defaults filled in, so "
    "that a client can draw the job's geometry before the result exists.",
    responses={
        404: error("Unknown job, or a job without a stored scenario"),
        409: error("The stored scenario no longer validates"),
    },
)
async def get_plan_scenario(job: JobDep) -> Response:
    raw = job.get("scenario")
    if not raw:
        raise HTTPException(404, f"job '{job['id']}' has no stored scenario")
    try:
        sc = parse_scenario(raw)
    except ScenarioError as exc:
        return invalid(
            "the stored scenario does not validate with this server's contract", exc.errors, 409
        )
    # the model's own JSON: an unbounded box is "-Infinity"/"Infinity" there (as in results,
    # and as the contract reads them back); FastAPI's encoder had written null
    return Response(sc.model_dump_json(), media_type="application/json")


@router.get(
    "/{job_id}/result",
    summary="The plan result (report, trajectory, checks) as JSON, or CSV per knot",
    responses={
        200: {
            "model": PlanResult,  # its schema in components, where its $refs resolve
            "content": {"text/csv": {"schema": {"type": "string"}}},
            "description": "The result: JSON, or CSV with ?format=csv or Accept: text/csv",
            "headers": {"Content-Disposition": header("CSV only: attachment; filename=ID.csv")},
        },
        404: error("Unknown job"),
        409: error(
            "The job has not finished, or finished without a result, or (CSV) its stored "
            "result does not validate with this server's contract",
            NoResult,
        ),
    },
    response_class=Response,
)
async def get_result(
    job: JobDep,
    store: StoreDep,
    request: Request,
    format: Annotated[
        Literal["json", "csv"] | None,
        Query(description="json or csv; default: by the Accept header, else json"),
    ] = None,
) -> Response:
    if format is None:
        format = "csv" if _prefers_csv(request.headers.get("accept", "")) else "json"
    state: State = job["state"]
    if state not in jobs.TERMINAL:
        return JSONResponse({"detail": f"job is {state}: no result yet", "state": state}, 409)
    raw = await store.result(job["id"])
    if raw is None:
        detail = f"job {state} without a result"
        if job.get("error"):
            detail += f": {job['error']}"
        return JSONResponse({"detail": detail, "state": state}, 409)
    if format == "csv":
        try:  # the stored JSON is served as it is; its CSV needs this server's contract
            parsed = PlanResult.model_validate_json(raw)
        except ValidationError as exc:
            errors = [{"path": json_path(e["loc"]), "message": e["msg"]} for e in exc.errors()]
            return invalid(
                "the stored result does not validate with this server's contract: its JSON "
                "is served as it is (format=json), not as CSV",
                errors[:20],
                409,
            )
        text = result_csv(parsed)
        return PlainTextResponse(
            text,
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{job["id"]}.csv"'},
        )
    return Response(raw, media_type="application/json")


def _prefers_csv(accept: str) -> bool:
    """Whether an Accept header ranks text/csv above application/json (q values)."""
    ranks: dict[str, float] = {}
    for part in accept.split(","):
        kind, *params = (x.strip() for x in part.split(";"))
        q = 1.0
        for param in params:
            if param.startswith("q="):
                try:
                    q = float(param[2:])
                except ValueError:
                    q = 0.0
        ranks[kind.lower()] = max(ranks.get(kind.lower(), 0.0), q)
    # the most specific range decides each type's q (RFC 9110 12.5.1): text/* for text/csv,
    # application/* for JSON, then */*
    anything = ranks.get("*/*", 0.0)
    csv = ranks.get("text/csv", ranks.get("text/*", anything))
    json_q = ranks.get("application/json", ranks.get("application/*", anything))
    return csv > json_q


@router.delete(
    "/{job_id}",
    summary="Cancel: a queued job never starts, a running solve stops within seconds",
    responses={
        200: {"model": JobStatus, "description": "Cancelled (it was queued, or already)"},
        202: {"model": JobStatus, "description": "Cancellation requested; the solve is stopping"},
        404: error("Unknown job"),
        409: error("The job already finished"),
    },
)
async def cancel_plan(job: JobDep, store: StoreDep, response: Response) -> JobStatus:
    outcome = await store.cancel(job["id"])
    if outcome == "missing":
        raise HTTPException(404, f"no job '{job['id']}'")
    if outcome in jobs.TERMINAL - {jobs.CANCELLED}:
        raise HTTPException(409, f"job already {outcome}")
    if outcome == "cancelling":
        response.status_code = status.HTTP_202_ACCEPTED
    rec = await store.get(job["id"])
    return to_status(rec or job)


def resume_from(
    last_event_id: Annotated[
        str | None, Header(description="Resume after this event id (set by EventSource).")
    ] = None,
    after: Annotated[
        str | None, Query(description="Same as Last-Event-ID, for clients without headers.")
    ] = None,
) -> str:
    where = ("header", "last-event-id") if last_event_id else ("query", "after")
    cursor = last_event_id or after or "0-0"
    if not STREAM_ID.match(cursor):
        why = f"is not an event id like 1712-0: {cursor!r}"
        raise RequestValidationError([{"loc": where, "msg": why, "type": "value_error"}])
    return cursor


async def events_left(
    job: JobDep, store: StoreDep, cursor: Annotated[str, Depends(resume_from)]
) -> None:
    """204 (``NoMoreEvents``) for a finished job's stream with no event after the cursor."""
    if job["state"] in jobs.TERMINAL and not await store.read_events(
        job["id"], cursor, block_ms=None, count=1
    ):
        raise NoMoreEvents


async def stream_slot(request: Request, settings: SettingsDep) -> AsyncIterator[None]:
    """One of this process's ``max_event_streams`` slots, held until the stream has ended
    (FastAPI runs a dependency's exit after the response is sent); 503 when none is free."""
    state = request.app.state
    if state.event_streams >= settings.max_event_streams:
        raise ServiceUnavailable(
            f"{state.event_streams} event streams are open on this server, its limit "
            f"(ECPLAN_MAX_EVENT_STREAMS = {settings.max_event_streams}): retry later"
        )
    state.event_streams += 1
    try:
        yield
    finally:
        state.event_streams -= 1


@router.get(
    "/{job_id}/events",
    response_class=EventSourceResponse,
    summary="Server-Sent Events: state, iteration, iterate, final (then the stream closes)",
    description="Every event of the job has an id; reconnecting with Last-Event-ID (or "
    "?after=) resumes after it (204 No Content for a finished job with nothing after it: "
    "an EventSource then stops reconnecting). A client that connects late gets the whole "
    "history, then the live events. Should the job store fail mid-stream, an `error` event "
    "(no id: it is no event of the job) gives the reason and the stream closes: reconnect "
    "from the last id.",
    responses={
        # its errors are JSON, not the stream's media type
        **{
            code: {
                **{k: v for k, v in spec.items() if k != "model"},
                "content": {"application/json": {"schema": ERROR_BODY_REF}},
            }
            for code, spec in {**ERROR_RESPONSES, 404: error("Unknown job")}.items()
        },
        204: {"description": "A finished job with no event after the cursor"},
    },
)
async def plan_events(
    job: JobDep,
    store: StoreDep,
    settings: SettingsDep,
    cursor: Annotated[str, Depends(resume_from)],
    _left: Annotated[None, Depends(events_left)],
    # last: a full pool had answered 503 before the key, the job and the cursor were judged
    _slot: Annotated[None, Depends(stream_slot)],
) -> AsyncIterable[ServerSentEvent]:
    async for event in _events(job["id"], cursor, job["state"] in jobs.TERMINAL, store, settings):
        yield event


async def _events(
    job_id: str, cursor: str, finished: bool, store: JobStore, settings: ApiSettings
) -> AsyncIterable[ServerSentEvent]:
    while True:
        try:
            batch = await store.read_events(
                job_id, cursor, block_ms=None if finished else settings.sse_block_ms
            )
        except RedisError as exc:
            yield ServerSentEvent(event="error", data={"detail": f"job store unavailable: {exc}"})
            return
        if not batch:
            if finished:
                return
            try:
                rec = await store.get(job_id)
            except RedisError:
                continue
            finished = rec is None or rec["state"] in jobs.TERMINAL
            continue
        for entry_id, event, data in batch:
            cursor = entry_id
            yield ServerSentEvent(raw_data=data, event=event, id=entry_id)
            if event == "final":
                return

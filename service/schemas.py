"""Request and response models of the REST API (documented in OpenAPI)."""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from worker.planning.result import IterationInfo, SolveReport

# succeeded: a plan (IPOPT converged, every independent check passed); not_converged: the solve
# ran to its end without one (report and result kept); failed: it did not run to its end
State = Literal["queued", "running", "succeeded", "not_converged", "failed", "cancelled"]


class PlanRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scenario: dict[str, Any] | str = Field(
        description="A full scenario object (see GET /v1/scenarios/{name}) or the name of a "
        "bundled scenario.",
        examples=["disk_two_fingers"],
    )
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="Merged into the scenario: keys may be dotted paths, list items by "
        'index, e.g. {"horizon.N": 40, "objects.0.mass": 0.4} (or "objects[0].mass"); an '
        "object of another kind or type replaces the one it lands on, {} clears one.",
    )
    time_limit_s: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        strict=True,  # a number: JSON's true is not 1 s
        description="Wall-time limit of the solve; capped by the server's maximum.",
    )


class ErrorItem(BaseModel):
    path: str = Field(description="JSON path in the scenario (or request), e.g. horizon.N.")
    message: str


class ErrorBody(BaseModel):
    detail: str
    errors: list[ErrorItem] = Field(default_factory=list)


class NoResult(ErrorBody):
    """Why a job's result cannot be served (409)."""

    state: State | None = Field(None, description="The job's state, when that is why.")


def header(description: str) -> dict[str, Any]:
    """A response header as OpenAPI declares one."""
    return {"description": description, "schema": {"type": "string"}}


def error(description: str, model: type[BaseModel] = ErrorBody, **headers: str) -> dict[str, Any]:
    """An error response as the routes declare it: its body (``ErrorBody``: service.errors
    writes every error so) and the headers it carries (``Retry_After`` for Retry-After)."""
    spec: dict[str, Any] = {"model": model, "description": description}
    if headers:
        spec["headers"] = {k.replace("_", "-"): header(v) for k, v in headers.items()}
    return spec


#: The error bodies every /v1 route may answer with.
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: error(
        "API keys are set and none, or an unknown one, was given",
        WWW_Authenticate="Bearer: the key goes in an Authorization: Bearer header",
    ),
    422: error("Invalid request, each error at its path"),
    503: error("Redis or the broker unreachable", Retry_After="Seconds to wait before retrying"),
}


class Progress(IterationInfo):
    """The latest IPOPT iteration of a running job, and the seconds since it started."""

    elapsed_s: float = 0.0


class JobLinks(BaseModel):
    self: str
    events: str
    result: str
    scenario: str = Field(description="The job's validated scenario (after overrides).")


LISTED_OVERRIDE_CHARS = 500  # an override value's JSON, at most, in a listing


class JobSummary(BaseModel):
    id: str
    state: State
    scenario_name: str
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="The submission's overrides as given (none: {}; infinite bounds as "
        '"Infinity" / "-Infinity", as the scenario writes them): what tells this job from '
        "others of the same scenario. In a listing, a value longer than "
        f"{LISTED_OVERRIDE_CHARS} characters of JSON is left out and its key named in "
        "overrides_elided; GET /v1/plans/{id} has them all.",
    )
    overrides_elided: list[str] = Field(
        default_factory=list, description="The override keys whose long values a listing omits."
    )
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    links: JobLinks


class JobStatus(JobSummary):
    time_limit_s: float
    estimated_variables: int = 0
    deliveries: int = Field(0, description="How many times a worker started this job.")
    released: bool = Field(
        False,
        description="A running job that no worker runs just now: the one that ran it died or "
        "gave it back (stopped), and it waits in the queue for another delivery, which starts "
        "it again from scratch.",
    )
    cancel_requested: bool = False
    progress: Progress | None = None
    report: SolveReport | None = None
    error: str | None = Field(
        None,
        description="Why a failed job has no plan (an exception, the time limit, IPOPT unable "
        "to run) or why a not_converged job's plan is not valid (IPOPT's status, or the "
        "independent checks that failed; its result is kept).",
    )
    note: str | None = Field(
        None,
        description="Set on a succeeded job whose solve was cut short, e.g. by the time limit "
        "during a later guess of solver.guesses: what the plan returned is.",
    )


class JobPage(BaseModel):
    items: list[JobSummary]
    total: int
    offset: int
    limit: int
    next: str | None = Field(None, description="The next page, relative to the server.")


class ScenarioInfo(BaseModel):
    name: str
    description: str


class Readiness(BaseModel):
    redis: str
    workers: list[str]


def _ts(v: Any) -> datetime | None:
    return datetime.fromtimestamp(float(v), UTC) if v not in (None, "") else None


def links(job_id: str) -> JobLinks:
    base = f"/v1/plans/{job_id}"
    return JobLinks(
        self=base, events=f"{base}/events", result=f"{base}/result", scenario=f"{base}/scenario"
    )


def _as_json(value: Any) -> Any:
    """``value`` with its non-finite numbers as the scenario writes them ("Infinity",
    "-Infinity", "NaN"): the response encoder had written a bound of -Infinity as null,
    which the API refuses when the overrides are submitted again."""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    if isinstance(value, dict):
        return {k: _as_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_as_json(v) for v in value]
    return value


def _overrides(rec: dict[str, Any], listed: bool) -> tuple[dict[str, Any], list[str]]:
    """The record's overrides, and (in a listing) the keys of those left out for length: a
    listing had repeated every job's full overrides (1.9 MB each at most)."""
    given = _as_json(rec.get("overrides") or {})
    if not listed:
        return given, []
    kept, elided = {}, []
    for k, v in given.items():
        if len(json.dumps(v)) > LISTED_OVERRIDE_CHARS:
            elided.append(k)
        else:
            kept[k] = v
    return kept, elided


def summary(rec: dict[str, Any], listed: bool = True) -> JobSummary:
    overrides, elided = _overrides(rec, listed)
    return JobSummary(
        id=rec["id"],
        state=rec["state"],
        scenario_name=rec.get("scenario_name", ""),
        overrides=overrides,
        overrides_elided=elided,
        created_at=_ts(rec["created_at"]),
        started_at=_ts(rec.get("started_at")),
        finished_at=_ts(rec.get("finished_at")),
        links=links(rec["id"]),
    )


def status(rec: dict[str, Any]) -> JobStatus:
    return JobStatus(
        **summary(rec, listed=False).model_dump(),
        time_limit_s=float(rec.get("time_limit_s") or 0),
        estimated_variables=int(rec.get("estimated_variables") or 0),
        deliveries=int(rec.get("deliveries") or 0),
        # the worker's name cleared by RECLAIM, RELEASE_LOST or GIVE_BACK (worker.jobs)
        released=rec.get("state") == "running" and rec.get("worker") == "",
        cancel_requested=bool(rec.get("cancel_requested_at")),
        progress=rec.get("progress") or None,
        report=rec.get("report") or None,
        error=rec.get("error") or None,
        note=rec.get("note") or None,
    )

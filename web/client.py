"""HTTP/SSE client of the planning API (issue 5), with httpx.

Only the pydantic contracts are used to decode results; nothing here imports casadi.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx

from worker import jobs
from worker.planning.result import PlanResult, Trajectory
from worker.planning.scenario import Scenario

log = logging.getLogger(__name__)

FINAL_STATES = jobs.TERMINAL  # the job states that end a job


@dataclass
class SseEvent:
    event: str
    data: Any
    id: str | None = None


OVERRIDES_SHOWN = 60  # characters of a job's overrides in a one-line label


def overrides_text(overrides: Any, elided: Any = (), limit: int = OVERRIDES_SHOWN) -> str:
    """A job's overrides (``JobSummary.overrides``) on one line, ``key=value, ...`` with
    the values as JSON (``key=…`` for those the listing left out, ``elided``), cut to
    ``limit`` characters: what tells variants of one scenario apart in a list of jobs. ''
    for none (or an older server's summary without them)."""
    parts = [
        f"{k}={json.dumps(v, separators=(',', ':'), ensure_ascii=False)}"
        for k, v in (overrides.items() if isinstance(overrides, dict) else ())
    ]
    parts += [f"{k}=…" for k in (elided if isinstance(elided, list) else ())]
    text = ", ".join(parts)
    return text if len(text) <= limit else text[: limit - 1] + "…"


SEGMENT = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")  # job ids (hex) and scenario names


def segment(text: str) -> str:
    """``text`` as one URL path segment; an ApiError for anything that is not a job id or a
    scenario name, so that what a user types ("x/../y", "x/result", "?") cannot reach
    another endpoint: the API's server decodes %2F before routing."""
    if not SEGMENT.match(text) or text in (".", ".."):
        raise ApiError(f"{text!r} is not a job id or scenario name (letters, digits, _ . -)")
    return text


def parse_sse(lines: Iterator[str]) -> Iterator[SseEvent]:
    """Server-Sent Events from an iterator of text lines (WHATWG event-stream format)."""
    event, data, eid = "message", [], None
    for raw in lines:
        line = raw.rstrip("\r\n")
        if not line:
            if data:
                text = "\n".join(data)
                try:
                    payload: Any = json.loads(text)
                except json.JSONDecodeError:
                    payload = text
                yield SseEvent(event, payload, eid)
            event, data = "message", []
            continue
        if line.startswith(":"):
            continue  # comment / keep-alive ping
        field, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if field == "event":
            event = value
        elif field == "data":
            data.append(value)
        elif field == "id":
            eid = value


def trajectory_of(data: Any) -> Trajectory | None:
    """The Trajectory in an ``iterate`` event (bare, or under a ``trajectory`` key)."""
    if isinstance(data, dict):
        if "trajectory" in data and isinstance(data["trajectory"], dict):
            data = data["trajectory"]
        try:
            return Trajectory.model_validate(data)
        except ValueError:
            return None
    return None


class ApiError(RuntimeError):
    pass


class ApiClient:
    """A thin client: every call opens its own request, so sessions may share one client."""

    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 10.0):
        self.base_url = base_url.rstrip("/")
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, path: str, detail: bool = False, **kw: Any) -> Any:
        """The JSON answer; ApiError for a transport error or an HTTP error (with
        ``detail``: the API's own ``detail`` where it gives one)."""
        try:
            r = self._http.request(method, path, **kw)
        except httpx.HTTPError as exc:
            raise ApiError(f"{method} {path}: {exc}") from exc
        if r.status_code >= 400:
            said = None
            if detail and "json" in r.headers.get("content-type", ""):
                said = r.json().get("detail")
            raise ApiError(str(said or f"{method} {path}: HTTP {r.status_code} {r.text[:200]}"))
        return r.json()

    def _get(self, path: str, **kw: Any) -> Any:
        return self._request("GET", path, **kw)

    def cancel_plan(self, plan_id: str) -> dict[str, Any]:
        """``DELETE /v1/plans/{id}``: a queued job is cancelled at once, a running one stops
        within seconds. The job's status; ApiError if it had finished already (409)."""
        return self._request("DELETE", f"/v1/plans/{segment(plan_id)}", detail=True)

    def list_plans(self, limit: int = 20) -> list[dict[str, Any]]:
        data = self._get("/v1/plans", params={"limit": limit})
        if isinstance(data, dict):
            for key in ("items", "plans", "jobs", "results", "data"):
                if isinstance(data.get(key), list):
                    return data[key]
            return []
        return list(data)

    def get_plan(self, plan_id: str) -> dict[str, Any]:
        return self._get(f"/v1/plans/{segment(plan_id)}")

    def get_result(self, plan_id: str) -> PlanResult:
        return PlanResult.model_validate(self._get(f"/v1/plans/{segment(plan_id)}/result"))

    def get_scenario(self, name: str) -> Scenario:
        return Scenario.model_validate(self._get(f"/v1/scenarios/{segment(name)}"))

    def get_plan_scenario(self, plan_id: str) -> Scenario:
        """The job's own scenario as the API validated it (``GET /v1/plans/{id}/scenario``)."""
        return Scenario.model_validate(self._get(f"/v1/plans/{segment(plan_id)}/scenario"))

    def scenario_of(self, plan: dict[str, Any]) -> Scenario | None:
        """The scenario of a job record: embedded in it, else the job's own scenario from the
        API (inline scenarios and overrides included), else -- for an API without that
        endpoint -- the bundled scenario of the same name."""
        sc = plan.get("scenario")
        if isinstance(sc, dict):
            try:
                return Scenario.model_validate(sc)
            except ValueError:
                pass
        links = plan.get("links") if isinstance(plan.get("links"), dict) else {}
        plan_id = plan.get("id")
        link = links.get("scenario") or (f"/v1/plans/{plan_id}/scenario" if plan_id else None)
        if isinstance(link, str):
            try:
                return Scenario.model_validate(self._get(link))
            except (ApiError, ValueError):
                log.warning("job %s: no scenario from %s; trying the bundled one", plan_id, link)
        name = sc if isinstance(sc, str) else plan.get("scenario_name")
        if isinstance(name, str):
            try:
                return self.get_scenario(name)
            except (ApiError, ValueError):
                return None
        return None

    def events(
        self, plan_id: str, stop: Any = None, retry_s: float = 1.0, max_retries: int = 30
    ) -> Iterator[SseEvent]:
        """Follow ``/v1/plans/{id}/events`` until the ``final`` event; reconnects with
        ``Last-Event-ID`` after a dropped connection, waiting ``retry_s`` and then twice as
        long each time, up to 10 ``retry_s`` (30 tries: ~4.5 min of an unreachable API by
        default). Raises ApiError once ``max_retries`` reconnections in a row have failed:
        the stream is lost, not ended. ``stop``: an object with ``is_set()``."""
        last_id: str | None = None
        failures = 0
        why = "the stream ended without its final event"
        while not (stop is not None and stop.is_set()):
            headers = {"Accept": "text/event-stream"}
            if last_id is not None:
                headers["Last-Event-ID"] = last_id
            try:
                with self._http.stream(
                    "GET",
                    f"/v1/plans/{segment(plan_id)}/events",
                    headers=headers,
                    timeout=httpx.Timeout(10.0, read=60.0),
                ) as r:
                    if r.status_code == 404:
                        raise ApiError(f"plan {plan_id} not found")
                    if r.status_code == 204:  # finished, nothing after last_id: the end
                        return
                    r.raise_for_status()
                    for ev in parse_sse(r.iter_lines()):
                        failures = 0
                        if ev.id is not None:
                            last_id = ev.id
                        yield ev
                        if ev.event == "final" or (stop is not None and stop.is_set()):
                            return
            except ApiError:
                raise
            except httpx.HTTPError as exc:
                why = f"{type(exc).__name__}: {exc}"
            # The stream ended without a final event: the job may have finished meanwhile.
            try:
                state = self.get_plan(plan_id).get("state")
            except ApiError:
                state = None
            if state in FINAL_STATES and last_id is None:
                return
            failures += 1  # one per attempt that brought nothing
            if failures > max_retries:
                raise ApiError(
                    f"lost the events of job {plan_id}: {max_retries} reconnections failed ({why})"
                )
            time.sleep(retry_s * min(2 ** (failures - 1), 10))

"""The viewer's API client (web/client.py): what a user types never leaves its path segment."""

from __future__ import annotations

import pytest

from web.client import ApiClient, ApiError, overrides_text


@pytest.mark.parametrize("typed", ["x/result", "nope/../x", "..", "a?b=1", "a#b", "", "a" * 65])
def test_a_typed_job_id_that_is_not_one_is_refused_before_any_request(typed):
    api = ApiClient("http://127.0.0.1:9")  # nothing listens there: a request would say so
    for call in (
        api.get_plan,
        api.get_result,
        api.get_plan_scenario,
        api.get_scenario,
        api.cancel_plan,
    ):
        with pytest.raises(ApiError, match="is not a job id or scenario name"):
            call(typed)
    with pytest.raises(ApiError, match="is not a job id or scenario name"):
        next(api.events(typed))


def test_a_well_formed_id_is_requested():
    api = ApiClient("http://127.0.0.1:9")
    with pytest.raises(ApiError) as exc:
        api.get_plan("0123456789abcdef0123456789abcdef")
    assert "is not a job id" not in str(exc.value)  # it got as far as the (absent) server


def test_an_event_stream_that_cannot_be_reached_again_is_lost_not_ended():
    """The viewer had given up after ~15 s of an unreachable API (two failures counted per
    try) and taken the silence for the job's end: it showed "running" for ever."""
    from worker.cli.service_cmds import free_port

    api = ApiClient(f"http://127.0.0.1:{free_port()}")
    job = "0" * 32
    with pytest.raises(ApiError, match=f"lost the events of job {job}: 3 reconnections failed"):
        list(api.events(job, retry_s=0.01, max_retries=3))


def test_overrides_text_names_a_variant_on_one_line():
    assert overrides_text({}) == "" and overrides_text(None) == ""
    assert overrides_text({"horizon.N": 40, "objects.0.name": "é"}) == (
        'horizon.N=40, objects.0.name="é"'
    )
    assert overrides_text({"horizon.N": 40}, ["guess.waypoints"]) == (
        "horizon.N=40, guess.waypoints=…"
    )
    long = overrides_text({"cost": [{"kind": "acceleration", "weight": 1.0}] * 5}, limit=30)
    assert len(long) == 30 and long.endswith("…") and long.startswith('cost=[{"kind"')


def test_a_stream_resumed_past_a_finished_job_s_end_ends_on_204():
    """The viewer's client reconnects with Last-Event-ID when a stream ends without its final
    event; a finished job with nothing after that id answers 204 (an empty 200 before), and
    the client then ends instead of retrying 30 times."""
    import httpx

    calls: list[str | None] = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request.headers.get("Last-Event-ID"))
        if request.url.path.endswith("/events"):
            if request.headers.get("Last-Event-ID") is None:  # cut before its final event
                return httpx.Response(200, text="id: 1-0\nevent: state\ndata: {}\n\n")
            return httpx.Response(204)
        return httpx.Response(200, json={"state": "succeeded"})

    api = ApiClient("http://api")
    api._http = httpx.Client(base_url="http://api", transport=httpx.MockTransport(handler))
    events = list(api.events("0" * 32, retry_s=0.01, max_retries=3))
    assert [e.event for e in events] == ["state"]
    assert calls == [None, None, "1-0"]  # the stream, the job's state, the resume: 204

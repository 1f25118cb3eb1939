"""API behaviour with a real Redis and no workers (jobs stay queued)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

from worker import jobs
from worker.cli.service_cmds import free_port
from worker.planning.library import load_scenario, scenario_dict

SMALL = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10}}


def test_api_process_never_imports_casadi():
    code = (
        "import sys, service.app, service.main\n"
        "from fastapi.testclient import TestClient\n"
        "TestClient(service.main.app).get('/openapi.json').raise_for_status()\n"
        "heavy = ('casadi', 'worker.tasks', 'worker.planning.solve')\n"
        "bad = [m for m in heavy if m in sys.modules]\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr


def test_submit_queues_one_task_by_name(client, r):
    resp = client.post("/v1/plans", json=SMALL)
    assert resp.status_code == 202, resp.text
    body = resp.json()
    assert resp.headers["location"] == f"/v1/plans/{body['id']}"
    assert body["state"] == "queued" and body["scenario_name"] == "disk_push_small"
    assert r.llen("ecplan") == 1
    message = json.loads(r.lindex("ecplan", 0))
    assert message["headers"]["task"] == jobs.TASK_SOLVE
    assert message["headers"]["id"] == body["id"]
    assert client.get(f"/v1/plans/{body['id']}").json()["state"] == "queued"
    assert client.get(f"/v1/plans/{body['id']}/result").status_code == 409


def test_full_scenario_object_accepted(client):
    data = scenario_dict("disk_push_small")
    resp = client.post("/v1/plans", json={"scenario": data, "overrides": {"horizon.N": 12}})
    assert resp.status_code == 202, resp.text
    assert json.loads(resp.text)["scenario_name"] == data["name"]


def test_time_limit_capped_by_server_maximum(make_client):
    c = make_client(time_limit_max_s=60)  # the default (900 s) left unset: capped too
    resp = c.post("/v1/plans", json={**SMALL, "time_limit_s": 1e6})
    assert resp.json()["time_limit_s"] == 60
    assert c.post("/v1/plans", json=SMALL).json()["time_limit_s"] == 60


def test_limits_body_horizon_variables(make_client, r):
    c = make_client(max_body_bytes=4096, max_horizon_n=50, max_variables=300)
    big = {"scenario": "disk_push_small", "overrides": {"description": "x" * 10_000}}
    resp = c.post("/v1/plans", json=big)
    assert resp.status_code == 413 and resp.headers["content-type"] == "application/json"
    message = resp.json()["errors"][0]["message"]
    assert message.startswith("the request body is 10") and "at most 4096 bytes" in message
    # without a Content-Length (chunked): the same answer once the body passes the limit
    chunks = iter([json.dumps(big).encode()[i : i + 1000] for i in range(0, 11_000, 1000)])
    resp = c.post("/v1/plans", content=chunks, headers={"content-type": "application/json"})
    assert resp.status_code == 413 and resp.json()["detail"] == "request body too large"
    assert resp.json()["errors"][0]["message"] == (
        "the request body passes this server's limit of 4096 bytes (ECPLAN_MAX_BODY_BYTES)"
    )
    # a compressed body: 415 naming the encoding (it had been read as text: "not UTF-8")
    import gzip

    resp = c.post(
        "/v1/plans",
        content=gzip.compress(json.dumps(SMALL).encode()),
        headers={"content-type": "application/json", "content-encoding": "gzip"},
    )
    assert resp.status_code == 415 and "Content-Encoding 'gzip' is not supported" in resp.text
    # a request without a body is served whatever it declares
    assert c.get("/v1/plans", headers={"content-encoding": "gzip"}).status_code == 200
    resp = c.post("/v1/plans", json={"scenario": "disk_push_small", "overrides": {"horizon.N": 51}})
    assert resp.status_code == 413 and resp.json()["errors"][0]["path"] == "horizon.N"
    resp = c.post("/v1/plans", json={"scenario": "disk_push_small", "overrides": {"horizon.N": 50}})
    assert resp.status_code == 413 and "NLP variables" in resp.json()["errors"][0]["message"]
    assert r.llen("ecplan") == 0 and not r.keys("ecplan:job:*")


def test_malformed_requests_422_with_paths(client, r):
    resp = client.post("/v1/plans", json={"overrides": {}})
    assert resp.status_code == 422 and resp.json()["errors"][0]["path"] == "scenario"
    resp = client.post(
        "/v1/plans", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert resp.status_code == 422
    resp = client.post("/v1/plans", json={"scenario": "disk_push_small", "extra": 1})
    assert resp.status_code == 422 and resp.json()["errors"][0]["path"] == "extra"
    resp = client.post("/v1/plans", json={"scenario": "disk_push_small", "overides": {}})
    assert resp.status_code == 422
    assert resp.json()["errors"] == [
        {
            "path": "overides",
            "message": "overides Extra inputs are not permitted (did you mean 'overrides'?)",
        }
    ]
    resp = client.post("/v1/plans", json={**SMALL, "overrides": {"horizon.N.x": 3}})
    assert resp.status_code == 422
    bad_option = {"solver.warm_ipopt": {"mu_strategy": "fast"}}  # not one of IPOPT's values
    resp = client.post("/v1/plans", json={**SMALL, "overrides": bad_option})
    assert resp.status_code == 422
    assert resp.json()["errors"][0]["path"] == "solver.warm_ipopt.mu_strategy"
    # a value that is no member of a union: one error at its own path, not one per member
    resp = client.post("/v1/plans", json={"scenario": ["disk_push_small"]})
    assert resp.status_code == 422
    assert resp.json()["errors"] == [
        {
            "path": "scenario",
            "message": 'scenario must be a JSON object or a string (got ["disk_push_small"])',
        }
    ]
    resp = client.post("/v1/plans", json={**SMALL, "overrides": {"solver.ipopt": {"tol": [1]}}})
    assert resp.status_code == 422
    assert resp.json()["errors"] == [
        {
            "path": "solver.ipopt.tol",
            "message": "solver.ipopt.tol must be a finite number (got [1])",
        }
    ]
    # a list index in a digit that is not an ASCII one: an error of the path, not a 500
    resp = client.post("/v1/plans", json={**SMALL, "overrides": {"manipulators.\u00b2.x": 1}})
    assert resp.status_code == 422
    assert resp.json()["errors"][0]["message"] == (
        "override manipulators.\u00b2.x: no element \u00b2 in a list of 1"
    )
    assert r.llen("ecplan") == 0 and not r.keys("ecplan:job:*")


def test_a_rest_on_edge_too_steep_to_carry_the_object_is_refused_not_queued(client, r):
    """The engine's own placement finds it (a job would fail at once): refused at submission."""
    data = scenario_dict("disk_push_small")
    data["environment"]["segments"].append({"name": "steep", "a": [0.0, -0.2], "b": [0.049, 0.3]})
    data["objects"][0]["rest_on"] = ["steep"]
    resp = client.post("/v1/plans", json={"scenario": data})
    assert resp.status_code == 422, resp.text
    (err,) = resp.json()["errors"]
    assert err["path"] == "objects[0].rest_on"
    assert "on edge 'steep' gravity rolls the object from rest" in err["message"]
    assert r.llen("ecplan") == 0 and not r.keys("ecplan:job:*")


def test_a_body_nested_too_deeply_is_refused_saying_so(client, r):
    deep = '{"scenario": "disk_push_small", "overrides": {"description": ' + "[" * 5000
    deep += "]" * 5000 + "}}"
    resp = client.post("/v1/plans", content=deep, headers={"content-type": "application/json"})
    assert resp.status_code == 422
    assert resp.json()["errors"] == [
        {"path": "$", "message": "the request body is JSON nested too deeply to read"}
    ]
    assert r.llen("ecplan") == 0 and not r.keys("ecplan:job:*")


def _unicode_only(obj: dict) -> dict:
    for k, v in obj.items():
        for text in (k, *(v if isinstance(v, list) else [v])):
            if isinstance(text, str):
                text.encode("utf-8")  # raises on a lone surrogate
    return obj


@pytest.mark.parametrize(
    "body, path, why",
    [
        (  # a dotted key deeper than the JSON parser's limit: a RecursionError, a 500
            '{"scenario": "disk_push_small", "overrides": {"solver.ipopt.tol.'
            + ".".join(["a"] * 1000)
            + '": 1}}',
            "solver.ipopt.tol.a.a.a",
            "1003 levels deep (at most 32)",
        ),
        (  # a lone surrogate echoed in the message could not be encoded: a 500
            '{"scenario": "\\ud800"}',
            "scenario",
            "is not a bundled scenario",
        ),
        (  # pydantic's "unable to parse raw data as a unicode string"
            '{"scenario": "disk_push_small", "extra\\ud800": 1}',
            "$",
            "holds a lone UTF-16 surrogate",
        ),
        ('{"scenario": "disk_push_small", "time_limit_s": true}', "time_limit_s", "valid number"),
        ('{"scenario": "disk_push_small", "time_limit_s": 1e400}', "time_limit_s", "finite"),
        (  # 400 "There was an error parsing the body"
            b'{"scenario": "disk_push_small\xff"}',
            "$",
            "not valid JSON: not UTF-8",
        ),
        (
            '{"scenario": "disk_push_small", "overrides": {"horizon.N": 1' + "0" * 5000 + "}}",
            "$",
            "not valid JSON here: Exceeds the limit",
        ),
    ],
)
def test_odd_requests_are_422_at_their_path_not_500_or_400(client, r, body, path, why):
    headers = {"content-type": "application/json"}
    resp = client.post("/v1/plans", content=body, headers=headers)
    assert resp.status_code == 422, resp.text
    # valid Unicode throughout: an echoed lone surrogate is its escape's text, not the
    # escape (strict decoders refuse a lone surrogate)
    json.loads(resp.content.decode("utf-8"), object_hook=_unicode_only)
    errs = resp.json()["errors"]
    assert any(e["path"].startswith(path) and why in e["message"] for e in errs), errs
    assert r.llen("ecplan") == 0 and not r.keys("ecplan:job:*")


def test_a_jobs_scenario_writes_an_unbounded_box_as_the_contract_reads_it(client):
    """FastAPI's encoder wrote the infinite bounds as null, which the API itself refused
    when the scenario was submitted again, and the viewer fell back to the bundled one."""
    data = load_scenario("disk_push_small", {"horizon.N": 10}).model_dump(mode="json")
    del data["manipulators"][0]["workspace"]
    resp = client.post("/v1/plans", json={"scenario": data})
    assert resp.status_code == 202, resp.text
    got = client.get(f"/v1/plans/{resp.json()['id']}/scenario")
    assert got.status_code == 200 and got.headers["content-type"] == "application/json"
    ws = got.json()["manipulators"][0]["workspace"]
    assert ws == {"x": ["-Infinity", "Infinity"], "y": ["-Infinity", "Infinity"]}
    again = client.post("/v1/plans", json={"scenario": got.json()})
    assert again.status_code == 202, again.text


def test_ipopt_options_naming_a_file_on_the_worker_are_refused_unless_allowed(make_client, r):
    body = {
        **SMALL,
        "overrides": {
            "solver.ipopt": {"output_file": "/etc/ecplan-would-be-overwritten"},
            "solver.cold_ipopt": {"hsllib": "/tmp/anything.so", "bound_push": 1e-3},
        },
    }
    resp = make_client().post("/v1/plans", json=body)
    assert resp.status_code == 422
    paths = [e["path"] for e in resp.json()["errors"]]
    assert paths == ["solver.ipopt.output_file", "solver.cold_ipopt.hsllib"]
    assert "ECPLAN_ALLOW_IPOPT_FILES" in resp.json()["errors"][0]["message"]
    assert r.llen("ecplan") == 0 and not r.keys("ecplan:job:*")
    assert make_client(allow_ipopt_files=True).post("/v1/plans", json=body).status_code == 202


def test_idempotency_key_returns_same_job(client, r):
    h = {"Idempotency-Key": "abc-1"}
    first = client.post("/v1/plans", json=SMALL, headers=h)
    again = client.post("/v1/plans", json=SMALL, headers=h)
    assert first.status_code == 202 and again.status_code == 200
    assert again.headers["idempotent-replayed"] == "true"
    assert first.json()["id"] == again.json()["id"]
    assert r.llen("ecplan") == 1
    other = client.post("/v1/plans", json={**SMALL, "overrides": {"horizon.N": 11}}, headers=h)
    assert other.status_code == 422 and other.json()["errors"][0]["path"] == "Idempotency-Key"
    assert client.post("/v1/plans", json=SMALL).json()["id"] != first.json()["id"]


def test_an_idempotency_key_whose_job_expired_makes_a_new_job(client, r):
    """The key had outlived its job (24 h against the job's TTL): every retry got 409 "being
    created" for the rest of the day."""
    h = {"Idempotency-Key": "abc-2"}
    first = client.post("/v1/plans", json=SMALL, headers=h).json()["id"]
    key = jobs.idempotency_key("", "abc-2")
    job, digest, claimed = r.get(key).split(" ")
    assert job == first and float(claimed) <= jobs.now()
    r.delete(jobs.job_key(first))  # the job's record expired
    # just claimed: as for a job that is still being created, 409
    assert client.post("/v1/plans", json=SMALL, headers=h).status_code == 409
    r.set(key, f"{job} {digest} {jobs.now() - 60}", keepttl=True)  # claimed a minute ago
    again = client.post("/v1/plans", json=SMALL, headers=h)
    assert again.status_code == 202, again.text
    assert again.json()["id"] != first and r.get(key).split(" ")[0] == again.json()["id"]
    replay = client.post("/v1/plans", json=SMALL, headers=h)
    assert replay.status_code == 200 and replay.json()["id"] == again.json()["id"]


def test_cancel_queued_job_and_event_history(client, r):
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    resp = client.delete(f"/v1/plans/{job_id}")
    assert resp.status_code == 200 and resp.json()["state"] == "cancelled"
    assert client.delete(f"/v1/plans/{job_id}").status_code == 200
    assert r.exists(jobs.cancel_key(job_id))
    with client.stream("GET", f"/v1/plans/{job_id}/events") as s:
        text = "".join(s.iter_text())
    assert text.count("event: state") == 2 and text.count("event: final") == 1
    assert '"state":"cancelled"' in text and text.count("id: ") == 3
    result = client.get(f"/v1/plans/{job_id}/result")
    assert result.status_code == 409 and result.json()["state"] == "cancelled"


def test_unknown_job_404_and_bad_event_id_422(client):
    assert client.get("/v1/plans/nope").status_code == 404
    assert client.delete("/v1/plans/nope").status_code == 404
    assert client.get("/v1/plans/nope/result").status_code == 404
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    client.delete(f"/v1/plans/{job_id}")  # now it has a cancel key too
    for other in (f"{job_id}:events", f"{job_id}:cancel", f"{job_id}%3Aevents"):
        # another key of the job, not a job: looked up nowhere (was a 503 from Redis)
        assert client.get(f"/v1/plans/{other}").status_code == 404
        assert client.delete(f"/v1/plans/{other}").status_code == 404
    assert client.get(f"/v1/plans/{job_id.upper()}").status_code == 404
    # however long: 404 (an id over 64 characters had been 422), its echo cut short
    resp = client.get(f"/v1/plans/{'a' * 5000}")
    assert resp.status_code == 404 and len(resp.json()["detail"]) < 100
    resp = client.get(f"/v1/plans/{job_id}/events", headers={"Last-Event-ID": "zzz"})
    assert resp.status_code == 422
    assert resp.json()["errors"] == [
        {"path": "last-event-id", "message": "last-event-id is not an event id like 1712-0: 'zzz'"}
    ]
    resp = client.get(f"/v1/plans/{job_id}/events", params={"after": "-3"})
    assert resp.status_code == 422
    assert resp.json()["errors"][0]["path"] == "after"  # the parameter the caller used


def test_list_paginated(client):
    ids = [client.post("/v1/plans", json=SMALL).json()["id"] for _ in range(5)]
    page = client.get("/v1/plans", params={"limit": 2}).json()
    assert page["total"] == 5 and [i["id"] for i in page["items"]] == ids[::-1][:2]
    assert page["next"] is not None and "offset=2" in page["next"]
    last = client.get("/v1/plans", params={"limit": 2, "offset": 4}).json()
    assert [i["id"] for i in last["items"]] == [ids[0]] and last["next"] is None


def test_a_job_lists_the_overrides_it_was_submitted_with(client):
    """Jobs of one scenario with different overrides had been listed alike (the viewer's
    dropdown could not tell variants apart)."""
    bounds = {
        "scenario": "disk_push_small",
        "overrides": {"horizon.N": 12, "solver.ipopt": {"tol": 1e-7}},
    }
    a = client.post("/v1/plans", json=SMALL).json()
    b = client.post("/v1/plans", json=bounds).json()
    c = client.post("/v1/plans", json={"scenario": "disk_push_small"}).json()
    assert a["overrides"] == {"horizon.N": 10} and c["overrides"] == {}
    listed = {i["id"]: i["overrides"] for i in client.get("/v1/plans").json()["items"]}
    assert listed == {a["id"]: {"horizon.N": 10}, b["id"]: bounds["overrides"], c["id"]: {}}
    assert client.get(f"/v1/plans/{b['id']}").json()["overrides"] == bounds["overrides"]


def test_listed_overrides_are_bounded_and_keep_infinite_bounds_resubmittable(client):
    """A bound of -Infinity had come back as null (refused when submitted again), and the
    listing repeated each job's full overrides (1.9 MB each at most)."""
    box = {"manipulators.0.workspace.x": ["-Infinity", "Infinity"]}
    long = {"description": "x" * 2000}
    a = client.post("/v1/plans", json={"scenario": "disk_push_small", "overrides": {**box, **long}})
    assert a.status_code == 202, a.text
    job = client.get(f"/v1/plans/{a.json()['id']}").json()
    assert job["overrides"] == {**box, **long} and job["overrides_elided"] == []
    (item,) = client.get("/v1/plans").json()["items"]
    assert item["overrides"] == box and item["overrides_elided"] == ["description"]
    again = client.post(
        "/v1/plans", json={"scenario": "disk_push_small", "overrides": job["overrides"]}
    )
    assert again.status_code == 202, again.text


def test_expired_jobs_leave_the_total_and_the_pages(client, r):
    """The owner index kept expired jobs: the total counted them and pages came up short
    (total 258 with 1 item of 5 and a next link)."""
    ids = [client.post("/v1/plans", json=SMALL).json()["id"] for _ in range(4)]
    index = jobs.owner_index("")
    for job_id in ids[:2]:  # expired a week ago: record gone, index entry left behind
        r.delete(jobs.job_key(job_id))
        r.zadd(index, {job_id: jobs.now() - 8 * 24 * 3600})
    page = client.get("/v1/plans", params={"limit": 2}).json()
    assert page["total"] == 2 and [i["id"] for i in page["items"]] == ids[:1:-1]
    assert page["next"] is None and r.zcard(index) == 2


def test_the_owners_index_expires_and_a_submission_prunes_it(client, r):
    """The index of a key's jobs had no TTL and only GET /v1/plans pruned it: a key that
    only submits grew it without bound."""
    ttl = client.app.state.settings.result_ttl_s
    first = client.post("/v1/plans", json=SMALL).json()["id"]
    index = jobs.owner_index("")
    assert 0 < r.ttl(index) <= ttl
    r.zadd(index, {first: jobs.now() - ttl - 1})  # its job long expired
    client.post("/v1/plans", json=SMALL)
    assert first not in r.zrange(index, 0, -1) and r.zcard(index) == 1


def test_list_filtered_by_state(client, r):
    ids = [client.post("/v1/plans", json=SMALL).json()["id"] for _ in range(5)]
    for job_id in ids[1::2]:
        assert client.delete(f"/v1/plans/{job_id}").status_code == 200  # queued: cancelled
    r.delete(jobs.job_key(ids[0]))  # expired meanwhile: no longer listed, nor counted
    page = client.get("/v1/plans", params={"state": "cancelled", "limit": 1}).json()
    assert page["total"] == 2 and [i["id"] for i in page["items"]] == [ids[3]]
    assert "state=cancelled" in page["next"] and "offset=1" in page["next"]
    assert page["next"].startswith("/v1/plans?")  # relative: no client's Host header in it
    forged = client.get("/v1/plans?state=cancelled&limit=1", headers={"Host": "evil.example"})
    assert "evil" not in forged.json()["next"]
    rest = client.get(page["next"]).json()
    assert [i["id"] for i in rest["items"]] == [ids[1]] and rest["next"] is None
    both = client.get("/v1/plans", params=[("state", "queued"), ("state", "cancelled")]).json()
    assert [i["id"] for i in both["items"]] == ids[:0:-1] and both["total"] == 4
    assert client.get("/v1/plans", params={"state": "not_converged"}).json()["total"] == 0
    bad = client.get("/v1/plans", params={"state": "done"})
    assert bad.status_code == 422 and bad.json()["errors"][0]["path"].startswith("state")


def test_scenarios_endpoints(client):
    names = [s["name"] for s in client.get("/v1/scenarios").json()]
    assert {"disk_push_small", "disk_two_fingers"} <= set(names)
    assert client.get("/v1/scenarios/disk_push_small").json()["name"] == "disk_push_small"
    assert client.get("/v1/scenarios/nope").status_code == 404


def test_api_keys(make_client):
    c = make_client(api_keys="alpha, beta")
    assert c.get("/v1/plans").status_code == 401
    assert c.get("/v1/plans", headers={"Authorization": "Bearer gamma"}).status_code == 401
    assert c.get("/healthz").status_code == 200
    a = {"Authorization": "Bearer alpha"}
    b = {"Authorization": "Bearer beta"}
    job_id = c.post("/v1/plans", json=SMALL, headers=a).json()["id"]
    assert c.get(f"/v1/plans/{job_id}", headers=a).status_code == 200
    assert c.get(f"/v1/plans/{job_id}", headers=b).status_code == 404
    assert c.delete(f"/v1/plans/{job_id}", headers=b).status_code == 404
    assert c.get(f"/v1/plans/{job_id}/events", headers=b).status_code == 404
    assert c.get("/v1/plans", headers=b).json()["total"] == 0
    assert c.get("/v1/plans", headers=a).json()["total"] == 1
    # the same Idempotency-Key under two keys: two jobs
    h = {"Idempotency-Key": "k"}
    ja = c.post("/v1/plans", json=SMALL, headers={**a, **h}).json()["id"]
    jb = c.post("/v1/plans", json=SMALL, headers={**b, **h}).json()["id"]
    assert ja != jb


def test_redis_down_is_503_never_500(make_client):
    c = make_client(redis_url=f"redis://127.0.0.1:{free_port()}/0")
    job = "0" * 32  # of a job id's form: only Redis can say whether it exists
    for method, path, kw in [
        ("POST", "/v1/plans", {"json": SMALL}),
        ("GET", "/v1/plans", {}),
        ("GET", f"/v1/plans/{job}", {}),
        ("GET", f"/v1/plans/{job}/events", {}),
        ("DELETE", f"/v1/plans/{job}", {}),
        ("GET", "/readyz", {}),
    ]:
        resp = c.request(method, path, **kw)
        assert resp.status_code == 503, (path, resp.text)
        assert "Redis" in resp.json()["detail"]
    assert c.get("/healthz").status_code == 200


def test_readyz_without_workers_503(client):
    resp = client.get("/readyz")
    assert resp.status_code == 503 and "no worker" in resp.json()["detail"]


def test_an_idempotency_key_tells_overrides_in_another_order_apart(client):
    """The overrides are applied in turn, but the digest had sorted them: a body with the
    same keys in another order (another scenario) was replayed as the first job."""
    obj0 = client.get("/v1/scenarios/disk_push_small").json()["objects"][0]  # typed: replaces
    first = {"scenario": "disk_push_small", "overrides": {"objects.0": obj0, "objects.0.mass": 0.3}}
    other = {"scenario": "disk_push_small", "overrides": {"objects.0.mass": 0.3, "objects.0": obj0}}
    h = {"Idempotency-Key": "order"}
    resp = client.post("/v1/plans", json=first, headers=h)
    assert resp.status_code == 202, resp.text
    planned = client.get(f"/v1/plans/{resp.json()['id']}/scenario").json()
    assert planned["objects"][0]["mass"] == 0.3
    again = client.post("/v1/plans", json=other, headers=h)
    assert again.status_code == 422 and "different request body" in again.text, again.text
    # the scenario object's own key order is no other request
    inline = client.get("/v1/scenarios/disk_push_small").json()
    body = {"scenario": inline, "overrides": {"horizon.N": 10}}
    shuffled = {"overrides": {"horizon.N": 10}, "scenario": dict(reversed(list(inline.items())))}
    h = {"Idempotency-Key": "inline"}
    a = client.post("/v1/plans", json=body, headers=h)
    b = client.post("/v1/plans", json=shuffled, headers=h)
    assert a.status_code == 202 and b.status_code == 200 and a.json()["id"] == b.json()["id"]
    # nor an omitted time limit and the default one
    h = {"Idempotency-Key": "limit"}
    default = client.app.state.settings.time_limit_default_s
    a = client.post("/v1/plans", json=SMALL, headers=h)
    b = client.post("/v1/plans", json={**SMALL, "time_limit_s": default}, headers=h)
    assert a.status_code == 202 and b.status_code == 200 and a.json()["id"] == b.json()["id"]
    # nor are overrides in another order that plan the same scenario
    h = {"Idempotency-Key": "same"}
    one = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10, "horizon.T": 1.0}}
    two = {"scenario": "disk_push_small", "overrides": {"horizon.T": 1.0, "horizon.N": 10}}
    a, b = (client.post("/v1/plans", json=x, headers=h) for x in (one, two))
    assert a.status_code == 202 and b.status_code == 200 and a.json()["id"] == b.json()["id"]


def test_two_override_keys_for_one_field_are_refused(client):
    spelled = {"objects.00.mass": 0.2, "objects.0.mass": 0.3}  # the last had won
    resp = client.post("/v1/plans", json={"scenario": "disk_push_small", "overrides": spelled})
    assert resp.status_code == 422 and "(one field)" in resp.text
    # a nested object and a later dotted key into it layer, in order
    layered = {"horizon": {"N": 12}, "horizon.N": 14}
    resp = client.post("/v1/plans", json={"scenario": "disk_push_small", "overrides": layered})
    assert resp.status_code == 202
    assert client.get(f"/v1/plans/{resp.json()['id']}/scenario").json()["horizon"]["N"] == 14
    body = {
        "scenario": "disk_push_small",
        "overrides": {"objects.0.mass": 0.3, "objects[0].mass": 0.4},
    }
    resp = client.post("/v1/plans", json=body)
    assert resp.status_code == 422
    assert resp.json()["errors"] == [
        {
            "path": "objects.0.mass",
            "message": "overrides 'objects.0.mass' and 'objects[0].mass' both set objects.0.mass "
            "(one field): give it once",
        }
    ]


def test_readyz_names_the_broker_for_the_brokers_error(client, monkeypatch):
    """A broker out of memory (Celery's ping raises redis-py's own error) had read "job store
    unavailable" while the job store was fine."""
    from redis.exceptions import OutOfMemoryError

    from service.routers import health

    def oom(*_a):
        raise OutOfMemoryError("command not allowed when used memory > 'maxmemory'")

    monkeypatch.setattr(health, "ping_workers", oom)
    resp = client.get("/readyz")
    assert resp.status_code == 503 and resp.headers["retry-after"] == "5"
    assert resp.json()["detail"].startswith("task queue unavailable: the broker failed")
    assert "job store" not in resp.json()["detail"]


def test_a_body_that_is_not_a_json_object_is_refused_saying_why(client, r):
    cases = [
        (
            {"content": b'{"scenario":', "headers": {"content-type": "application/json"}},
            "the request body is not valid JSON at character 12: ",
        ),
        (
            {
                "content": b"scenario=disk_push_small",
                "headers": {"content-type": "application/x-www-form-urlencoded"},
            },
            "application/json (Content-Type 'application/x-www-form-urlencoded' here)",
        ),
        ({"content": json.dumps(SMALL).encode()}, "(no Content-Type here)"),
        # "json" in it, but not read as JSON (had been "$ Input should be a valid dictionary")
        (
            {"content": json.dumps(SMALL).encode(), "headers": {"content-type": "text/json"}},
            "application/json (Content-Type 'text/json' here)",
        ),
        ({}, 'the request body is missing: a JSON object, e.g. {"scenario":'),
    ]
    for kwargs, why in cases:
        resp = client.post("/v1/plans", **kwargs)
        assert resp.status_code == 422, resp.text
        [err] = resp.json()["errors"]
        assert err["path"] == "$" and why in err["message"], err
    assert r.llen("ecplan") == 0


def test_a_disconnected_sse_clients_traceback_is_not_logged():
    """FastAPI's SSE keepalive can write to a stream the client's disconnect closed: uvicorn
    logged "Exception in ASGI application" for most disconnects (a broken stream in a group)."""
    import logging

    import anyio

    from service.errors import SseDisconnectFilter

    def record(exc: BaseException) -> logging.LogRecord:
        return logging.LogRecord(
            "uvicorn.error",
            logging.ERROR,
            __file__,
            1,
            "Exception in ASGI application",
            (),
            (type(exc), exc, None),
        )

    f = SseDisconnectFilter()
    gone = ExceptionGroup("", [ExceptionGroup("", [anyio.BrokenResourceError()])])
    assert not f.filter(record(gone))
    assert not f.filter(record(anyio.ClosedResourceError()))
    other = ExceptionGroup("", [anyio.BrokenResourceError(), ValueError("a real error")])
    assert f.filter(record(other)) and f.filter(record(ValueError("x")))
    plain = logging.LogRecord("uvicorn.error", logging.INFO, __file__, 1, "started", (), None)
    assert f.filter(plain)
    assert any(
        isinstance(x, SseDisconnectFilter) for x in logging.getLogger("uvicorn.error").filters
    )


def _resolves(doc: dict, node) -> None:  # noqa: ANN001
    """Every $ref under ``node`` points at something in ``doc``."""
    if isinstance(node, dict):
        ref = node.get("$ref")
        if ref is not None:
            target = doc
            for part in ref.removeprefix("#/").split("/"):
                assert part in target, f"{ref} resolves to nothing"
                target = target[part]
        for value in node.values():
            _resolves(doc, value)
    elif isinstance(node, list):
        for value in node:
            _resolves(doc, value)


def test_the_openapi_document_resolves_and_says_what_the_routes_return(client):
    """The result's schema had $refs to a #/$defs that the document lacks; every GET route
    declared FastAPI's 422 body, not the ErrorBody it returns; a NaN objective ("NaN") was
    no number of the schema."""
    doc = client.get("/openapi.json").json()
    _resolves(doc, doc)
    result = doc["paths"]["/v1/plans/{job_id}/result"]["get"]["responses"]
    assert result["200"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/PlanResult"
    }
    bodies = {"#/components/schemas/ErrorBody", "#/components/schemas/NoResult"}
    for path, item in doc["paths"].items():
        for method, op in item.items():
            for code, spec in op.get("responses", {}).items():
                if code == "422":
                    schema = spec["content"]["application/json"]["schema"]
                    assert schema == {"$ref": "#/components/schemas/ErrorBody"}, (path, method)
                if code[0] in "45":  # 404s and 409s had declared no body at all
                    schema = spec["content"]["application/json"]["schema"]
                    assert schema["$ref"] in bodies, (path, method, code)
                if code == "503":
                    assert "Retry-After" in spec["headers"], (path, method)
    submit = doc["paths"]["/v1/plans"]["post"]["responses"]
    assert "Location" in submit["202"]["headers"]
    assert {"Location", "Idempotent-Replayed"} <= set(submit["200"]["headers"])
    assert submit["202"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/JobStatus"
    }
    assert result["409"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/NoResult"
    }
    assert "WWW-Authenticate" in submit["401"]["headers"]
    from service.schemas import NoResult

    job = client.post("/v1/plans", json=SMALL).json()["id"]
    early = client.get(f"/v1/plans/{job}/result")
    assert early.status_code == 409 and NoResult.model_validate(early.json()).state == "queued"
    objective = doc["components"]["schemas"]["SolveReport"]["properties"]["objective"]
    assert {"enum": ["NaN", "Infinity", "-Infinity"]} in objective["anyOf"]


def test_result_format_by_accept_header(client, r):
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    from worker.planning import solve_scenario
    from worker.planning.library import load_scenario

    result = solve_scenario(load_scenario("disk_push_small", {"horizon.N": 10}))
    r.set(jobs.result_key(job_id), result.model_dump_json())
    r.hset(jobs.job_key(job_id), "state", "succeeded")
    csv = client.get(f"/v1/plans/{job_id}/result", headers={"Accept": "text/csv"})
    assert csv.headers["content-type"].startswith("text/csv") and csv.text.startswith("k,t,")
    for accept in ("*/*", "application/json", "text/csv;q=0.5, application/json"):
        resp = client.get(f"/v1/plans/{job_id}/result", headers={"Accept": accept})
        assert resp.headers["content-type"] == "application/json", accept
    # a range counts for the types it covers (only an exact text/csv had)
    for accept in ("text/*, application/json;q=0.5", "text/*, */*;q=0.1"):
        resp = client.get(f"/v1/plans/{job_id}/result", headers={"Accept": accept})
        assert resp.headers["content-type"].startswith("text/csv"), accept
    forced = client.get(f"/v1/plans/{job_id}/result?format=json", headers={"Accept": "text/csv"})
    assert forced.headers["content-type"] == "application/json"


def test_head_is_get_without_the_body_and_405_names_every_method_of_the_path(client):
    """HEAD had been 405 on every GET route (/healthz included); a 405's Allow named only
    the first route matching the path (GET for /v1/plans/{id}, which DELETE serves too)."""
    got, head = client.get("/healthz"), client.head("/healthz")
    assert head.status_code == 200 and head.content == b""
    assert head.headers["content-length"] == got.headers["content-length"]
    job = client.post("/v1/plans", json=SMALL).json()["id"]
    assert client.head(f"/v1/plans/{job}").status_code == 200
    assert client.head("/v1/plans/nope").status_code == 404
    # an event stream does not end: its HEAD answers with the stream's headers, at once
    events = client.head(f"/v1/plans/{job}/events")
    assert events.status_code == 200 and events.content == b""
    assert events.headers["content-type"].startswith("text/event-stream")
    assert client.app.state.event_streams == 0  # its stream slot given back
    put = client.put(f"/v1/plans/{job}")
    assert put.status_code == 405
    assert put.headers["allow"] == "DELETE, GET, HEAD"
    assert client.put("/v1/plans").headers["allow"] == "GET, HEAD, POST"


def test_a_stored_result_outside_this_servers_contract_is_409_as_csv_not_500(client, r):
    """A result a newer or older worker wrote (results live a week): its JSON is served as
    it is, and its CSV had been a 500 with a ValidationError in the log."""
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    from worker.planning import solve_scenario
    from worker.planning.library import load_scenario

    data = json.loads(
        solve_scenario(load_scenario("disk_push_small", {"horizon.N": 10})).model_dump_json()
    )
    data["report"]["new_field"] = 1
    r.set(jobs.result_key(job_id), json.dumps(data))
    r.hset(jobs.job_key(job_id), "state", "succeeded")
    assert client.get(f"/v1/plans/{job_id}/result").json()["report"]["new_field"] == 1
    resp = client.get(f"/v1/plans/{job_id}/result?format=csv")
    assert resp.status_code == 409, resp.text
    body = resp.json()
    assert "does not validate with this server's contract" in body["detail"]
    assert body["errors"][0]["path"] == "report.new_field"


def test_a_job_that_changes_state_while_a_filtered_page_is_read_is_left_out(client, r, monkeypatch):
    """The filter read every job's state, then each record again: a job started between the
    two reads came back in a page of ?state=queued as running."""
    from service.store import JobStore

    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    original = JobStore.get

    async def started_meanwhile(self, jid):  # noqa: ANN001, ANN202
        r.hset(jobs.job_key(jid), "state", "running")
        return await original(self, jid)

    monkeypatch.setattr(JobStore, "get", started_meanwhile)
    page = client.get("/v1/plans?state=queued").json()
    assert page["items"] == [] and page["total"] == 0, page
    assert r.hget(jobs.job_key(job_id), "state") == "running"


def test_a_submission_with_the_broker_down_is_a_quick_503_that_queues_nothing(make_client, r):
    """Celery's result backend sat on the broker's URL: with the broker down a submission
    waited ~19 s for its reconnects, and the 503 said "The Celery application must be
    restarted" (it need not be). Without it, kombu's connection retries still took ~6 s,
    and the refused job stayed in the listing as failed; /readyz took ~12 s."""
    import time

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
    client = make_client(broker_url=f"redis://127.0.0.1:{dead}/0")
    for _ in range(2):  # the same key may be tried again once the broker is back
        t0 = time.monotonic()
        resp = client.post("/v1/plans", json=SMALL, headers={"Idempotency-Key": "k1"})
        took = time.monotonic() - t0
        assert resp.status_code == 503 and resp.headers["retry-after"] == "5"
        assert "cannot reach the broker" in resp.json()["detail"]
        assert "result store" not in resp.json()["detail"]
        assert took < 2, took
    assert [k for k in r.keys("ecplan:job:*") if r.type(k) == "hash"] == []  # no record
    page = client.get("/v1/plans").json()
    assert page["items"] == [] and page["total"] == 0, page
    t0 = time.monotonic()
    resp = client.get("/readyz")
    assert resp.status_code == 503 and "cannot reach the broker" in resp.json()["detail"]
    assert time.monotonic() - t0 < 2
    # a scenario that is wrong is still told so, broker or not
    bad = client.post("/v1/plans", json={"scenario": "disk_push_small", "overrides": {"x": 1}})
    assert bad.status_code == 422


def test_a_broker_url_with_kombus_own_options_is_probed_as_redis_reads_it(
    make_client, r, redis_url
):
    """kombu takes connect_timeout (and heartbeat, CERT_* names) in the URL, redis-py does
    not: every submission and /readyz had been a 500 (a TypeError in the probe)."""
    from service.broker import probe_url

    assert probe_url("rediss://:pw@h:6380/1?ssl_cert_reqs=CERT_REQUIRED&heartbeat=3") == (
        "rediss://:pw@h:6380/1?ssl_cert_reqs=required"
    )
    assert probe_url("redis+socket:///tmp/r.sock?virtual_host=2") == "unix:///tmp/r.sock?db=2"
    assert probe_url("redis://h:1/0?connect_timeout=3&ssl_cert_reqs=CERT_NONE") == "redis://h:1/0"
    import anyio

    from service.broker import BrokerProbe

    async def probe_once() -> None:
        probe = BrokerProbe(redis_url.rsplit("/", 1)[0] + "/5?connect_timeout=3")
        try:
            await probe.check()  # a live broker answers: no 500, no 503
        finally:
            await probe.aclose()

    anyio.run(probe_once)


def test_a_broker_on_a_socket_is_probed_too(make_client, r, tmp_path):
    """kombu's redis+socket:// broker had not been probed: its 503 took ~6 s, with a record
    written and failed."""
    import time

    client = make_client(broker_url=f"redis+socket://{tmp_path}/none.sock?virtual_host=0")
    t0 = time.monotonic()
    resp = client.post("/v1/plans", json=SMALL)
    assert resp.status_code == 503 and "cannot reach the broker" in resp.json()["detail"]
    assert time.monotonic() - t0 < 2
    assert [k for k in r.keys("ecplan:job:*") if r.type(k) == "hash"] == []


def test_a_job_the_broker_refuses_after_its_record_leaves_the_listing(client, r, monkeypatch):
    """The broker answered the probe and then refused the message: the job's record stays
    failed (a message that did reach it is not run), but the client got a 503 and no job
    id, and the job had stayed in the listing as failed."""
    from service.routers import plans

    def refuse(*_a, **_kw):
        raise ConnectionError("gone meanwhile")

    monkeypatch.setattr(plans, "send_solve", refuse)
    resp = client.post("/v1/plans", json=SMALL)
    assert resp.status_code == 503 and "gone meanwhile" in resp.json()["detail"]
    (job,) = [k for k in r.keys("ecplan:job:*") if r.type(k) == "hash"]
    assert r.hget(job, "state") == "failed"
    page = client.get("/v1/plans").json()
    assert page["items"] == [] and page["total"] == 0, page


def test_a_browser_may_read_the_headers_the_api_documents(client):
    """CORS had exposed only Location and Idempotent-Replayed: a page's script could not
    read Retry-After, Content-Disposition or WWW-Authenticate, which the OpenAPI promises."""
    resp = client.get("/v1/plans", headers={"Origin": "http://viewer.example"})
    exposed = {h.strip() for h in resp.headers["access-control-expose-headers"].split(",")}
    doc = client.get("/openapi.json").json()
    promised = {
        name
        for item in doc["paths"].values()
        for op in item.values()
        for spec in op.get("responses", {}).values()
        for name in spec.get("headers", {})
    }
    assert promised and promised <= exposed, promised - exposed


def test_a_lone_surrogate_in_free_text_is_refused_at_its_path(client, r):
    """A description with "\\ud800" had been queued: its listing answered 500 for a week and
    the worker could not write its result."""
    body = '{"scenario": "disk_push_small", "overrides": {"description": "\\ud800"}}'
    resp = client.post("/v1/plans", content=body, headers={"Content-Type": "application/json"})
    assert resp.status_code == 422, resp.text
    assert resp.json()["errors"][0]["path"] == "description"
    assert "lone UTF-16 surrogate" in resp.json()["errors"][0]["message"]
    assert [k for k in r.keys("ecplan:job:*") if r.type(k) == "hash"] == []
    assert client.get("/v1/plans").status_code == 200

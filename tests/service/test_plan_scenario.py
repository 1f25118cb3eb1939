"""GET /v1/plans/{id}/scenario: the job's own validated scenario (real Redis, no workers), and
the viewer's client that draws live snapshots with it."""

from __future__ import annotations

import json

from web.client import ApiClient
from worker import jobs
from worker.planning.library import scenario_dict
from worker.planning.scenario import Scenario

FLOOR = [
    {"name": "floor", "a": [-0.9, 0.02], "b": [0.7, -0.03]},
    {"name": "wall", "a": [0.3, 0.0], "b": [0.3, 0.4]},
]


def submit(client, body) -> dict:
    resp = client.post("/v1/plans", json=body)
    assert resp.status_code == 202, resp.text
    return resp.json()


def test_scenario_of_a_bundled_job_with_overrides(client):
    job = submit(
        client,
        {
            "scenario": "disk_push_small",
            "overrides": {"environment.segments": FLOOR, "horizon.N": 12},
        },
    )
    assert job["links"]["scenario"] == f"/v1/plans/{job['id']}/scenario"
    resp = client.get(job["links"]["scenario"])
    assert resp.status_code == 200, resp.text
    sc = Scenario.model_validate(resp.json())
    assert sc.name == "disk_push_small" and sc.horizon.N == 12
    assert [(e.name, tuple(e.a), tuple(e.b)) for e in sc.edges()] == [
        ("floor", (-0.9, 0.02), (0.7, -0.03)),
        ("wall", (0.3, 0.0), (0.3, 0.4)),
    ]
    # Validated: defaults are filled in (the bundled file does not give them).
    assert resp.json()["solver"]["linear_solver"] == sc.solver.linear_solver
    assert "acceptable_tol" in resp.json()["solver"]
    # The status links to it too.
    assert client.get(f"/v1/plans/{job['id']}").json()["links"]["scenario"] == resp.url.path


def test_scenario_of_an_inline_job(client):
    data = scenario_dict("disk_push_small")
    data["name"] = "my_push"
    data["objects"][0]["radius"] = 0.07
    job = submit(client, {"scenario": data})
    sc = Scenario.model_validate(client.get(f"/v1/plans/{job['id']}/scenario").json())
    assert sc.name == "my_push" and sc.objects[0].radius == 0.07


def test_unknown_job_and_other_key(make_client):
    c = make_client(api_keys="k1,k2")
    k1 = {"Authorization": "Bearer k1"}
    k2 = {"Authorization": "Bearer k2"}
    resp = c.post("/v1/plans", json={"scenario": "disk_push_small"}, headers=k1)
    job_id = resp.json()["id"]
    assert c.get(f"/v1/plans/{job_id}/scenario", headers=k1).status_code == 200
    assert c.get(f"/v1/plans/{job_id}/scenario", headers=k2).status_code == 404
    assert c.get(f"/v1/plans/{job_id}/scenario").status_code == 401
    assert c.get("/v1/plans/nope/scenario", headers=k1).status_code == 404


def test_stored_scenario_that_no_longer_validates_is_409_not_500(client, r):
    job = submit(client, {"scenario": "disk_push_small"})
    stored = json.loads(r.hget(jobs.job_key(job["id"]), "scenario"))
    stored["horizon"]["N"] = 1  # e.g. a record written under an older contract
    r.hset(jobs.job_key(job["id"]), "scenario", json.dumps(stored))
    resp = client.get(f"/v1/plans/{job['id']}/scenario")
    assert resp.status_code == 409
    assert resp.json()["errors"][0]["path"] == "horizon.N"


def test_viewer_client_uses_the_jobs_scenario_not_the_bundled_one(client):
    job = submit(
        client, {"scenario": "disk_push_small", "overrides": {"environment.segments": FLOOR}}
    )
    api = ApiClient("http://testserver")
    api._http = client  # the TestClient has httpx's client API, over the ASGI app
    plan = api.get_plan(job["id"])
    assert plan["scenario_name"] == "disk_push_small"
    sc = api.scenario_of(plan)
    assert sc is not None and [e.name for e in sc.edges()] == ["floor", "wall"]
    assert tuple(sc.edges()[0].a) == (-0.9, 0.02)
    # Without the job's link (an older API record) it still finds the job's endpoint by id.
    sc2 = api.scenario_of({"id": job["id"], "scenario_name": "disk_push_small"})
    assert sc2 is not None and [e.name for e in sc2.edges()] == ["floor", "wall"]
    # An unknown job falls back to the bundled scenario of that name.
    sc3 = api.scenario_of({"id": "nope", "scenario_name": "disk_push_small"})
    assert sc3 is not None and [e.name for e in sc3.edges()] == ["floor"]
    assert tuple(sc3.edges()[0].a) == (-0.4, 0.0)

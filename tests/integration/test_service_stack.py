"""The service against real processes: redis-server, Celery workers (prefork), uvicorn.

Tests run in file order; the Redis restart comes last because it wipes the store."""

from __future__ import annotations

import subprocess
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from worker import jobs

SMALL = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10}}
LONG = {"scenario": "disk_two_fingers", "time_limit_s": 200}
# converges in ~0.1 s of IPOPT (a succeeded job; with max_iter 150 it would end not_converged)
TINY = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10}}


def submit(api, body=SMALL, **kw) -> str:
    r = api.post("/v1/plans", json=body, **kw)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def stream_ids(stack, job_id):
    return stack.redis().xrange(f"ecplan:job:{job_id}:events")


def state_events(stack, job_id) -> list[str]:
    import json

    return [
        json.loads(f["data"])["state"]
        for _, f in stream_ids(stack, job_id)
        if f["event"] == "state"
    ]


def wait_progress(api, job_id, timeout=60) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        body = api.get(f"/v1/plans/{job_id}").json()
        if body["state"] == "running" and body["progress"]:
            return body
        assert body["state"] in ("queued", "running"), body
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} never reported progress")


def test_ready(api):
    r = api.get("/readyz")
    assert r.status_code == 200, r.text
    assert "w1@test" in r.json()["workers"]
    assert api.get("/healthz").json() == {"status": "ok"}


def test_plan_end_to_end(api, sse, stack):
    t0 = time.monotonic()
    r = api.post("/v1/plans", json=SMALL)
    assert r.status_code == 202
    job = r.json()
    assert job["state"] == "queued" and r.headers["location"] == f"/v1/plans/{job['id']}"

    events = sse(api, f"/v1/plans/{job['id']}/events")
    kinds = [e[1] for e in events]
    assert kinds[:2] == ["state", "state"]
    assert [events[0][2]["state"], events[1][2]["state"]] == ["queued", "running"]
    assert kinds[-1] == "final" and events[-1][2]["state"] == "succeeded"
    assert kinds[-2] == "state" and events[-2][2]["state"] == "succeeded"
    ids = [tuple(map(int, e[0].split("-"))) for e in events]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    its = [(e[2]["stage"], e[2]["iteration"]) for e in events if e[1] == "iteration"]
    assert len(its) > 20 and its == sorted(its)
    snaps = [e[2] for e in events if e[1] == "iterate"]
    assert snaps and len(snaps[0]["trajectory"]["t"]) == 11

    status = api.get(f"/v1/plans/{job['id']}").json()
    assert status["state"] == "succeeded" and status["deliveries"] == 1
    assert status["report"]["success"] is True
    assert status["progress"]["iteration"] > 0 and status["finished_at"] >= status["started_at"]
    n_var = status["report"]["n_variables"]
    assert n_var / 2 <= status["estimated_variables"] <= 2 * n_var

    result = api.get(f"/v1/plans/{job['id']}/result").json()
    assert result["report"]["success"] and result["checks"]["passed"]
    assert len(result["trajectory"]["t"]) == 11
    csv = api.get(f"/v1/plans/{job['id']}/result", params={"format": "csv"})
    assert csv.headers["content-type"].startswith("text/csv")
    lines = csv.text.strip().splitlines()
    assert len(lines) == 12 and lines[0].startswith("k,t,O.x,O.y,O.theta")

    # a late client gets the whole history; Last-Event-ID resumes right after that event
    assert sse(api, f"/v1/plans/{job['id']}/events") == events
    resumed = sse(api, f"/v1/plans/{job['id']}/events", headers={"Last-Event-ID": events[4][0]})
    assert resumed == events[5:]
    assert api.get("/v1/plans").json()["items"][0]["id"] == job["id"]
    print(f"end-to-end small plan: {time.monotonic() - t0:.1f} s")


def test_best_of_two_guesses_through_the_stack(api, sse, stack):
    body = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10, "solver.guesses": 2}}
    job_id = submit(api, body)
    events = sse(api, f"/v1/plans/{job_id}/events")
    assert events[-1][1] == "final" and events[-1][2]["state"] == "succeeded"
    seen = [(e[2]["guess"], e[2]["stage"]) for e in events if e[1] == "iteration"]
    assert seen[0] == (0, 0) and seen == sorted(seen)
    assert {g for g, _ in seen} == {0, 1} and {(0, 1), (1, 0), (1, 1)} <= set(seen)
    rep = api.get(f"/v1/plans/{job_id}").json()["report"]
    assert [g["index"] for g in rep["guesses"]] == [0, 1]
    ok = [g for g in rep["guesses"] if g["success"] and g["checks_passed"]]
    chosen = rep["guesses"][rep["chosen_guess"]]
    assert chosen in ok and rep["objective"] == min(g["objective"] for g in ok)
    result = api.get(f"/v1/plans/{job_id}/result").json()
    assert result["report"]["chosen_guess"] == rep["chosen_guess"] and result["checks"]["passed"]


PUSH = "disk_push_small"
INVALID = [
    ({"scenario": "no_such_scenario"}, "scenario"),
    ({"scenario": PUSH, "overrides": {"horizon.N": 1}}, "horizon.N"),
    ({"scenario": PUSH, "overrides": {"horizon.T": -1}}, "horizon.T"),
    ({"scenario": PUSH, "overrides": {"horizon.N": "many"}}, "horizon.N"),
    ({"scenario": PUSH, "overrides": {"objects": []}}, "objects"),
    ({"scenario": PUSH, "overrides": {"objects.0": 1}}, "objects[0]"),
    ({"scenario": PUSH, "overrides": {"objects.3.mass": 1}}, "objects.3.mass"),  # no element 3
    ({"scenario": PUSH, "overrides": {"contact_model.f_hat": 0.01}}, "contact_model"),
    # the finger starts 8 cm above the floor; 1 mm would need 70 points per step
    (
        {"scenario": PUSH, "overrides": {"manipulators.0.environment_clearance": 0.09}},
        "manipulators[0].environment_clearance",
    ),
    (
        {"scenario": PUSH, "overrides": {"manipulators.0.environment_clearance": 0.001}},
        "manipulators[0].environment_clearance",
    ),
    ({"scenario": PUSH, "overrides": {"solver.tol": 0}}, "solver.tol"),
    ({"scenario": PUSH, "overrides": {"solver.linear_solver": "x"}}, "solver.linear_solver"),
    (
        {"scenario": PUSH, "overrides": {"solver.ipopt": {"mu_stratgy": "adaptive"}}},
        "solver.ipopt.mu_stratgy",
    ),
    ({"scenario": PUSH, "overrides": {"colour": "red"}}, "colour"),
    ({"scenario": PUSH, "overrides": {"task.object": "Q"}}, "task.object"),
    ({"scenario": PUSH, "overrides": {"name": "bad name!"}}, "name"),
    ({"scenario": {"name": "empty"}}, "objects"),
    ({"scenario": PUSH, "overrides": {"schema_version": 2}}, "schema_version"),
]


@pytest.mark.parametrize(("body", "path"), INVALID, ids=[p for _, p in INVALID])
def test_invalid_scenario_rejected_nothing_queued(api, stack, body, path):
    r = stack.redis()
    before = (r.zcard("ecplan:jobs:-"), len(r.keys("ecplan:job:*")))
    resp = api.post("/v1/plans", json=body)
    assert resp.status_code == 422, resp.text
    errors = resp.json()["errors"]
    assert any(e["path"].startswith(path) for e in errors), errors
    assert all(e["message"] for e in errors)
    assert (r.zcard("ecplan:jobs:-"), len(r.keys("ecplan:job:*"))) == before
    assert r.llen("ecplan") == 0


def test_a_solve_that_does_not_converge_is_not_converged_with_its_result(api, stack, until):
    job_id = submit(api, {**SMALL, "overrides": {**SMALL["overrides"], "solver.max_iter": 3}})
    body = until(api, job_id, jobs.TERMINAL, 90)
    assert body["state"] == "not_converged", body
    assert body["error"].startswith("not converged: IPOPT stopped with ")
    assert body["report"]["success"] is False
    assert state_events(stack, job_id) == ["queued", "running", "not_converged"]
    result = api.get(f"/v1/plans/{job_id}/result")
    assert result.status_code == 200 and result.json()["report"]["success"] is False


def test_a_linear_solver_the_worker_cannot_load_fails_the_job_with_ipopts_reason(api, stack, until):
    """Valid to the API (whether a library loads is the worker's machine's to say); the
    worker's IPOPT refuses it at the first stage: a failed job, its report kept. (Pardiso is
    not in CasADi's wheel: IPOPT looks for pardiso-project's libpardiso.so.)"""
    overrides = {"solver.linear_solver": "pardiso"}
    job_id = submit(api, {**SMALL, "overrides": {**SMALL["overrides"], **overrides}})
    body = until(api, job_id, jobs.TERMINAL, 90)
    assert body["state"] == "failed" and "libpardiso.so" in body["error"], body
    rep = body["report"]
    assert rep["status"] == "Invalid_Option" and rep["iterations"] == 0
    assert len(rep["stages"]) == 1 and rep["message"] == body["error"]
    result = api.get(f"/v1/plans/{job_id}/result")
    assert result.status_code == 200 and result.json()["report"]["status"] == "Invalid_Option"
    assert result.json()["report"]["objective"] == "NaN"  # never evaluated, and says so
    csv = api.get(f"/v1/plans/{job_id}/result", params={"format": "csv"})
    assert csv.status_code == 200 and csv.text.startswith("k,t,")


def test_cancel_queued_and_running(api, sse, stack):
    long_id = submit(api, LONG)
    queued_id = submit(api)  # behind the long one: w1 has one process
    wait_progress(api, long_id)

    r = api.delete(f"/v1/plans/{queued_id}")
    assert r.status_code == 200 and r.json()["state"] == "cancelled"

    t0 = time.monotonic()
    r = api.delete(f"/v1/plans/{long_id}")
    assert r.status_code == 202 and r.json()["cancel_requested"] is True
    deadline = t0 + 10
    while api.get(f"/v1/plans/{long_id}").json()["state"] != "cancelled":
        assert time.monotonic() < deadline, "running solve not cancelled within 10 s"
        time.sleep(0.1)
    elapsed = time.monotonic() - t0
    final = sse(api, f"/v1/plans/{long_id}/events")[-1]
    assert final[1] == "final" and final[2]["state"] == "cancelled"
    assert final[2]["report"]["status"] == "User_Requested_Stop"
    # said of the cancel (it had read as IPOPT's own "User_Requested_Stop", unexplained)
    assert final[2]["report"]["message"].startswith("cancelled on request")
    assert api.delete(f"/v1/plans/{long_id}").status_code == 200  # idempotent

    # the worker takes the next job; the cancelled queued job never started
    next_id = submit(api)
    done = api.get(f"/v1/plans/{next_id}")
    deadline = time.monotonic() + 60
    while (done := api.get(f"/v1/plans/{next_id}").json())["state"] != "succeeded":
        assert done["state"] in ("queued", "running") and time.monotonic() < deadline, done
        time.sleep(0.2)
    assert state_events(stack, queued_id) == ["queued", "cancelled"]
    assert api.get(f"/v1/plans/{queued_id}").json()["deliveries"] == 0
    assert api.get(f"/v1/plans/{queued_id}/result").status_code == 409
    print(f"running solve cancelled in {elapsed:.1f} s")


def test_kill_9_worker_mid_solve_job_completes(api, stack, until):
    job_id = submit(api, {"scenario": "disk_push_small"})
    wait_progress(api, job_id)
    stack.kill_worker("w1")
    t0 = time.monotonic()
    stack.start_worker("w1")
    body = until(api, job_id, jobs.TERMINAL, 90)
    assert body["state"] == "succeeded" and body["report"]["success"], body
    assert body["deliveries"] == 2
    assert state_events(stack, job_id) == ["queued", "running", "running", "succeeded"]
    print(f"job recovered after kill -9 in {time.monotonic() - t0:.1f} s")


def test_kill_9_pool_process_job_completes(api, stack, until):
    job_id = submit(api, {"scenario": "disk_push_small"})
    wait_progress(api, job_id)
    main = stack.workers["w1"].pid
    children = subprocess.run(["pgrep", "-P", str(main)], capture_output=True, text=True)
    pids = [int(p) for p in children.stdout.split()]
    assert pids, "no pool process"
    for pid in pids:
        subprocess.run(["kill", "-9", str(pid)], check=True)
    body = until(api, job_id, jobs.TERMINAL, 90)
    assert body["state"] == "succeeded" and body["deliveries"] == 2, body


def test_twenty_jobs_two_workers(api, stack, until):
    stack.start_worker("w2")
    stack.wait_worker("w2")
    try:
        t0 = time.monotonic()
        with ThreadPoolExecutor(10) as pool:
            ids = list(pool.map(lambda _: submit(stack.client(), TINY), range(20)))
        assert len(set(ids)) == 20
        finals = [until(api, j, jobs.TERMINAL, 240) for j in ids]
        assert [f["state"] for f in finals] == ["succeeded"] * 20
        assert all(f["deliveries"] == 1 for f in finals)
        assert all(state_events(stack, j) == ["queued", "running", "succeeded"] for j in ids)
        workers = {stack.redis().hget(f"ecplan:job:{j}", "worker") for j in ids}
        assert workers == {"w1@test", "w2@test"}
        print(f"20 jobs on 2 workers: {time.monotonic() - t0:.1f} s")
    finally:
        stack.stop_worker("w2")


def test_a_worker_started_with_precompile_answers_with_the_cache_filled(
    stack, tmp_path, gcc_worthy_scenario
):
    """``ecplan worker --precompile``, the real command: the scenario's grid is compiled into
    the compile cache, then the same process becomes the Celery worker and answers."""
    from worker.cli.service_cmds import THREAD_ENV, _ecplan_argv

    cache = tmp_path / "cache"
    env = dict(stack.env, ECPLAN_COMPILE_CACHE=str(cache), **THREAD_ENV)
    argv = _ecplan_argv("worker", "--precompile", str(gcc_worthy_scenario), "--name", "pre@test")
    stack.workers["pre"] = proc = stack._spawn("pre", argv, env)
    try:
        stack.wait_worker("pre", timeout=120)
        assert len(list(cache.glob("*.so"))) == 3
        log = (stack.logs / "pre.log").read_text()
        assert "capsule_slide_small: N = 120:" in log and "3 compiled libraries (3 new)" in log
        assert log.index("compiled libraries") < log.index("pre@test")  # before celery starts
        assert proc.poll() is None
    finally:
        stack.stop_worker("pre")


def test_redis_down_503_then_recovers(api, stack, until):
    stack.stop_redis()
    try:
        r = api.get("/readyz")
        assert r.status_code == 503 and "Redis" in r.json()["detail"]
        r = api.post("/v1/plans", json=SMALL)
        assert r.status_code == 503 and "Redis" in r.json()["detail"], r.text
        assert api.get(f"/v1/plans/{'0' * 32}").status_code == 503
        assert api.get("/v1/plans").status_code == 503
        assert api.get("/healthz").status_code == 200
    finally:
        stack.start_redis()
    deadline = time.monotonic() + 60
    while api.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline, "service did not recover after Redis came back"
        time.sleep(0.5)
    job_id = submit(api)
    assert until(api, job_id, jobs.TERMINAL, 90)["state"] == "succeeded"

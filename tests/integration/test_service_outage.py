"""The job store (Redis) failing under a running stack: a job delivered while the store is
down runs once it is back, and a record that vanishes during a solve is not recreated.
Real processes: two redis-servers (broker and job store apart, as ECPLAN_BROKER_URL allows),
a Celery worker and uvicorn."""

from __future__ import annotations

import contextlib
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis
from conftest import Stack, wait_state

from worker import jobs
from worker.celery_app import make_celery
from worker.cli.procs import spawn_logged, stop_processes, wait_until
from worker.cli.service_cmds import free_port, redis_argv
from worker.settings import CommonSettings

pytestmark = pytest.mark.timeout(240)

QUICK = {"scenario": "disk_push_small", "overrides": {"horizon.N": 20}}


def test_a_job_delivered_while_its_store_is_down_runs_when_the_store_is_back(tmp_path: Path):
    """The worker takes the task from the broker, cannot start the job (its record is out of
    reach) and gives the task back to the broker, instead of acknowledging it: the job had
    stayed queued for ever with no task left in any queue."""
    s = Stack(tmp_path)
    broker_port = free_port()
    broker_dir = tmp_path / "broker"
    broker_dir.mkdir()
    s.env["ECPLAN_BROKER_URL"] = f"redis://127.0.0.1:{broker_port}/0"
    store_dir = tmp_path / "store"
    store_dir.mkdir()
    procs = []
    try:
        procs.append(
            spawn_logged(
                "broker", redis_argv("redis-server", broker_port, broker_dir, False), s.env, s.logs
            )
        )
        # the job store persists (append-only file), so that it comes back with the record
        store_argv = redis_argv("redis-server", s.redis_port, store_dir, persist=True)
        store = spawn_logged("store", store_argv, s.env, s.logs)
        wait_until(lambda: s.redis().ping(), 10, "job store", [store])
        s.start_api(s.api_port)
        with s.client() as api:
            resp = api.post("/v1/plans", json=QUICK)
            assert resp.status_code == 202, resp.text
            job = resp.json()["id"]
            stop_processes([store])  # the record is on disk; the task waits in the broker
            worker = s.start_worker("w1")
            app = make_celery(
                CommonSettings(redis_url=s.redis_url, broker_url=s.env["ECPLAN_BROKER_URL"])
            )
            wait_until(
                lambda: any("w1@test" in r for r in app.control.ping(timeout=0.5)),
                60,
                "worker w1",
                [worker],
            )
            time.sleep(4)  # the worker has taken the task and found the store down
            store = spawn_logged("store-again", store_argv, s.env, s.logs)
            wait_until(lambda: s.redis().ping(), 10, "job store again", [store])
            rec = wait_state(api, job, ("succeeded",), 90)
            assert rec["deliveries"] == 1
        log = (s.logs / "w1.log").read_text()
        assert "job store unreachable" in log, log[-2000:]
        procs.append(store)
    finally:
        s.close()
        stop_processes(procs)


def test_a_record_gone_during_the_solve_stops_it_and_is_not_recreated(api, stack):
    """Expired, or Redis restarted empty: the worker's heartbeat and progress had recreated
    the record with only those two fields and no expiry (GET answered 500 for ever)."""
    body = {"scenario": "disk_push_small", "overrides": {"horizon.N": 150, "solver.tol": 1e-12}}
    job = api.post("/v1/plans", json=body).json()["id"]
    wait_state(api, job, ("running",), 60)
    r: redis.Redis = stack.redis()
    wait_until(lambda: r.hget(jobs.job_key(job), "progress") is not None, 60, "progress", [])
    r.delete(jobs.job_key(job), jobs.events_key(job))
    time.sleep(3)  # several heartbeats (0.5 s) and, unless it stopped, iterations
    assert not r.exists(jobs.job_key(job)), r.hgetall(jobs.job_key(job))
    assert not r.exists(jobs.events_key(job))
    assert api.get(f"/v1/plans/{job}").status_code == 404
    # the worker is free again at once: the next job runs
    other = api.post("/v1/plans", json=QUICK).json()["id"]
    assert wait_state(api, other, ("succeeded",), 60)["state"] == "succeeded"
    log = (stack.logs / "w1.log").read_text()
    assert f"job {job}: its record vanished during the solve" in log


def test_a_ghost_record_without_id_is_not_found_not_a_500(api, stack):
    r: redis.Redis = stack.redis()
    ghost = jobs.new_job_id()
    r.hset(jobs.job_key(ghost), mapping={"heartbeat": jobs.now(), "progress": "{}"})
    try:
        resp = api.get(f"/v1/plans/{ghost}")
        assert resp.status_code == 404, resp.text
    finally:
        r.delete(jobs.job_key(ghost))


def test_a_workers_pool_process_is_replaced_after_its_share_of_jobs(tmp_path: Path):
    """Each distinct scenario's compiled libraries stay mapped in the process that solved it
    (a worker grew from 425 to 1135 mappings over 80 jobs): the pool process is recycled."""
    s = Stack(tmp_path)
    try:
        s.start_redis()
        s.env["ECPLAN_WORKER_MAX_TASKS_PER_CHILD"] = "2"
        s.start_worker("w1")
        s.start_api(s.api_port)
        s.wait_worker("w1")
        with s.client() as api:
            for k in range(3):
                body = {**QUICK, "overrides": {"horizon.N": 10 + k}}
                job = api.post("/v1/plans", json=body).json()["id"]
                assert wait_state(api, job, ("succeeded",), 90)["state"] == "succeeded"
        log = (s.logs / "w1.log").read_text()
        pids = [line.rsplit("process ", 1)[1] for line in log.splitlines() if ": running (" in line]
        assert len(pids) == 3 and pids[0] == pids[1] != pids[2], pids
    finally:
        s.close()


def test_the_apis_redis_client_survives_a_redis_restart(tmp_path: Path):
    """A pooled connection to the restarted Redis is closed by then: its next command had
    failed ("Connection closed by server", a 503 of the API) although Redis was back."""
    import asyncio

    from service.config import ApiSettings
    from service.main import redis_client

    s = Stack(tmp_path)

    async def ping_across_a_restart() -> bool:
        r = redis_client(ApiSettings(redis_url=s.redis_url), 4)
        try:
            assert await r.ping()
            s.stop_redis()
            s.start_redis()
            return await r.ping()
        finally:
            await r.aclose()

    try:
        s.start_redis()
        assert asyncio.run(ping_across_a_restart())
    finally:
        s.close()


def test_the_worker_ping_of_readyz_survives_a_redis_restart(tmp_path: Path):
    """The Celery client's first ping after a Redis restart raised ConnectionError
    ("Connection closed by server"): /readyz said the job store was down, Redis back."""
    from service.routers.health import ping_workers

    s = Stack(tmp_path)
    try:
        s.start_redis()
        app = make_celery(CommonSettings(redis_url=s.redis_url))
        assert ping_workers(app, 0.3) == []  # no worker, but an answer
        s.stop_redis()
        s.start_redis()
        assert ping_workers(app, 0.3) == []
    finally:
        s.close()


@contextlib.contextmanager
def _a_stack_with_a_worker(tmp_path: Path, **env: str) -> Iterator[tuple[Stack, subprocess.Popen]]:
    """Redis, the API and one worker ("w1") of a stack of its own, closed afterwards."""
    s = Stack(tmp_path)
    s.env.update(env)
    try:
        s.start_redis()
        s.start_api(s.api_port)
        worker = s.start_worker("w1")
        s.wait_worker("w1")
        yield s, worker
    finally:
        s.close()


def _a_job_solving(api, worker, **extra: float) -> str:  # noqa: ANN001 - httpx client, Popen
    """A job of some seconds submitted, once its solve has begun iterating."""
    body = {"scenario": "disk_push_small", "overrides": {"horizon.N": 150}, **extra}
    job = api.post("/v1/plans", json=body).json()["id"]

    def solving() -> bool:
        rec = api.get(f"/v1/plans/{job}").json()
        return rec["state"] == "running" and (rec.get("progress") or {}).get("iteration", 0) > 5

    wait_until(solving, 120, "the job solving", [worker])
    return job


def test_a_solve_that_ends_while_redis_is_down_keeps_its_result(tmp_path: Path):
    """Redis down from mid-solve until well past the solve's end and the stale time (10 s
    here): the finished solve waits for Redis (finishing_client), and the reaper, Redis back,
    waits for the live worker's heartbeat before it re-queues anything. The first pass back
    had re-queued the job and its result was thrown away (solved again, delivery 2; three
    such outages failed it as "the worker process died each time")."""
    s = Stack(tmp_path)
    # the reaper looks 5 times a heartbeat: back, it sees the outage's stale heartbeat first.
    # The stale time well above the heartbeat (3 s against 4 s had left 1 s for a loaded
    # machine's late beat) and above the finishing client's 4 s between tries
    s.env.update(ECPLAN_HEARTBEAT_S="1", ECPLAN_STALE_AFTER_S="10", ECPLAN_REAPER_INTERVAL_S="0.2")
    try:
        s.start_redis(persist=True)
        s.start_api(s.api_port)
        worker = s.start_worker("w1")
        s.wait_worker("w1")
        with s.client() as api:
            job = _a_job_solving(api, worker)
            s.stop_redis()
            log = s.logs / "w1.log"
            wait_until(
                lambda: f"job {job}: solve ended" in log.read_text(),
                120,
                "the solve's end, Redis down",
                [worker],
            )
            time.sleep(12)  # past the stale time
            s.start_redis(persist=True)
            rec = wait_state(api, job, ("succeeded",), 60)
        assert rec["deliveries"] == 1, rec
        text = log.read_text()
        assert "heartbeat stale, re-queued" not in text and "Traceback" not in text, text[-3000:]
        assert "Redis out of reach" in text  # one line of each failed progress write
    finally:
        s.close()


def test_a_sigterm_to_the_solving_pool_process_gives_the_job_back(tmp_path: Path):
    """systemd, `tini -g` and killpg stop a worker's whole process group with SIGTERM: in
    the pool process it raised inside IPOPT, and the job ended failed for good
    (NonIpopt_Exception_Thrown). The solve stops, the job goes back to the queue (its
    delivery taken back) and runs again; the process serves on."""
    import os
    import signal

    with _a_stack_with_a_worker(tmp_path) as (s, worker):
        with s.client() as api:
            job = _a_job_solving(api, worker)
            out = subprocess.run(["pgrep", "-P", str(worker.pid)], capture_output=True, text=True)
            (child,) = [int(p) for p in out.stdout.split()]
            os.kill(child, signal.SIGTERM)
            rec = wait_state(api, job, ("succeeded", "failed", "not_converged"), 180)
            assert rec["state"] == "succeeded", rec
            assert rec["deliveries"] == 1  # a give-back is no delivery used up
        log = (s.logs / "w1.log").read_text()
        assert "asked to stop (SIGTERM): job re-queued" in log, log[-3000:]
        assert "NonIpopt_Exception_Thrown" not in log


def test_a_sigterm_to_the_whole_worker_group_leaves_the_job_to_the_next_worker(tmp_path: Path):
    """A stop of the worker's process group (systemd's KillMode, `docker stop` with tini -g,
    `ecplan serve`'s own stop): the job had ended failed; now the worker shuts down and the
    next one runs the job."""
    import os
    import signal

    with _a_stack_with_a_worker(tmp_path) as (s, worker), s.client() as api:
        job = _a_job_solving(api, worker)
        os.killpg(worker.pid, signal.SIGTERM)
        worker.wait(60)
        s.workers.pop("w1")
        assert api.get(f"/v1/plans/{job}").json()["state"] in ("running", "queued")
        s.start_worker("w2")
        rec = wait_state(api, job, ("succeeded", "failed", "not_converged"), 180)
        assert rec["state"] == "succeeded" and rec["deliveries"] == 1, rec


def test_a_killed_pool_process_s_job_runs_again_at_once(tmp_path: Path):
    """kill -9 of the pool process solving a job (the OOM killer): Celery sends the task
    again at once, but a delivery to another worker took the dead run's fresh heartbeat for
    a live run's ("duplicate") and the job waited for the reaper, a whole stale time. The
    worker's main process releases it now, whichever worker takes it next; the death uses
    up a delivery."""
    import os
    import signal

    stale = 600  # the reaper cannot be what runs it again within this test's time
    s = Stack(tmp_path)
    s.env["ECPLAN_STALE_AFTER_S"] = str(stale)
    try:
        s.start_redis()
        s.start_api(s.api_port)
        workers = {name: s.start_worker(name) for name in ("w1", "w2")}
        for name in workers:
            s.wait_worker(name)
        with s.client() as api:
            job = _a_job_solving(api, workers["w1"])
            name = s.redis().hget(jobs.job_key(job), "worker").split("@")[0]
            out = subprocess.run(
                ["pgrep", "-P", str(workers[name].pid)], capture_output=True, text=True
            )
            (child,) = [int(p) for p in out.stdout.split()]
            os.kill(child, signal.SIGKILL)
            rec = wait_state(api, job, ("succeeded", "failed", "not_converged"), 180)
            assert rec["state"] == "succeeded", rec
            assert rec["deliveries"] == 2
        log = (s.logs / f"{name}.log").read_text()
        assert f"its pool process {child} died: job released" in log, log[-3000:]
    finally:
        s.close()


def test_a_job_celerys_hard_limit_kills_fails_at_once(tmp_path: Path):
    """A solve that does not stop at its soft limit (a long C call; here its process
    stopped) is killed by Celery's hard limit: the job had stayed running, been re-run
    twice from scratch by the reaper and then failed as "the worker process died each
    time". It fails at once, saying why, and runs no more."""
    import os
    import signal

    margin = {"ECPLAN_TIME_LIMIT_MARGIN_S": "0.5"}
    with _a_stack_with_a_worker(tmp_path, **margin) as (s, worker), s.client() as api:
        job = _a_job_solving(api, worker, time_limit_s=4)
        out = subprocess.run(["pgrep", "-P", str(worker.pid)], capture_output=True, text=True)
        (child,) = [int(p) for p in out.stdout.split()]
        os.kill(child, signal.SIGSTOP)
        rec = wait_state(api, job, ("succeeded", "failed", "not_converged"), 60)
        assert rec["state"] == "failed" and "Celery killed its process" in rec["error"], rec
        time.sleep(2 * 4)  # the stale time of the stack: no reaper re-runs it
        rec = api.get(f"/v1/plans/{job}").json()
        assert rec["state"] == "failed" and rec["deliveries"] == 1, rec

"""The worker's job-state scripts, progress callback and reaper, against a real Redis."""

from __future__ import annotations

import json
import time
from datetime import datetime

import pytest

from worker import jobs, tasks
from worker.planning.result import IterationInfo
from worker.settings import CommonSettings

SMALL = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10}}


@pytest.fixture()
def settings(redis_url, monkeypatch):
    s = CommonSettings(
        redis_url=redis_url,
        max_deliveries=2,
        stale_after_s=1.0,
        heartbeat_s=0.2,
        reaper_interval_s=0.5,
        event_min_interval_s=0.0,
    )
    monkeypatch.setattr(tasks, "common_settings", lambda: s)
    tasks._clients.clear()
    tasks._finishing.clear()
    return s


def info(i, stage=0):
    return IterationInfo(
        iteration=i,
        objective=1.0 / (i + 1),
        inf_pr=1e-3,
        inf_du=1e-2,
        mu=0.1,
        stage=stage,
        stage_name="s",
    )


def start(r, job_id, s, worker="w@x"):
    script = r.register_script(jobs.START)
    return script(
        keys=[jobs.job_key(job_id), jobs.events_key(job_id), jobs.cancel_key(job_id)],
        args=[
            jobs.now(),
            worker,
            s.stale_after_s,
            s.max_deliveries,
            s.stream_maxlen,
            "{}",
            "{}",
            "{}",
            "{}",
            "{}",
        ],
    )


def test_reporter_streams_progress_and_stops_on_cancel(client, r, settings):
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert start(r, job_id, settings) == ["running", 1]
    rep = tasks.Reporter(tasks.redis_client(), job_id, settings, deadline=time.time() + 60)
    rep.s = settings.model_copy(update={"cancel_poll_s": 0.0})
    assert rep(info(0)) is False and rep(info(1)) is False
    r.set(jobs.cancel_key(job_id), "1")
    assert rep(info(2)) is True and rep.cancelled
    progress = json.loads(r.hget(jobs.job_key(job_id), "progress"))
    assert progress["iteration"] == 2
    kinds = [f["event"] for _, f in r.xrange(jobs.events_key(job_id))]
    assert kinds == ["state", "state", "iteration", "iteration", "iteration"]


def test_reporter_sends_the_last_iteration_the_throttle_held_back(client, r, settings):
    """Events are throttled (event_min_interval_s); a finished job's progress is still its
    solve's last iteration, sent by ``flush`` before the job finishes."""
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    start(r, job_id, settings)
    rep = tasks.Reporter(tasks.redis_client(), job_id, settings, deadline=time.time() + 60)
    rep.s = settings.model_copy(update={"event_min_interval_s": 60.0})
    for i in range(4):
        rep(info(i))
    sent = [json.loads(f["data"]) for _, f in r.xrange(jobs.events_key(job_id))[2:]]
    assert [e["iteration"] for e in sent] == [0]  # held back: 1, 2, 3
    rep.flush()
    rep.flush()  # nothing more to send
    sent = [json.loads(f["data"]) for _, f in r.xrange(jobs.events_key(job_id))[2:]]
    assert [e["iteration"] for e in sent] == [0, 3]
    assert json.loads(r.hget(jobs.job_key(job_id), "progress"))["iteration"] == 3


def test_reporter_streams_an_iteration_with_nan_as_the_string(client, r, settings):
    """Before IPOPT reports its dual infeasibility the callback has NaN there: the event is
    still sent ("NaN"), not dropped by the strict JSON encoder."""
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    start(r, job_id, settings)
    rep = tasks.Reporter(tasks.redis_client(), job_id, settings, deadline=time.time() + 60)
    assert rep(info(0).model_copy(update={"inf_du": float("nan")})) is False
    assert rep.errors == 0
    events = [f for _, f in r.xrange(jobs.events_key(job_id)) if f["event"] == "iteration"]
    assert len(events) == 1 and json.loads(events[0]["data"])["inf_du"] == "NaN"
    assert client.get(f"/v1/plans/{job_id}").status_code == 200  # the API reads it back


def test_an_outcome_that_cannot_be_recorded_fails_the_job_saying_so(
    client, r, settings, monkeypatch
):
    real = tasks._finish

    def refuse_reports(rr, job_id, state, s, report=None, **kw):
        if report is not None:
            raise ValueError("Out of range float values are not JSON compliant")
        return real(rr, job_id, state, s, report=report, **kw)

    monkeypatch.setattr(tasks, "_finish", refuse_reports)
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "failed"
    body = client.get(f"/v1/plans/{job_id}").json()
    assert body["state"] == "failed" and "could not be recorded" in body["error"]
    assert "JSON compliant" in body["error"] and body["deliveries"] == 1


def test_a_result_that_is_not_json_fails_the_job_saying_so(client, r, settings, monkeypatch):
    """Its serialisation raised outside every handler: the job stayed running, the reaper ran
    it twice more and failed it as "the worker process died each time"."""
    from worker.planning.result import PlanResult

    def refuse(self, **kw):
        raise ValueError("surrogates not allowed")

    monkeypatch.setattr(PlanResult, "model_dump_json", refuse)
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "failed"
    body = client.get(f"/v1/plans/{job_id}").json()
    assert body["state"] == "failed" and body["deliveries"] == 1
    assert "could not be written as JSON: surrogates not allowed" in body["error"]
    assert not r.sismember(jobs.RUNNING_SET, job_id)


def test_the_soft_limit_striking_while_the_result_is_serialised_writes_it_once_more(
    client, r, settings, monkeypatch
):
    """It had failed the job as "could not be written as JSON: SoftTimeLimitExceeded()"."""
    from billiard.exceptions import SoftTimeLimitExceeded

    from worker.planning.result import PlanResult

    real, calls = PlanResult.model_dump_json, []

    def strike_once(self, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise SoftTimeLimitExceeded()
        return real(self, **kw)

    monkeypatch.setattr(PlanResult, "model_dump_json", strike_once)
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "succeeded"
    assert client.get(f"/v1/plans/{job_id}/result").status_code == 200


def test_reporter_stops_at_deadline(client, r, settings):
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    rep = tasks.Reporter(tasks.redis_client(), job_id, settings, deadline=time.time() - 1)
    assert rep(info(0)) is True and rep.timed_out


def test_sse_resume_from_worker_written_events(client, r, settings):
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    start(r, job_id, settings)
    rep = tasks.Reporter(tasks.redis_client(), job_id, settings, deadline=time.time() + 60)
    for i in range(5):
        rep(info(i))
    tasks._finish(tasks.redis_client(), job_id, jobs.SUCCEEDED, settings, report=None)
    with client.stream("GET", f"/v1/plans/{job_id}/events") as s:
        lines = [ln for ln in s.iter_lines() if ln.startswith("id: ")]
    ids = [ln[4:] for ln in lines]
    assert len(ids) == 2 + 5 + 2
    with client.stream("GET", f"/v1/plans/{job_id}/events", headers={"Last-Event-ID": ids[3]}) as s:
        rest = [ln[4:] for ln in s.iter_lines() if ln.startswith("id: ")]
    assert rest == ids[4:]
    # past the finished job's last event: 204, which stops an EventSource reconnecting (an
    # empty 200 had it reconnect forever)
    for params in ({"after": ids[-1]}, {"after": "9999999999999-0"}):
        resp = client.get(f"/v1/plans/{job_id}/events", params=params)
        assert resp.status_code == 204 and resp.content == b"", params
    resp = client.get(f"/v1/plans/{job_id}/events", headers={"Last-Event-ID": ids[-1]})
    assert resp.status_code == 204


def test_terminal_job_is_not_run_again(client, r, settings):
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    client.delete(f"/v1/plans/{job_id}")
    assert tasks.run_job(job_id, "w@x", settings) == "cancelled"
    assert r.hget(jobs.job_key(job_id), "deliveries") == "0"


def test_duplicate_delivery_skipped_while_owner_alive(client, r, settings):
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert start(r, job_id, settings, "a@x")[0] == "running"
    assert start(r, job_id, settings, "b@x")[0] == "duplicate"
    assert start(r, job_id, settings, "a@x") == ["running", 2]  # same node: its process died


def test_delivery_counting_gives_up(client, r, settings):
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    for n in (1, 2):
        assert start(r, job_id, settings) == ["running", n]
    assert start(r, job_id, settings)[0] == "failed"
    rec = jobs.decode_record(r.hgetall(jobs.job_key(job_id)))
    assert rec["state"] == "failed" and "gave up after 2 deliveries" in rec["error"]
    assert rec["deliveries"] == 2  # the starts that ran, not the refused third
    assert not r.sismember(jobs.RUNNING_SET, job_id)


def test_reaper_requeues_stale_running_job(client, r, settings, monkeypatch):
    sent = []
    monkeypatch.setattr(tasks, "send_solve", lambda app, job_id, tl, s: sent.append(job_id))
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert client.get(f"/v1/plans/{job_id}").json()["released"] is False  # queued
    start(r, job_id, settings, "dead@x")
    assert tasks.reap_once(settings) == []  # heartbeat fresh
    assert client.get(f"/v1/plans/{job_id}").json()["released"] is False  # running
    r.hset(jobs.job_key(job_id), "heartbeat", jobs.now() - 10)
    assert tasks.reap_once(settings) == [job_id] and sent == [job_id]
    assert r.hget(jobs.job_key(job_id), "worker") == ""
    # it had read as running, as if a worker ran it, while it waited in the queue
    st = client.get(f"/v1/plans/{job_id}").json()
    assert st["state"] == "running" and st["released"] is True
    assert tasks.reap_once(settings) == []  # released once, not re-sent every pass
    # nor once its stale time has passed again while it waits for a worker: the copies had
    # piled up in the queue, one a stale time, and ran the job again later
    r.hset(jobs.job_key(job_id), "heartbeat", jobs.now() - 10)
    assert tasks.reap_once(settings) == [] and sent == [job_id]
    # only past the broker's redelivery time (its message lost with a Redis that lost data)
    r.hset(jobs.job_key(job_id), "heartbeat", jobs.now() - settings.visibility_timeout - 1)
    assert tasks.reap_once(settings) == [job_id] and sent == [job_id, job_id]
    assert start(r, job_id, settings, "new@x") == ["running", 2]
    assert client.get(f"/v1/plans/{job_id}").json()["released"] is False


def test_a_job_celerys_hard_limit_killed_fails_at_once_saying_so(client, r, settings):
    """The hard limit kills the pool process and Celery acknowledges the task: the record
    had stayed running, the reaper ran the job twice more from scratch, and failed it as
    "the worker process died each time"."""
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    start(r, job_id, settings, "w@x")
    r.hset(jobs.job_key(job_id), "pid", "4242")
    tasks._fail_killed("w@x", 4243, [job_id], 31.5)  # another process's: not its job
    assert r.hget(jobs.job_key(job_id), "state") == "running"
    tasks._fail_killed("w@x", 4242, [job_id], 31.5)
    rec = client.get(f"/v1/plans/{job_id}").json()
    assert rec["state"] == "failed" and "Celery killed its process 31.5 s" in rec["error"]
    assert not r.sismember(jobs.RUNNING_SET, job_id)
    finals = [f for _, f in r.xrange(jobs.events_key(job_id)) if f["event"] == "final"]
    assert len(finals) == 1 and json.loads(finals[0]["data"])["state"] == "failed"
    # the hung process's heartbeat went stale before the hard limit: the reaper released
    # the job (and sent it again); the kill still fails it, and its next delivery runs nothing
    other = client.post("/v1/plans", json=SMALL).json()["id"]
    start(r, other, settings, "w@x")
    r.hset(jobs.job_key(other), mapping={"pid": "4242", "worker": "", "heartbeat": jobs.now()})
    tasks._fail_killed("w@x", 4242, [other], 31.5)
    assert r.hget(jobs.job_key(other), "state") == "failed"
    assert tasks.run_job(other, "w2@x", settings) == "failed"


def test_a_sibling_pool_process_does_not_start_a_job_another_one_runs(client, r, settings):
    """The processes of a worker with --concurrency 2 share its name, which START's
    duplicate check took for the worker's own dead run: a sibling's copy of the task had
    started the job a second time (and a third failed it, "died each time")."""
    import subprocess

    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    start(r, job_id, settings, "w@x")
    sibling = subprocess.Popen(["sleep", "30"])
    try:
        r.hset(jobs.job_key(job_id), "pid", str(sibling.pid))
        assert tasks.run_job(job_id, "w@x", settings) == "duplicate"
        assert r.hget(jobs.job_key(job_id), "deliveries") == "1"
    finally:
        sibling.kill()
        sibling.wait()
    # the process gone (a restarted worker of that name): this delivery takes the job
    assert tasks._held_by_a_sibling(r, job_id, "w@x", settings) is False


@pytest.mark.parametrize(("stop_in", "state"), [(1, "succeeded"), (0, "failed")])
def test_time_limit_during_a_later_guess_keeps_the_plan_before_it(
    client, r, settings, monkeypatch, stop_in, state
):
    """The deadline is reached in guess ``stop_in`` of three (the reporter is told so at that
    guess's third iteration): a plan that converged before it makes a succeeded job; without
    one the job fails on the time limit. The result is stored either way."""

    class DeadlineInGuess(tasks.Reporter):
        def _step(self, info, snapshot):
            stop = super()._step(info, snapshot)
            if info.guess == stop_in and info.iteration >= 3:
                self.timed_out = True
            return stop or self.timed_out

    monkeypatch.setattr(tasks, "Reporter", DeadlineInGuess)
    body = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10, "solver.guesses": 3}}
    job_id = client.post("/v1/plans", json=body).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == state
    rec = jobs.decode_record(r.hgetall(jobs.job_key(job_id)))
    report = json.loads(rec["report"]) if isinstance(rec["report"], str) else rec["report"]
    assert [g["index"] for g in report["guesses"]] == list(range(stop_in + 1))
    assert report["guesses"][-1]["status"] == "User_Requested_Stop"
    job = client.get(f"/v1/plans/{job_id}").json()
    if state == "succeeded":
        assert report["success"] and report["chosen_guess"] == 0 and not rec.get("error")
        # the job says why the plan is an earlier guess's
        limit = float(rec["time_limit_s"])
        assert job["note"] == (
            f"time limit of {limit:g} s reached during guess 1 of 3: the plan is guess 0's, "
            "the best of those that converged before it"
        )
    else:
        assert not report["success"] and "time limit" in rec["error"]
        assert job["note"] is None
    assert client.get(f"/v1/plans/{job_id}/result").status_code == 200


def test_a_solve_without_a_valid_plan_is_not_converged_never_succeeded(client, r, settings):
    """IPOPT stopped by max_iter: the job is not_converged with IPOPT's reason as its error;
    the report and result are kept and it cannot be cancelled any more."""
    body = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10, "solver.max_iter": 2}}
    job_id = client.post("/v1/plans", json=body).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "not_converged"
    job = client.get(f"/v1/plans/{job_id}").json()
    assert job["state"] == "not_converged" and job["report"]["success"] is False
    assert job["error"] == "not converged: IPOPT stopped with Maximum_Iterations_Exceeded"
    result = client.get(f"/v1/plans/{job_id}/result")
    assert result.status_code == 200 and result.json()["report"]["success"] is False
    events = r.xrange(jobs.events_key(job_id))
    finals = [json.loads(f["data"]) for _, f in events if f["event"] == "final"]
    assert [f["state"] for f in finals] == ["not_converged"]
    cancel = client.delete(f"/v1/plans/{job_id}")
    assert cancel.status_code == 409 and cancel.json()["detail"] == "job already not_converged"


def test_a_converged_solve_whose_checks_fail_is_not_converged_naming_the_checks(
    client, r, settings, monkeypatch
):
    from worker.planning import solve as planning_solve

    real = planning_solve.solve_scenario

    def strict_checks(scenario, **kwargs):
        result = real(scenario, **kwargs)
        assert result.report.success and result.checks.passed
        result.checks.items[0].passed = False
        result.checks.passed = False
        return result

    monkeypatch.setattr(planning_solve, "solve_scenario", strict_checks)
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "not_converged"
    job = client.get(f"/v1/plans/{job_id}").json()
    first = client.get(f"/v1/plans/{job_id}/result").json()["checks"]["items"][0]
    assert job["report"]["success"] is True
    assert job["error"] == (
        "IPOPT converged, but independent checks failed: "
        f"{first['name']} {first['value']:.3g} > {first['tolerance']:.3g}"
    )


def test_a_result_that_cannot_be_stored_fails_the_job_and_keeps_its_report(
    client, r, settings, monkeypatch, tmp_path
):
    """A data dir that is a file (as a full or read-only disk): the job failed at once with
    the reason and the report; before, the exception left it running for the reaper to
    re-solve until it gave up, report lost."""
    blocked = tmp_path / "data"
    blocked.write_text("not a directory")
    disk = settings.model_copy(update={"result_store": "disk", "data_dir": blocked})
    monkeypatch.setattr(tasks, "common_settings", lambda: disk)
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert tasks.run_job(job_id, "w@x", disk) == "failed"
    job = client.get(f"/v1/plans/{job_id}").json()
    assert job["state"] == "failed" and job["report"]["success"] is True
    assert job["error"].startswith("the solve ended but its result could not be stored: ")
    assert job_id not in r.smembers(jobs.RUNNING_SET)


def test_celerys_soft_time_limit_inside_a_c_call_is_the_time_limit(
    client, r, settings, monkeypatch
):
    """Raised by its signal inside CasADi, the soft limit surfaces as a SystemError; the job
    had failed with that error instead of "time limit ... exceeded"."""
    from celery.exceptions import SoftTimeLimitExceeded

    from worker.planning import solve as planning_solve

    def struck(scenario, **kwargs):
        try:
            raise SoftTimeLimitExceeded()
        except SoftTimeLimitExceeded as exc:
            raise SystemError(
                "<function DM.__array__> returned a result with an exception set"
            ) from exc

    monkeypatch.setattr(planning_solve, "solve_scenario", struck)
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "failed"
    job = client.get(f"/v1/plans/{job_id}").json()
    assert job["error"] == f"time limit of {job['time_limit_s']:g} s exceeded"


def test_celerys_soft_limit_raised_inside_ipopt_is_the_time_limit(client, r, settings, monkeypatch):
    """IPOPT takes the soft limit raised in its callback for an exception and stops with
    NonIpopt_Exception_Thrown; the job had failed with that status as its reason (the limit
    strikes before the job's own deadline when the task waited before the job started)."""
    from worker.planning import solve as planning_solve

    real = planning_solve.solve_scenario

    def struck(scenario, **kwargs):
        result = real(scenario, **kwargs)
        tasks.SOFT_LIMIT.set()  # what the signal handler notes before raising
        result.report.success, result.report.status = False, "NonIpopt_Exception_Thrown"
        result.report.message = "IPOPT stopped with NonIpopt_Exception_Thrown in stage 'soft_0'"
        return result

    monkeypatch.setattr(planning_solve, "solve_scenario", struck)
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    try:
        assert tasks.run_job(job_id, "w@x", settings) == "failed"
    finally:
        tasks.SOFT_LIMIT.clear()
    job = client.get(f"/v1/plans/{job_id}").json()
    assert job["error"] == f"time limit of {job['time_limit_s']:g} s exceeded"
    # and the result file says so too (it had read as IPOPT's own failure, or a user's stop)
    stored = json.loads(r.get(jobs.result_key(job_id)))
    assert stored["report"]["message"].startswith("the job's time limit of ")


def test_celerys_soft_time_limit_while_the_result_is_stored_keeps_the_result(
    client, r, settings, monkeypatch
):
    """The solve ended by its own deadline and the soft limit struck while the result was
    written: the job had failed as "could not be stored", its result lost."""
    from celery.exceptions import SoftTimeLimitExceeded

    real, calls = tasks.store_result, []

    def interrupted_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise SoftTimeLimitExceeded()
        return real(*args, **kwargs)

    monkeypatch.setattr(tasks, "store_result", interrupted_once)
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "succeeded"  # converged before the limit
    assert len(calls) == 2
    assert client.get(f"/v1/plans/{job_id}/result").status_code == 200


def test_an_earlier_jobs_leftover_compile_takes_nothing_from_the_next_jobs_time_limit(
    client, r, settings
):
    """A job stopped early leaves its gcc work ahead running; the next job on the worker had
    waited for it inside its own time limit (failed without one iteration) and could not be
    cancelled meanwhile. The worker now waits before the job starts."""
    import threading

    from worker.planning import solve as planning_solve

    t0 = jobs.now()  # before the leftover's 2 s begin
    leftover = threading.Thread(target=time.sleep, args=(2.0,))
    leftover.start()
    planning_solve._leave_running(leftover)
    job_id = client.post("/v1/plans", json={**SMALL, "time_limit_s": 1.5}).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "succeeded"
    job = client.get(f"/v1/plans/{job_id}").json()
    started = datetime.fromisoformat(job["started_at"]).timestamp()
    assert started - t0 >= 1.99  # after the leftover, not before it


def test_result_files_older_than_the_ttl_are_swept(settings, tmp_path):
    """With result_store disk the files had stayed for good, their records long expired."""
    import os

    disk = settings.model_copy(
        update={"result_store": "disk", "data_dir": tmp_path, "result_ttl_s": 100}
    )
    folder = tmp_path / "results"
    folder.mkdir()
    old, new = folder / f"{jobs.new_job_id()}.json", folder / f"{jobs.new_job_id()}.json"
    for p in (old, new):
        p.write_text("{}")
    now = time.time()
    os.utime(old, (now - 101, now - 101))
    assert tasks.sweep_results(disk, now) == 1
    assert not old.exists() and new.exists()
    assert tasks.sweep_results(settings, now) == 0  # results in Redis expire there


def test_the_results_scenario_keeps_the_submitted_wall_time(client, r, settings):
    """The job's time limit was written into the scenario the result keeps, as
    solver.max_wall_time_s: a re-solve of result.scenario inherited the job's limit."""
    body = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10}, "time_limit_s": 60}
    job_id = client.post("/v1/plans", json=body).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "succeeded"
    result = client.get(f"/v1/plans/{job_id}/result").json()
    submitted = client.get(f"/v1/plans/{job_id}/scenario").json()
    assert result["scenario"]["solver"]["max_wall_time_s"] is None
    assert result["scenario"]["solver"] == submitted["solver"]


def test_a_run_another_delivery_took_over_stops_and_records_nothing(
    client, r, settings, monkeypatch
):
    """A run that stalled past the stale time (a paused VM, a network partition) and was
    re-queued ran on beside the new delivery: its progress and events went on after the job
    had finished, and its result overwrote the new run's."""

    class TakenOver(tasks.Reporter):
        def _step(self, info, snapshot):
            if info.iteration == 3:  # the reaper re-queued it, another worker started it
                r.hset(jobs.job_key(self.job_id), "deliveries", 2)
            return super()._step(info, snapshot)

    monkeypatch.setattr(tasks, "Reporter", TakenOver)
    body = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10}}
    job_id = client.post("/v1/plans", json=body).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "missing"
    rec = jobs.decode_record(r.hgetall(jobs.job_key(job_id)))
    assert rec["state"] == "running" and rec["deliveries"] == 2  # the new delivery's
    assert r.get(jobs.result_key(job_id)) is None
    iterations = [f for _, f in r.xrange(jobs.events_key(job_id)) if f["event"] == "iteration"]
    assert len(iterations) <= 3  # nothing written after the takeover


def test_a_solve_that_ends_while_redis_restarts_is_recorded_once_it_is_back(tmp_path, monkeypatch):
    """The result and outcome of a finished solve are written through a client that waits
    out a Redis restart: the solve had been thrown away (ConnectionError), and the reaper
    ran the whole job again, a delivery used up."""
    import subprocess
    import threading

    import redis as redis_py
    from fastapi.testclient import TestClient

    from service.config import ApiSettings
    from service.main import create_app
    from worker.cli.procs import wait_until
    from worker.cli.service_cmds import free_port, redis_argv
    from worker.planning import solve as planning_solve

    port = free_port()
    argv = redis_argv("redis-server", port, tmp_path, persist=False)
    server = subprocess.Popen(argv, stdout=subprocess.DEVNULL)
    url = f"redis://127.0.0.1:{port}/0"
    direct = redis_py.Redis.from_url(url, decode_responses=True)
    wait_until(direct.ping, 5, "redis", [server])
    s = CommonSettings(redis_url=url, stale_after_s=60.0, heartbeat_s=0.2)
    monkeypatch.setattr(tasks, "common_settings", lambda: s)
    tasks._clients.clear()
    tasks._finishing.clear()
    real = planning_solve.solve_scenario
    restarted: list[subprocess.Popen] = []

    def back() -> None:
        time.sleep(3.0)
        restarted.append(subprocess.Popen(argv, stdout=subprocess.DEVNULL))

    restart = threading.Thread(target=back)

    def solve_then_restart(scenario, **kwargs):
        result = real(scenario, **kwargs)
        direct.shutdown(save=True)  # the data kept, as with AOF or an RDB
        server.wait(10)
        restart.start()
        return result

    try:
        with TestClient(create_app(ApiSettings(redis_url=url))) as client:
            job_id = client.post("/v1/plans", json=SMALL).json()["id"]
            monkeypatch.setattr(planning_solve, "solve_scenario", solve_then_restart)
            assert tasks.run_job(job_id, "w@x", s) == "succeeded"
            assert direct.hget(jobs.job_key(job_id), "deliveries") == "1"
            assert direct.exists(jobs.result_key(job_id))
    finally:
        if restart.is_alive():
            restart.join(10)
        for p in [server, *restarted]:
            p.terminate()
            p.wait(10)
        tasks._clients.clear()
        tasks._finishing.clear()


def test_the_heartbeat_beats_until_the_outcome_is_recorded(client, r, settings, monkeypatch):
    """It had stopped when the solve ended: a result written through a Redis restart let
    the job go stale meanwhile, and the reaper could run it again."""
    real = tasks.store_result
    ages = []

    def slow_store(rr, job_id, payload, s):  # noqa: ANN001
        time.sleep(1.0)  # five heartbeats' time (heartbeat_s 0.2)
        ages.append(jobs.now() - float(r.hget(jobs.job_key(job_id), "heartbeat")))
        return real(rr, job_id, payload, s)

    monkeypatch.setattr(tasks, "store_result", slow_store)
    job_id = client.post("/v1/plans", json=SMALL).json()["id"]
    assert tasks.run_job(job_id, "w@x", settings) == "succeeded"
    assert ages and ages[0] < 0.6, ages

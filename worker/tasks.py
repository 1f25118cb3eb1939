"""The Celery task that runs a planning job, and the reaper that re-queues orphaned jobs."""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import redis
from billiard.exceptions import WorkerLostError
from celery import signals
from celery.exceptions import Reject, SoftTimeLimitExceeded
from celery.worker.request import Request

from worker import jobs
from worker.celery_app import app, send_solve
from worker.settings import CommonSettings, common_settings

log = logging.getLogger("ecplan.worker")

_clients: dict[int, redis.Redis] = {}
_finishing: dict[int, redis.Redis] = {}


def _process_client(cache: dict[int, redis.Redis], **options: Any) -> redis.Redis:
    """This process's client of ``cache`` (one per process: the prefork pool forks after
    the module is imported), made with ``options`` on top of the common ones."""
    pid = os.getpid()
    client = cache.get(pid)
    if client is None:
        client = redis.Redis.from_url(
            common_settings().redis_url,
            decode_responses=True,
            socket_connect_timeout=3,
            socket_timeout=10,
            **options,
        )
        cache.clear()
        cache[pid] = client
    return client


def redis_client() -> redis.Redis:
    """One client per process."""
    return _process_client(_clients, health_check_interval=30, retry_on_timeout=True)


#: the finishing client's longest wait between two tries to reach Redis
FINISHING_BACKOFF_CAP_S = 4.0


def finishing_client() -> redis.Redis:
    """A client of this process for what a finished solve writes (its result and outcome),
    which retries a lost connection for at least ``outage_wait_s``: a solve that ended during
    a Redis restart had been thrown away (the reaper ran the whole job again, a delivery used
    up), after ~30 s of retries. The worker has nothing else to do meanwhile: its broker is
    out of reach too, or its next job's record."""
    from redis.backoff import ExponentialBackoff
    from redis.retry import Retry

    tries = math.ceil(common_settings().outage_wait_s / FINISHING_BACKOFF_CAP_S) + 4
    return _process_client(
        _finishing,
        retry=Retry(ExponentialBackoff(cap=FINISHING_BACKOFF_CAP_S, base=0.25), tries),
        retry_on_error=[redis.ConnectionError, redis.TimeoutError],
    )


def _script(r: redis.Redis, src: str) -> Any:
    return r.register_script(src)


def store_result(r: redis.Redis, job_id: str, payload: str, settings: CommonSettings) -> str:
    """Store the PlanResult JSON; returns where (``redis`` or a file path)."""
    if settings.result_store == "disk":
        path = Path(settings.data_dir) / "results" / f"{job_id}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(payload)
        tmp.replace(path)
        return str(path)
    r.set(jobs.result_key(job_id), payload, ex=settings.result_ttl_s)
    return "redis"


class Reporter:
    """The ``on_iteration`` callback: streams progress, checks the cancel flag and deadline."""

    def __init__(
        self,
        r: redis.Redis,
        job_id: str,
        settings: CommonSettings,
        deadline: float,
        delivery: int | None = None,
    ) -> None:
        self.r = r
        self.job_id = job_id
        self.delivery = _token(delivery)  # whose writes these are
        self.s = settings
        self.deadline = deadline
        self.t0 = time.monotonic()
        self.last_emit = -math.inf
        self.last_check = -math.inf
        self.last_stage: tuple[int, int] | None = None  # (guess, stage) of the last event
        self.cancelled = False
        self.timed_out = False
        self.gone = False  # the job's record vanished: the solve stops, nothing is written
        self.terminated = False  # this process was asked to stop (SIGTERM): the job goes back
        self.progress_script = _script(r, jobs.PROGRESS)
        self.iterations = 0
        self.errors = 0
        self.unsent: tuple[Any, float] | None = None  # the latest iteration and its time, if
        # the throttle held it back

    def progress(self, info: Any, t: float) -> dict[str, Any]:
        """The event of the iteration ``info`` seen at ``t`` (time.monotonic)."""
        # through the model's JSON: a NaN (inf_du before IPOPT reports one) as "NaN", not an
        # error of the strict JSON encoder that would drop the event
        data = json.loads(info.model_dump_json())
        return {**data, "elapsed_s": round(t - self.t0, 3)}

    def __call__(self, info: Any, snapshot: Any = None) -> bool:
        if TERMINATING.is_set():
            self.terminated = True
            return True
        try:
            return self._step(info, snapshot) or self.gone
        except SoftTimeLimitExceeded:
            self.timed_out = True
            return True
        except Exception:  # progress must never break a solve
            self.errors += 1
            if self.errors <= 3:
                _progress_failed(self.job_id, "progress callback failed")
            return self.cancelled or self.timed_out

    def flush(self) -> None:
        """Send the latest iteration if the throttle held it back, so that a finished job's
        progress and last ``iteration`` event are its solve's last iteration."""
        if self.unsent is None:
            return
        try:
            self._write(*self._emit(*self.unsent))
        except Exception:  # as in the callback: progress never decides a job's outcome
            _progress_failed(self.job_id, "sending the last iteration failed")
        self.unsent = None

    def _emit(self, info: Any, t: float) -> tuple[str, list[str]]:
        """The progress field and the ``iteration`` event of ``info``."""
        data = jobs.dumps(self.progress(info, t))
        return data, ["iteration", data]

    def _write(self, progress: str, events: list[str], pipe: Any = None) -> None:
        """Progress (or '') and events through ``jobs.PROGRESS``, in ``pipe`` if given."""
        args = [self.s.stream_maxlen, jobs.now(), progress, self.delivery, *events]
        keys = [jobs.job_key(self.job_id), jobs.events_key(self.job_id)]
        if pipe is not None:
            self.progress_script(keys=keys, args=args, client=pipe)
        elif not self.progress_script(keys=keys, args=args):
            self.gone = True

    def _step(self, info: Any, snapshot: Any) -> bool:
        self.iterations += 1
        t = time.monotonic()
        s = self.s
        stage = (info.guess, info.stage)  # every stage of every guess is seen
        progress, events = "", []
        if t - self.last_emit >= s.event_min_interval_s or stage != self.last_stage:
            progress, events = self._emit(info, t)
            self.last_emit, self.last_stage, self.unsent = t, stage, None
        else:
            self.unsent = (info, t)
        if snapshot is not None:
            data = (
                f'{{"iteration":{info.iteration},"stage":{info.stage},'
                f'"guess":{info.guess},'
                f'"trajectory":{snapshot.model_dump_json()}}}'
            )
            events += ["iterate", data]
        check = t - self.last_check >= s.cancel_poll_s
        if not (progress or events or check):
            return self.cancelled or self.timed_out
        pipe = self.r.pipeline(transaction=False)
        if progress or events:
            self._write(progress, events, pipe)
        if check:
            pipe.exists(jobs.cancel_key(self.job_id))
            self.last_check = t
        out = pipe.execute()
        if (progress or events) and out[0] == 0:
            self.gone = True  # the record expired or Redis lost it: stop, recreate nothing
        if check and out[-1]:
            self.cancelled = True
        if time.time() > self.deadline:
            self.timed_out = True
        return self.cancelled or self.timed_out


def _progress_failed(job_id: str, what: str) -> None:
    """Log the progress write that just failed: one line when Redis is out of reach (an
    outage, whose tracebacks had filled the worker's log), else its traceback."""
    exc = sys.exc_info()[1]
    if isinstance(exc, redis.ConnectionError | redis.TimeoutError):
        log.warning("job %s: %s: Redis out of reach (%s)", job_id, what, exc)
    else:
        log.exception("job %s: %s", job_id, what)


class Heartbeat(threading.Thread):
    """Keeps the job's heartbeat fresh while the solve builds or runs."""

    def __init__(self, r: redis.Redis, job_id: str, every: float, delivery: int | None = None):
        super().__init__(daemon=True, name=f"heartbeat-{job_id}")
        self.r, self.job_id, self.every = r, job_id, every
        self.delivery = _token(delivery)
        self.stop = threading.Event()

    def run(self) -> None:
        beat = _script(self.r, jobs.PROGRESS)
        keys = [jobs.job_key(self.job_id), jobs.events_key(self.job_id)]
        while not self.stop.wait(self.every):
            with contextlib.suppress(redis.RedisError):  # never recreates a vanished record
                beat(keys=keys, args=[0, jobs.now(), "", self.delivery])


def _held_by_a_sibling(r: redis.Redis, job_id: str, worker: str, s: CommonSettings) -> bool:
    """Whether another live pool process of this worker (``--concurrency`` 2 and up, whose
    processes share the worker's name) runs the job: START's duplicate check takes a run of
    the same worker name for this worker's own earlier, dead one (a restarted worker), and a
    sibling's copy of the task had started the job a second time."""
    holder, pid, beat = r.hmget(jobs.job_key(job_id), ["worker", "pid", "heartbeat"])
    if holder != worker or not pid or int(pid) == os.getpid():
        return False
    if jobs.now() - float(beat or 0) >= s.stale_after_s:
        return False
    try:
        os.kill(int(pid), 0)  # on this host: the worker's processes share it
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _token(delivery: int | None) -> str:
    """A delivery as the Lua scripts take it: its number, or '' for any (no owner check)."""
    return "" if delivery is None else str(delivery)


def _send_again(r: redis.Redis, job_id: str, s: CommonSettings) -> None:
    """The job's task sent to the broker once more, with the job's own time limit."""
    tl = r.hget(jobs.job_key(job_id), "time_limit_s")
    send_solve(app, job_id, float(tl or s.time_limit_default_s), s)


def _still_ours(r: redis.Redis, job_id: str, delivery: int) -> bool:
    """Whether the job still runs as this delivery: its result may be stored (FINISH then
    checks it again, atomically, for the outcome)."""
    state, current = r.hmget(jobs.job_key(job_id), ["state", "deliveries"])
    return state == jobs.RUNNING and current == str(delivery)


def _finish(
    r: redis.Redis,
    job_id: str,
    state: str,
    settings: CommonSettings,
    report: dict[str, Any] | None = None,
    error: str | None = None,
    note: str | None = None,
    delivery: int | None = None,
) -> bool:
    fields: list[Any] = []
    if report is not None:
        fields += ["report", jobs.dumps(report)]
    if error is not None:
        fields += ["error", error]
    if note is not None:
        fields += ["note", note]
    final = jobs.dumps({"state": state, "report": report, "error": error, "note": note})
    done = _script(r, jobs.FINISH)(
        keys=[jobs.job_key(job_id), jobs.events_key(job_id)],
        args=[
            jobs.now(),
            state,
            settings.stream_maxlen,
            jobs.state_event(state),
            final,
            _token(delivery),
            *fields,
        ],
    )
    return bool(done)


def run_job(job_id: str, worker_name: str, settings: CommonSettings | None = None) -> str:
    """Run one job to a terminal state; returns the outcome. Never raises for a solve error."""
    s = settings or common_settings()
    r = redis_client()
    # An earlier job stopped early (time limit, cancel) may have left its gcc work ahead
    # running in this process; the engine waits for it before it builds anything. Waited for
    # here, before the job starts, the wait takes nothing from this job's time limit, and a
    # cancel meanwhile finds the job queued and cancels it at once.
    from worker.planning.solve import wait_for_work_ahead

    try:
        wait_for_work_ahead()
    except SoftTimeLimitExceeded as exc:  # Celery's backstop struck during a long leftover
        raise NotStarted("the worker was still finishing an earlier job's compile") from exc
    gave_up = f"gave up after {s.max_deliveries} deliveries: {jobs.GAVE_UP_WHY}"
    try:
        if _held_by_a_sibling(r, job_id, worker_name, s):
            log.info(
                "job %s: not run (duplicate: another process of %s runs it)", job_id, worker_name
            )
            return "duplicate"
        outcome, deliveries = _script(r, jobs.START)(
            keys=[jobs.job_key(job_id), jobs.events_key(job_id), jobs.cancel_key(job_id)],
            args=[
                jobs.now(),
                worker_name,
                s.stale_after_s,
                s.max_deliveries,
                s.stream_maxlen,
                jobs.state_event(jobs.RUNNING, worker=worker_name),
                jobs.state_event(jobs.CANCELLED),
                jobs.dumps({"state": jobs.CANCELLED, "report": None, "error": None}),
                jobs.state_event(jobs.FAILED),
                jobs.dumps({"state": jobs.FAILED, "report": None, "error": gave_up}),
                os.getpid(),
            ],
        )
    except (redis.ConnectionError, redis.TimeoutError) as exc:
        raise StoreUnreachable(f"{type(exc).__name__}: {exc}") from exc
    if outcome != jobs.RUNNING:
        log.info("job %s: not run (%s)", job_id, outcome)
        return str(outcome)
    log.info(
        "job %s: running (delivery %s) on %s, process %d",
        job_id,
        deliveries,
        worker_name,
        os.getpid(),
    )

    rec = jobs.decode_record(r.hgetall(jobs.job_key(job_id)))
    time_limit = float(rec.get("time_limit_s") or s.time_limit_default_s)
    deadline = float(rec["started_at"]) + time_limit
    beat = Heartbeat(r, job_id, s.heartbeat_s, deliveries)
    beat.start()
    reporter = Reporter(r, job_id, s, deadline, deliveries)
    try:
        from worker.planning import solve_scenario
        from worker.planning.scenario import parse_scenario
        from worker.planning.solve import ABORTING

        scenario = parse_scenario(json.loads(rec["scenario"]))
        wall = scenario.solver.max_wall_time_s
        # the job's limit bounds each IPOPT call too, in a copy: the result keeps the
        # scenario as submitted (a re-solve of it had inherited the job's 2.5 s)
        solved = scenario.model_copy(
            update={
                "solver": scenario.solver.model_copy(
                    update={"max_wall_time_s": min(wall or time_limit, time_limit)}
                )
            }
        )
        result = solve_scenario(solved, on_iteration=reporter)
        result.scenario.solver.max_wall_time_s = wall
        rep = result.report
        log.info("job %s: solve ended: %s, %d iterations", job_id, rep.status, rep.iterations)
        if SOFT_LIMIT.is_set() and result.report.status == "NonIpopt_Exception_Thrown":
            reporter.timed_out = True  # the limit, raised in IPOPT's call: not its failure
        if reporter.cancelled and result.report.status == "User_Requested_Stop":
            # said of the cancel, as of the time limit below (a user's stop, unexplained)
            result.report.message = "cancelled on request (IPOPT's status: User_Requested_Stop)"
        elif reporter.timed_out and result.report.status in TIME_LIMIT_STATUSES:
            # the result file says why the solve stopped, as the job record does (it had read
            # as a user's stop: someone with only the file took it for a cancel)
            result.report.message = (
                f"the job's time limit of {time_limit:g} s stopped the solve "
                f"(IPOPT's status: {result.report.status})"
            )
    except SoftTimeLimitExceeded:
        reporter.timed_out = True
        result = None
    except Exception as exc:
        if _soft_time_limit_in(exc):  # raised inside a CasADi call, it comes back wrapped
            reporter.timed_out = True
            result = None
        else:
            beat.stop.set()
            log.error("job %s failed:\n%s", job_id, traceback.format_exc())
            _finish(
                r, job_id, jobs.FAILED, s, error=f"{type(exc).__name__}: {exc}", delivery=deliveries
            )
            return jobs.FAILED
    except BaseException:
        beat.stop.set()
        raise
    # the heartbeat beats on until the outcome is recorded: a result written through a
    # Redis restart (finishing_client) had let the job go stale, and the reaper ran it again
    try:
        reporter.flush()
        if reporter.terminated:  # stopped by it; a solve that ended meanwhile is recorded
            return _give_back(r, job_id, s, deliveries)
        r = finishing_client()  # from here on, a Redis restart is waited out
        if reporter.gone or not _still_ours(r, job_id, deliveries):
            log.warning(
                "job %s: its record vanished during the solve (expired, or Redis lost its data), "
                "or a later delivery took the job over (this run stalled past the stale time): "
                "the solve was stopped and nothing is recorded",
                job_id,
            )
            return "missing"

        # as in the stored result's JSON (NaN as "NaN": model_dump would keep the float, which
        # the strict JSON encoder of the job record refuses, and the job would never finish)
        def serialised() -> tuple[Any, str | None]:
            if result is None:
                return None, None
            return json.loads(result.report.model_dump_json()), result.model_dump_json()

        try:  # Celery's soft limit striking here too: once more, as when storing below
            (report, payload), struck = _again_after_soft_limit(serialised)
            reporter.timed_out = reporter.timed_out or struck
        except Exception as exc:  # text no JSON encoder takes: it had escaped, the job left
            # running, re-run twice by the reaper and failed as "the worker process died"
            log.error("job %s: its result is not JSON:\n%s", job_id, traceback.format_exc())
            if reporter.cancelled:  # cancelled all the same: no result was asked for
                _finish(r, job_id, jobs.CANCELLED, s, delivery=deliveries)
                return jobs.CANCELLED
            why = f"the solve ended but its result could not be written as JSON: {exc}"
            _finish(r, job_id, jobs.FAILED, s, error=why, delivery=deliveries)
            return jobs.FAILED
        unstored = None
        if payload is not None:
            try:
                # Celery's soft limit striking while the result is written (the solve ended by its
                # own deadline, the checks and the writing took the margin): once more, before
                # the hard limit
                if _again_after_soft_limit(lambda: store_result(r, job_id, payload, s))[1]:
                    reporter.timed_out = True
            except (redis.ConnectionError, redis.TimeoutError):
                raise  # the job stays running; the reaper re-queues it once Redis is back
            except Exception as exc:  # a full disk, an unwritable data dir, Redis out of memory
                log.error("job %s: storing its result failed:\n%s", job_id, traceback.format_exc())
                unstored = f"the solve ended but its result could not be stored: {exc!r}"
        note = None
        if reporter.cancelled:
            state, error = jobs.CANCELLED, None
        elif unstored is not None:
            state, error = jobs.FAILED, unstored  # the report is kept in the job record
        # stopped by the time limit, unless an earlier guess (solver.guesses) converged before it
        elif reporter.timed_out and not (result is not None and result.report.success):
            state, error = jobs.FAILED, f"time limit of {time_limit:g} s exceeded"
        elif result is not None and result.report.status in ABORTING:
            # IPOPT could not run at all here (its options, e.g. a linear solver's library that
            # does not load on this worker; memory; an exception in its call): not a plan that
            # did not converge
            state, error = jobs.FAILED, result.report.message
        elif result is not None and (error := result.problem()) is not None:
            state = jobs.NOT_CONVERGED  # a finished solve without a valid plan: never "succeeded"
        else:
            state, error = jobs.SUCCEEDED, None
            if reporter.timed_out and result is not None:
                rep = result.report
                during = f"during guess {len(rep.guesses) - 1} of {scenario.solver.guesses}"
                note = (
                    f"time limit of {time_limit:g} s reached {during}: the plan is guess "
                    f"{rep.chosen_guess}'s, the best of those that converged before it"
                )
        try:
            finished, _ = _again_after_soft_limit(
                lambda: _finish(
                    r, job_id, state, s, report=report, error=error, note=note, delivery=deliveries
                )
            )
        except redis.RedisError:
            raise  # the job stays running; the reaper re-queues it once Redis is back
        except Exception as exc:  # e.g. a report the job record cannot hold: say so, not "died"
            log.error("job %s: recording its outcome failed:\n%s", job_id, traceback.format_exc())
            why = f"the solve ended ({state}) but its outcome could not be recorded: {exc!r}"
            _finish(r, job_id, jobs.FAILED, s, error=why, delivery=deliveries)
            return jobs.FAILED
        if not finished:  # its record vanished, or another delivery finished it first
            log.warning("job %s: ended %s, but its record was no longer running", job_id, state)
            return "missing"
        log.info("job %s: %s", job_id, state)
        return state
    finally:
        beat.stop.set()


#: IPOPT's statuses of a solve the job's time limit stopped: the reporter's stop, the
#: per-call wall bound (max_wall_time_s, set to the job's limit), the soft limit inside IPOPT
TIME_LIMIT_STATUSES = (
    "User_Requested_Stop",
    "Maximum_WallTime_Exceeded",
    "NonIpopt_Exception_Thrown",
)

# --------------------------------------------------------------------------- soft limit
#: billiard's soft time limit signal; ``SOFT_LIMIT`` is set when it strikes in a pool process
SIG_SOFT_LIMIT = getattr(signal, "SIGUSR1", signal.SIGTERM)
SOFT_LIMIT = threading.Event()


def _on_soft_limit(raise_it: Callable[[int, Any], Any], signum: int, frame: Any) -> None:
    """Celery's soft time limit: noted, then raised as billiard raises it. Raised inside
    IPOPT's callbacks, IPOPT takes it for an exception in its call and stops with
    NonIpopt_Exception_Thrown, which had been reported as the job's failure (the limit
    strikes before the job's own deadline when the task waited for an earlier job's work
    before the job started)."""
    SOFT_LIMIT.set()
    raise_it(signum, frame)


# --------------------------------------------------------------------------- SIGTERM
#: set by SIGTERM in a pool process (``_on_sigterm``): the solve stops at its next iteration
#: and its job goes back to the queue (``_give_back``)
TERMINATING = threading.Event()


def _on_sigterm(_signum: int, _frame: Any) -> None:
    """SIGTERM while a job runs in a pool process (a stop of the whole process group:
    systemd, ``tini -g``, ``killpg``). billiard's own handler there raises SystemExit, which
    IPOPT took for an exception in its call: the job ended failed with
    NonIpopt_Exception_Thrown, for good, and the process went on. Now the solve stops at its
    next iteration and the job is given back (``_give_back``)."""
    TERMINATING.set()


def _give_back(r: redis.Redis, job_id: str, s: CommonSettings, delivery: int) -> str:
    """The job back to the queue at once, as the reaper gives back a dead worker's (its
    record released, the task sent again), its delivery taken back (``jobs.GIVE_BACK``);
    stays running for the reaper if that fails."""
    log.warning("job %s: this worker process was asked to stop (SIGTERM): job re-queued", job_id)
    try:
        args = [jobs.now(), _token(delivery)]
        if _script(r, jobs.GIVE_BACK)(keys=[jobs.job_key(job_id)], args=args) == 1:
            _send_again(r, job_id, s)
    except Exception:  # the reaper re-queues it once its heartbeat is stale
        log.exception("job %s: giving it back failed", job_id)
    return "requeued"


def _soft_time_limit_in(exc: BaseException | None) -> bool:
    """Whether Celery's soft time limit is ``exc`` or its cause: raised by the signal inside
    a C extension's call, it surfaces as that call's SystemError ("returned a result with an
    exception set"), and as a time limit it must be reported, not as that error."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, SoftTimeLimitExceeded):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _again_after_soft_limit(call: Callable[[], Any]) -> tuple[Any, bool]:
    """``call()``, and once more if Celery's soft time limit struck in it (the hard limit is
    its margin later): its value and whether the limit struck. Any other exception is
    raised."""
    try:
        return call(), False
    except Exception as exc:
        if not _soft_time_limit_in(exc):
            raise
    return call(), True


class NotStarted(Exception):
    """The job could not start on this delivery, and nothing of it ran: the task goes back
    to the broker."""


class StoreUnreachable(NotStarted):
    """The job store did not answer before the job started."""


STORE_RETRY_S = 2.0  # between deliveries of a task whose job store is unreachable


class SolveRequest(Request):
    """A solve task's request in the worker's main process. When the pool process running
    it dies (SIGKILL, the OOM killer), Celery sends the task back to the broker at once; the
    job is released first (``jobs.RELEASE_LOST``), or the next delivery would take the dead
    run's fresh heartbeat for a live run's and leave the job to the reaper, a stale time
    later."""

    def on_failure(self, exc_info: Any, send_failed_event: bool = True, return_ok: bool = False):  # noqa: ANN201
        exc = getattr(exc_info.exception, "exc", exc_info.exception)
        if isinstance(exc, (WorkerLostError, SystemExit, KeyboardInterrupt)):
            _release_lost(self.hostname, self.worker_pid, self.args)
        return super().on_failure(exc_info, send_failed_event, return_ok)

    def on_timeout(self, soft: bool, timeout: float) -> None:
        if not soft:  # the hard limit: billiard kills the process, Celery acknowledges
            _fail_killed(self.hostname, self.worker_pid, self.args, timeout)
        super().on_timeout(soft, timeout)


def _fail_killed(worker: str, pid: int | None, args: Any, timeout: float) -> None:
    """Fail the job of a pool process Celery's hard time limit killed (``jobs.KILLED``)."""
    if pid is None or not args or not isinstance(args[0], str):
        return
    job_id, s = args[0], common_settings()
    why = (
        f"time limit exceeded: the solve did not stop at its time limit, and Celery killed "
        f"its process {timeout:g} s after the task started (the hard limit)"
    )
    try:
        r = redis_client()
        script_args = [
            jobs.now(),
            worker,
            pid,
            s.stream_maxlen,
            jobs.state_event(jobs.FAILED),
            jobs.dumps({"state": jobs.FAILED, "report": None, "error": why}),
            why,
        ]
        if _script(r, jobs.KILLED)(
            keys=[jobs.job_key(job_id), jobs.events_key(job_id)], args=script_args
        ):
            log.warning("job %s: %s", job_id, why)
    except Exception:  # the reaper re-queues it once its heartbeat is stale
        log.exception("job %s: failing the killed pool process's job failed", job_id)


def _release_lost(worker: str, pid: int | None, args: Any) -> None:
    """Release the job of a pool process that died (``SolveRequest``)."""
    if pid is None or not args or not isinstance(args[0], str):
        return
    job_id = args[0]
    try:
        r = redis_client()
        if _script(r, jobs.RELEASE_LOST)(
            keys=[jobs.job_key(job_id)], args=[jobs.now(), worker, pid]
        ):
            log.warning(
                "job %s: its pool process %d died: job released for the next delivery", job_id, pid
            )
    except Exception:  # the reaper re-queues it once its heartbeat is stale
        log.exception("job %s: releasing the dead pool process's job failed", job_id)


@app.task(
    name=jobs.TASK_SOLVE,
    bind=True,
    acks_late=True,
    reject_on_worker_lost=True,
    Request=SolveRequest,
)
def solve(self: Any, job_id: str) -> dict[str, str]:
    worker_name = self.request.hostname or socket.gethostname()
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if in_main else None
    soft = signal.getsignal(SIG_SOFT_LIMIT) if in_main else None
    if callable(soft):  # billiard's, which raises SoftTimeLimitExceeded: noted first
        signal.signal(SIG_SOFT_LIMIT, functools.partial(_on_soft_limit, soft))
    try:
        return {"job": job_id, "outcome": run_job(job_id, worker_name)}
    except NotStarted as exc:
        # Acknowledged, the task would be gone while its record still says queued (no
        # reaper looks at queued jobs): give it back to the broker and try again.
        what = "job store unreachable" if isinstance(exc, StoreUnreachable) else "not started"
        log.warning(
            "job %s: %s before the job started (%s): the task goes back to the broker",
            job_id,
            what,
            exc,
        )
        time.sleep(STORE_RETRY_S)
        raise Reject(str(exc), requeue=True) from exc
    finally:
        if callable(soft):
            signal.signal(SIG_SOFT_LIMIT, soft)
        SOFT_LIMIT.clear()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        # the job given back, the process is the worker's again: in a stop of the whole
        # group its main process shuts the pool down; a lone SIGTERM leaves it serving
        TERMINATING.clear()


# --------------------------------------------------------------------------- reaper


def reap_once(settings: CommonSettings | None = None) -> list[str]:
    """Re-queue running jobs whose heartbeat went stale (their worker died)."""
    s = settings or common_settings()
    r = redis_client()
    reclaim = _script(r, jobs.RECLAIM)
    requeued = []
    for job_id in r.smembers(jobs.RUNNING_SET):
        args = [jobs.now(), s.stale_after_s, max(s.stale_after_s, s.visibility_timeout)]
        released = reclaim(keys=[jobs.job_key(job_id)], args=args)
        if released == -1:
            r.srem(jobs.RUNNING_SET, job_id)
        elif released == 1:
            _send_again(r, job_id, s)
            log.warning("job %s: heartbeat stale, re-queued", job_id)
            requeued.append(job_id)
    return requeued


def sweep_results(settings: CommonSettings, now: float | None = None) -> int:
    """Delete result files (``result_store`` disk) older than ``result_ttl_s``, as Redis
    expires the records they belong to; returns how many. Redis results expire by themselves."""
    if settings.result_store != "disk":
        return 0
    folder = Path(settings.data_dir) / "results"
    cutoff = (time.time() if now is None else now) - settings.result_ttl_s
    gone = 0
    for path in folder.glob("*.json"):
        with contextlib.suppress(OSError):  # another worker's sweep took it first
            if path.stat().st_mtime < cutoff:
                path.unlink()
                gone += 1
    return gone


def _reaper_loop(stop: threading.Event) -> None:
    """Reap every ``reaper_interval_s``; after this process lost Redis, only once Redis has
    been back for ``stale_after_s``: every running job's heartbeat went stale with the
    outage, and the first pass back had re-queued the jobs of live workers that were storing
    a result (the result thrown away, the job solved again)."""
    s = common_settings()
    last_sweep = -math.inf
    lost, back_at = False, -math.inf
    while not stop.wait(s.reaper_interval_s):
        try:
            redis_client().ping()
        except (redis.ConnectionError, redis.TimeoutError):
            lost = True
            continue
        if lost:
            lost, back_at = False, time.monotonic()
            log.info("job store back: jobs go stale again in %g s, not before", s.stale_after_s)
        if time.monotonic() - back_at < s.stale_after_s:
            continue  # the live workers' heartbeats beat again first
        try:
            reap_once(s)
            if time.monotonic() - last_sweep >= 60.0:
                last_sweep = time.monotonic()
                sweep_results(s)
        except Exception:
            log.exception("reaper pass failed")


_reaper_stop = threading.Event()


@signals.worker_ready.connect
def _start_reaper(**_: Any) -> None:
    from worker.planning.derivatives import sweep_scratch

    with contextlib.suppress(Exception):  # what killed pool processes left behind
        if gone := sweep_scratch():
            log.info("removed %d stale compile scratch directories", gone)
    threading.Thread(target=_reaper_loop, args=(_reaper_stop,), daemon=True, name="reaper").start()


@signals.worker_shutdown.connect
def _stop_reaper(**_: Any) -> None:
    _reaper_stop.set()

"""Job records in Redis, shared by the API (async client) and the workers (sync client).

Per job ``<id>``:
  ``ecplan:job:<id>``          hash: state, timestamps, owner, scenario, progress, report, ...
  ``ecplan:job:<id>:events``   stream of ``{event, data}``; the entry id is the SSE ``id``
  ``ecplan:job:<id>:result``   the PlanResult JSON (when result_store=redis)
  ``ecplan:job:<id>:cancel``   cancel flag read by the solve's iteration callback
Indexes: ``ecplan:jobs:<owner>`` (sorted set by creation time), ``ecplan:running`` (set).

Every state change and its event are written by one Lua script, so that a client reading the
stream never sees a state without its event, and two parties never both win a transition.
Imports only the standard library.
"""

from __future__ import annotations

import json
import re
import time
import uuid
from typing import Any

QUEUED, RUNNING, SUCCEEDED, NOT_CONVERGED, FAILED, CANCELLED = (
    "queued",
    "running",
    "succeeded",  # a plan: IPOPT converged and every independent check passed
    "not_converged",  # the solve ran to its end without a valid plan (result kept, error why)
    "failed",  # no solve to its end: an exception, the time limit, IPOPT unable to run
    "cancelled",
)
STATES = (QUEUED, RUNNING, SUCCEEDED, NOT_CONVERGED, FAILED, CANCELLED)
TERMINAL = frozenset({SUCCEEDED, NOT_CONVERGED, FAILED, CANCELLED})

TASK_SOLVE = "ecplan.solve"
RUNNING_SET = "ecplan:running"


JOB_ID = re.compile(r"[0-9a-f]{32}")  # what new_job_id makes: no key of another kind can match


def new_job_id() -> str:
    return uuid.uuid4().hex


def is_job_id(text: str) -> bool:
    """Whether ``text`` has the form of a job id (a job's own keys then hold it, never
    another job's events, result or cancel key, e.g. an id ending in ':events')."""
    return JOB_ID.fullmatch(text) is not None


def job_key(job_id: str) -> str:
    return f"ecplan:job:{job_id}"


def events_key(job_id: str) -> str:
    return f"ecplan:job:{job_id}:events"


def result_key(job_id: str) -> str:
    return f"ecplan:job:{job_id}:result"


def cancel_key(job_id: str) -> str:
    return f"ecplan:job:{job_id}:cancel"


def owner_index(owner: str) -> str:
    return f"ecplan:jobs:{owner or '-'}"


def idempotency_key(owner: str, key: str) -> str:
    return f"ecplan:idem:{owner or '-'}:{key}"


def now() -> float:
    return time.time()


def dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=str)


def state_event(state: str, **extra: Any) -> str:
    return dumps({"state": state, "time": now(), **extra})


# --------------------------------------------------------------------------- Lua scripts
# Common ARGV conventions: times are epoch seconds as strings.

_XADD = "redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[%d], '*', 'event', %s, 'data', %s)"

# KEYS: job, events, index. ARGV: id, owner, created_at, maxlen, ttl, state-event data,
# then field/value pairs for the record.
CREATE = f"""
redis.call('HSET', KEYS[1], 'id', ARGV[1], 'owner', ARGV[2], 'state', 'queued',
           'created_at', ARGV[3], 'deliveries', '0')
for i = 7, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
{_XADD % (4, "'state'", "ARGV[6]")}
redis.call('EXPIRE', KEYS[1], ARGV[5])
redis.call('EXPIRE', KEYS[2], ARGV[5])
redis.call('ZADD', KEYS[3], ARGV[3], ARGV[1])
-- the index holds a TTL's worth of jobs and lives as long as its newest: a key that only
-- submits had grown it without bound (GET /v1/plans alone pruned it)
redis.call('ZREMRANGEBYSCORE', KEYS[3], '-inf', '(' .. (tonumber(ARGV[3]) - tonumber(ARGV[5])))
redis.call('EXPIRE', KEYS[3], ARGV[5])
return 1
"""

#: why a job was given up after max_deliveries: no delivery ended (a pool process killed, a
#: worker gone, or a worker that lost Redis for longer than the stale time)
GAVE_UP_WHY = "none of them ended (each time its worker died or lost Redis, its heartbeat stale)"

# KEYS: job, events, cancel. ARGV: now, worker, stale_after, max_deliveries, maxlen,
# running-event data, cancelled-event data, final-cancelled data, failed-event data,
# failed-final data, the pool process's pid (or ''). Returns {outcome, deliveries}.
START = f"""
local st = redis.call('HGET', KEYS[1], 'state')
if not st then return {{'missing', 0}} end
if st ~= 'queued' and st ~= 'running' then return {{st, 0}} end
local id = redis.call('HGET', KEYS[1], 'id')
if redis.call('EXISTS', KEYS[3]) == 1 then
  redis.call('HSET', KEYS[1], 'state', 'cancelled', 'finished_at', ARGV[1])
  redis.call('SREM', '{RUNNING_SET}', id)
  {_XADD % (5, "'state'", "ARGV[7]")}
  {_XADD % (5, "'final'", "ARGV[8]")}
  return {{'cancelled', 0}}
end
if st == 'running' then
  local hb = tonumber(redis.call('HGET', KEYS[1], 'heartbeat') or '0')
  local w = redis.call('HGET', KEYS[1], 'worker') or ''
  if w ~= '' and w ~= ARGV[2] and (tonumber(ARGV[1]) - hb) < tonumber(ARGV[3]) then
    return {{'duplicate', 0}}
  end
end
local n = tonumber(redis.call('HGET', KEYS[1], 'deliveries') or '0') + 1
if n > tonumber(ARGV[4]) then
  local msg = 'gave up after ' .. (n - 1) .. ' deliveries: {GAVE_UP_WHY}'
  redis.call('HSET', KEYS[1], 'state', 'failed', 'finished_at', ARGV[1], 'error', msg)
  redis.call('SREM', '{RUNNING_SET}', id)
  {_XADD % (5, "'state'", "ARGV[9]")}
  {_XADD % (5, "'final'", "ARGV[10]")}
  return {{'failed', n}}
end
redis.call('HSET', KEYS[1], 'state', 'running', 'started_at', ARGV[1], 'worker', ARGV[2],
           'heartbeat', ARGV[1], 'deliveries', n, 'pid', ARGV[11] or '')
redis.call('SADD', '{RUNNING_SET}', id)
{_XADD % (5, "'state'", "ARGV[6]")}
return {{'running', n}}
"""

# KEYS: job, events. ARGV: now, state, maxlen, state-event data, final data, the delivery
# finishing it ('' = any), then field/value pairs. Only a running job finishes, and only by
# its latest delivery (a stalled run the reaper replaced does not); returns 1 if this call
# finished it.
FINISH = f"""
if redis.call('HGET', KEYS[1], 'state') ~= 'running' then return 0 end
if ARGV[6] ~= '' and redis.call('HGET', KEYS[1], 'deliveries') ~= ARGV[6] then return 0 end
redis.call('HSET', KEYS[1], 'state', ARGV[2], 'finished_at', ARGV[1])
for i = 7, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
redis.call('SREM', '{RUNNING_SET}', redis.call('HGET', KEYS[1], 'id'))
{_XADD % (3, "'state'", "ARGV[4]")}
{_XADD % (3, "'final'", "ARGV[5]")}
return 1
"""

# KEYS: job, events. ARGV: maxlen, heartbeat (now), progress data or '', the delivery writing
# ('' = any), then event/data pairs to append. A running solve's progress and heartbeat,
# written only while its record exists: a record gone (expired, or Redis restarted empty) is
# not recreated as a ghost with neither id, state nor expiry; and only by the job's latest
# delivery while it runs (a run that stalled past the stale time and was re-queued wrote on
# after the job had finished). Returns 1 if written, 0 if not this run's to write.
PROGRESS = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
if ARGV[4] ~= '' and (redis.call('HGET', KEYS[1], 'state') ~= 'running'
    or redis.call('HGET', KEYS[1], 'deliveries') ~= ARGV[4]) then return 0 end
redis.call('HSET', KEYS[1], 'heartbeat', ARGV[2])
if ARGV[3] ~= '' then redis.call('HSET', KEYS[1], 'progress', ARGV[3]) end
for i = 5, #ARGV, 2 do
  redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[1], '*', 'event', ARGV[i], 'data', ARGV[i + 1])
end
return 1
"""

# KEYS: job, events, cancel. ARGV: now, ttl, maxlen, state-event data, final data.
# Returns the outcome: 'cancelled' (was queued), 'cancelling' (running), or the terminal state.
CANCEL = f"""
local st = redis.call('HGET', KEYS[1], 'state')
if not st then return 'missing' end
if st == 'queued' then
  redis.call('SET', KEYS[3], ARGV[1], 'EX', ARGV[2])
  redis.call('HSET', KEYS[1], 'state', 'cancelled', 'finished_at', ARGV[1],
             'cancel_requested_at', ARGV[1])
  {_XADD % (3, "'state'", "ARGV[4]")}
  {_XADD % (3, "'final'", "ARGV[5]")}
  return 'cancelled'
end
if st == 'running' then
  redis.call('SET', KEYS[3], ARGV[1], 'EX', ARGV[2])
  redis.call('HSET', KEYS[1], 'cancel_requested_at', ARGV[1])
  return 'cancelling'
end
return st
"""

# KEYS: job. ARGV: now, stale_after, resend_after. A running job whose heartbeat is stale is
# released (worker cleared) so that a re-sent task may take it over; returns 1 if released.
# A job released already (its task sent again, waiting for a worker) is sent once more only
# after resend_after (the broker's redelivery time): it had been sent again every stale
# time while the workers were busy, and the copies ran it again later.
RECLAIM = """
if redis.call('HGET', KEYS[1], 'state') ~= 'running' then return -1 end
local hb = tonumber(redis.call('HGET', KEYS[1], 'heartbeat') or '0')
local wait = tonumber(ARGV[2])
if (redis.call('HGET', KEYS[1], 'worker') or '') == '' then wait = tonumber(ARGV[3]) end
if (tonumber(ARGV[1]) - hb) < wait then return 0 end
redis.call('HSET', KEYS[1], 'worker', '', 'pid', '', 'heartbeat', ARGV[1])
return 1
"""


# KEYS: job. ARGV: now, worker, pid. The worker's main process saw the pool process running
# the job die (SIGKILL, the OOM killer): the job is released at once, as RECLAIM releases a
# stale one, so that the task Celery sends again starts it now rather than take the dead
# run's fresh heartbeat for a live run's. The delivery stays used up (a death). Returns 1 if
# released, 0 if the job is not that process's run.
RELEASE_LOST = """
if redis.call('HGET', KEYS[1], 'state') ~= 'running' then return 0 end
if redis.call('HGET', KEYS[1], 'worker') ~= ARGV[2] then return 0 end
if redis.call('HGET', KEYS[1], 'pid') ~= ARGV[3] then return 0 end
redis.call('HSET', KEYS[1], 'worker', '', 'pid', '', 'heartbeat', ARGV[1])
return 1
"""

# KEYS: job, events. ARGV: now, worker, pid, maxlen, state-event data, final data, error.
# Celery's hard time limit killed the pool process running the job (its solve did not stop
# at the soft limit): the job fails now, with that reason. Acknowledged, its task is not
# sent again; left running, the reaper had re-run it from scratch, twice, and then failed it
# as "the worker process died each time". Returns 1 if failed, 0 if another run has it.
KILLED = f"""
if redis.call('HGET', KEYS[1], 'state') ~= 'running' then return 0 end
local w = redis.call('HGET', KEYS[1], 'worker') or ''
-- its run, or the job released meanwhile (the hung process's heartbeat went stale before
-- the hard limit: the reaper had re-run it, and a hang on every delivery had ended as "the
-- worker process died each time"); another delivery that took it over runs on
if w ~= '' and (w ~= ARGV[2] or redis.call('HGET', KEYS[1], 'pid') ~= ARGV[3]) then
  return 0
end
redis.call('HSET', KEYS[1], 'state', 'failed', 'finished_at', ARGV[1], 'error', ARGV[7])
redis.call('SREM', '{RUNNING_SET}', redis.call('HGET', KEYS[1], 'id'))
{_XADD % (4, "'state'", "ARGV[5]")}
{_XADD % (4, "'final'", "ARGV[6]")}
return 1
"""

# KEYS: job. ARGV: now, the delivery giving it back. A run stopped by its worker (SIGTERM)
# releases the job as RECLAIM does a dead worker's, and takes back its delivery: a give-back
# is not a worker that died (three of them had failed the job, "the worker process died
# each time"). Returns 1 if released, 0 if not this delivery's to give back.
GIVE_BACK = """
if redis.call('HGET', KEYS[1], 'state') ~= 'running' then return 0 end
if redis.call('HGET', KEYS[1], 'deliveries') ~= ARGV[2] then return 0 end
redis.call('HSET', KEYS[1], 'worker', '', 'heartbeat', ARGV[1])
redis.call('HINCRBY', KEYS[1], 'deliveries', -1)
return 1
"""


def decode_record(raw: dict[Any, Any]) -> dict[str, Any]:
    """Hash fields (bytes or str) -> a dict with JSON fields decoded."""
    rec: dict[str, Any] = {}
    for k, v in raw.items():
        k = k.decode() if isinstance(k, bytes) else k
        v = v.decode() if isinstance(v, bytes) else v
        rec[k] = v
    for k in ("progress", "report", "limits", "overrides"):
        if rec.get(k):
            rec[k] = json.loads(rec[k])
    for k in ("created_at", "started_at", "finished_at", "heartbeat", "time_limit_s"):
        if rec.get(k):
            rec[k] = float(rec[k])
    if "deliveries" in rec:
        rec["deliveries"] = int(rec["deliveries"])
    return rec


# KEYS: job, events, owner index. ARGV: now, error, maxlen, state-event data, final data,
# job id. A job that could not be queued (broker down) fails at once and leaves its owner's
# listing: the client got a 503 and no job id, so it is nobody's job to see. The failed
# record stays, so that a message that did reach the broker is not run.
FAIL_QUEUED = f"""
if redis.call('HGET', KEYS[1], 'state') ~= 'queued' then return 0 end
redis.call('HSET', KEYS[1], 'state', 'failed', 'finished_at', ARGV[1], 'error', ARGV[2])
redis.call('ZREM', KEYS[3], ARGV[6])
{_XADD % (3, "'state'", "ARGV[4]")}
{_XADD % (3, "'final'", "ARGV[5]")}
return 1
"""

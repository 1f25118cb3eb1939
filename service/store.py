"""Async access to job records, event streams and results in Redis (see ``worker.jobs``)."""

from __future__ import annotations

import hashlib
import json
import re
import uuid
from pathlib import Path
from typing import Any

from redis.asyncio import Redis

from worker import jobs
from worker.settings import CommonSettings

STREAM_ID = re.compile(r"^\d{1,19}-\d{1,19}$")
CLAIM_GRACE_S = 30.0  # an idempotency key's job may lack its record this long (creation)

# KEYS: an idempotency key. ARGV: the value it must still hold, the new value, ttl.
RECLAIM_KEY = """
if redis.call('GET', KEYS[1]) ~= ARGV[1] then return 0 end
redis.call('SET', KEYS[1], ARGV[2], 'EX', ARGV[3])
return 1
"""


def owner_of(api_key: str | None) -> str:
    """Jobs belong to the hash of the key that created them ('' without keys)."""
    return hashlib.sha256(api_key.encode()).hexdigest()[:16] if api_key else ""


class JobStore:
    def __init__(self, r: Redis, settings: CommonSettings, events: Redis | None = None) -> None:
        self.r = r
        self.events = events or r  # the client the event streams wait on
        self.s = settings
        self._create = r.register_script(jobs.CREATE)
        self._cancel = r.register_script(jobs.CANCEL)
        self._fail_queued = r.register_script(jobs.FAIL_QUEUED)
        self._reclaim = r.register_script(RECLAIM_KEY)

    async def ping(self) -> bool:
        return bool(await self.r.ping())

    async def create(
        self,
        owner: str,
        scenario_json: str,
        scenario_name: str,
        time_limit_s: float,
        estimated_variables: int,
        job_id: str | None = None,
        overrides: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        job_id = job_id or uuid.uuid4().hex
        fields = {
            "scenario": scenario_json,
            "scenario_name": scenario_name,
            "time_limit_s": time_limit_s,
            "estimated_variables": estimated_variables,
        }
        if overrides:  # as submitted: what tells this job from others of its scenario
            fields["overrides"] = json.dumps(overrides)  # a bound may be Infinity
        flat: list[Any] = [x for kv in fields.items() for x in kv]
        await self._create(
            keys=[jobs.job_key(job_id), jobs.events_key(job_id), jobs.owner_index(owner)],
            args=[
                job_id,
                owner,
                jobs.now(),
                self.s.stream_maxlen,
                self.s.result_ttl_s,
                jobs.state_event(jobs.QUEUED),
                *flat,
            ],
        )
        rec = await self.get(job_id)
        assert rec is not None
        return rec

    async def get(self, job_id: str) -> dict[str, Any] | None:
        raw = await self.r.hgetall(jobs.job_key(job_id))
        rec = jobs.decode_record(raw) if raw else None
        # a record without id or state is no job's (an older worker's heartbeat could
        # recreate a vanished record with nothing else in it)
        return rec if rec and "id" in rec and "state" in rec else None

    async def page(
        self, owner: str, offset: int, limit: int, states: frozenset[str] | None = None
    ) -> tuple[int, list[dict[str, Any]]]:
        """The owner's jobs, newest first, ``limit`` from ``offset`` (only those in ``states``
        if given) and how many there are in all."""
        index = jobs.owner_index(owner)
        # records expire result_ttl_s after their creation, the index's score: the entries
        # of expired ones go first, so that the total and the pages count live jobs only
        await self.r.zremrangebyscore(index, "-inf", f"({jobs.now() - self.s.result_ttl_s}")
        if states is None:
            total = await self.r.zcard(index)
            ids = await self.r.zrevrange(index, offset, offset + limit - 1)
        else:  # every job's state, in one round trip: the index holds a TTL's worth of jobs
            every = await self.r.zrevrange(index, 0, -1)
            pipe = self.r.pipeline(transaction=False)
            for job_id in every:
                pipe.hget(jobs.job_key(job_id), "state")
            found = await pipe.execute()
            gone = [j for j, st in zip(every, found, strict=True) if st is None]
            if gone:
                await self.r.zrem(index, *gone)
            matching = [j for j, st in zip(every, found, strict=True) if st in states]
            total, ids = len(matching), matching[offset : offset + limit]
        out = []
        stale = []
        moved = 0  # left the states asked for between the two reads (a job that started)
        for job_id in ids:
            rec = await self.get(job_id)
            if rec is None:  # expired
                stale.append(job_id)
            elif states is not None and rec.get("state") not in states:
                moved += 1
            else:
                out.append(rec)
        if stale:
            await self.r.zrem(index, *stale)
        return total - len(stale) - moved, out

    async def cancel(self, job_id: str) -> str:
        return await self._cancel(
            keys=[jobs.job_key(job_id), jobs.events_key(job_id), jobs.cancel_key(job_id)],
            args=[
                jobs.now(),
                self.s.result_ttl_s,
                self.s.stream_maxlen,
                jobs.state_event(jobs.CANCELLED),
                jobs.dumps({"state": jobs.CANCELLED, "report": None, "error": None}),
            ],
        )

    async def fail_queued(self, job_id: str, owner: str, error: str) -> None:
        await self._fail_queued(
            keys=[jobs.job_key(job_id), jobs.events_key(job_id), jobs.owner_index(owner)],
            args=[
                jobs.now(),
                error,
                self.s.stream_maxlen,
                jobs.state_event(jobs.FAILED),
                jobs.dumps({"state": jobs.FAILED, "report": None, "error": error}),
                job_id,
            ],
        )

    async def result(self, job_id: str) -> str | None:
        if self.s.result_store == "disk":
            path = Path(self.s.data_dir) / "results" / f"{job_id}.json"
            return path.read_text() if path.exists() else None
        return await self.r.get(jobs.result_key(job_id))

    # -- idempotency ------------------------------------------------------------------------
    async def claim_idempotency(
        self, owner: str, key: str, body_hash: str, job_id: str, ttl: int
    ) -> tuple[str, str] | None:
        """Reserve ``key`` for ``job_id``; if taken, return the (job id, body hash) it holds.
        A key whose job has vanished (its record expired before the key, or was lost) and
        that was claimed more than ``CLAIM_GRACE_S`` ago goes to ``job_id``: a job that is
        only being created has no record for a few milliseconds."""
        k = jobs.idempotency_key(owner, key)
        mine = f"{job_id} {body_hash} {jobs.now()}"
        if await self.r.set(k, mine, nx=True, ex=ttl):
            return None
        held = await self.r.get(k)
        if held is None:  # expired in between: try once more
            if await self.r.set(k, mine, nx=True, ex=ttl):
                return None
            held = await self.r.get(k) or mine
        other, h, claimed = (held.split(" ") + ["0"])[:3]
        stale = jobs.now() - float(claimed or 0) > CLAIM_GRACE_S
        gone = stale and not await self.r.exists(jobs.job_key(other))
        if gone and await self._reclaim(keys=[k], args=[held, mine, ttl]):
            return None
        return other, h

    async def release_idempotency(self, owner: str, key: str) -> None:
        await self.r.delete(jobs.idempotency_key(owner, key))

    # -- events -----------------------------------------------------------------------------
    async def read_events(
        self, job_id: str, after: str, block_ms: int | None, count: int = 500
    ) -> list[tuple[str, str, str]]:
        """Events after stream id ``after`` as (id, event, data); waits up to ``block_ms``."""
        key = jobs.events_key(job_id)
        reply = await self.events.xread({key: after}, count=count, block=block_ms)
        out = []
        for _stream, entries in reply or []:
            for entry_id, fields in entries:
                out.append((entry_id, fields.get("event", "message"), fields.get("data", "null")))
        return out

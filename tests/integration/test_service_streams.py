"""Many open event streams against a real uvicorn and redis-server (no worker: the job stays
queued and its streams wait on Redis): they must not take the connections that every other
request needs, and past the configured limit a new stream gets a 503 saying so."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

import httpx
import pytest
from conftest import Stack

from worker.cli.service_cmds import free_port

pytestmark = pytest.mark.timeout(180)

QUEUED = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10}}
#: what the other requests get while the streams are open (``_open_streams``)
ANSWERS = {"get": 200, "list": 200, "post": 202, "unknown stream": 404, "bad cursor": 422}


async def _open_streams(url: str, job: str, n: int) -> tuple[list[int], list[str], dict]:
    """Open n event streams at once and keep them open while the API is asked other things;
    the statuses of the streams, the first event line of each one opened, and the answers."""
    statuses: list[int] = []
    first: list[str] = []
    opened = asyncio.Event()
    release = asyncio.Event()
    limits = httpx.Limits(max_connections=n + 10, max_keepalive_connections=0)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:

        async def one() -> None:
            async with client.stream("GET", f"/v1/plans/{job}/events") as resp:
                statuses.append(resp.status_code)
                if resp.status_code == 200:
                    async for line in resp.aiter_lines():
                        if line.startswith("event:"):
                            first.append(line)
                            break
                else:
                    first.append((await resp.aread()).decode())
                if len(statuses) == n:
                    opened.set()
                await release.wait()

        tasks = [asyncio.create_task(one()) for _ in range(n)]
        await asyncio.wait_for(opened.wait(), 60)
        await asyncio.sleep(1.0)  # every stream is now waiting on Redis (XREAD BLOCK)
        answers = {
            "get": (await client.get(f"/v1/plans/{job}")).status_code,
            "list": (await client.get("/v1/plans")).status_code,
            "post": (await client.post("/v1/plans", json=QUEUED)).status_code,
            # judged before a stream slot is asked for (a full pool had answered 503)
            "unknown stream": (await client.get(f"/v1/plans/{'0' * 32}/events")).status_code,
            "bad cursor": (
                await client.get(f"/v1/plans/{job}/events", headers={"Last-Event-ID": "junk"})
            ).status_code,
        }
        release.set()
        for t in tasks:
            t.cancel()
            with contextlib.suppress(asyncio.CancelledError, httpx.HTTPError):
                await t
    return statuses, first, answers


def test_many_event_streams_leave_the_api_answering(tmp_path: Path):
    """redis-py's pool holds 100 connections by default; 110 streams had taken them all and
    every other request got 503 "cannot reach Redis" (MaxConnectionsError)."""
    s = Stack(tmp_path)
    try:
        s.start_redis()
        s.start_api(s.api_port, ECPLAN_SSE_BLOCK_MS="5000")
        job = httpx.post(f"{s.url}/v1/plans", json=QUEUED, timeout=30).json()["id"]
        statuses, first, answers = asyncio.run(_open_streams(s.url, job, 110))
        assert statuses == [200] * 110, [f for f in first if not f.startswith("event")][:2]
        assert first == ["event: state"] * 110
        assert answers == ANSWERS, answers

        # past ECPLAN_MAX_EVENT_STREAMS a new stream is refused, saying why
        port = free_port()
        s.start_api(port, ECPLAN_MAX_EVENT_STREAMS="5", ECPLAN_SSE_BLOCK_MS="5000")
        url = f"http://127.0.0.1:{port}"
        statuses, first, answers = asyncio.run(_open_streams(url, job, 8))
        assert sorted(statuses) == [200] * 5 + [503] * 3, statuses
        refused = [f for f in first if not f.startswith("event:")]
        assert len(refused) == 3
        assert all("ECPLAN_MAX_EVENT_STREAMS = 5" in f for f in refused), refused
        assert answers == ANSWERS, answers
    finally:
        s.close()


def test_a_reader_that_never_reads_gives_its_stream_slot_back(tmp_path: Path):
    """A client that opened an event stream and never read held one of the process's
    ECPLAN_MAX_EVENT_STREAMS for as long as it kept the socket open: a few such sockets
    refused every other stream (503). Past ECPLAN_SSE_SEND_TIMEOUT_S the stream ends."""
    import socket
    import time

    from worker import jobs

    s = Stack(tmp_path)
    try:
        s.start_redis()
        s.start_api(s.api_port, ECPLAN_MAX_EVENT_STREAMS="1", ECPLAN_SSE_SEND_TIMEOUT_S="2")
        job = httpx.post(f"{s.url}/v1/plans", json=QUEUED, timeout=30).json()["id"]
        r = s.redis()
        pipe = r.pipeline(transaction=False)
        for _ in range(1500):  # 15 MB of history: more than every buffer on the way holds
            pipe.xadd(jobs.events_key(job), {"event": "iterate", "data": "x" * 10_000})
        pipe.execute()
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", s.api_port))
        stalled.sendall(f"GET /v1/plans/{job}/events HTTP/1.1\r\nHost: x\r\n\r\n".encode())
        time.sleep(1.0)  # the stream is open (its slot taken) and its reader reads nothing
        busy = httpx.get(f"{s.url}/v1/plans/{job}/events?after=9999999999999-0", timeout=10)
        assert busy.status_code == 503, busy.text
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # the slot comes back once the send timed out
            with httpx.stream(
                "GET", f"{s.url}/v1/plans/{job}/events?after=9999999999999-0", timeout=10
            ) as resp:
                if resp.status_code == 200:
                    break
            time.sleep(0.5)
        else:
            raise AssertionError("the stalled reader kept its slot")
        stalled.close()
        log = (s.logs / f"api-{s.api_port}.log").read_text()
        assert "its socket stayed full for 2 s" in log, log[-2000:]
    finally:
        s.close()

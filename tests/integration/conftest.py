"""A real stack for the service integration tests: redis-server, Celery worker processes
(prefork pool) and uvicorn, all subprocesses on loopback. No mocks."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import redis

from worker.cli.procs import spawn_logged, stop_processes, wait_until
from worker.cli.service_cmds import api_argv, free_port, redis_argv, worker_argv

ROOT = Path(__file__).resolve().parents[2]


def _wait(predicate, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    wait_until(predicate, timeout, what, [proc] if proc is not None else [])


class Stack:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.redis_port = free_port()
        self.api_port = free_port()
        self.redis_url = f"redis://127.0.0.1:{self.redis_port}/0"
        self.env = dict(
            os.environ,
            ECPLAN_REDIS_URL=self.redis_url,
            ECPLAN_DATA_DIR=str(tmp / "data"),
            ECPLAN_STALE_AFTER_S="4",
            ECPLAN_REAPER_INTERVAL_S="1",
            ECPLAN_HEARTBEAT_S="0.5",
            ECPLAN_TIME_LIMIT_DEFAULT_S="120",
            ECPLAN_TIME_LIMIT_MAX_S="300",
            ECPLAN_SSE_BLOCK_MS="1000",
            ECPLAN_EVENT_MIN_INTERVAL_S="0",
            PYTHONPATH=str(ROOT),
        )
        self.env.pop("ECPLAN_API_KEYS", None)
        self.redis_proc: subprocess.Popen | None = None
        self.workers: dict[str, subprocess.Popen] = {}
        self.apis: list[subprocess.Popen] = []
        self.logs = tmp / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)

    # -- processes --------------------------------------------------------------------------
    def _spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None):
        return spawn_logged(name, argv, env or self.env, self.logs, cwd=ROOT)

    def start_redis(self, persist: bool = False) -> None:
        """Redis on the stack's port; ``persist``: with an append-only file in the stack's
        folder, so that a restart keeps the jobs."""
        argv = redis_argv("redis-server", self.redis_port, self.tmp, persist=persist)
        self.redis_proc = self._spawn("redis", argv)
        _wait(lambda: self.redis().ping(), 10, "redis", self.redis_proc)

    def stop_redis(self) -> None:
        assert self.redis_proc is not None
        self.redis_proc.terminate()
        self.redis_proc.wait(10)
        self.redis_proc = None

    def redis(self) -> redis.Redis:
        return redis.Redis.from_url(self.redis_url, decode_responses=True, socket_timeout=5)

    def start_worker(self, name: str) -> subprocess.Popen:
        env = dict(self.env, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        proc = self._spawn(name, worker_argv(1, f"{name}@test", "info"), env)
        self.workers[name] = proc
        return proc

    def wait_worker(self, name: str, timeout: float = 60) -> None:
        from worker.celery_app import make_celery
        from worker.settings import CommonSettings

        app = make_celery(CommonSettings(redis_url=self.redis_url))
        node = f"{name}@test"

        def answers() -> bool:
            return any(node in r for r in app.control.ping(timeout=0.5, destination=[node]))

        _wait(answers, timeout, f"worker {name}", self.workers[name])

    def kill_worker(self, name: str) -> None:
        """kill -9 the worker's whole process group (main process and pool children)."""
        proc = self.workers.pop(name)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)

    def stop_worker(self, name: str) -> None:
        stop_processes([self.workers.pop(name)], grace=15)

    def start_api(self, port: int, **extra_env: str) -> subprocess.Popen:
        env = dict(self.env, **extra_env)
        proc = self._spawn(f"api-{port}", api_argv("127.0.0.1", port, "warning"), env)
        self.apis.append(proc)
        _wait(
            lambda: httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200,
            30,
            "api",
            proc,
        )
        return proc

    def close(self) -> None:
        for name in list(self.workers):
            self.stop_worker(name)
        stop_processes(self.apis)
        if self.redis_proc is not None:
            stop_processes([self.redis_proc])

    # -- client helpers ---------------------------------------------------------------------
    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30, **kw)


@pytest.fixture(scope="session")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    s = Stack(tmp_path_factory.mktemp("stack"))
    try:
        s.start_redis()
        s.start_worker("w1")
        s.start_api(s.api_port)
        s.wait_worker("w1")
        yield s
    finally:
        s.close()


@pytest.fixture()
def api(stack: Stack) -> Iterator[httpx.Client]:
    with stack.client() as c:
        yield c


def read_sse(client: httpx.Client, path: str, headers: dict | None = None, timeout=120):
    """All events of an SSE stream until the server closes it: [(id, event, data)]."""
    events = []
    with client.stream("GET", path, headers=headers or {}, timeout=timeout) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"].startswith("text/event-stream")
        cur: dict[str, str] = {}
        for line in r.iter_lines():
            if line == "":
                if "data" in cur:
                    data = json.loads(cur["data"])
                    events.append((cur.get("id"), cur.get("event", "message"), data))
                cur = {}
            elif line.startswith(":"):
                continue
            else:
                k, _, v = line.partition(":")
                cur[k] = v[1:] if v.startswith(" ") else v
    return events


def wait_state(client: httpx.Client, job_id: str, states, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    body = {}
    while time.monotonic() < deadline:
        body = client.get(f"/v1/plans/{job_id}").json()
        if body.get("state") in states:
            return body
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} not in {states} after {timeout} s: {body}")


@pytest.fixture(scope="session")
def sse():
    return read_sse


@pytest.fixture(scope="session")
def until():
    return wait_state


@pytest.fixture()
def gcc_worthy_scenario(tmp_path: Path) -> Path:
    """capsule_slide_small on N = 120, refined from N = 20, as a JSON file: precompiling it
    keeps three libraries (N = 120's stage functions are worth gcc; N = 20 gets tcc's build,
    never kept)."""
    from worker.planning.library import scenario_dict

    data = scenario_dict("capsule_slide_small")
    data["horizon"]["N"] = 120
    data["solver"] = {**data.get("solver", {}), "refine_from_N": 20}
    path = tmp_path / "slide.json"
    path.write_text(json.dumps(data))
    return path

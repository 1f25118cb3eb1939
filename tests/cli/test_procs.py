"""worker.cli.procs: real child processes (a shell with a child of its own), no mocks."""

from __future__ import annotations

import os
import sys
import time

import pytest

from worker.cli.procs import spawn_logged, stop_processes, wait_until

# a parent that starts a long-lived child and records its pid, then waits
PARENT = (
    "import subprocess, sys, time; "
    "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
    "open(sys.argv[1], 'w').write(str(c.pid)); print('ready', flush=True); time.sleep(60)"
)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie counts as gone
        return f.read().split()[2] != "Z"


def test_stop_reaches_the_whole_group_and_logs_are_written(tmp_path):
    pidfile = tmp_path / "child.pid"
    p = spawn_logged("parent", [sys.executable, "-c", PARENT, str(pidfile)], os.environ, tmp_path)
    wait_until(lambda: pidfile.exists() and pidfile.read_text() != "", 20, "child", [p])
    child = int(pidfile.read_text())
    wait_until(lambda: "ready" in (tmp_path / "parent.log").read_text(), 20, "log", [p])
    assert _alive(child)
    t0 = time.monotonic()
    stop_processes([p], grace=5)
    assert p.poll() is not None
    wait_until(lambda: not _alive(child), 5, "the child to go")  # SIGTERM to the group
    assert time.monotonic() - t0 < 10


def test_wait_until_fails_fast_when_the_process_exits(tmp_path):
    p = spawn_logged("quit", [sys.executable, "-c", "raise SystemExit(3)"], os.environ, tmp_path)
    with pytest.raises(RuntimeError, match="exited with 3"):
        wait_until(lambda: False, 20, "never", [p])


def test_wait_until_times_out_and_tolerates_errors():
    calls = []

    def flaky() -> bool:
        calls.append(1)
        raise ConnectionError("not up yet")

    with pytest.raises(TimeoutError, match="waiting for thing"):
        wait_until(flaky, 0.3, "thing", poll_s=0.05)
    assert len(calls) >= 2

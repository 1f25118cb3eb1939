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


# on SIGTERM: note, half a second later, whether the process given (started before) still runs
SLOW_TO_STOP = (
    "import os, signal, sys, time\n"
    "def stop(*_):\n"
    "    time.sleep(0.5)\n"
    "    try:\n"
    "        os.kill(int(sys.argv[1]), 0); alive = 'alive'\n"
    "    except ProcessLookupError:\n"
    "        alive = 'gone'\n"
    "    open(sys.argv[2], 'w').write(alive); sys.exit(0)\n"
    "signal.signal(signal.SIGTERM, stop)\n"
    "print('ready', flush=True)\n"
    "time.sleep(60)\n"
)


def test_processes_stop_newest_first_each_before_the_next(tmp_path):
    """A worker finishing its job needs the Redis started before it: ``ecplan serve`` had
    sent SIGTERM to everything at once."""
    older = spawn_logged(
        "older", [sys.executable, "-c", "import time; time.sleep(60)"], os.environ, tmp_path
    )
    note = tmp_path / "note"
    newer = spawn_logged(
        "newer",
        [sys.executable, "-c", SLOW_TO_STOP, str(older.pid), str(note)],
        os.environ,
        tmp_path,
    )
    wait_until(lambda: "ready" in (tmp_path / "newer.log").read_text(), 20, "ready", [newer])
    stop_processes([older, newer], grace=5)
    assert note.read_text() == "alive"  # the older one was still up while the newer stopped
    assert older.poll() is not None and newer.poll() is not None


# on SIGTERM: take 1.5 s to stop
TAKES_A_WHILE = (
    "import signal, sys, time\n"
    "signal.signal(signal.SIGTERM, lambda *_: (time.sleep(1.5), sys.exit(0)))\n"
    "print('ready', flush=True)\n"
    "time.sleep(60)\n"
)


def test_processes_of_one_tier_stop_together(tmp_path):
    """Busy workers stopped one after another took a grace each (22 s for two): a tier stops
    within one, after the newer tier and before the older."""
    first = spawn_logged("api", [sys.executable, "-c", TAKES_A_WHILE], os.environ, tmp_path)
    workers = [
        spawn_logged(f"w{i}", [sys.executable, "-c", TAKES_A_WHILE], os.environ, tmp_path)
        for i in range(3)
    ]
    for name, p in [("api", first)] + [(f"w{i}", w) for i, w in enumerate(workers)]:
        wait_until(lambda n=name: "ready" in (tmp_path / f"{n}.log").read_text(), 20, name, [p])
    t0 = time.monotonic()
    stop_processes([first, *workers], grace=5, tiers=["api", "worker", "worker", "worker"])
    took = time.monotonic() - t0
    assert all(p.poll() == 0 for p in [first, *workers])  # each stopped on SIGTERM
    assert 2.9 < took < 5.4, took  # the workers' 1.5 s together, then the API's (6 s in turn)

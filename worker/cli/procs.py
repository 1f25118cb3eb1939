"""Child processes of a local stack: start one with its log file, wait until it answers,
stop them all. Used by ``ecplan serve``, the throughput benchmark and the integration
tests' stack, which all run redis-server, Celery workers and uvicorn as real processes."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path


def spawn_logged(
    name: str,
    argv: list[str],
    env: Mapping[str, str],
    log_dir: Path,
    *,
    cwd: Path | None = None,
    own_group: bool = True,
) -> subprocess.Popen:
    """Start ``argv`` with stdout and stderr appended to ``log_dir/<name>.log``.

    ``own_group``: in a new session (its own process group), so that ``stop_processes``
    also reaches the pool children of a Celery worker and a Ctrl-C in the parent's terminal
    does not. ``ecplan serve`` keeps its children in its group instead."""
    log_dir.mkdir(parents=True, exist_ok=True)
    out = open(log_dir / f"{name}.log", "ab")  # noqa: SIM115 - lives as long as the process
    return subprocess.Popen(
        argv,
        env=dict(env),
        cwd=cwd,
        stdout=out,
        stderr=subprocess.STDOUT,
        start_new_session=own_group,
    )


def wait_until(
    predicate: Callable[[], bool],
    timeout: float,
    what: str,
    procs: Iterable[subprocess.Popen] = (),
    poll_s: float = 0.1,
) -> None:
    """Poll ``predicate`` (exceptions count as not yet) until it is true; TimeoutError after
    ``timeout`` s, RuntimeError as soon as one of ``procs`` has exited."""
    procs = list(procs)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        dead = [p for p in procs if p.poll() is not None]
        if dead:
            raise RuntimeError(f"{what}: process exited with {dead[0].returncode}")
        try:
            if predicate():
                return
        except Exception:  # noqa: BLE001 - not up yet
            pass
        time.sleep(poll_s)
    raise TimeoutError(f"timed out waiting for {what}")


def _signal(p: subprocess.Popen, sig: signal.Signals) -> None:
    try:
        if os.getpgid(p.pid) == p.pid:  # leads its own group: reach its children too
            os.killpg(p.pid, sig)
        else:
            p.send_signal(sig)
    except ProcessLookupError:
        pass


def stop_processes(
    procs: Iterable[subprocess.Popen], grace: float = 10.0, tiers: Sequence[str] | None = None
) -> None:
    """Stop the processes newest first: SIGTERM (its whole group if it leads one), then
    SIGKILL if it is still there after ``grace`` s. A stack started as Redis, API, workers,
    viewer so stops its viewer and workers while the API and Redis they report to are still
    up (all at once, a worker finishing its job met a Redis gone). ``tiers``: a label per
    process; neighbours with the same label (the workers) are stopped together, within one
    ``grace`` (one after another, n busy workers took n times the grace)."""
    procs = list(procs)
    labels = list(tiers) if tiers is not None else [str(i) for i in range(len(procs))]
    groups: list[list[subprocess.Popen]] = []
    last = None
    for p, label in reversed(list(zip(procs, labels, strict=True))):
        if groups and label == last:
            groups[-1].append(p)
        else:
            groups.append([p])
        last = label
    for group in groups:
        for p in group:
            if p.poll() is None:
                _signal(p, signal.SIGTERM)
        deadline = time.monotonic() + grace
        for p in group:
            try:
                p.wait(max(deadline - time.monotonic(), 0.0))
            except subprocess.TimeoutExpired:
                _signal(p, signal.SIGKILL)
                p.wait(10)

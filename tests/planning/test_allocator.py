"""The retained heap (worker.planning.allocator): freed memory stays in the process while a
solve runs, is returned at its end, and changes no number of a plan.

Each case runs in a fresh interpreter: malloc's settings are process-wide."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
glibc_only = pytest.mark.skipif(
    platform.libc_ver()[0] != "glibc", reason="the allocator settings are glibc's"
)

RSS_AFTER_FREE = textwrap.dedent(
    """
    import json, os, sys
    from worker.planning import allocator

    def rss_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    out = {}
    with allocator.retained_heap() as applied:
        out["applied"] = applied
        block = b"\\x01" * (256 * 2**20)  # malloc'd and written: resident
        out["held"] = rss_mb()
        del block
        out["freed_inside"] = rss_mb()
    out["after"] = rss_mb()
    print(json.dumps(out))
    """
)


def _run(code: str, env: dict[str, str] | None = None) -> dict:
    full_env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=full_env, timeout=600
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc_only
def test_freed_memory_stays_inside_and_is_returned_at_the_end() -> None:
    r = _run(RSS_AFTER_FREE)
    assert r["applied"] is True
    # by glibc's defaults a 256 MB block is unmapped at free; here it stays resident ...
    assert r["freed_inside"] > r["held"] - 16, r
    # ... until the outermost solve ends and the heap is trimmed
    assert r["after"] < r["held"] - 200, r


@glibc_only
def test_environment_switches_it_off() -> None:
    r = _run(RSS_AFTER_FREE, {"ECPLAN_RETAIN_HEAP": "0"})
    assert r["applied"] is False
    assert r["freed_inside"] < r["held"] - 200, r  # glibc's defaults: unmapped at once


SOLVE = textwrap.dedent(
    """
    import json
    from worker.planning.library import load_scenario
    from worker.planning.solve import solve_scenario

    r = solve_scenario(load_scenario("disk_push_small"))
    t = r.trajectory
    print(json.dumps({"iterations": r.report.iterations, "objective": r.report.objective,
                      "q": t.model_dump(mode="json")}))
    """
)


@glibc_only
def test_a_plan_is_bit_identical_with_and_without_it() -> None:
    on = _run(SOLVE)
    off = _run(SOLVE, {"ECPLAN_RETAIN_HEAP": "0"})
    assert on["iterations"] == off["iterations"]
    assert on["objective"] == off["objective"]  # exact: same arithmetic, other addresses
    assert on["q"] == off["q"]

"""Work ahead (worker.planning.solve.ahead): the fine grid's derivatives are generated in a
thread while the coarse grid solves; the plan is the same to the last bit."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from worker.planning import solve

ROOT = Path(__file__).resolve().parents[2]


def test_work_runs_beside_the_body_and_is_waited_for(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ECPLAN_BUILD_AHEAD", "1")
    if not solve.build_ahead_enabled():
        pytest.skip("this CasADi's symbolics are not thread-safe")
    started, done = threading.Event(), []

    def work() -> None:
        started.set()
        time.sleep(0.2)
        done.append(threading.current_thread().name)

    with solve.ahead(work):
        assert started.wait(5.0)  # running while the body runs
        assert done == []
    assert done == ["ecplan-ahead"]  # finished when the body ends


def test_failing_work_is_left_to_the_code_after(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ECPLAN_BUILD_AHEAD", "1")

    def work() -> None:
        raise RuntimeError("boom")

    with solve.ahead(work):
        pass  # no exception here: the code after the body redoes the work itself


def test_switched_off_it_does_not_run(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ECPLAN_BUILD_AHEAD", "0")
    ran = []
    with solve.ahead(lambda: ran.append(1)):
        pass
    assert ran == []


SOLVE = textwrap.dedent(
    """
    import json
    from worker.planning.library import load_scenario
    from worker.planning.solve import solve_scenario

    sc = load_scenario("disk_push_small", {"horizon": {"N": 40}, "solver": {"refine_from_N": 20}})
    r = solve_scenario(sc)
    print(json.dumps({"stages": [s.name for s in r.report.stages],
                      "iterations": r.report.iterations, "objective": r.report.objective,
                      "nnz": [r.report.nnz_jacobian, r.report.nnz_hessian],
                      "trajectory": r.trajectory.model_dump(mode="json")}))
    """
)


def _run(env: dict[str, str]) -> dict:
    full = {**os.environ, "PYTHONPATH": str(ROOT), **env}
    out = subprocess.run(
        [sys.executable, "-c", SOLVE], capture_output=True, text=True, env=full, timeout=600
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_refined_plan_is_bit_identical_with_and_without_it() -> None:
    on = _run({"ECPLAN_BUILD_AHEAD": "1"})
    off = _run({"ECPLAN_BUILD_AHEAD": "0"})
    assert any(name.startswith("coarse_N20/") for name in on["stages"])  # refined indeed
    assert on["iterations"] == off["iterations"]
    assert on["objective"] == off["objective"]
    assert on["nnz"] == off["nnz"]
    assert on["trajectory"] == off["trajectory"]

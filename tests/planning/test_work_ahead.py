"""Work ahead (worker.planning.solve.beside_stages): the finer grids' derivatives are
generated in a thread while the coarsest grid's homotopy stages run; the plan is the same
to the last bit."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from worker.planning import solve
from worker.planning.library import load_scenario

ROOT = Path(__file__).resolve().parents[2]


def test_the_wheel_allows_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "1")
    # the PyPI wheel is built with thread-safe symbolics, and this machine has two cores
    assert solve.work_ahead_enabled()


def test_jobs_run_beside_the_body_and_are_waited_for(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "1")
    started, done = threading.Event(), []

    def job(tag: str) -> None:
        started.set()
        time.sleep(0.2)
        done.append((tag, threading.current_thread().name))

    with solve.beside_stages([lambda: job("a"), lambda: job("b")]):
        assert started.wait(5.0)  # running while the body runs
        assert done == []
    # both finished, in order, on the one thread, when the body ended
    assert done == [("a", "ecplan-work-ahead"), ("b", "ecplan-work-ahead")]


def test_the_body_can_wait_for_the_jobs_before_it_constructs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "1")
    done = []

    def job() -> None:
        time.sleep(0.3)
        done.append(1)

    with solve.beside_stages([job, job]) as wait:
        assert done == []  # still running beside the body
        wait()  # e.g. before the solver of a stage the loop adds is built
        assert done == [1, 1]
    assert done == [1, 1]


def test_a_failing_job_is_logged_and_the_rest_still_run(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "1")
    ran = []

    def boom() -> None:
        raise RuntimeError("boom")

    with (
        caplog.at_level(logging.WARNING, logger="worker.planning.solve"),
        solve.beside_stages([boom, lambda: ran.append(1)]),
    ):
        pass  # no exception here: the code after the body redoes the work itself
    assert ran == [1]
    assert any("work ahead failed" in r.getMessage() for r in caplog.records)


def test_a_stop_does_not_wait_and_the_next_planner_does(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "1")
    skip, started, ran = threading.Event(), threading.Event(), []

    def first() -> None:
        started.set()
        time.sleep(1.0)
        ran.append("first")

    t0 = time.monotonic()
    with solve.beside_stages([first, lambda: ran.append("second")], skip):
        assert started.wait(5.0)
        skip.set()  # the solve was stopped while the first job ran
    assert time.monotonic() - t0 < 0.9 and ran == []  # the stopped solve did not wait
    # the next planner waits for the running job before it constructs anything
    solve.Planner(load_scenario("disk_push_small", {"horizon.N": 6}))
    assert ran == ["first"]  # finished, and the second job dropped
    solve.wait_for_work_ahead()  # nothing left: returns at once


def test_an_error_in_the_body_propagates_and_drops_the_rest(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "1")
    started, ran = threading.Event(), []

    def first() -> None:
        started.set()
        time.sleep(0.3)
        ran.append("first")

    with (
        pytest.raises(KeyError),
        solve.beside_stages([first, lambda: ran.append("second")]),
    ):
        assert started.wait(5.0)
        raise KeyError("time limit")
    solve.wait_for_work_ahead()
    assert ran == ["first"]


def test_switched_off_the_jobs_do_not_run(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "0")
    assert not solve.work_ahead_enabled()
    ran = []
    with solve.beside_stages([lambda: ran.append(1)]):
        pass
    assert ran == []


SOLVE = textwrap.dedent(
    """
    import json, threading
    from worker.planning.library import load_scenario
    from worker.planning import solve

    prepared = []
    original = solve.Planner.prepare_derivatives

    def prepare(self):
        prepared.append([self.tr.N, threading.current_thread().name])
        original(self)

    solve.Planner.prepare_derivatives = prepare
    sc = load_scenario("disk_push_small", {"horizon": {"N": 40},
                                            "solver": {"refine_from_N": [10, 20]}})
    r = solve.solve_scenario(sc)
    print(json.dumps({"stages": [s.name for s in r.report.stages], "prepared": prepared,
                      "success": r.report.success, "iterations": r.report.iterations,
                      "objective": r.report.objective,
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
    on = _run({"ECPLAN_WORK_AHEAD": "1"})
    off = _run({"ECPLAN_WORK_AHEAD": "0"})
    # two coarser grids: both finer grids' derivatives were made on the thread, the finest
    # last, while the N = 10 grid solved its first stage
    assert any("coarse_N10/" in name for name in on["stages"])
    assert on["prepared"] == [[20, "ecplan-work-ahead"], [40, "ecplan-work-ahead"]]
    assert off["prepared"] == []
    assert on["success"] and off["success"]
    assert on["iterations"] == off["iterations"]
    assert on["objective"] == off["objective"]
    assert on["nnz"] == off["nnz"]
    assert on["trajectory"] == off["trajectory"]


def test_a_refined_solve_stopped_at_once_reports_without_waiting(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "1")
    # A.1: its fine grid's derivatives take seconds, its coarse grid's first iteration not
    sc = load_scenario("disk_two_fingers")
    r = solve.solve_scenario(sc, lambda info, snap: True)
    assert r.report.status == "User_Requested_Stop" and not r.report.success
    # stopped on the coarsest grid: its plan is the result
    assert sc.solver.refine_grids()[0] == r.scenario.horizon.N
    # reported while the fine grid's derivatives were still being generated
    assert any(t.is_alive() for t in solve._running)
    solve.wait_for_work_ahead()
    assert not solve._running
    after = solve.solve_scenario(load_scenario("disk_push_small"))  # the process goes on
    assert after.report.success


def test_work_ahead_that_waits_for_work_ahead_does_not_wait_for_itself() -> None:
    """The work ahead of a screened grid builds a planner, which waits for the work ahead
    stopped solves left running: after a cancel that list held the thread itself, and it
    logged "work ahead failed" with RuntimeError: cannot join current thread."""
    errors: list[BaseException] = []

    def work() -> None:
        solve._leave_running(threading.current_thread())  # what a stopped solve does
        try:
            solve.wait_for_work_ahead()  # what the planner built in the thread does
        except BaseException as exc:  # noqa: BLE001 - the test reports it
            errors.append(exc)

    thread = threading.Thread(target=work)
    thread.start()
    thread.join(10)
    assert errors == []
    assert thread in solve._running  # still to be waited for, by the others
    solve.wait_for_work_ahead()
    assert thread not in solve._running


@pytest.mark.parametrize(
    ("value", "on"), [("off", False), ("OFF", False), ("0", False), ("on", True), ("", True)]
)
def test_a_switch_is_off_for_off_too(monkeypatch: pytest.MonkeyPatch, value: str, on: bool):
    """ECPLAN_WORK_AHEAD=off had left it on (only 0, no, false switched it off), as for
    ECPLAN_RETAIN_HEAP; ECPLAN_COMPILE_CACHE takes off."""
    from worker.planning import allocator

    monkeypatch.setenv("ECPLAN_WORK_AHEAD", value)
    monkeypatch.setenv("ECPLAN_RETAIN_HEAP", value)
    monkeypatch.setattr(solve, "usable_cores", lambda: 2)
    assert solve.work_ahead_enabled() is on
    assert allocator.enabled() is on

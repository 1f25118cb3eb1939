"""The benchmark machinery on disk_push_small, R = 1 (a smoke test, not a timing test)."""

from __future__ import annotations

import re

import pytest

from bench.baseline import BaselinePlanner, equivalence
from bench.common import parse_ipopt_timing
from bench.paper import linear_systems, markdown, run_benchmark
from worker.planning.library import load_scenario

TASK = "disk_push_small"


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        (TASK, None),  # penalty model
        ("capsule_slide_small", None),  # time-stepping, no hands
        ("capsule_gripper", {"horizon": {"N": 8}}),  # gripper, capsule, 15 contacts
        ("disk_three_fingers_sliding", {"horizon": {"N": 8}}),  # normal-impulse sums
    ],
)
def test_baseline_is_the_same_nlp(name, overrides):
    bp = BaselinePlanner(load_scenario(name, overrides))
    eq = equivalence(bp)
    assert bp.nlp["x"].numel() == bp.engine_nlp["x"].numel() == bp.n
    assert eq["bounds_max_abs_diff"] == 0.0
    for tag in ("guess", "perturbed"):
        assert eq[f"{tag}_f_engine"] == pytest.approx(eq[f"{tag}_f_baseline"], rel=1e-10)
        assert eq[f"{tag}_violation_engine"] > 0  # not trivially feasible: a real check
        assert eq[f"{tag}_violation_engine"] == pytest.approx(
            eq[f"{tag}_violation_baseline"], rel=1e-10, abs=1e-12
        )
        assert eq[f"{tag}_g_max_abs_diff"] < 1e-10


def test_ipopt_timing_parser():
    text = (
        "Timing Statistics:\n\n"
        "OverallAlgorithm....................:      0.161 (sys:      0.004 wall:      0.168)\n"
        "PDSystemSolverTotal.................:      0.086 (sys:      0.002 wall:      0.091)\n"
        " LinearSystemBackSolve..............:      0.016 (sys:      0.000 wall:      0.016)\n"
        " StdAugSystemSolverMultiSolve.......:      0.120 (sys:      0.002 wall:      0.125)\n"
        "Function Evaluations................:      0.056 (sys:      0.002 wall:      0.058)\n"
        "EXIT: Optimal Solution Found.\n"
    )
    (b,) = parse_ipopt_timing(text)
    assert b == {
        "ipopt_total": 0.168,
        "linear_system": 0.091,
        "back_solve": 0.016,
        "aug_system": 0.125,
        "ipopt_fevals": 0.058,
    }
    # the restoration phase solves outside PDSystemSolverTotal: all of them count
    assert linear_systems(b) == 0.125
    assert linear_systems({"linear_system": 0.091}) == 0.091  # logs without the timer


def test_paper_table_on_small_task():
    res = run_benchmark({TASK: TASK}, 1, 1, [], 1, {}, timeout_s=120, log=lambda _: None)
    eng, base = res["engine"][0], res["baseline"][0]
    assert not eng.errors and not base.errors, (eng.errors, base.errors)
    r, rb = eng.median_run(), base.median_run()
    assert r["success"] and rb["success"]
    n_stages = len(r["stages"])
    assert n_stages >= 1 and len(r["ipopt_blocks"]) == n_stages  # one timing block per stage
    assert all(st["iterations"] > 0 for st in r["stages"])
    assert 0 < r["t_eval_s"] < r["wall_s"] < 60
    assert 0 < r["ipopt"]["linear_system"] <= r["ipopt"]["ipopt_total"] < r["wall_s"]
    assert r["n"] == rb["n"] > 0 and r["m"] == rb["m"] > 0
    assert r["nnz_jacobian"] == rb["nnz_jacobian"] > r["m"]
    assert r["nnz_hessian"] == rb["nnz_hessian"] > 0
    assert 20 < r["maxrss_mb"] < 4000 and r["cpu_s"] > 0
    md = markdown(res)
    header = next(ln for ln in md.splitlines() if ln.startswith("| task | scenario"))
    for col in (
        "converged",
        "IPOPT iterations per stage",
        "wall median [s]",
        "process CPU [s]",
        "f-evals [s] (% of IPOPT)",
        "linear systems [s]",
        "IPOPT rest [s]",
        "| n |",
        "| m |",
        "nnz J",
        "nnz H",
        "peak RSS [MB]",
    ):
        assert col in header
    row = next(ln for ln in md.splitlines() if ln.startswith(f"| {TASK} | {TASK} (20)"))
    assert "yes (1/1)" in row
    assert re.search(r"\| \d+ / \d+ \|", row)  # iterations of both homotopy stages
    brow = next(ln for ln in md.splitlines() if ln.startswith(f"| {TASK} | yes"))
    assert re.search(r"\| \d+\.\d+× \|", brow)  # the speed-up
    assert "rel. Δf 0e+00" in brow or "rel. Δf" in brow
    assert "Targets:" in md


def test_throughput_through_the_real_stack(tmp_path, capsys):
    """bench.throughput on its own private stack (redis-server, uvicorn, one Celery worker):
    every job finishes, and jobs/min is K over the server-side span."""
    import json

    from bench.throughput import main as throughput_main

    out = tmp_path / "t.json"
    assert (
        throughput_main(["-K", "3", "--workers", "1", "--timeout", "300", "--json", str(out)]) == 0
    )
    (row,) = json.loads(out.read_text())["rows"]
    assert row["workers"] == 1 and row["jobs"] == 3
    assert row["succeeded"] == 3 and row["converged"] == 3
    assert 0 < row["span_s"] <= row["client_wall_s"]
    assert row["jobs_per_min"] == pytest.approx(60 * 3 / row["span_s"])
    assert 0 < row["mean_solve_s"] < row["span_s"]
    assert "| 1 | 3/3 (3) |" in capsys.readouterr().out

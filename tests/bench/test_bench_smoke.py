"""The benchmark machinery on disk_push_small, R = 1 (a smoke test, not a timing test)."""

from __future__ import annotations

import re

import casadi as ca
import numpy as np
import pytest

from bench.baseline import BaselinePlanner, equivalence
from bench.common import parse_ipopt_timing
from bench.paper import linear_systems, markdown, run_benchmark
from worker.planning.derivatives import stage_derivatives
from worker.planning.library import load_scenario

TASK = "disk_push_small"


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        (TASK, None),  # penalty model
        # a refined grid: midpoints as expressions, not variables
        ("disk_two_fingers", {"horizon": {"N": 12}, "solver": {"refine_from_N": 6}}),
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


def test_baseline_with_screened_contacts_is_the_same_nlp():
    """solver.screen_distance's finer-grid NLP (no variables for the screened contacts, only
    their gaps): the baseline builds it from the same rows."""
    screened = {"O.0-P0P1", "O.1-P0P1", "O-P4"}
    bp = BaselinePlanner(load_scenario("capsule_gripper", {"horizon": {"N": 8}}), screened)
    assert bp.screened == screened and bp.n < BaselinePlanner(bp.scenario).n
    eq = equivalence(bp)
    assert eq["bounds_max_abs_diff"] == 0.0
    for tag in ("guess", "perturbed"):
        assert eq[f"{tag}_f_engine"] == pytest.approx(eq[f"{tag}_f_baseline"], rel=1e-10)
        assert eq[f"{tag}_g_max_abs_diff"] < 1e-10


def test_baseline_takes_the_same_absolute_cone_curvature():
    """solver.cone_curvature 'absolute' changes the steps, not the NLP: the baseline's Hessian
    (CasADi's of the Opti problem plus the engine's correction) is the engine's to round-off,
    and differs from the exact one where some cone row's curvature term is negative."""
    sc = load_scenario(
        "disk_three_fingers_sliding",
        {
            "horizon": {"N": 8},
            "contact_model": {"friction_cone": "metric"},
            "solver": {"derivatives": "stages", "cone_curvature": "absolute"},
        },
    )
    bp = BaselinePlanner(sc)
    engine = stage_derivatives(bp.tr.stage_map, bp.engine_nlp, absolute_curvature=True)
    exact = stage_derivatives(bp.tr.stage_map, bp.engine_nlp)["hess_lag"]
    baseline = bp.derivative_functions()["hess_lag"]
    rng = np.random.default_rng(3)
    p = bp.tr.stage_params()[0][1]
    v = bp.tr.initial_guess(p)
    nx, nw, sl = bp.tr.layout.nx, bp.tr.layout.nw, bp.tr.sl
    for key in ("lam_Tp", "lam_Tm"):  # net friction impulses inside the smoothing (|f| < ε)
        for k in range(bp.tr.N):
            i = nx + k * nw + nx + np.arange(sl[key].start, sl[key].stop)
            v[i] = 1e-5 * rng.random(i.size)
    lam_g = rng.standard_normal(bp.m)
    args = (v, p, 0.7, lam_g)
    # the baseline's functions take the free variable of hessian_regularization "carry"
    assert bp.n_aux == 1
    H_base = np.array(ca.densify(baseline(np.append(v, 0.0), *args[1:])))[:-1, :-1]
    H_eng = np.array(ca.densify(engine["hess_lag"](*args)))
    H_exact = np.array(ca.densify(exact(*args)))
    scale = np.abs(H_eng).max()
    assert np.abs(H_base - H_eng).max() <= 1e-12 * scale
    assert np.abs(H_eng - H_exact).max() > 1e-6 * scale  # the correction is not empty here
    # with the exact curvature the baseline leaves its Hessian to nlpsol
    exact_sc = load_scenario(
        "disk_three_fingers_sliding",
        {"horizon": {"N": 8}, "contact_model": {"friction_cone": "metric"}},
    )
    assert "hess_lag" not in BaselinePlanner(exact_sc).derivative_functions()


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
    (b,) = parse_ipopt_timing(text)  # the back-solve timer is not read (MUMPS: see common.py)
    assert b == {
        "ipopt_total": 0.168,
        "linear_system": 0.091,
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
    assert r["compile_cache"] == rb["compile_cache"] == "off"  # cold: every run compiles
    md = markdown(res)
    header = next(ln for ln in md.splitlines() if ln.startswith("| task | scenario"))
    for col in (
        "converged",
        "IPOPT iterations per stage",
        "wall per stage [s]",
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
        "CPU probe before / after [s]",
    ):
        assert col in header
    row = next(ln for ln in md.splitlines() if ln.startswith(f"| {TASK} | {TASK} (20)"))
    assert "yes (1/1)" in row
    assert 0 < r["probe_before_s"] < 30 and 0 < r["probe_after_s"] < 30
    assert row.endswith(f"| {r['probe_before_s']:.3f} / {r['probe_after_s']:.3f} |")
    assert re.search(r"CPU probe \(`cpu_probe`\) before: \d+\.\d{3} s, after: \d+\.\d{3} s", md)
    assert re.search(r"\| \d+ / \d+ \|", row)  # iterations of both homotopy stages
    walls = " / ".join(f"{st['wall_s']:.1f}" for st in r["stages"])
    assert f"| {walls} |" in row  # and each one's wall time
    assert 0 < sum(st["wall_s"] for st in r["stages"]) <= r["wall_s"]
    brow = next(ln for ln in md.splitlines() if ln.startswith(f"| {TASK} | yes"))
    assert re.search(r"\| \d+\.\d+× \|", brow)  # the speed-up
    assert r["attempt"] == rb["attempt"] == 0  # made back to back: one pair, run by run
    assert f"| {rb['wall_s'] / r['wall_s']:.2f}× |" in brow
    objectives = f"| {rb['objective']:.4g} ({r['objective']:.4g}) |"
    assert objectives in brow  # both plans' objectives, the baseline's first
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


def test_throughput_rounds_alternate_and_the_ratio_is_of_medians():
    from bench.common import machine
    from bench.throughput import markdown, schedule

    assert schedule([1, 2], 3) == [1, 2, 2, 1, 1, 2]
    jpm = {1: [100.0, 60.0, 90.0], 2: [150.0, 190.0, 170.0]}  # medians 90 and 170
    rows = [
        {
            "workers": w,
            "jobs": 4,
            "succeeded": 4,
            "converged": 4,
            "span_s": 240.0 / jpm[w][i // 2],
            "jobs_per_min": jpm[w][i // 2],
            "mean_solve_s": 0.5,
            "probe_s": 0.1,
        }
        for i, w in enumerate(schedule([1, 2], 3))
    ]
    md = markdown(machine(), {"scenario": "disk_push_small"}, rows, None)
    assert "Medians over the rounds: 1 worker(s) 90.0 jobs/min (1.00×)" in md
    assert "Target 2 workers >= 1.8× of 1: met (median 1.89×)." in md
    rows[1]["jobs_per_min"] = rows[2]["jobs_per_min"] = 100.0  # two of the three at 100
    assert "MISSED (median 1.11×)" in markdown(machine(), {}, rows, None)


@pytest.mark.parametrize("name", ["capsule_slide_small", "disk_three_fingers_sliding"])
def test_stagewise_nlp_for_fatrop_is_the_same_nlp(name):
    """bench.fatrop_ts's stage-wise form (u_k = (v_{k+1}, c_{k+1}), x_{k+1} = F(x_k, u_k)):
    at a point that satisfies (8a) its objective and rows equal the engine's, and fatrop's
    structure detection accepts it (N stages of nx states)."""
    import casadi as ca
    import numpy as np

    from bench.fatrop_ts import stagewise_nlp
    from worker.planning.solve import Planner

    planner = Planner(load_scenario(name, {"horizon": {"N": 12}}))
    tr = planner.tr
    sw = stagewise_nlp(planner)
    p = tr.stage_params()[0][1]
    X, C = tr.layout.split(tr.initial_guess(p))
    rng = np.random.default_rng(0)
    C = C + 0.01 * rng.standard_normal(C.shape)
    for b in tr.system.bodies:  # integrate (8a) so that the kinematics rows vanish
        q, v = slice(b.q_offset, b.q_offset + b.nq), slice(b.q_offset + b.nq, b.q_offset + 2 * b.nq)
        sq, sv = tr.x_scale[q], tr.x_scale[v]
        for k in range(tr.N):
            X[q, k + 1] = (sq * X[q, k] + tr.h * sv * X[v, k + 1]) / sq
    v_engine = tr.layout.join(X, C)
    z = sw["to_stagewise"](v_engine)
    np.testing.assert_array_equal(sw["to_engine"](z), v_engine)
    f = ca.Function("f", [sw["nlp"]["x"], sw["nlp"]["p"]], [sw["nlp"]["f"], sw["nlp"]["g"]])
    f_en = ca.Function(
        "f", [planner.nlp["x"], planner.nlp["p"]], [planner.nlp["f"], planner.nlp["g"]]
    )
    fs, gs = (np.array(a).ravel() for a in f(z, p))
    fe, ge = (np.array(a).ravel() for a in f_en(v_engine, p))
    assert fs[0] == pytest.approx(fe[0], rel=1e-12)
    kin = next(g for g in tr.groups if g.name == "kinematics").rows
    assert np.abs(ge[kin]).max() < 1e-12
    # every engine row but (8a) appears among the stage-wise rows with the same value
    others = np.sort(np.delete(ge, kin))
    ours = np.sort(gs[~np.isin(np.arange(gs.size), _gap_closing_rows(sw, tr))])
    np.testing.assert_allclose(ours, others, atol=1e-12)
    solver = ca.nlpsol(
        "fatrop_probe",
        "fatrop",
        sw["nlp"],
        {
            "structure_detection": "auto",
            "equality": sw["equality"],
            "fatrop": {"max_iter": 1, "print_level": 0},
            "print_time": False,
        },
    )
    solver(x0=z, p=p, lbx=sw["lbx"], ubx=sw["ubx"], lbg=sw["lbg"], ubg=sw["ubg"])
    st = solver.stats()
    assert st["N"] == tr.N and list(st["nx"])[1:] == [tr.system.nx] * tr.N


def _gap_closing_rows(sw, tr):
    """Row indices of the stage-wise NLP's x_{k+1} - F(x_k, u_k) blocks."""
    import numpy as np

    per_step = sw["lbg"].size // tr.N
    return (np.arange(tr.N)[:, None] * per_step + np.arange(tr.system.nx)).ravel()


def test_perturbed_runs_use_their_own_seeds():
    res = run_benchmark(
        {TASK: TASK}, 2, 0, [], 1, {}, timeout_s=120, log=lambda _: None, perturb=1e-12
    )
    eng = res["engine"][0]
    assert not eng.errors, eng.errors
    assert [(r["perturb"], r["seed"]) for r in eng.runs] == [(1e-12, 1), (1e-12, 2)]
    assert all(r["success"] for r in eng.runs)
    assert "initial guesses multiplied by 1 + 1e-12 N(0, 1)" in markdown(res)


def test_perturb_guesses_changes_the_guess_by_eps(monkeypatch):
    from bench import child
    from worker.planning.penalty import PenaltyTranscription
    from worker.planning.timestepping import TimeSteppingTranscription

    for cls in (PenaltyTranscription, TimeSteppingTranscription):  # undone after the test
        monkeypatch.setattr(cls, "initial_guess", cls.initial_guess)
    tr = BaselinePlanner(load_scenario(TASK)).tr
    p = tr.stage_params()[0][1]
    v0 = tr.initial_guess(p)
    child.perturb_guesses(1e-6, seed=5)
    v1 = tr.initial_guess(p)
    rel = np.abs(v1 - v0)[v0 != 0] / np.abs(v0[v0 != 0])
    assert 0 < rel.max() < 1e-4 and np.all(v1[v0 == 0] == 0)


def test_warm_cache_runs_share_one_cache_filled_by_an_untimed_run(tmp_path):
    logs: list[str] = []
    res = run_benchmark(
        {TASK: TASK}, 2, 0, [], 1, {}, timeout_s=120, log=logs.append, cache_dir=tmp_path
    )
    eng = res["engine"][0]
    assert not eng.errors, eng.errors
    assert len(eng.runs) == 2 and all(r["success"] for r in eng.runs)  # the warm-up is not timed
    assert [r["compile_cache"] for r in eng.runs] == [str(tmp_path)] * 2
    assert f"{TASK}: untimed run to fill the compile cache: done" in logs
    assert res["warm_cache"] and "compile cache warm" in markdown(res)


def _run(wall: float, objective: float) -> dict:
    """A converged child run as ``Summary`` holds it, with what ``targets`` reads."""
    return {
        "wall_s": wall,
        "success": True,
        "objective": objective,
        "t_eval_s": 0.1,
        "ipopt": {"ipopt_total": wall},
    }


def test_targets_name_unequal_plans():
    """A wall ratio between plans of different objectives is marked as such; equal plans
    (within 1 %) are not."""
    from bench.paper import Summary, targets

    eng = Summary("t", "T", "engine", "mumps", [_run(2.0, 0.42)])
    unequal = Summary("t", "T", "baseline", "mumps", [_run(9.0, 0.18)])
    equal = Summary("t", "T", "baseline", "mumps", [_run(9.0, 0.4201)])
    text = targets([(eng, unequal)])
    assert "4.50× the baseline >= 5× (unequal plans: objective 0.42, the baseline's 0.18)" in text
    assert "unequal plans" not in targets([(eng, equal)])


def test_paired_speedups_pair_the_runs_made_back_to_back():
    """Run by run, each baseline run is divided by the engine run of the same attempt (made
    just before it), skipping attempts that failed on either side; the targets list them."""
    from bench.paper import Summary, paired_speedups, targets

    def run(attempt: int, wall: float) -> dict:
        return {**_run(wall, 0.2), "attempt": attempt}

    # engine attempt 1 failed (not among the runs); the machine slowed 2x after attempt 0
    eng = Summary("t", "T", "engine", "mumps", [run(0, 2.0), run(2, 4.0)], ["timeout"])
    base = Summary("t", "T", "baseline", "mumps", [run(0, 10.0), run(1, 21.0), run(2, 22.0)])
    assert paired_speedups(eng, base) == [5.0, 5.5]
    # the ratio of medians (3.0 s against 21.0 s) mixes spells; run by run does not (the
    # targets are judged on an engine whose every run converged: the timeout left out)
    eng.errors.clear()
    text = targets([(eng, base)])
    assert "7.00× the baseline >= 5×; run by run 5.00 / 5.50× (median 5.25×)" in text
    assert paired_speedups(eng, Summary("t", "T", "baseline", "mumps")) == []


def test_guesses_table_lists_each_guess_of_the_median_run():
    res = run_benchmark(
        {TASK: TASK}, 1, 0, [], 1, {"solver.guesses": 2}, timeout_s=120, log=lambda _: None
    )
    r = res["engine"][0].median_run()
    assert [g["index"] for g in r["guesses"]] == [0, 1]
    assert r["objective"] == r["guesses"][r["chosen_guess"]]["objective"]
    # f-evals and IPOPT's timers both cover every guess: the share compares like with like
    assert r["t_eval_s"] == pytest.approx(
        sum(g["time_in_function_evaluations_s"] for g in r["guesses"])
    )
    assert len(r["ipopt_blocks"]) == 2 * len(r["stages"])  # every stage of both guesses
    assert 0 < r["t_eval_s"] < r["ipopt"]["ipopt_total"]
    md = markdown(res)
    assert "Guesses (solver.guesses" in md
    row = next(ln for ln in md.splitlines() if ln.startswith(f"| {TASK} | 0: "))
    g0, g1 = r["guesses"]
    assert f"0: {g0['objective']:.4g} ({g0['iterations']}, " in row
    assert f"; 1: {g1['objective']:.4g} ({g1['iterations']}, " in row
    assert row.endswith(f"| {r['chosen_guess']} |")
    plain = run_benchmark({TASK: TASK}, 1, 0, [], 1, {}, timeout_s=120, log=lambda _: None)
    assert "Guesses (" not in markdown(plain)


def test_paper_refuses_unknown_tasks_and_invalid_overrides_before_any_run(capsys):
    from bench.paper import main

    args = ["--tasks", "no_such_task,disk_push_small", "--runs", "1", "--set", "horizon.N=1"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "'no_such_task' is neither a bundled scenario" in err
    assert "disk_push_small: horizon.N must be in [2, 2000]" in err
    assert "engine run" not in err  # no child was started


@pytest.mark.parametrize(
    "module, args",
    [
        ("bench.kkt", ["no_such_task", "--set", "horizon.N"]),
        ("bench.mumps", ["no_such_task", "--set", "horizon.N"]),
        ("bench.replay", ["capture", "no_such_task", "calls.pkl", "--set", "horizon.N"]),
        ("bench.throughput", ["--scenario", "no_such_task", "--set", "horizon.N"]),
    ],
)
def test_every_tool_refuses_unknown_tasks_and_malformed_overrides_with_status_2(
    module, args, capsys, tmp_path, monkeypatch
):
    import importlib

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        importlib.import_module(module).main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "no_such_task: --set 'horizon.N': expected key=value" in err
    assert "no_such_task: 'no_such_task' is neither a bundled scenario" in err
    assert list(tmp_path.iterdir()) == []  # nothing captured, no stack started


@pytest.mark.parametrize(
    "module, args, why",
    [
        ("bench.paper", ["--runs", "0"], "argument --runs/-R: must be >= 1: 0"),
        ("bench.paper", ["--baseline-runs", "-1"], "argument --baseline-runs: must be >= 0: -1"),
        ("bench.paper", ["--timeout", "0"], "argument --timeout: must be > 0: 0"),
        ("bench.throughput", ["-K", "0"], "argument -K/--jobs: must be >= 1: 0"),
        ("bench.throughput", ["--workers", "1,0"], "argument --workers: must be >= 1: 0"),
        ("bench.throughput", ["--rounds", "x"], "argument --rounds: not a number: 'x'"),
        ("bench.kkt", ["disk_push_small", "--iterations", "0"], "must be >= 1: 0"),
        ("bench.mumps", ["disk_push_small", "--timeout", "-5"], "must be > 0: -5"),
        ("bench.replay", ["curvature", "c.pkl", "0", "--stop", "0"], "must be >= 1: 0"),
        ("bench.kkt", ["disk_push_small", "--variant", "{bad"], "argument --variant: not JSON"),
        ("bench.replay", ["run", "c.pkl", "0", "--variant", "[1]"], "expected a JSON object"),
        ("bench.replay", ["run", "none.pkl", "0"], "none.pkl: No such file or directory"),
        ("bench.replay", ["run", "/dev/null", "0"], "not a file of `bench.replay capture`"),
    ],
)
def test_counts_and_times_out_of_range_are_refused_by_their_option(module, args, why, capsys):
    import importlib

    with pytest.raises(SystemExit) as exc:
        importlib.import_module(module).main(args)
    assert exc.value.code == 2
    assert why in capsys.readouterr().err


def test_render_of_a_file_that_is_not_a_benchmarks_json_says_so(tmp_path, capsys):
    from bench.paper import main

    (tmp_path / "e.json").write_text("{}")
    for path, why in [("none.json", "No such file or directory"), ("e.json", "KeyError")]:
        assert main(["--render", str(tmp_path / path)]) == 2
        assert "not a --json file of bench.paper" in (err := capsys.readouterr().err) and why in err


def test_a_run_whose_checks_fail_has_not_converged_and_leaves_the_targets_undecided():
    """IPOPT's success alone had counted: "converged yes" and "met: converges" for a plan
    whose checks failed, and the wall and speed-up were judged on engine runs that did not
    converge (they could read "met")."""
    from bench.paper import Summary, targets

    bad = {**_run(2.0, 0.2), "checks_passed": False}
    eng = Summary("t", "T", "engine", "mumps", [bad])
    base = Summary("t", "T", "baseline", "mumps", [_run(20.0, 0.2)])
    assert eng.converged == 0
    text = targets([(eng, base)])
    assert "MISSED: converges" in text
    assert "undecided: wall 2.0 s <= 30 s, of runs that did not all converge" in text
    assert "undecided: 10.00× the baseline >= 5×, of runs that did not all converge" in text
    assert "met:" not in text


def test_an_output_path_that_cannot_be_written_is_refused_before_anything_runs(tmp_path):
    from bench.paper import main

    assert main(["--tasks", TASK, "--markdown", str(tmp_path / "nodir" / "x.md")]) == 2
    assert main(["--tasks", TASK, "--json", str(tmp_path)]) == 2


def test_the_throughput_target_is_undecided_when_jobs_failed():
    from bench.throughput import markdown

    def row(workers: int, ok: int, rate: float) -> dict:
        return {
            "workers": workers,
            "jobs": 4,
            "succeeded": ok,
            "converged": ok,
            "span_s": 1.0,
            "jobs_per_min": rate,
            "mean_solve_s": 0.1,
        }

    m = {"date": "d", "nproc": 2, "cpu": "c", "python": "3", "casadi": "3", "load": (0, 0, 0)}
    good = markdown(m, {}, [row(1, 4, 100.0), row(2, 4, 190.0)], None)
    assert "Target 2 workers >= 1.8× of 1: met (1.90×)." in good
    failed = markdown(m, {}, [row(1, 0, 100.0), row(2, 0, 190.0)], None)
    assert "undecided, 8 job(s) did not succeed" in failed
    assert "Target" not in markdown(m, {}, [row(2, 4, 190.0), row(4, 4, 380.0)], None)


def test_per_iteration_costs_count_every_guess():
    from bench.paper import _per_iter

    r = {
        "stages": [{"iterations": 100}],
        "guesses": [{"iterations": 100}, {"iterations": 150}, {"iterations": 150}],
        "ipopt": {"ipopt_total": 4.0},
        "t_eval_s": 0.4,
    }
    assert _per_iter(r) == "10 / 1"  # 4 s over 400 iterations, not over the chosen's 100
    assert _per_iter({**r, "guesses": [{"iterations": 100}]}) == "40 / 4"


def test_a_negative_or_nan_perturbation_is_refused(capsys):
    """They were accepted, and the header claimed a perturbation the runs never had."""
    from bench.paper import main

    for bad in ("-0.5", "nan"):
        with pytest.raises(SystemExit) as exc:
            main(["--tasks", TASK, "--perturb", bad])
        assert exc.value.code == 2
    assert "argument --perturb: must be a finite number: nan" in capsys.readouterr().err


def test_ecplan_bench_kind_help_is_the_tools_own():
    from typer.testing import CliRunner

    from worker.cli import app

    r = CliRunner().invoke(app, ["bench", "paper", "--help"])
    assert r.exit_code == 0 and "--perturb" in r.output and "--baseline-runs" in r.output
    r = CliRunner().invoke(app, ["bench", "--help"])
    assert r.exit_code == 0 and "Benchmarks:" in r.output
    # bare, a question too: it had run the whole paper benchmark (a helper's ~10 minutes)
    r = CliRunner().invoke(app, ["bench"])
    assert r.exit_code == 0 and "Benchmarks:" in r.output


def test_an_unknown_linear_solver_is_refused_before_any_run(capsys):
    """It had been refused only in the child, after the task's engine and baseline runs."""
    from bench.paper import main

    assert main(["--tasks", "disk_push_small", "--linear-solvers", "mumps,mumsp"]) == 2
    err = capsys.readouterr().err
    assert "--linear-solvers: unknown 'mumsp'" in err
    assert "engine run" not in err


def test_an_error_cell_keeps_the_markdown_row_whole():
    """A child's error holding '|' or a line break split its row into extra columns."""
    from bench.paper import Summary, solver_table

    s = Summary("t", "T", "engine", "spral", errors=["exit 1: a | b\nc"])
    row = solver_table([s]).splitlines()[-1]
    assert row.replace("\\|", "").count("|") == 9  # 8 cells
    assert "a \\| b c" in row


def test_a_sigterm_to_the_benchmark_stops_its_child_solve(tmp_path):
    """SIGTERM (timeout, a cancelled CI job) had left the running bench.child solve on,
    orphaned, with its temporary directory."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from bench.common import ROOT

    argv = [sys.executable, "-m", "bench.paper", "--tasks", "disk_push_small", "--runs", "1",
            "--baseline-runs", "0", "--set", "horizon.N=400"]  # fmt: skip
    parent = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        child = None
        deadline = time.monotonic() + 120
        while child is None and time.monotonic() < deadline:
            out = subprocess.run(["pgrep", "-P", str(parent.pid), "-f", "bench.child engine"],
                                 capture_output=True, text=True)  # fmt: skip
            child = int(out.stdout.split()[0]) if out.stdout.split() else None
            time.sleep(0.2)
        assert child is not None, "no child solve started"
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(30) == 128 + signal.SIGTERM
        for _ in range(50):  # the child is gone with it
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            raise AssertionError(f"bench.child {child} still runs")
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_sigterm_while_the_child_compiles_stops_its_compilers_and_removes_their_files(tmp_path):
    """The child's C compilers run in process groups of their own: SIGTERM to the benchmark
    had left them running, with their /tmp/ecplan-cc-* directories."""
    import contextlib
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from bench.common import ROOT, session_members

    # A.1: its stage functions go to gcc at the start (a small task's stay in the VM)
    argv = [sys.executable, "-m", "bench.paper", "--tasks", "disk_two_fingers", "--runs", "1",
            "--baseline-runs", "0"]  # fmt: skip
    env = {**os.environ, "TMPDIR": str(tmp_path)}

    def compilers(sid: int) -> list[str]:
        out = []
        for pid in session_members(sid):
            with contextlib.suppress(OSError):
                comm = Path(f"/proc/{pid}/comm").read_text().strip()
                out += [comm] if comm in ("cc", "gcc", "cc1", "tcc", "as", "collect2", "ld") else []
        return out

    parent = subprocess.Popen(
        argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        child, cc = None, []
        deadline = time.monotonic() + 120
        while not (cc and list(tmp_path.glob("ecplan-bench-*/ecplan-cc-*"))):
            assert time.monotonic() < deadline, "no gcc seen in the child's session"
            out = subprocess.run(["pgrep", "-P", str(parent.pid), "-f", "bench.child engine"],
                                 capture_output=True, text=True)  # fmt: skip
            child = int(out.stdout.split()[0]) if out.stdout.split() else None
            cc = compilers(child) if child else []
            time.sleep(0.02)
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(30) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 5  # SIGKILLed: gone as soon as the kernel has run it
        while session_members(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert session_members(child) == []  # the child and its compilers
        assert list(tmp_path.iterdir()) == []  # the child's scratch went with its directory
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_linear_solver_that_does_not_load_is_not_applicable_not_unconverged():
    """A solver IPOPT cannot load (Invalid_Option) had been listed as "no (0/1)", as if it
    had run and not converged; bench/README calls it n/a."""
    from bench.paper import Summary, solver_table

    run = {"wall_s": 0.3, "success": False, "status": "Invalid_Option", "stages": []}
    table = solver_table([Summary("t", "T", "engine", "ma27", runs=[run])])
    assert "| T | ma27 | n/a (Invalid_Option) |" in table


def test_the_solvers_rows_are_the_solvers_they_name():
    """With --set solver.linear_solver=spral the "mumps" row had shown SPRAL's runs."""
    over = {"horizon.N": 10, "solver.linear_solver": "spral"}
    res = run_benchmark(
        {"disk_push_small": "P"},
        1,
        0,
        ["mumps", "spral"],
        1,
        over,
        timeout_s=120,
        log=lambda _: None,
    )
    assert res["engine"][0].linear_solver == "spral"
    rows = {s.linear_solver: s.median_run() for s in res["solvers"]}
    assert rows["mumps"]["linear_solver"] == "mumps"
    assert rows["spral"]["linear_solver"] == "spral"


def test_fatrop_and_replay_refuse_what_they_cannot_do_before_solving(capsys, tmp_path):
    """fatrop_ts with an unknown task had been a KeyError traceback; replay capture had
    solved first and then failed to write its file."""
    from bench import fatrop_ts, replay

    with pytest.raises(SystemExit) as exc:
        fatrop_ts.main(["nope"])
    assert exc.value.code == 2 and "'nope' is neither a bundled scenario" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        replay.main(["capture", "disk_push_small", str(tmp_path / "no" / "calls.pkl")])
    assert exc.value.code == 2 and "cannot write" in capsys.readouterr().err


def test_the_baseline_row_sets_the_engine_run_of_the_same_pair_beside_its_median_run():
    """With --perturb each pair starts from its own guess: the row had set the baseline's
    median run (seed 3 here) beside the engine's median run (seed 1), two paths."""
    from bench.paper import Summary, baseline_table

    def run(attempt: int, wall: float, iterations: int, objective: float) -> dict:
        return {
            **_run(wall, objective),
            "attempt": attempt,
            "stages": [{"iterations": iterations, "wall_s": wall}],
            "build_s": 0.1,
            "cpu_s": wall,
            "maxrss_mb": 100.0,
        }

    eng = Summary("t", "T", "engine", "mumps")
    base = Summary("t", "T", "baseline", "mumps")
    eng.runs = [run(0, 2.0, 100, 0.5), run(1, 3.0, 300, 0.7), run(2, 1.0, 200, 0.6)]
    base.runs = [run(0, 9.0, 110, 0.51), run(1, 7.0, 310, 0.71), run(2, 8.0, 210, 0.61)]
    table = baseline_table([(eng, base, None)], perturbed=True)
    (row,) = [ln for ln in table.splitlines() if ln.startswith("| T")]
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[2] == "210 (200)" and cells[3] == "0.61 (0.6)", cells  # both of seed 3
    # without --perturb every run starts from the same guess: the engine's median run
    (row,) = [ln for ln in baseline_table([(eng, base, None)]).splitlines() if ln.startswith("| T")]
    assert [c.strip() for c in row.split("|")[1:-1]][2] == "210 (100)"


def test_a_tasks_list_of_no_names_says_so(capsys):
    """`--tasks ,` had said "no paper tasks bundled"."""
    from bench.paper import main

    assert main(["--tasks", " , "]) == 2
    assert "--tasks ' , ' names no task" in capsys.readouterr().err

"""A small scenario solved in the test suite: convergence, checks, progress, cancel."""

import json
import os

import numpy as np
import pytest

from worker.planning import solve_scenario
from worker.planning.checks import check_result
from worker.planning.library import load_scenario
from worker.planning.result import PlanResult


@pytest.fixture(scope="module")
def small():
    seen = []

    def on_iteration(info, snapshot):
        seen.append((info, snapshot))

    result = solve_scenario(load_scenario("disk_push_small"), on_iteration)
    return result, seen


def test_converges_and_passes_checks(small):
    r, _ = small
    assert r.report.success and r.report.status == "Solve_Succeeded"
    assert r.checks.passed
    assert r.report.max_constraint_violation < 1e-5
    assert [s.name for s in r.report.stages] == ["soft_0", "calibrated"]
    assert all(s.success for s in r.report.stages)
    assert r.report.n_variables > 0 and r.report.nnz_jacobian > r.report.n_constraints


def test_pushes_the_disk_to_the_goal(small):
    r, _ = small
    o = np.array(r.body("O").q)
    assert o[-1, 0] == pytest.approx(0.05, abs=1e-6)
    assert np.abs(np.array(r.body("O").v)[-1]).max() < 1e-6
    assert max(r.contact("H0-O").normal) > 0.01  # the finger pushed (rolling needs ~0.03 N)


def test_result_round_trips_and_checks_are_recomputable(small, tmp_path):
    r, _ = small
    path = tmp_path / "r.json"
    path.write_text(r.model_dump_json())
    back = PlanResult.model_validate_json(path.read_text())
    again = check_result(back.scenario, back.trajectory)
    assert again.passed and [c.value for c in again.items] == [c.value for c in r.checks.items]


def test_report_names_the_software_the_plan_depends_on(small):
    import importlib.metadata
    import platform

    import casadi as ca

    from worker.planning.blas import use_native_blas

    sw = small[0].report.software
    assert sw == {
        "ecplan": importlib.metadata.version("ecplan"),
        "casadi": ca.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "blas": use_native_blas(),  # "casadi" unless ECPLAN_NATIVE_BLAS=1
        "blas_threads": "1",  # worker.planning sets it, as the CLI and the workers do
    }
    assert sw["blas"].startswith(("casadi", "scipy-openblas32"))


def test_checks_fail_on_a_tampered_trajectory(small):
    r, _ = small
    bad = json.loads(r.trajectory.model_dump_json())
    contact = next(c for c in bad["contacts"] if c["name"] == "O-floor")
    contact["normal"] = [f * 1.5 for f in contact["normal"]]  # break the spring law / dynamics
    from worker.planning.result import Trajectory

    checks = check_result(r.scenario, Trajectory.model_validate(bad))
    failed = {c.name for c in checks.items if not c.passed}
    assert {"spring_law_eq2", "dynamics_residual_eq6"} <= failed and not checks.passed


def test_checks_fail_on_a_trajectory_holding_nan(small):
    """The checks take maxima, and max(0.0, nan) is 0.0: a NaN passed every one of them."""
    r, _ = small
    bad = r.trajectory.model_copy(deep=True)
    bad.bodies[0].q[10][0] = float("nan")
    checks = check_result(r.scenario, bad)
    failed = [c for c in checks.items if not c.passed]
    assert [c.name for c in failed] == ["trajectory_finite"] and failed[0].value == 1
    assert not checks.passed
    assert check_result(r.scenario, r.trajectory).items[0].name == "trajectory_finite"


def test_penetration_is_checked_where_no_contact_models_the_pair(small):
    """The penalty checks looked at modelled contacts only: with contacts.pairs leaving out
    O-floor, a disk that sank through the floor passed."""
    r, _ = small
    pairs = {"contacts.pairs": [{"a": "H0", "b": "O"}], "objects.0.rest_on": []}
    sc = load_scenario("disk_push_small", pairs)  # (rest_on needs the floor's contact)
    traj = r.trajectory.model_copy(deep=True)
    traj.contacts = [c for c in traj.contacts if c.name == "H0-O"]
    # (the floor's forces are left out of the dynamics now: only penetration is looked at)
    pen = {c.name: c for c in check_result(sc, traj).items}["penetration"]
    assert pen.passed  # the plan itself rests on the floor within the spring's calibration
    traj.bodies[0].q[10][1] -= 0.03  # O 3 cm into the floor at one knot
    pen = {c.name: c for c in check_result(sc, traj).items}["penetration"]
    assert not pen.passed and pen.value == pytest.approx(0.05 - (r.body("O").q[10][1] - 0.03))


def test_objects_passing_through_each_other_fail_the_checks():
    """Neither model has object-object contact: a disk that drifts through another (no
    gravity, no edges) was a plan that passed every check."""
    sc = {
        "name": "drift_two",
        "world": {"gravity": [0, 0]},
        "objects": [
            {"name": "O", "radius": 0.05, "mass": 0.2, "velocity": {"vx": 1.0}},
            {"name": "Q", "radius": 0.05, "mass": 0.2, "pose": {"x": 0.15, "y": 0.0}},
        ],
        "contact_model": {"type": "time_stepping"},
        "horizon": {"T": 0.2, "N": 10},
        "task": {"object": "O", "terminal": {"zero_velocity": False}},
    }
    res = solve_scenario(sc)
    assert res.report.success  # IPOPT's plan of the model: O drifts on, through Q
    items = {c.name: c for c in res.checks.items}
    assert not items["penetration"].passed and items["penetration"].value == pytest.approx(0.09)
    assert not items["penetration_between_knots"].passed
    assert "O-Q" in items["penetration_between_knots"].where and not res.checks.passed


def test_a_free_object_may_drift_beyond_the_scenes_box_and_faster_than_the_sanity_speed():
    """The objects' sanity box (what the scenario mentions, 5 sizes around) and speed bound
    (5 m/s) made a free disk drifting at 1 m/s for 1 s, or one thrown at 6 m/s, infeasible."""
    sc = {
        "name": "drift",
        "world": {"gravity": [0, 0]},
        "objects": [{"name": "O", "radius": 0.05, "mass": 0.2, "velocity": {"vx": 1.0}}],
        "contact_model": {"type": "time_stepping"},
        "horizon": {"T": 1.0, "N": 10},
        "task": {"object": "O", "terminal": {"zero_velocity": False}},
    }
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed, res.report.message
    assert res.body("O").q[-1][0] == pytest.approx(1.0)
    sc["objects"][0]["velocity"]["vx"], sc["horizon"]["T"] = 6.0, 0.02
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed, res.report.message


def test_a_result_whose_trajectory_does_not_fit_its_scenario_is_refused(small):
    from pydantic import ValidationError

    r, _ = small
    data = json.loads(r.model_dump_json())
    data["scenario"]["horizon"]["T"] = 4.0  # the trajectory ends at 2 s
    data["trajectory"]["contacts"][0]["name"] = "zzz"
    data["trajectory"]["bodies"][1]["q"][3] = [1.0]
    del data["trajectory"]["contacts"][1]["normal"][:3]
    with pytest.raises(ValidationError) as exc:
        PlanResult.model_validate_json(json.dumps(data))
    text = str(exc.value)
    assert "trajectory.t must rise from 0 to horizon.T = 4 (got 0 ... 2)" in text
    assert "trajectory.bodies[1].q (H0) must be 21 rows of 2 (x, y)" in text
    assert "trajectory.contacts are ['zzz', 'O-floor']; the scenario's contacts are" in text
    assert "trajectory.contacts[1].normal (O-floor) must hold 20 values" in text


@pytest.mark.parametrize(
    ("body", "k", "j", "delta", "check"),
    [
        ("H0", -1, 1, 5.0, "workspace_and_actuator_bounds"),  # a finger out of its box
        ("H0", 0, 0, 1e-3, "initial_state"),  # a finger not where it starts
        ("O", 0, 2, 1e-3, "initial_state"),  # the object turned at t = 0
    ],
)
def test_checks_see_bounds_and_initial_state(small, body, k, j, delta, check):
    r, _ = small
    bad = r.trajectory.model_copy(deep=True)
    b = next(b for b in bad.bodies if b.name == body)
    b.q[k][j] += delta
    items = {c.name: c for c in check_result(r.scenario, bad).items}
    assert r.checks.passed and not items[check].passed
    assert items[check].value >= delta * 0.99 or check == "workspace_and_actuator_bounds"


def test_progress_callback_gets_iterations_and_snapshots(small):
    r, seen = small
    assert len(seen) >= r.report.iterations
    infos = [i for i, _ in seen]
    assert {i.stage for i in infos} == {0, 1}
    assert all(np.isfinite(i.inf_pr) and np.isfinite(i.mu) for i in infos)
    snaps = [s for _, s in seen if s is not None]
    assert snaps and len(snaps[0].t) == 21 and snaps[0].bodies[0].name == "O"


def test_callback_returning_true_stops_the_solve():
    calls = []

    def stop_at_5(info, _snapshot):
        calls.append(info.iteration)
        return info.iteration >= 5

    r = solve_scenario(load_scenario("disk_push_small"), stop_at_5)
    assert r.report.status == "User_Requested_Stop" and not r.report.success
    assert len(calls) <= 8


def test_a_world_without_gravity_is_planned_and_checked():
    """Forces are scaled by m |g|: without gravity by m · 9.81 (it divided by zero). (rest_on
    is refused there: nothing presses the disk onto the floor; test_guess)"""
    zero_g = {"world.gravity": [0.0, 0.0], "horizon.N": 10, "objects.0.rest_on": []}
    sc = load_scenario("disk_push_small", zero_g)
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed, res.report.message
    assert all(np.isfinite(c.value) for c in res.checks.items)
    # nothing pulls the disk onto the floor: it rests where it was put
    assert res.body("O").q[0][1] == sc.objects[0].pose.y


def test_solve_scenario_takes_a_dict_or_a_name_and_validates_a_changed_scenario():
    from worker.planning.library import scenario_dict
    from worker.planning.scenario import ScenarioError

    data = scenario_dict("disk_push_small")
    data["horizon"]["N"] = 10
    assert solve_scenario(data).report.success
    assert solve_scenario("disk_push_small").scenario.horizon.N == 20
    sc = load_scenario("disk_push_small")
    sc.horizon.N = 1  # pydantic does not validate assignments
    with pytest.raises(ScenarioError, match=r"horizon\.N must be in \[2, 2000\]"):
        solve_scenario(sc)
    with pytest.raises(TypeError, match="not int"):
        solve_scenario(42)


def test_bodies_and_contacts_are_looked_up_by_name_and_a_wrong_one_is_named(small):
    r, _ = small
    assert r.body("O").name == "O" and r.contact("H0-O").name == "H0-O"
    with pytest.raises(KeyError, match="no body 'Q': O, H0"):
        r.body("Q")
    with pytest.raises(KeyError, match="no contact 'O-H0': H0-O, O-floor"):
        r.contact("O-H0")


def test_a_plan_is_sampled_at_any_time_not_indexed_by_knot(small):
    r, _ = small
    t, q, v = r.trajectory.t, r.body("O").q, r.body("H0").v
    assert r.sample("O", t[3]) == q[3] and r.sample("H0", t[-1], "v") == v[-1]
    mid = 0.25 * t[3] + 0.75 * t[4]
    between = [0.25 * a + 0.75 * b for a, b in zip(q[3], q[4], strict=True)]
    assert r.sample("O", mid) == pytest.approx(between)
    assert r.sample("O", np.array([t[0], mid])) == [q[0], r.sample("O", mid)]  # numpy times too
    normal = r.contact("H0-O").normal
    assert r.sample_contact("H0-O", [t[0], mid, t[4], t[-1]]) == [
        normal[0],
        normal[3],
        normal[4],
        normal[-1],
    ]  # constant over an interval, a knot starts its own, t_N ends the last
    with pytest.raises(ValueError, match=r"t = 2.5 lies outside the plan's horizon \[0.0, 2.0\]"):
        r.sample("O", 2.5)


def test_sampling_refuses_what_is_not_a_time_or_a_quantity(small):
    r, _ = small
    one = r.sample("O", 1.0)
    assert r.sample("O", np.array(1.0)) == one and r.sample("O", np.float32(1.0)) == one
    with pytest.raises(TypeError, match="t must be a time or a sequence of times, got '1'"):
        r.sample("O", "1")  # had been iterated as the times '1'
    with pytest.raises(TypeError, match="sequence of times"):
        r.sample("O", [1.0, "x"])
    with pytest.raises(ValueError, match="what must be 'q' or 'v', got 'u'"):
        r.sample("H0", 1.0, what="u")
    with pytest.raises(ValueError, match="what must be one of normal, tangential, gap"):
        r.sample_contact("H0-O", 1.0, "mu")


def test_a_result_written_with_null_for_nan_still_loads(small):
    """Before results wrote NaN as "NaN" they wrote null, which no float field reads."""
    r, _ = small
    data = json.loads(r.model_dump_json())
    data["report"]["objective"] = None
    data["report"]["stages"][0]["objective"] = None
    data["trajectory"]["contacts"][0]["normal"][2] = None
    data["trajectory"]["bodies"][0]["q"][1][0] = None
    old = PlanResult.model_validate_json(json.dumps(data))
    assert np.isnan(old.report.objective) and np.isnan(old.report.stages[0].objective)
    assert np.isnan(old.trajectory.contacts[0].normal[2])
    assert np.isnan(old.trajectory.bodies[0].q[1][0])
    assert old.report.complementarity_residual is None  # null where null is a value


def test_a_result_whose_scenario_starts_bodies_inside_one_another_still_loads(small):
    """The start-overlap rule (thirty-eighth session) refuses such a scenario as submitted;
    a result solved before the rule existed is a record, and loads and re-checks."""
    from worker.planning.guess import settle
    from worker.planning.scenario import ScenarioError, parse_scenario

    r, _ = small
    data = json.loads(r.model_dump_json())
    o = data["scenario"]["objects"][0]["pose"]
    data["scenario"]["manipulators"][0]["position"] = [o["x"], o["y"]]  # at the disk's centre
    old = PlanResult.model_validate_json(json.dumps(data))
    assert old.scenario.manipulators[0].position == (o["x"], o["y"])
    assert check_result(old.scenario, old.trajectory).items
    with pytest.raises(ScenarioError, match=r"manipulators\[0\].position puts H0 .* inside"):
        settle(parse_scenario(data["scenario"]))  # the disk rests on the floor: once placed


def test_what_on_iteration_raises_stops_the_solve_and_is_raised():
    """It had been swallowed by CasADi's callback (IPOPT stopped, stderr flooded with the
    iterate, and the result said User_Requested_Stop)."""
    calls = []

    def on_iteration(info, snapshot):
        calls.append(info.iteration)
        if len(calls) == 3:
            raise LookupError("from the callback")

    with pytest.raises(LookupError, match="from the callback"):
        solve_scenario("disk_push_small", on_iteration)
    assert len(calls) == 3
    with pytest.raises(TypeError, match="on_iteration must be callable"):
        solve_scenario("disk_push_small", on_iteration=5)


def test_ctrl_c_stops_a_library_solve_and_raises_keyboard_interrupt():
    """In a process of its own, Python's SIGINT handler as in a script or a notebook."""
    import signal
    import subprocess
    import sys

    code = (
        "import os, signal\n"
        "from worker.planning import solve_scenario\n"
        "seen = []\n"
        "def on_iteration(info, snapshot):\n"
        "    seen.append(info.iteration)\n"
        "    if len(seen) == 5:\n"
        "        os.kill(os.getpid(), signal.SIGINT)\n"
        "try:\n"
        "    solve_scenario('disk_push_small', on_iteration)\n"
        "except KeyboardInterrupt as exc:\n"
        "    print('interrupted after', len(seen), exc)\n"
        "print('handler restored', signal.getsignal(signal.SIGINT) is signal.default_int_handler)\n"
    )
    p = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        # SIGINT as at a terminal: a shell's background job (CI may run as one) starts with
        # it ignored, and its children inherit that
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0].startswith("interrupted after ") and int(lines[0].split()[2]) <= 7
    assert "(SIGINT)" in lines[0] and lines[1] == "handler restored True"


def test_non_convergence_is_reported_not_raised():
    sc = load_scenario("disk_push_small", {"solver.max_iter": 3})
    r = solve_scenario(sc)
    assert not r.report.success
    assert r.report.status == "Maximum_Iterations_Exceeded"


def test_a_final_stage_at_the_acceptable_level_is_run_once_more_and_still_reported():
    # IPOPT stops at its first acceptable iterate: never the tolerance it was asked for
    sc = load_scenario(
        "disk_push_small",
        {"solver.tol": 1e-12, "solver.ipopt": {"acceptable_iter": 1, "acceptable_tol": 1e-1}},
    )
    r = solve_scenario(sc)
    names = [s.name for s in r.report.stages]
    assert names[-2:] == ["calibrated", "calibrated/again"]  # once more, not more
    assert [s.status for s in r.report.stages[-2:]] == ["Solved_To_Acceptable_Level"] * 2
    assert r.report.stages[-1].iterations >= 1  # it ran, from the first run's point
    assert not r.report.success and r.report.status == "Solved_To_Acceptable_Level"


@pytest.mark.parametrize(
    ("scenario", "overrides", "expected"),
    [
        ("disk_push_small", {}, 1e-5),  # the penalty model's default
        ("disk_push_small", {"solver.refine_mu_init": 1e-3}, 1e-3),
        ("capsule_slide_small", {}, 1e-3),  # the time-stepping model's default
    ],
)
def test_fine_grid_starts_from_the_refinement_barrier(monkeypatch, scenario, overrides, expected):
    """After a grid refinement the fine grid's first stage gets IPOPT's mu_init from
    ``solver.refine_mu_init`` or, unset, from the contact model; the other stages keep theirs."""
    import casadi as ca

    from worker.planning import solve

    seen: list[dict] = []
    real = ca.nlpsol

    def recording(name, plugin, nlp, opts):
        seen.append(dict(opts["ipopt"]))
        return real(name, plugin, nlp, opts)

    monkeypatch.setattr(solve.ca, "nlpsol", recording)
    sc = load_scenario(scenario, {"solver.refine_from_N": 10, "horizon.N": 20, **overrides})
    planner = solve.Planner(sc)
    planner.solver(None, "refined")
    planner.solver(None, "warm")
    assert seen[0]["mu_init"] == expected and seen[0]["mu_strategy"] == "monotone"
    assert seen[1]["mu_init"] == 1e-4


def _ipopt_options(monkeypatch):
    """A function (planner, mode) -> the IPOPT options that ``planner.solver(None, mode)``
    hands to nlpsol (which still builds the solver)."""
    import casadi as ca

    from worker.planning import solve

    seen: list[dict] = []
    real = ca.nlpsol

    def recording(name, plugin, nlp, opts):
        seen.append(dict(opts["ipopt"]))
        return real(name, plugin, nlp, opts)

    monkeypatch.setattr(solve.ca, "nlpsol", recording)

    def options(planner, mode: str) -> dict:
        planner.solver(None, mode)
        return seen[-1]

    return options


def test_stage_ipopt_options_reach_their_stages_only(monkeypatch):
    """``solver.cold_ipopt`` is applied to the cold first stage after ``solver.ipopt``, and
    ``solver.warm_ipopt`` to the warm stages after ecplan's own barrier options; the other
    stages keep ``solver.ipopt`` and ecplan's own options."""
    from worker.planning import solve

    options = _ipopt_options(monkeypatch)
    sc = load_scenario(
        "disk_push_small",
        {
            "solver.ipopt": {"bound_push": 0.05, "max_soc": 2},
            "solver.cold_ipopt": {"bound_push": 1e-3, "bound_frac": 1e-3},
            "solver.warm_ipopt": {"mu_strategy": "adaptive", "max_soc": 3},
        },
    )
    planner = solve.Planner(sc)
    seen = {mode: options(planner, mode) for mode in ("cold", "warm", "refined")}
    assert seen["cold"]["bound_push"] == 1e-3 and seen["cold"]["bound_frac"] == 1e-3
    assert seen["cold"]["max_soc"] == 2
    assert seen["warm"]["bound_push"] == 0.05 and "bound_frac" not in seen["warm"]
    assert seen["refined"]["bound_push"] == 0.05 and seen["refined"]["bound_frac"] == 1e-6
    assert seen["warm"]["mu_strategy"] == "adaptive" and seen["warm"]["max_soc"] == 3
    assert seen["warm"]["mu_init"] == 1e-4  # ecplan's warm start, not overridden
    for mode in ("cold", "refined"):
        assert seen[mode]["max_soc"] == 2
    assert (
        seen["cold"]["mu_strategy"] == "adaptive" and seen["refined"]["mu_strategy"] == "monotone"
    )


def test_fine_warm_ipopt_reaches_a_refined_grids_warm_stages_only(monkeypatch):
    """``solver.fine_warm_ipopt`` is applied after ``solver.warm_ipopt`` to the warm stages of
    a grid that refines a coarser one, and to no other stage: not the coarse grid's warm
    stages, not the fine grid's first (refined) stage, not a cold one."""
    from worker.planning import solve

    options = _ipopt_options(monkeypatch)
    overrides = {
        "horizon.N": 20,
        "solver.warm_ipopt": {"mu_init": 1e-5, "max_soc": 3},
        "solver.fine_warm_ipopt": {"mu_init": 1e-7},
    }
    fine = solve.Planner(
        load_scenario("disk_push_small", {**overrides, "solver.refine_from_N": 10})
    )
    coarse = solve.Planner(load_scenario("disk_push_small", {**overrides, "horizon.N": 10}))
    seen = {
        f"{name}/{mode}": options(planner, mode)
        for name, planner in (("fine", fine), ("coarse", coarse))
        for mode in ("cold", "warm", "refined")
    }
    assert seen["fine/warm"]["mu_init"] == 1e-7 and seen["fine/warm"]["max_soc"] == 3
    assert seen["coarse/warm"]["mu_init"] == 1e-5 and seen["coarse/warm"]["max_soc"] == 3
    assert seen["fine/refined"]["mu_init"] != 1e-7 and "max_soc" not in seen["fine/refined"]
    assert seen["fine/cold"] == seen["coarse/cold"]


@pytest.mark.parametrize("reg", ["zero_first", "carry"])
def test_the_callbacks_last_iterate_is_the_solution(reg):
    """The iteration callback reads IPOPT's iterate from CasADi's buffers (without the free
    variable of "carry"): its last snapshot is the plan the result decodes, bit for bit."""
    snaps = []
    sc = load_scenario(
        "disk_push_small", {"solver": {"iterate_every": 1, "hessian_regularization": reg}}
    )
    r = solve_scenario(sc, lambda _info, snapshot: snaps.append(snapshot))
    assert r.report.success and len(snaps) == r.report.iterations + len(r.report.stages)
    last, final = snaps[-1], r.trajectory
    assert np.array_equal(np.array(last.bodies[0].q), np.array(final.bodies[0].q))
    assert np.array_equal(np.array(last.contacts[0].normal), np.array(final.contacts[0].normal))


@pytest.fixture(scope="module")
def three_guesses():
    seen = []
    sc = load_scenario("disk_push_small", {"solver.guesses": 3})
    result = solve_scenario(sc, lambda info, _snapshot: seen.append(info.guess))
    return result, seen


def test_best_of_guesses_returns_the_lowest_converged_objective(three_guesses, small):
    r, seen = three_guesses
    rep = r.report
    assert [o.index for o in rep.guesses] == [0, 1, 2] and set(seen) == {0, 1, 2}
    ok = [o for o in rep.guesses if o.success and o.checks_passed]
    assert ok, rep.guesses
    best = min(ok, key=lambda o: o.objective)
    assert rep.chosen_guess == best.index and rep.objective == best.objective
    assert rep.success and r.checks.passed and rep.iterations == best.iterations
    assert f"guess {best.index} of 3" in rep.message
    assert rep.wall_time_s >= sum(o.wall_time_s for o in rep.guesses)
    # guess 0 is the scenario's own: the plain solve's path
    plain = small[0].report
    assert rep.guesses[0].iterations == plain.iterations
    assert rep.guesses[0].objective == pytest.approx(plain.objective, rel=1e-9)
    # the others start elsewhere (round-off-sized perturbations change the path)
    assert len({(o.iterations, o.objective) for o in rep.guesses}) > 1
    assert not plain.guesses and plain.chosen_guess == 0  # one guess: no list


def test_perturbed_guesses_are_seeded_and_small():
    from worker.planning.solve import Planner

    sc = load_scenario("disk_push_small", {"solver.guess_perturbation": 1e-3})
    planner = Planner(sc)
    p = planner.tr.stage_params()[0][1]
    v0 = planner.tr.initial_guess(p)
    assert np.array_equal(planner.initial_guess(p, 0), v0)
    v1, v1b, v2 = (planner.initial_guess(p, k) for k in (1, 1, 2))
    assert np.array_equal(v1, v1b) and not np.array_equal(v1, v2)
    rel = np.abs(v1 - v0) / np.maximum(np.abs(v0), 1e-300)
    assert 0 < rel.max() < 1e-2 and np.median(rel[v0 != 0]) > 1e-5


def test_best_guess_ranks_checked_then_converged_then_violation():
    from worker.planning.result import GuessOutcome
    from worker.planning.solve import best_guess

    def o(i, success, checks, obj, viol):
        return GuessOutcome(
            index=i,
            success=success,
            status="Solve_Succeeded" if success else "Maximum_Iterations_Exceeded",
            checks_passed=checks,
            objective=obj,
            max_constraint_violation=viol,
            iterations=10,
            wall_time_s=1.0,
        )

    # a lower objective with a failed check, or unconverged, never wins over a checked plan
    assert (
        best_guess(
            [o(0, True, False, 0.1, 0), o(1, False, False, 0.0, 1), o(2, True, True, 0.5, 0)]
        )
        == 2
    )
    assert (
        best_guess([o(0, True, True, 0.3, 0), o(1, True, True, 0.2, 0), o(2, True, True, 0.2, 0)])
        == 1
    )
    assert best_guess([o(0, False, False, 0.1, 1e-2), o(1, False, True, 0.5, 1e-4)]) == 1
    assert best_guess([o(0, False, False, 0.1, 1e-2), o(1, True, False, 0.9, 1e-6)]) == 1


def test_a_stop_during_a_later_guess_returns_the_best_plan_before_it():
    def stop_in_guess_1(info, _snapshot):
        return info.guess == 1 and info.iteration >= 3

    sc = load_scenario("disk_push_small", {"solver.guesses": 3})
    r = solve_scenario(sc, stop_in_guess_1)
    rep = r.report
    assert [o.index for o in rep.guesses] == [0, 1]  # the loop ended
    assert rep.guesses[0].success and rep.guesses[1].status == "User_Requested_Stop"
    assert rep.chosen_guess == 0 and rep.success and rep.status == "Solve_Succeeded"
    assert rep.objective == rep.guesses[0].objective and r.checks.passed
    assert "stopped during guess 1" in rep.message
    # of the 2 solved, not "of 2" as if two had been asked for
    assert "guess 0 of the 2 solved of 3 (numbered from 0)" in rep.message


def test_guesses_in_processes_give_the_plans_of_guesses_in_turn():
    """processes = 2: two guesses at a time, each in a spawned process; the same outcomes,
    choice and plan as one after the other here, every guess's progress relayed."""
    sc = load_scenario("disk_push_small", {"solver.guesses": 3})
    seen: set[int] = set()
    par = solve_scenario(sc, lambda info, _snapshot: seen.add(info.guess), processes=2)
    seq = solve_scenario(sc)

    def key(r):
        return [(o.index, o.status, o.objective, o.iterations) for o in r.report.guesses]

    assert key(par) == key(seq) and len(key(par)) == 3
    assert par.report.chosen_guess == seq.report.chosen_guess
    assert par.trajectory.model_dump() == seq.trajectory.model_dump()
    assert par.report.success and par.checks.passed and seen == {0, 1, 2}


def test_a_stop_stops_every_guess_running_in_a_process():
    sc = load_scenario("disk_push_small", {"solver.guesses": 4})
    r = solve_scenario(sc, lambda info, _snapshot: info.iteration >= 3, processes=2)
    rep = r.report
    assert [o.index for o in rep.guesses] == [0, 1]  # none started after the stop
    assert [o.status for o in rep.guesses] == ["User_Requested_Stop"] * 2
    assert rep.status == "User_Requested_Stop" and "stopped during guess 0 and 1" in rep.message


def test_a_stop_during_the_first_guess_returns_the_stopped_solve():
    sc = load_scenario("disk_push_small", {"solver.guesses": 3})
    r = solve_scenario(sc, lambda info, _snapshot: info.iteration >= 3)
    rep = r.report
    assert [o.index for o in rep.guesses] == [0] and rep.chosen_guess == 0
    assert rep.status == "User_Requested_Stop" and not rep.success


def test_guesses_on_a_refined_grid_reuse_the_coarse_planner(monkeypatch):
    from worker.planning import solve

    built = []
    real_init = solve.Planner.__init__

    def counting(self, scenario):
        built.append(scenario.horizon.N)
        real_init(self, scenario)

    monkeypatch.setattr(solve.Planner, "__init__", counting)
    sc = load_scenario("disk_push_small", {"solver.refine_from_N": 10, "solver.guesses": 2})
    r = solve_scenario(sc)
    assert built == [20, 10]  # the coarse grid's planner once, for both guesses
    assert len(r.report.guesses) == 2 and all(o.success for o in r.report.guesses)
    assert r.report.stages[0].name.startswith("coarse_N10/")


def _beside_a_heavy_disk(ratio: float) -> dict:
    """disk_push_small with a second disk, ``ratio`` times the task disk's mass, resting on
    the floor out of the finger's way."""
    sc = json.loads(json.dumps(load_scenario("disk_push_small").model_dump(mode="json")))
    sc["name"] = "push_beside_heavy"
    light = sc["objects"][0]
    sc["objects"].append(
        {**light, "name": "B", "mass": ratio * light["mass"], "pose": {"x": 0.2, "y": 0.05}}
    )
    sc["contacts"]["pairs"] = [
        {"a": "H0", "b": "O"},
        {"a": "O", "b": "floor"},
        {"a": "B", "b": "floor"},
    ]
    return sc


def test_a_resting_object_starts_each_soft_stage_at_rest_under_that_stages_spring():
    """A 4 kg disk beside the 0.2 kg task disk: it started the soft stage at the calibrated
    spring's rest, 11 mm above the soft spring's, oscillated undamped and the soft stage
    was infeasible (Infeasible_Problem_Detected)."""
    from worker.planning.guess import equilibrium_height
    from worker.planning.scenario import PenaltyParams, Scenario
    from worker.planning.solve import Planner

    sc = Scenario.model_validate(_beside_a_heavy_disk(20.0))
    planner = Planner(sc)
    tr = planner.tr
    (soft, p_soft), (_, p_cal) = tr.stage_params()
    b = next(b for b in tr.system.bodies if b.name == "B")
    o = next(b for b in tr.system.bodies if b.name == "O")
    iy, oy = b.q_offset + 1, o.q_offset + 1
    lo, hi = tr.stage_bounds(soft, p_soft, tr.lbx, solved=False)
    y_soft = equilibrium_height(
        planner.scenario,
        planner.scenario.objects[1],
        PenaltyParams(**sc.contact_model.homotopy[0].model_dump()),
    )
    assert lo[iy] == hi[iy] == pytest.approx(y_soft / tr.x_scale[iy], rel=1e-12)
    assert y_soft < tr.system.x_initial()[iy] - 0.01  # the soft spring's rest is deeper
    assert lo[oy] == tr.lbx[oy]  # the task object keeps the scenario's start
    cal_lo, cal_hi = tr.stage_bounds("calibrated", p_cal, tr.lbx, solved=True)
    assert cal_lo is tr.lbx and cal_hi is tr.ubx

    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed, res.report.message
    y = np.array(res.body("B").q)[:, 1]
    assert np.ptp(y) < 1e-4  # at rest throughout


def test_a_solve_ipopt_could_not_start_reports_the_violation_of_its_start():
    """IPOPT ends at once (no linear solver loads) and returns the start with g = 0,
    unevaluated: the report had said 0 constraint violation for a guess far from feasible."""
    sc = load_scenario(
        "disk_push_small",
        {"solver.linear_solver": "ma27", "solver.ipopt": {"hsllib": "/nonexistent/libhsl.so"}},
    )
    r = solve_scenario(sc)
    assert r.report.status == "Invalid_Option" and not r.report.success
    assert r.report.max_constraint_violation > 1.0
    assert max(g.max_violation for g in r.report.constraint_groups) > 1.0


def test_a_resting_object_without_a_rest_under_a_soft_spring_keeps_its_start_there():
    """A second disk resting on the floor and a ledge 2 mm up: at rest under the
    calibrated spring on both, but under this soft one the ledge bears nothing. The soft
    stage's rest height had raised ValueError mid-solve (a traceback, a failed job)."""
    sc = _beside_a_heavy_disk(1.0)
    sc["environment"]["segments"].append({"name": "ledge", "a": [0.27, 0.002], "b": [0.35, 0.002]})
    sc["objects"][1].update(rest_on=["floor", "ledge"], pose={"x": 0.25, "y": 0.05})
    sc["contacts"]["pairs"].append({"a": "B", "b": "ledge"})
    sc["contact_model"]["homotopy"] = [
        {"f_N0": 0.5, "f_hat": 4.0, "g_hat": -0.004, "c1": 100.0, "c2": -0.03, "c3": 0.05}
    ]
    res = solve_scenario(sc)  # raises no more
    assert [s.name for s in res.report.stages] == ["soft_0", "calibrated"]


def test_the_library_solves_with_one_blas_thread_as_the_cli_and_the_workers():
    """A notebook's solve_scenario had run MUMPS on a threaded BLAS, the CLI and the service
    on one thread: another homotopy path (628 against 582 iterations) for the same scenario."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    code = "import worker.planning, os; print(os.environ['OPENBLAS_NUM_THREADS'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "1", out.stderr


def test_a_finger_far_from_the_object_is_guessed_within_its_bounds_and_holding_still_solves():
    """The finger's guess reached the object in 15 % of T whatever its bounds (0.2 m in
    0.075 s with 1 m/s and 5 m/s² allowed): the clipped start was inconsistent, and holding
    a resting disk still ended Infeasible_Problem_Detected after 1253 iterations."""
    from worker.planning.guess import finger_path_guess, object_path_guess, settle

    hold = {
        "objects.0.pose.x": 0.0,
        "manipulators.0.position": [-0.2, 0.2],
        "task.terminal.x": 0.0,
        "horizon.T": 0.5,
        "horizon.N": 20,
    }
    sc = settle(load_scenario("disk_push_small", hold))
    t = np.linspace(0.0, sc.horizon.T, 201)
    finger, obj = sc.manipulators[0], sc.task_object()
    path = finger_path_guess(sc, finger, object_path_guess(sc, obj, t), obj, t)
    v = np.diff(path, axis=0) / np.diff(t)[:, None]
    a = np.diff(v, axis=0) / np.diff(t)[1:, None]
    assert np.abs(v).max() <= 1.01 * finger.max_velocity
    assert np.abs(a).max() <= 1.05 * finger.max_acceleration
    res = solve_scenario(load_scenario("disk_push_small", hold))
    assert res.report.success and res.checks.passed, res.report.status


def test_the_engines_own_solve_says_it_takes_a_validated_scenario():
    """A dict had failed deep inside: AttributeError: 'dict' object has no attribute ..."""
    from worker.planning.library import scenario_dict
    from worker.planning.solve import solve_scenario as engine_solve

    with pytest.raises(TypeError, match="worker.planning.solve_scenario validates a dict"):
        engine_solve(scenario_dict("disk_push_small"))


def test_a_failed_plan_names_a_force_at_its_bound_and_only_then(small):
    small, _ = small
    """The penalty model's forces are bounded by 100 m g: a plan pressing there is named
    (failed plans had sat at exactly 196.2 N with nothing saying why)."""
    from worker.planning.scenario import PENALTY_FORCE_LIMIT
    from worker.planning.solve import bound_note

    assert bound_note(small.scenario, small.trajectory) is None
    traj = small.trajectory.model_copy(deep=True)
    bound = PENALTY_FORCE_LIMIT * small.scenario.force_scale()
    traj.contacts[0].normal[3] = bound
    note = bound_note(small.scenario, traj)
    assert note is not None and note.startswith(
        f"contact {traj.contacts[0].name}'s normal force is at its bound at interval 3"
    )
    assert "the penalty model's safety limit, 100 m g" in note


def test_a_failed_plan_names_the_hand_bounds_it_presses_on():
    """A finger whose workspace ends before the disk it must push (x <= -0.07, the disk's
    left side at -0.05) ends infeasible; the message had said only that (and the floor's
    force at its bound), nothing pointing at the workspace."""
    r = solve_scenario(
        load_scenario("disk_push_small", {"manipulators.0.workspace.x": [-0.3, -0.07]})
    )
    assert not r.report.success
    assert "H0's x is at its workspace bound -0.07 at " in r.report.message
    assert "(manipulators[0].workspace.x)" in r.report.message
    ok = solve_scenario(load_scenario("disk_push_small"))
    assert ok.report.success and "workspace" not in ok.report.message


def test_rest_for_holds_the_object_at_rest_over_the_last_intervals():
    """task.terminal.rest_for 0.3 s at h = 0.1 s: the velocity is 0 at the last four knots
    (zero_velocity alone fixes only v(T)), the guess arrives by then, the check covers them."""
    sc = load_scenario("disk_push_small", {"task.terminal.rest_for": 0.3})
    assert sc.task.terminal.rest_intervals(sc.horizon.T, sc.horizon.N) == 3
    r = solve_scenario(sc)
    assert r.report.success and r.checks.passed, r.report.message
    v = np.asarray(r.body("O").v)
    assert np.abs(v[-4:]).max() == 0.0 and np.abs(v[-5]).max() > 1e-3
    item = next(c for c in r.checks.items if c.name == "terminal_velocity")
    assert item.detail == "object velocity over the last 3 intervals"
    # a refinement's coarser grid rests over the whole intervals within rest_for (none at
    # h = 0.4 s), where a rest over its last interval had frozen the object there
    assert sc.task.terminal.rest_intervals(2.0, 5) == 0
    res = solve_scenario(
        load_scenario("disk_push_small", {"task.terminal.rest_for": 0.3, "solver.refine_from_N": 5})
    )
    assert res.report.success and res.checks.passed, res.report.message


@pytest.mark.parametrize(
    ("over", "message"),
    [
        (
            {"task.terminal.rest_for": 0.3, "task.terminal.zero_velocity": False},
            "task.terminal.rest_for 0.3 needs task.terminal.zero_velocity true",
        ),
        (
            {"task.terminal.rest_for": 1.95},
            "task.terminal.rest_for 1.95 must be at most horizon.T - h = 1.9 s (the velocity at "
            "t = 0 is the object's initial one)",
        ),
        (
            {"task.terminal.rest_for": 0.05},
            "task.terminal.rest_for 0.05 is below one interval (h = 0.1 s): no knot but T's "
            "would rest, v(T) = 0 as zero_velocity alone; give at least h",
        ),
    ],
)
def test_rest_for_that_cannot_hold_is_refused(over, message):
    from worker.planning.scenario import ScenarioError

    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", over)
    assert [e["message"] for e in exc.value.errors] == [message]


def _toss(rest_for: float) -> dict:
    """A disk on the floor whose finger cannot reach above y = 0.06 must end at y = 0.12
    with zero velocity: a toss's apex meets v(T) = 0 (time stepping), a rest cannot."""
    return {
        "schema_version": 1,
        "name": "toss",
        "environment": {"segments": [{"name": "floor", "a": [-0.5, 0.0], "b": [0.5, 0.0]}]},
        "objects": [
            {"type": "disk", "name": "O", "radius": 0.05, "mass": 0.2, "pose": {"y": 0.05}}
        ],
        "manipulators": [
            {
                "type": "point_finger",
                "name": "H0",
                "position": [-0.1, 0.02],
                "workspace": {"x": [-0.3, 0.3], "y": [0.0, 0.06]},
                "max_velocity": 3.0,
                "max_acceleration": 30.0,
            }
        ],
        "contacts": {"default_mu": 1.0},
        "contact_model": {"type": "time_stepping"},
        "horizon": {"T": 1.0, "N": 40},
        "task": {"object": "O", "terminal": {"y": 0.12, "rest_for": rest_for}},
        "cost": [
            {"kind": "contact_force", "name": "impulses", "weight": 0.01},
            {"kind": "acceleration", "name": "accelerations", "weight": 0.01},
            {"kind": "friction_work", "name": "friction_work", "weight": 1.0},
        ],
    }


def test_a_toss_s_apex_meets_zero_velocity_but_not_rest_for():
    from worker.planning.scenario import parse_scenario

    apex = solve_scenario(parse_scenario(_toss(0.0)))
    assert apex.report.success and apex.checks.passed, apex.report.message
    q = np.asarray(apex.body("O").q)
    assert q[-1, 1] == pytest.approx(0.12) and np.asarray(apex.body("H0").q)[:, 1].max() <= 0.06
    held = solve_scenario(parse_scenario(_toss(0.1)))
    assert not held.report.success
    assert "H0's y is at its workspace bound 0.06" in held.report.message


def test_terminal_rest_on_ends_the_disk_at_the_springs_rest_height():
    """The penalty spring's rest height (46.5 mm for a 5 cm disk here) had been known only
    from a first run's result: task.terminal.rest_on computes it at task.terminal.x, as
    objects[].rest_on does for the start, and the plan ends there at rest."""
    from worker.planning.guess import settle

    sc = load_scenario("disk_push_small", {"task.terminal.rest_on": ["floor"]})
    settled = settle(sc)
    assert settled.task.terminal.y == pytest.approx(settled.objects[0].pose.y, abs=1e-12)
    assert 0.04 < settled.task.terminal.y < 0.05
    band = 0.1 * abs(sc.contact_model.g_hat)  # penalty.REST_BAND: a finger's residual push
    for rest_for in (0.0, 0.2):  # resting over the last intervals too (exact: max_iter)
        r = solve_scenario(
            sc.model_copy(
                update={
                    "task": sc.task.model_copy(
                        update={
                            "terminal": sc.task.terminal.model_copy(update={"rest_for": rest_for})
                        }
                    )
                }
            )
        )
        assert r.report.success and r.checks.passed, (rest_for, r.report.message)
        q = np.asarray(r.body("O").q)
        assert q[-1, 0] == pytest.approx(0.05, abs=1e-9)
        assert abs(q[-1, 1] - settled.task.terminal.y) <= band + 1e-9
        assert r.scenario.task.terminal.y == settled.task.terminal.y  # the result says it


def test_the_hand_bound_note_names_a_gripper_s_opening_and_turning_bounds():
    """A gripper's w at its opening_range and ψ̇ at max_angular_velocity are named like a
    finger's workspace; the start (given) is not."""
    from worker.planning.library import scenario_dict
    from worker.planning.result import BodyTrajectory, Trajectory
    from worker.planning.scenario import parse_scenario
    from worker.planning.solve import hand_bound_note

    sc = parse_scenario(scenario_dict("capsule_gripper"))
    m = sc.manipulators[0]
    q = np.tile([0.0, 0.2, 0.0, 0.05], (6, 1))
    v = np.zeros((6, 4))
    q[3, 3] = m.opening_range[1]
    v[4, 2] = m.max_angular_velocity
    v[0, 0] = m.max_velocity  # at the start: given
    body = BodyTrajectory(
        name=m.name,
        kind="parallel_gripper",
        coordinates=["x", "y", "psi", "w"],
        q=q.tolist(),
        v=v.tolist(),
    )
    traj = Trajectory(t=list(np.linspace(0.0, 1.0, 6)), bodies=[body], contacts=[])
    note = hand_bound_note(sc, traj)
    assert note is not None
    assert f"G's w is at its bound {m.opening_range[1]:g} at t = 0.6 s" in note
    assert "(manipulators[0].opening_range)" in note
    assert "G's vpsi is at its bound 3 rad/s at t = 0.8 s" in note
    assert "vx" not in note

"""Contact screening (solver.screen_distance): environment contacts apart throughout a coarse
plan leave the fine grid's NLP, only their gaps stay constrained, and the plan and its checks
are the full model's."""

import threading
import time

import casadi as ca
import numpy as np
import pytest

from worker.planning import solve_scenario
from worker.planning.library import load_scenario, scenario_dict
from worker.planning.scenario import ScenarioError, parse_scenario
from worker.planning.solve import Planner
from worker.planning.system import System
from worker.planning.timestepping import CV, TimeSteppingTranscription

WALL = ["O.0-wall", "O.1-wall"]


def _slide_with_wall(**solver) -> dict:
    """The sliding capsule (4.25 cm from x = 0) with a wall at x = 0.3 m it never reaches."""
    d = scenario_dict("capsule_slide_small")
    d["environment"]["segments"].append({"name": "wall", "a": [0.3, 0.0], "b": [0.3, 0.3]})
    d["contacts"]["pairs"].append({"a": "O", "b": "wall"})
    d["solver"].update(solver)
    return d


def test_system_moves_screened_contacts_out_and_keeps_the_order():
    sc = parse_scenario(_slide_with_wall())
    full = System.of(sc)
    names = [c.name for c in full.contacts]
    assert set(WALL) <= set(names)
    part = System.of(sc, WALL)
    assert [c.name for c in part.screened] == WALL
    assert [c.name for c in part.contacts] == [n for n in names if n not in WALL]
    assert [c.name for c in part.all_contacts] == names
    with pytest.raises(ValueError, match="only environment contacts"):
        System.of(sc, ["nothing"])


def test_screened_nlp_has_no_contact_variables_only_gap_rows():
    sc = parse_scenario(_slide_with_wall())
    full = TimeSteppingTranscription(System.of(sc))
    full.build()
    part = TimeSteppingTranscription(System.of(sc, WALL))
    part.build()
    N = sc.horizon.N
    assert full.n - part.n == len(WALL) * CV * N
    sizes = {g.name: g.rows.size for g in part.groups}
    assert sizes["gap_screened"] == len(WALL) * N  # no mid-step bound in this scenario
    assert "gap_screened" not in {g.name for g in full.groups}
    # the group's rows: the screened contacts' gaps / L at q_{k+1} (the plan's gaps, knots
    # 1..N), bounded below by 0
    grp = next(g for g in part.groups if g.name == "gap_screened")
    assert np.all(grp.lb == 0) and np.all(np.isinf(grp.ub))
    v = part.initial_guess(part.stage_params()[0][1])
    g = np.array(ca.Function("g", [part.V, part.P], [part.g])(v, part.stage_params()[0][1]))
    traj = part.decode(v, part.stage_params()[0][1])
    gaps = np.array([traj.contacts[[c.name for c in traj.contacts].index(n)].gap for n in WALL])
    L = part.system.scaling.length
    np.testing.assert_allclose(g.ravel()[grp.rows].reshape(N, -1).T, gaps / L, atol=1e-12)


def test_a_mid_step_bound_is_kept_for_screened_contacts():
    d = _slide_with_wall()
    d["contact_model"]["midstep_penetration"] = 0.001
    sc = parse_scenario(d)
    part = TimeSteppingTranscription(System.of(sc, WALL))
    part.build()
    grp = next(g for g in part.groups if g.name == "gap_screened")
    assert grp.rows.size == 2 * len(WALL) * sc.horizon.N
    assert np.isclose(grp.lb.min(), -0.001 / part.system.scaling.length)


def test_screening_needs_the_time_stepping_model_and_is_inert_without_a_coarser_grid():
    # it screens on a coarser grid's plan: without one (refine_from_N at or above N, as in
    # the tests that take A.2 at a few steps) there is nothing to screen on, as with the
    # other refinement options
    sc = parse_scenario(_slide_with_wall(screen_distance=0.05))
    assert sc.solver.screen_distance == 0.05 and not sc.solver.coarser_grids(sc.horizon.N)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(_slide_with_wall(screen_distance=-1, refine_from_N=20))
    assert any(e["path"] == "solver.screen_distance" for e in exc.value.errors)
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", {"solver": {"screen_distance": 0.05}})
    assert any(
        "solver.screen_distance needs contact_model.type 'time_stepping'" in e["message"]
        for e in exc.value.errors
    )


@pytest.fixture(scope="module")
def screened_and_full():
    sc = parse_scenario(_slide_with_wall(refine_from_N=20, screen_distance=0.05))
    full_sc = sc.model_copy(
        update={"solver": sc.solver.model_copy(update={"screen_distance": None})}
    )
    return solve_scenario(sc), solve_scenario(full_sc)


def test_screened_solve_converges_to_the_full_models_plan(screened_and_full):
    res, full = screened_and_full
    r = res.report
    assert r.success and res.checks.passed, r.message
    assert r.screened_contacts == WALL
    assert full.report.screened_contacts == []
    assert r.n_variables == full.report.n_variables - len(WALL) * CV * res.scenario.horizon.N
    # every contact is in the plan, in the scenario's order; the screened ones apart, unloaded
    assert [c.name for c in res.trajectory.contacts] == [c.name for c in full.trajectory.contacts]
    for name in WALL:
        c = res.contact(name)
        assert max(map(abs, c.normal)) == 0 and max(map(abs, c.tangential)) == 0
        assert min(c.gap) > 0.05
        np.testing.assert_allclose(c.gamma, np.abs(c.sliding_velocity))
    # the wall plays no part: the same slide
    q, q_full = np.asarray(res.body("O").q), np.asarray(full.body("O").q)
    np.testing.assert_allclose(q, q_full, atol=1e-6)
    assert "gap_screened" in {g.name for g in r.constraint_groups}


def test_contacts_near_the_coarse_plan_or_in_a_constraint_are_not_screened(screened_and_full):
    res, _ = screened_and_full
    planner = Planner(res.scenario)
    assert planner.screen(res.trajectory) == frozenset(WALL)  # the floor contacts touch
    d = _slide_with_wall(refine_from_N=20, screen_distance=0.05)
    d["constraints"] = [
        {"kind": "normal_force_sum", "name": "wall_touch", "contacts": ["O.0-wall"], "min": 0.01}
    ]
    planner = Planner(parse_scenario(d))
    assert planner.screen(res.trajectory) == frozenset({"O.1-wall"})
    d = _slide_with_wall(refine_from_N=20, screen_distance=0.5)  # the wall is nearer than that
    assert Planner(parse_scenario(d)).screen(res.trajectory) == frozenset()


def test_the_initial_guess_screens_by_the_same_rule():
    """``screen_guess``: the gaps of the initial guess's motion, as the decoded initial guess
    has them, screened by ``screen``'s rule."""
    planner = Planner(parse_scenario(_slide_with_wall(refine_from_N=20, screen_distance=0.05)))
    p0 = planner.tr.stage_params()[0][1]
    traj = planner.tr.decode(planner.tr.initial_guess(p0), p0)
    gaps = planner.tr.guess_gaps()
    assert set(gaps) == {c.name for c in traj.contacts}
    for c in traj.contacts:
        np.testing.assert_allclose(gaps[c.name], c.gap, atol=1e-9)
    assert planner.screen_guess() == planner.screen(traj) == frozenset(WALL)


def test_the_work_ahead_prepares_the_guess_screened_planner_before_any_plan():
    """The screening job first prepares the planner for the contacts the initial guess
    screens, and only then waits for the coarse grid's first plan (which here screens the
    same contacts: nothing more is built)."""
    top = Planner(parse_scenario(_slide_with_wall(refine_from_N=20, screen_distance=0.05)))
    job = top._screen_ahead()
    worker = threading.Thread(target=job, name="test-screen-ahead")
    worker.start()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        ready = top._screening.get(frozenset(WALL))
        if ready is not None and ready._derivatives is not None:
            break
        time.sleep(0.05)
    assert ready is not None and ready._derivatives is not None
    assert worker.is_alive()  # waiting for the first plan
    res = solve_scenario(top.scenario)  # a first plan that screens the same contacts
    for hook in top._first_plan_hooks:
        hook(res.trajectory)
    worker.join(60)
    assert not worker.is_alive() and set(top._screening) == {frozenset(WALL)}


def _record_builds(monkeypatch) -> list[tuple[frozenset[str], str]]:
    """Every Planner built from now on, as (its screened contacts, the building thread)."""
    built: list[tuple[frozenset[str], str]] = []
    real = Planner.__init__

    def spy(self, scenario, screened=()):
        real(self, scenario, screened)
        built.append((frozenset(screened), threading.current_thread().name))

    monkeypatch.setattr(Planner, "__init__", spy)
    return built


def test_a_first_plan_that_screens_otherwise_gets_its_own_planner(monkeypatch):
    """If the initial guess screens other contacts than the coarse grid's first plan (here:
    none), the work ahead prepares the guess's planner (this one) and then the first plan's;
    the fine grid solves on the latter."""
    monkeypatch.setattr(Planner, "screen_guess", lambda self: frozenset())
    built = _record_builds(monkeypatch)
    top = Planner(parse_scenario(_slide_with_wall(refine_from_N=20, screen_distance=0.05)))
    res = top.solve()
    assert res.report.success and res.checks.passed and res.report.screened_contacts == WALL
    assert top._derivatives is not None  # the guess's (unscreened) planner was prepared
    assert (frozenset(WALL), "ecplan-work-ahead") in built  # and the first plan's, ahead


def test_the_screened_planner_is_built_beside_the_coarse_stages(monkeypatch):
    """With two cores the fine grid's screened planner is built (and its derivatives
    prepared) by the work ahead, not after the coarse solve; the full fine grid's
    derivatives are then not prepared at all."""
    from worker.planning.solve import work_ahead_enabled

    assert work_ahead_enabled()  # the test machine has two cores
    built = _record_builds(monkeypatch)
    top = Planner(parse_scenario(_slide_with_wall(refine_from_N=20, screen_distance=0.05)))
    res = top.solve()
    assert res.report.success and res.report.screened_contacts == WALL
    assert (frozenset(WALL), "ecplan-work-ahead") in built
    assert top._derivatives is None  # the unscreened fine NLP was never needed


def test_a_stop_before_the_first_coarse_plan_leaves_no_work_ahead_waiting():
    """The screening job waits for the coarse grid's first plan; a stop in that first stage
    hands it None instead, so it ends and the next solve runs normally."""
    sc = parse_scenario(_slide_with_wall(refine_from_N=20, screen_distance=0.05))
    stopped = Planner(sc).solve(on_iteration=lambda info, snap: info.iteration >= 1)
    assert stopped.report.status == "User_Requested_Stop"
    again = Planner(sc).solve()
    assert again.report.success and again.report.screened_contacts == WALL
    assert not [t for t in threading.enumerate() if t.name == "ecplan-work-ahead"]


def test_screening_through_a_list_of_grids():
    """refine_from_N [10, 20] on N = 40: each finer grid screens on the plan below it (the
    work ahead of both is picked by the coarsest grid's first plan)."""
    sc = parse_scenario(_slide_with_wall(refine_from_N=[10, 20], screen_distance=0.05))
    res = solve_scenario(sc)
    r = res.report
    assert r.success and res.checks.passed and r.screened_contacts == WALL
    assert r.stages[0].name.startswith("coarse_N20/coarse_N10/")
    assert r.n_variables == Planner(sc, WALL).n

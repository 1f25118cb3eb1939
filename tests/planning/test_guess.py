"""Initial-guess hints (scenario ``guess.waypoints``): interpolation, validation, and that
both transcriptions start from them; the resting path of a disk, computed for all knots at
once as point by point."""

import copy

import numpy as np
import pytest

from worker.planning import reference as ref
from worker.planning.guess import _lowest_touching_y, _lowest_touching_ys, waypoint_path
from worker.planning.library import load_scenario, scenario_dict
from worker.planning.scenario import ScenarioError, parse_scenario
from worker.planning.system import System
from worker.planning.timestepping import TimeSteppingTranscription, _exact_gap, _tip_gaps


def _with_guess(name: str, waypoints: dict, **over) -> dict:
    d = copy.deepcopy(scenario_dict(name))
    d["guess"] = {"waypoints": waypoints}
    d.update(over)
    return d


def test_waypoint_path_passes_the_points_at_rest_and_holds_outside():
    d = _with_guess(
        "disk_two_fingers",
        {"O": [{"t": 1.0, "q": [0.0, 0.1, 0.0]}, {"t": 2.0, "q": [0.2, 0.1, -1.0]}]},
    )
    sc = parse_scenario(d)
    t = np.linspace(0.0, 3.0, 301)
    q = waypoint_path(sc, "O", t)
    assert q.shape == (301, 3)
    np.testing.assert_allclose(q[t <= 1.0], np.tile([0.0, 0.1, 0.0], ((t <= 1.0).sum(), 1)))
    np.testing.assert_allclose(q[t >= 2.0], np.tile([0.2, 0.1, -1.0], ((t >= 2.0).sum(), 1)))
    mid = np.argmin(np.abs(t - 1.5))
    np.testing.assert_allclose(q[mid], [0.1, 0.1, -0.5], atol=1e-12)  # symmetric quintic
    v = np.gradient(q[:, 0], t)
    assert abs(v[np.argmin(np.abs(t - 1.0))]) < 1e-3 and abs(v[np.argmin(np.abs(t - 2.0))]) < 1e-3
    assert np.all(np.diff(q[:, 0]) >= -1e-15)  # monotone between the points
    assert waypoint_path(sc, "H0", t) is None


@pytest.mark.parametrize(
    ("waypoints", "expected"),
    [
        ({"X": [{"t": 0, "q": [0, 0, 0]}]}, "guess.waypoints.X names unknown body 'X'"),
        ({"O": [{"t": 0, "q": [0, 0]}]}, "guess.waypoints.O[0].q has 2 values, a disk has 3"),
        ({"H0": [{"t": 99, "q": [0.0, 0.3]}]}, "guess.waypoints.H0[0].t = 99.0 lies beyond"),
        ({"H0": [{"t": 1, "q": [5.0, 0.3]}]}, "guess.waypoints.H0[0].q [5.0, 0.3] lies outside"),
        (
            {"O": [{"t": 2, "q": [0, 0, 0]}, {"t": 1, "q": [0, 0, 0]}]},
            "guess.waypoints.O[1].t = 1.0 is not after guess.waypoints.O[0].t = 2.0",
        ),
        ({"O": []}, "guess.waypoints.O has no waypoints"),
    ],
)
def test_bad_waypoints_name_their_json_path(waypoints, expected):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(_with_guess("disk_two_fingers", waypoints))
    messages = [e["message"] for e in exc.value.errors]
    assert any(expected in m for m in messages), messages


def test_gripper_waypoints_are_checked_against_its_ranges():
    d = _with_guess("capsule_gripper", {"G": [{"t": 0, "q": [0.0, 0.2, 0.0, 0.5]}]})
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d)
    assert any(
        "guess.waypoints.G[0].q[3] = 0.5 lies outside opening_range" in e["message"]
        for e in exc.value.errors
    )


def test_time_stepping_guess_follows_the_waypoints_and_clears_objects_by_small_moves():
    """The object keeps its hinted orientation and is translated clear of every edge by
    about the depth it penetrates (A.2's hinted capsule cuts the corner P3: lifting it
    straight up cleared it only above the step, 12 cm up); the gripper keeps its hinted
    angle and opening and is carried along where it holds the object, so no fingertip sinks
    deeper into it than hinted (before, up to 9 mm where the hinted tips touched)."""
    sc = load_scenario("capsule_gripper", {"horizon.N": 50})
    tr = TimeSteppingTranscription(System.of(sc))
    X = tr.object_guess()
    s = tr.system
    o, g = s.body("O"), s.body("G")
    hint_o, hint_g = waypoint_path(sc, "O", tr.t), waypoint_path(sc, "G", tr.t)
    qo, qg = X[o.q_offset : o.q_offset + 3].T, X[g.q_offset : g.q_offset + 4].T
    np.testing.assert_allclose(qo[:, 2], hint_o[:, 2], atol=1e-12)
    np.testing.assert_allclose(qg[:, 2:], hint_g[:, 2:], atol=1e-12)
    assert _exact_gap(sc, o.spec, qo[1:]).min() >= 0.0  # (q_0 is the scenario's own)
    depth = np.maximum(-_exact_gap(sc, o.spec, hint_o), 0.0)
    assert depth.max() > 5e-3  # the hint does cut into the environment
    moved = np.linalg.norm(qo[:, :2] - hint_o[:, :2], axis=1)
    assert np.all(moved <= 1.5 * depth + 1e-9)
    hinted_tips, tips = _tip_gaps(g, o.spec, hint_o, hint_g), _tip_gaps(g, o.spec, qo, qg)
    touching = np.abs(hinted_tips) < 1e-9
    assert touching.sum() >= 10
    np.testing.assert_allclose(tips[touching], 0.0, atol=1e-9)  # carried rigidly
    assert np.all(tips >= np.minimum(hinted_tips, 0.0) - 1e-12)
    for b in (o, g):  # backward Euler velocities, consistent with (8a)
        q = X[b.q_offset : b.q_offset + b.nq]
        v = X[b.q_offset + b.nq : b.q_offset + 2 * b.nq, 1:]
        np.testing.assert_allclose(v, np.diff(q, axis=1) / tr.h, atol=1e-9)


def test_penalty_guess_follows_finger_waypoints():
    from worker.planning.solve import Planner

    d = scenario_dict("disk_two_fingers")
    h0 = next(m for m in d["manipulators"] if m["name"] == "H0")
    start = list(h0["position"])
    away = [start[0], start[1] + 0.05]
    d = _with_guess(
        "disk_two_fingers",
        {"H0": [{"t": 0.0, "q": start}, {"t": 1.0, "q": away}, {"t": 2.0, "q": start}]},
        horizon={**d["horizon"], "N": 20},
        solver={**d["solver"], "refine_from_N": None},
    )
    p = Planner(parse_scenario(d))
    v = p.tr.initial_guess(p.tr.stage_params()[0][1])
    X = p.tr.layout.split(v)[0] * p.tr.x_scale[:, None]
    b = p.system.body("H0")
    want = waypoint_path(p.scenario, "H0", p.tr.t)
    np.testing.assert_allclose(X[b.q_offset : b.q_offset + 2].T, want, atol=1e-12)


def test_penalty_guess_lifts_object_waypoints_clear_of_the_edges():
    """As the guess's description says (it held for time stepping only): waypoints through
    the floor gave spring forces at 5 cm deep gaps, and the solve ended infeasible."""
    from worker.planning.solve import Planner

    d = scenario_dict("disk_push_small")
    sunk = [{"t": 0.0, "q": [0.0, 0.0, 0.0]}, {"t": 2.0, "q": [0.05, 0.0, -1.0]}]
    p = Planner(parse_scenario(_with_guess("disk_push_small", {"O": sunk})))
    v = p.tr.initial_guess(p.tr.stage_params()[0][1])
    X = p.tr.layout.split(v)[0] * p.tr.x_scale[:, None]
    b = p.system.body("O")
    q = X[b.q_offset : b.q_offset + 3].T
    r = d["objects"][0]["radius"]
    assert q[1:, 1] == pytest.approx(r, abs=1e-4)  # on the floor, not in it
    np.testing.assert_allclose(q[1:, 0], waypoint_path(p.scenario, "O", p.tr.t)[1:, 0], atol=1e-8)
    assert q[0, 1] == p.system.x_initial()[b.q_offset + 1]  # x_0 is the scenario's
    from worker.planning import solve_scenario

    res = solve_scenario(_with_guess("disk_push_small", {"O": sunk}))
    assert res.report.success and res.checks.passed, res.report.message


def test_closest_point_of_a_segment_rounds_alike_alone_and_in_an_array():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(5000, 2))
    a, b = (-0.6, 0.35), (0.2, -0.1)
    together = ref.closest_on_segment(a, b, pts)
    alone = np.array([ref.closest_on_segment(a, b, p) for p in pts])
    assert np.array_equal(together, alone)


def test_resting_heights_at_all_abscissae_at_once_are_those_point_by_point():
    sc = load_scenario("disk_two_fingers")
    obj = sc.objects[0]
    edges = [e.name for e in sc.edges()]
    xs = np.linspace(-0.5, 0.5, 101)
    together = _lowest_touching_ys(sc, obj, xs, edges, -0.004)
    alone = np.array([_lowest_touching_y(sc, obj, x, edges, -0.004) for x in xs])
    assert np.array_equal(together, alone)
    # resting: at the clearance from the nearer edge, clear of the other
    gaps = np.array(
        [
            [ref.disk_segment(np.array([x, y]), obj.radius, e.a, e.b)[0] for e in sc.edges()]
            for x, y in zip(xs, together, strict=True)
        ]
    )
    assert np.allclose(gaps.min(axis=1), -0.004, atol=1e-9)


def test_a_rest_on_edge_that_cannot_carry_the_object_is_an_error_not_a_bad_start():
    """Under the object and not vertical, but too steep for its springs to carry the weight:
    the bisection had returned its deepest bracket, the disk 20 mm into the edge."""
    from worker.planning import solve_scenario

    data = scenario_dict("disk_push_small")
    data["environment"]["segments"] += [
        {"name": "steep", "a": [0.0, -0.2], "b": [0.049, 0.3]},
        {"name": "steep2", "a": [-0.049, 0.3], "b": [0.0, -0.2]},
    ]
    data["objects"][0]["rest_on"] = ["steep", "steep2"]  # a narrow V
    with pytest.raises(ScenarioError) as exc:
        solve_scenario(data)
    (err,) = exc.value.errors
    assert err["path"] == "objects[0].rest_on"
    assert err["message"].startswith(
        "objects[0].rest_on: the springs of ['steep', 'steep2'] carry at most"
    )
    # one such edge: the disk would roll down it, slipping at μ 1
    data["objects"][0]["rest_on"] = ["steep"]
    with pytest.raises(ScenarioError) as exc:
        solve_scenario(data)
    assert "on edge 'steep' gravity rolls the object from rest" in str(exc.value)
    assert "of the object's weight of 1.96 N" in err["message"]


def _at_rest(overrides: dict) -> tuple[float, float, float]:
    """disk_push_small settled with ``overrides``: (the object's spring force on its
    rest_on edge, its weight, that edge's slope cos α)."""
    from worker.planning.guess import settle

    sc = settle(load_scenario("disk_push_small", overrides))
    o, e = sc.objects[0], sc.edges()[0]
    gap = ref.disk_segment(np.array([[o.pose.x, o.pose.y]]), o.radius, e.a, e.b)[0][0]
    cm = sc.contact_model
    force = float(ref.spring_force(gap, cm.f_N0, cm.f_hat, cm.g_hat))
    dx, dy = np.subtract(e.b, e.a)
    return force, -o.mass * sc.world.gravity[1], abs(dx) / float(np.hypot(dx, dy))


SLOPE = {  # 30 degrees down to the right through the disk's foot, the finger clear above
    "environment.segments": [
        {
            "name": "floor",
            "a": [-0.4, 0.4 * np.tan(np.pi / 6)],
            "b": [0.4, -0.4 * np.tan(np.pi / 6)],
        }
    ],
    "manipulators.0.position": [-0.1, 0.25],
}


def test_a_disk_on_a_slope_starts_without_a_spring_bounce():
    """rest_on a 30 degree slope: the spring carried the whole weight vertically, f_N =
    m g / cos α (1.33 times the m g cos α of the slope's normal balance), and the disk
    bounced on the undamped spring all the horizon. It rolls down from rest, which without
    slipping needs μ >= tan α / 3 for a uniform disk (μ >= tan α had been asked, as if
    friction could hold it: its torque rolls it)."""
    force, weight, cos_a = _at_rest(SLOPE)
    assert cos_a == pytest.approx(np.cos(np.pi / 6))
    assert force == pytest.approx(weight * cos_a, rel=1e-6)
    _at_rest({**SLOPE, "contacts.default_mu": 0.2})  # >= tan 30 degrees / 3 = 0.192
    with pytest.raises(ScenarioError, match=r"needs μ >= 0.192 \(its contact.s μ is 0.1\)"):
        _at_rest({**SLOPE, "contacts.default_mu": 0.1})


def test_a_light_object_rests_above_its_edge():
    """Lighter than f_N0 (the spring's force at zero gap), a disk rests at a positive gap:
    it had been refused, "edge 'floor' is 0.5 mm away ... on []"."""
    force, weight, _ = _at_rest({"objects.0.mass": 0.001})
    assert weight < 0.02 and force == pytest.approx(weight, rel=1e-6)


def test_a_disk_rests_by_gravitys_direction_not_the_vertical():
    """Gravity off the vertical: normal to a 30 degree slope it needs no friction (it had
    been refused); a level floor with g_x = 5 rolls the disk, which needs μ >= 0.17 (it had
    been accepted at μ 0.1); gravity along the floor presses nothing onto it (it had been
    accepted, the disk left where it was put); past the floor's end the spring pushes from
    the end point, not along the floor's normal."""
    a = np.pi / 6
    tilted = {**SLOPE, "world.gravity": [-9.81 * np.sin(a), -9.81 * np.cos(a)]}
    force, _, _ = _at_rest({**tilted, "contacts.default_mu": 0.1})
    assert force == pytest.approx(0.2 * 9.81, rel=1e-6)  # all of m g along the normal
    with pytest.raises(ScenarioError, match=r"needs μ >= 0.17 \(its contact.s μ is 0.1\)"):
        _at_rest({"world.gravity": [5.0, -9.81], "contacts.default_mu": 0.1})
    force, _, _ = _at_rest({"world.gravity": [5.0, -9.81]})  # μ 1: it rolls, no bounce
    assert force == pytest.approx(0.2 * 9.81, rel=1e-6)
    with pytest.raises(ScenarioError, match="gravity does not press the object onto edge"):
        _at_rest({"world.gravity": [9.81, 0.0]})
    with pytest.raises(ScenarioError, match="needs μ >= "):  # x = 0.43: 3 cm past the end
        _at_rest({"objects.0.pose.x": 0.43, "contacts.default_mu": 0.1})


def test_an_unlisted_edge_that_bears_on_the_object_at_rest_is_named():
    """On a floor split at the disk's foot, rest_on ["L"] put the disk where L's spring
    alone carries it: R pushed as much again, and the disk started bouncing."""
    split = {
        "environment.segments": [
            {"name": "L", "a": [-0.4, 0.0], "b": [0.0, 0.0]},
            {"name": "R", "a": [0.0, 0.0], "b": [0.4, 0.0]},
        ],
        "objects.0.pose.x": 0.0,
        "task.terminal.x": 0.0,
    }
    with pytest.raises(ScenarioError, match="edge 'R' also bears on the object at its rest"):
        _at_rest({**split, "objects.0.rest_on": ["L"]})
    _at_rest({**split, "objects.0.rest_on": ["L", "R"]})


def test_past_an_edges_end_the_spring_balances_gravity_along_the_normal_where_it_rests():
    """The normal from the end point turns as the disk sinks: taken at the touching height,
    the spring had pushed 0.8 N more than gravity's part along the normal at rest."""
    from worker.planning.guess import settle

    sc = settle(load_scenario("disk_push_small", {"objects.0.pose.x": 0.43}))
    o, e = sc.objects[0], sc.edges()[0]
    gap, n, _ = ref.disk_segment(np.array([o.pose.x, o.pose.y]), o.radius, e.a, e.b)
    cm = sc.contact_model
    spring = float(ref.spring_force(gap, cm.f_N0, cm.f_hat, cm.g_hat))
    along = float(-o.mass * np.asarray(sc.world.gravity) @ np.asarray(n, float).ravel())
    assert abs(float(np.asarray(n).ravel()[0])) > 0.5  # well past the end: a turned normal
    assert spring == pytest.approx(along, rel=1e-9)


def test_rest_that_no_plan_could_pass_is_refused():
    """100 kg on the bundled spring rests 8.15 mm deep, past the checks' 8 mm: it solved and
    failed `penetration` at the start. Without gravity nothing presses the disk onto its
    edge: it had been left where it was put, and f_N0 pushed it off."""
    with pytest.raises(ScenarioError, match=r"8.15 mm into edge 'floor' .* allow, 8.00 mm"):
        _at_rest({"objects.0.mass": 100.0})
    with pytest.raises(ScenarioError, match="there is no gravity to press the object"):
        _at_rest({"world.gravity": [0.0, 0.0]})


def test_a_normal_force_sum_above_what_its_contacts_can_carry_is_refused():
    """f_N is bounded by 100 times the heaviest object's weight: a minimum of 1000 N on one
    finger had been queued, and no plan could meet it."""
    con = {"kind": "normal_force_sum", "name": "c", "contacts": ["H0-O"], "min": 1000.0}
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", {"constraints": [con]})
    assert exc.value.errors == [
        {
            "path": "constraints[0].min",
            "message": "constraints[0].min 1000 N exceeds what its 1 contact point(s) can "
            "carry: each normal force is bounded by 100 times the heaviest object's weight, "
            "196.2 N",
        }
    ]
    load_scenario("disk_push_small", {"constraints": [{**con, "min": 190.0}]})


def test_a_wall_beside_the_object_and_a_softer_stage_do_not_refuse_its_rest():
    """A disk touching a wall was refused ("list it in rest_on", which refuses a vertical
    edge); under a softer homotopy spring an edge the scenario's own spring leaves alone
    may bear on the object, which had then started at the calibrated height, bouncing."""
    from worker.planning.guess import equilibrium_height
    from worker.planning.scenario import PenaltyParams

    wall = {"name": "wall", "a": [0.1, 0.3], "b": [0.1, -0.05]}
    data = scenario_dict("disk_push_small")
    data["environment"]["segments"].append(wall)
    data["objects"][0]["pose"]["x"] = 0.05  # touching the wall
    data["task"]["terminal"]["x"] = 0.0
    _settled(data)

    data = scenario_dict("disk_push_small")
    data["environment"]["segments"] = [
        {"name": "floor", "a": [-0.4, 0.0], "b": [0.2, 0.0]},
        {"name": "f2", "a": [0.2, 0.0], "b": [0.4, 0.0]},
    ]
    p_disk = {"type": "disk", "name": "P", "radius": 0.05, "mass": 0.2}
    data["objects"].append({**p_disk, "pose": {"x": 0.22, "y": 0.05}, "rest_on": ["f2"]})
    sc = _settled(data)
    soft = PenaltyParams(**sc.contact_model.homotopy[0].model_dump())
    y_soft = equilibrium_height(sc, sc.objects[1], soft, submitted=False)
    assert y_soft < sc.objects[1].pose.y - 1e-3  # deeper under the softer spring
    # the soft stage starts P there (the refusal had left it at the calibrated height)
    from worker.planning.penalty import PenaltyTranscription

    tr = PenaltyTranscription(System.of(sc))
    heights = tr._rest_heights(tuple(float(x) for x in tr.stage_params()[0][1]))
    assert list(heights.values()) == [y_soft]


def _settled(data: dict):
    from worker.planning.guess import settle

    return settle(parse_scenario(data))

"""Bad scenarios are rejected with the JSON path and the rule broken."""

import copy
import json
import math

import pytest

from worker.planning.library import list_scenarios, load_scenario, scenario_dict
from worker.planning.scenario import ScenarioError, merge_overrides, parse_scenario

BASE = scenario_dict("disk_two_fingers")


def _errors(mutate) -> list[str]:
    data = copy.deepcopy(BASE)
    mutate(data)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    return [e["message"] for e in exc.value.errors]


def _set(path, value):
    def mutate(d):
        keys = path.split(".")
        t = d
        for k in keys[:-1]:
            t = t[int(k)] if k.isdigit() else t[k]
        last = keys[-1]
        if last.isdigit():
            t[int(last)] = value
        else:
            t[last] = value

    return mutate


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (_set("horizon.N", 1), "horizon.N must be in [2, 2000]"),
        (_set("horizon.N", 5000), "horizon.N must be in [2, 2000]"),
        (
            _set("manipulators.1.workspace", {"x": [0.7, 0.2]}),
            "manipulators[1].workspace.x (0.7, 0.2) is empty: its lower",
        ),
        (
            _set(
                "contacts",
                {
                    "pairs": [
                        {"a": "O", "b": "e0"},
                        {"a": "H0", "b": "O"},
                        {"a": "H1", "b": "O"},
                        {"a": "O", "b": "e7"},
                    ]
                },
            ),
            "contacts.pairs[3] names unknown edge or end point 'e7'",
        ),
        (
            _set("contacts", {"pairs": [{"a": "O", "b": "e0"}, {"a": "O", "b": "e0.b"}]}),
            "contacts.pairs[1] pairs disk 'O' with the end point 'e0.b'",
        ),
        (
            _set("environment.polygons", [{"points": [[1.0, 0.0], [2.0, 0.0]], "prefix": "e"}]),
            "environment.polygons[0].prefix makes the end point 'e0', as "
            "environment.segments[0].name makes the edge 'e0'",
        ),
        (_set("objects.0.radius", -0.1), "objects[0].radius"),
        (_set("objects.0.mass", 0), "objects[0].mass"),
        (_set("contact_model.g_hat", 0.01), "contact_model.g_hat"),
        (_set("contact_model.f_hat", 0.05), "f_hat must exceed f_N0"),
        (_set("contact_model.type", "magic"), "contact_model.type"),
        (_set("cost.0.contacts", ["H9-O"]), "cost[0].contacts[0] names unknown contact 'H9-O'"),
        (_set("task.object", "Q"), "task.object names unknown object 'Q'"),
        (_set("manipulators.0.position", [0.5, 0.5]), "manipulators[0].position"),
        (
            _set("manipulators.0.environment_clearance", -0.01),
            "manipulators[0].environment_clearance",
        ),
        (
            _set("manipulators.0.environment_clearance", 0.5),
            "manipulators[0].environment_clearance 0.5 m: H0 starts 0.2051 m from edge 'e0'",
        ),
        (_set("objects.0.rest_on", ["floor"]), "objects[0].rest_on[0] names unknown edge 'floor'"),
        (_set("name", "has spaces!"), "name"),
        (_set("solver.linear_solver", "magic"), "solver.linear_solver"),
        (_set("horizon.T", -1), "horizon.T"),
        (
            _set("solver.cone_curvature", "absolute"),  # A.1: penalty model, CasADi's Hessian
            "solver.cone_curvature 'absolute' needs contact_model.type 'time_stepping'",
        ),
        (
            _set("solver", {"cone_curvature": "absolute", "derivatives": "nlp"}),
            "solver.cone_curvature 'absolute' needs solver.derivatives 'stages' or 'compiled'",
        ),
        (_set("solver.cone_curvature", "signed"), "solver.cone_curvature"),
        (
            _set("solver.fine_cone_curvature", "absolute"),  # A.1 again: the penalty model
            "solver.fine_cone_curvature 'absolute' needs contact_model.type 'time_stepping'",
        ),
        (_set("solver.guesses", 0), "solver.guesses Input should be greater than or equal to 1"),
        (_set("solver.guesses", 17), "solver.guesses Input should be less than or equal to 16"),
        (_set("solver.guess_perturbation", 0.0), "solver.guess_perturbation"),
        (_set("solver.guess_perturbation", 0.5), "solver.guess_perturbation"),
        (_set("unknown_section", {}), "unknown_section"),
        (
            _set("cost.3.reference", {"kind": "waypoints", "points": [[0, 0], [0, 1]]}),
            "cost[3].reference.points",
        ),
    ],
)
def test_invalid_scenarios_name_their_json_path(mutate, expected):
    messages = _errors(mutate)
    assert any(expected in m for m in messages), messages


def test_every_error_is_reported_at_once():
    def mutate(d):
        d["horizon"]["N"] = 1
        d["manipulators"][1]["workspace"] = {"x": [1, 0]}

    assert len(_errors(mutate)) == 2


def test_bundled_scenarios_are_valid():
    names = list_scenarios()
    assert {"disk_two_fingers", "disk_push_small"} <= set(names)
    for n in names:
        assert load_scenario(n).name == n


def test_an_unbounded_workspace_round_trips_through_json_and_the_schema_is_json():
    """A manipulator without a workspace box has the unbounded default (-inf, inf): written
    as "-Infinity", "Infinity", it reads back (pydantic's default wrote null, and a stored
    result with such a scenario could not be read). The JSON Schema holds no such number."""
    import json

    from worker.planning.scenario import Scenario, scenario_json_schema

    data = scenario_dict("disk_push_small")
    del data["manipulators"][0]["workspace"]
    sc = parse_scenario(data)
    text = sc.model_dump_json()
    assert '"workspace":{"x":["-Infinity","Infinity"]' in text
    assert Scenario.model_validate_json(text) == sc
    schema = scenario_json_schema()
    json.dumps(schema, allow_nan=False)  # raises on a NaN or an infinity
    # and the schema takes those bounds as written
    bound = schema["$defs"]["Box"]["properties"]["x"]["prefixItems"][0]
    assert bound == {"anyOf": [{"type": "number"}, {"enum": ["-Infinity", "Infinity"]}]}


def test_a_box_bound_must_be_a_number_or_an_infinity_that_leaves_room():
    """NaN, or a lower bound of +Infinity (an upper of -Infinity), passed the empty-box
    rule and reached IPOPT as an assertion failure of its bounds."""

    def errors(box):
        try:
            load_scenario("disk_push_small", {"task.position_box": box})
        except ScenarioError as exc:
            return [e["message"] for e in exc.errors]
        return []

    inf = float("inf")
    assert errors({"x": [float("nan"), 1.0]}) == [
        "task.position_box.x holds NaN (nan, 1.0): each bound is a number or +-Infinity"
    ]
    assert errors({"y": [inf, inf]})[0].startswith("task.position_box.y (inf, inf) holds no")
    assert errors({"y": [-inf, -inf]})[0].startswith("task.position_box.y (-inf, -inf) holds")
    assert errors({"x": [-inf, inf], "y": [-inf, 1.0]}) == []


def test_overrides_merge_dotted_and_nested():
    merged = merge_overrides(BASE, {"horizon.N": 40, "solver": {"tol": 1e-4}})
    sc = parse_scenario(merged)
    assert sc.horizon.N == 40 and sc.solver.tol == 1e-4 and sc.solver.max_iter == 3000
    assert BASE["horizon"]["N"] == 180  # the base is not modified


def test_overrides_index_lists_and_name_a_missing_element():
    merged = merge_overrides(BASE, {"manipulators.1.environment_clearance": 0.01})
    assert merged["manipulators"][1]["environment_clearance"] == 0.01
    assert "environment_clearance" not in merged["manipulators"][0]
    with pytest.raises(ScenarioError, match="no element 2 in a list of 2"):
        merge_overrides(BASE, {"manipulators.2.max_velocity": 1.0})
    with pytest.raises(ScenarioError, match="not an object"):
        merge_overrides(BASE, {"horizon.N.x": 1})


def test_a_type_set_alone_replaces_its_object_keeping_its_name():
    """'contact_model.type' had merged into the penalty model's fields (seven "Extra inputs
    are not permitted"); another type given alone replaces its object, as a whole object of
    that type does, keeping only its name. The same type, or the default one where none is
    given, merges as any field does."""
    base = copy.deepcopy(BASE)
    base["contact_model"] = {"type": "penalty", "f_N0": 5.0}
    merged = merge_overrides(base, {"contact_model.type": "time_stepping"})
    assert merged["contact_model"] == {"type": "time_stepping"}
    assert merge_overrides(base, {"contact_model.type": "penalty"})["contact_model"]["f_N0"] == 5
    base["contact_model"] = {"f_N0": 5.0}  # the union's default member, unnamed
    assert merge_overrides(base, {"contact_model.type": "penalty"})["contact_model"]["f_N0"] == 5
    merged = merge_overrides(base, {"objects.0.type": "capsule", "objects.0.length": 0.1})
    assert merged["objects"][0] == {
        "type": "capsule",
        "name": BASE["objects"][0]["name"],
        "length": 0.1,
    }


def test_default_contacts_are_every_finger_object_and_object_edge_pair():
    sc = load_scenario("disk_two_fingers")
    assert sc.contact_names() == ["H0-O", "H1-O", "O-e0", "O-e1"]
    assert all(p.mu == 2.0 for p in sc.contact_pairs())


def test_polygon_expands_into_named_edges():
    data = copy.deepcopy(BASE)
    data["environment"] = {"polygons": [{"points": [[0, 0], [1, 0], [1, 1]]}]}
    data["objects"][0]["rest_on"] = ["P0P1"]
    sc = parse_scenario(data)
    assert [e.name for e in sc.edges()] == ["P0P1", "P1P2"]


@pytest.mark.parametrize(
    ("points", "closed", "expected"),
    [
        ([[0, 0], [0, 0], [1, 0]], False, "points[1] repeats points[0]: the edge P0P1"),
        ([[0, 0], [1, 0], [0, 0]], True, "points[0] repeats points[2]: the edge P2P0"),
    ],
)
def test_a_polygon_edge_of_zero_length_is_named(points, closed, expected):
    """Before, the edges that failed to build were dropped silently and every edge (also
    the lone segments) went unknown: 'rest_on[0] names unknown edge floor'."""
    data = copy.deepcopy(BASE)
    data["environment"]["polygons"] = [{"points": points, "closed": closed}]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    assert [e["message"] for e in exc.value.errors] == [
        f"environment.polygons[0] {expected} would have zero length"
    ]


def test_scenario_models_import_only_pydantic():
    import subprocess
    import sys

    code = (
        "import sys, worker.planning.scenario, worker.planning.result, worker.planning.library;"
        "bad=[m for m in ('casadi','numpy','fastapi','celery') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_gripper_orientation_range_is_validated_bounded_and_checked():
    from worker.planning.checks import check_result
    from worker.planning.solve import Planner

    data = copy.deepcopy(scenario_dict("capsule_gripper"))
    data.pop("guess", None)  # its waypoints turn the wrist beyond the ranges tried here
    data["horizon"]["N"] = 6
    data["solver"]["refine_from_N"] = None
    data["manipulators"][0]["orientation_range"] = [0.5, 1.0]  # excludes psi(0) = 0
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    (err,) = exc.value.errors
    assert err["path"] == "manipulators[0]" and "orientation_range" in err["message"]

    data["manipulators"][0]["orientation_range"] = [-0.3, 0.4]
    p = Planner(parse_scenario(data))
    g = p.system.body("G")
    x_lo, x_hi = (p.tr.layout.split(b)[0] * p.tr.x_scale[:, None] for b in (p.tr.lbx, p.tr.ubx))
    assert x_lo[g.q_offset + 2, 1:] == pytest.approx(-0.3)
    assert x_hi[g.q_offset + 2, 1:] == pytest.approx(0.4)
    v = p.tr.initial_guess(p.tr.stage_params()[0][1])
    assert p.tr.layout.split(v)[0][g.q_offset + 2].max() * p.tr.x_scale[g.q_offset + 2] <= 0.4
    traj = p.tr.decode(v, p.tr.stage_params()[0][1])
    turned = traj.model_copy(deep=True)
    gb = next(b for b in turned.bodies if b.name == "G")
    gb.q[-1][2] = 0.6  # beyond the range: the independent check must see it
    items = {c.name: c for c in check_result(p.scenario, turned).items}
    assert not items["workspace_and_actuator_bounds"].passed
    assert items["workspace_and_actuator_bounds"].value == pytest.approx(0.2, abs=1e-9)


def test_fine_cone_curvature_is_a_refined_grids_only():
    d = scenario_dict("capsule_slide_small")
    d["solver"].update(derivatives="stages", fine_cone_curvature="absolute")
    # without refine_from_N no grid is refined (A.2 with its refinement switched off)
    assert parse_scenario(d).solver.cone_curvature_on(40) == "exact"
    d["solver"]["refine_from_N"] = 20
    sv = parse_scenario(d).solver
    assert sv.cone_curvature_on(40) == "absolute" and sv.cone_curvature_on(20) == "exact"
    d["solver"]["fine_cone_curvature"] = "exact"  # fine exact, coarse absolute
    d["solver"]["cone_curvature"] = "absolute"
    sv = parse_scenario(d).solver
    assert sv.cone_curvature_on(40) == "exact" and sv.cone_curvature_on(20) == "absolute"


def test_absolute_cone_curvature_needs_the_metric_cone():
    d = scenario_dict("capsule_slide_small")
    d["solver"].update(derivatives="stages", cone_curvature="absolute")
    parse_scenario(d)  # the metric cone (set in the file): accepted
    for form in ("linear", "polyhedral"):
        d["contact_model"]["friction_cone"] = form
        with pytest.raises(ScenarioError, match="needs contact_model.friction_cone 'metric'"):
            parse_scenario(d)
    d["contact_model"]["friction_cone"] = "square"
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d)
    assert any(e["path"] == "contact_model.friction_cone" for e in exc.value.errors)


def test_numbers_must_be_finite_except_a_boxs_bounds():
    """JSON's 1e400 parses as an infinity: rejected where it would only make NaNs, kept where
    it means "unbounded" (a workspace box)."""
    data = scenario_dict("disk_push_small")
    data["world"]["gravity"] = [0.0, -1e400]
    data["manipulators"][0]["max_velocity"] = 1e400
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    assert {e["path"] for e in exc.value.errors} == {
        "world.gravity[1]",
        "manipulators[0].max_velocity",
    }
    data = scenario_dict("disk_push_small")
    data["manipulators"][0]["workspace"] = {"x": [-1e400, 1e400], "y": [0.0, 0.3]}
    assert parse_scenario(data).manipulators[0].workspace.x == (-float("inf"), float("inf"))


def test_bodies_that_start_inside_one_another_are_refused_by_how_deep():
    """Deeper than a tenth of the object's radius is a misplaced body; touching (and a shallow
    overlap, as of a resting spring contact) is a start like any other."""

    def problems(name, overrides):
        try:
            load_scenario(name, overrides)
        except ScenarioError as exc:
            return [e["message"] for e in exc.errors]
        return []

    # the finger H0 of B.2 starts on the disk (r = 0.1 m, centre at the origin)
    b2 = "disk_three_fingers_sliding"
    assert problems(b2, {"manipulators.0.position": [0.0, 0.091]}) == []
    assert problems(b2, {"manipulators.0.position": [0.0, 0.05]}) == [
        "manipulators[0].position puts H0 50.0 mm inside object 'O' at the start (at most 0.1 "
        "of its radius): start it on or off the object's boundary"
    ]
    # a gripper's fingertip (capsule_gripper: w = 0.1, the capsule lies flat at y = 0.03)
    inside = {"manipulators.0.position": [0.1, 0.03], "manipulators.0.opening": 0.06}
    assert problems("capsule_gripper", inside) == [
        "manipulators[0].position puts G.0 30.0 mm inside object 'O' at the start (at most 0.1 "
        "of its radius): start it on or off the object's boundary"
    ]
    # an object in the floor, unless rest_on places it
    sunk = {"objects.0.rest_on": [], "objects.0.pose.y": 0.01}
    assert problems("disk_push_small", sunk) == [
        "objects[0].pose puts 'O' 40.0 mm into edge 'floor' at the start (at most 0.1 of its "
        "radius): lift it, or list the edge in rest_on to have it placed there"
    ]
    assert problems("disk_push_small", {**sunk, "objects.0.pose.y": 0.046}) == []
    assert problems("disk_push_small", {"objects.0.pose.y": -0.5}) == []  # rest_on places it
    # two objects
    data = scenario_dict("disk_push_small")
    data["objects"].append({**data["objects"][0], "name": "Q", "pose": {"x": 0.05, "y": 0.05}})
    for o in data["objects"]:  # placed by rest_on, they are checked once placed (below)
        o["rest_on"] = []
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    assert "objects[0].pose puts 'O' 50.0 mm into object 'Q' at the start" in str(exc.value)


def test_the_start_overlap_rule_holds_for_an_object_at_its_rest_height():
    """An object with rest_on has its start height only once placed (guess.settle): the
    rule had measured fingertips against the pose.y given (any, it is replaced) and left out
    every edge, not only those the object rests on. Such starts were accepted and the solve
    ended Infeasible_Problem_Detected."""
    from worker.planning.guess import settle

    def problems(overrides):
        try:
            settle(load_scenario("disk_push_small", overrides))
        except ScenarioError as exc:
            return [(e["path"], e["message"]) for e in exc.errors]
        return []

    # H0 at y = 0.07 is clear of the disk as given (y = 0), 26.5 mm inside it at rest
    finger = {"objects.0.pose.y": 0.0, "manipulators.0.position": [0.0, 0.07]}
    assert problems(finger) == [
        (
            "manipulators[0].position",
            "manipulators[0].position puts H0 26.5 mm inside object 'O' at the start (at its "
            "rest height) (at most 0.1 of its radius): start it on or off the object's boundary",
        )
    ]
    curb = [
        {"name": "floor", "a": [-0.4, 0], "b": [0.4, 0]},
        {"name": "curb", "a": [-0.03, 0], "b": [-0.03, 0.03]},
    ]
    ((path, message),) = problems({"environment.segments": curb})
    assert path == "objects[0].rest_on"
    assert "places 'O' 15.7 mm into edge 'curb' at the start" in message
    curb[1]["a"], curb[1]["b"] = [-0.06, 0], [-0.06, 0.03]  # beside the disk: a start
    assert problems({"environment.segments": curb}) == []
    assert problems({}) == []


def test_rest_on_edges_must_all_bear_on_the_object_and_have_a_contact():
    """A lid listed with the floor placed the disk on top of the lid, through it (the
    highest touching height wins), and the plan pushed it along there, checks passing."""
    from worker.planning.guess import settle

    slot = {
        "environment.segments": [
            {"name": "floor", "a": [-0.4, 0], "b": [0.4, 0]},
            {"name": "lid", "a": [-0.4, 0.101], "b": [0.4, 0.101]},
        ],
        "objects.0.rest_on": ["floor", "lid"],
        "manipulators.0.position": [-0.1, 0.18],
    }
    with pytest.raises(ScenarioError) as exc:
        settle(load_scenario("disk_push_small", slot))
    assert "edge 'floor' (rest_on[0]) carries 0.0% of the object's weight, 97.5 mm away" in str(
        exc.value
    )
    # the weight carried by an edge no contact models: the disk had fallen through it
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", {"contacts.pairs": [{"a": "H0", "b": "O"}]})
    assert exc.value.errors[0]["path"] == "objects[0].rest_on[0]"
    assert "contacts.pairs has no contact of 'O' with it" in exc.value.errors[0]["message"]


@pytest.mark.parametrize(
    "name, overrides, message",
    [
        (
            "disk_push_small",
            {"manipulators.0.velocity": [1.5, 0.0]},
            "manipulators[0].velocity[0] = 1.5 exceeds max_velocity 1 (|component|)",
        ),
        (
            "capsule_gripper",
            {"manipulators.0.velocity": [0.0, 0.0, -4.0, 0.0]},
            "manipulators[0].velocity[2] = -4 exceeds max_angular_velocity 3 (|component|)",
        ),
    ],
)
def test_a_hand_starting_faster_than_its_bounds_is_refused(name, overrides, message):
    """x_0 is fixed: the solve was infeasible from the first knot, nothing naming why."""
    with pytest.raises(ScenarioError) as exc:
        load_scenario(name, overrides)
    assert [e["message"] for e in exc.value.errors] == [message]


def test_a_cross_reference_problem_holding_a_semicolon_stays_one_problem(monkeypatch):
    from worker.planning import scenario

    problems = ["horizon.N is odd; here even", "task.object is round"]
    monkeypatch.setattr(scenario, "cross_check", lambda s, submitted=True: problems)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(copy.deepcopy(BASE))
    assert exc.value.errors == [
        {"path": "horizon.N", "message": "horizon.N is odd; here even"},
        {"path": "task.object", "message": "task.object is round"},
    ]


def test_two_contacts_of_one_name_are_refused():
    """A finger 'O-x' on object 'O' and 'O' on an edge 'x-O' were both contact 'O-x-O': the
    result, the checks' gaps and sample_contact saw only one of them."""
    data = scenario_dict("disk_push_small")
    data["manipulators"][0]["name"] = "O-x"
    data["environment"]["segments"].append({"name": "x-O", "a": [0.3, 0.0], "b": [0.3, 0.5]})
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    assert exc.value.errors == [
        {
            "path": "contacts",
            "message": "contacts name two contact points 'O-x-O' (a '-' in a body's or an "
            "edge's name makes one pair's name another's): rename one of the bodies or edges",
        }
    ]


def test_rest_on_names_edges_that_can_carry_the_object_under_the_penalty_model():
    """rest_on had been ignored by the time-stepping model (the capsule started 30 mm in the
    floor), and an edge beside the object 'placed' it 5 |g_hat| below where it touched."""

    def errors(name, overrides, edge=None):
        data = merge_overrides(scenario_dict(name), overrides)
        if edge is not None:
            data["environment"]["segments"].append(edge)
        try:
            parse_scenario(data)
        except ScenarioError as exc:
            return [e["message"] for e in exc.errors]
        return []

    wall = {"name": "wall", "a": [2.0, 0.0], "b": [2.0, 1.0]}
    far = {"name": "far", "a": [2.0, 0.0], "b": [3.0, 0.1]}
    assert errors("disk_push_small", {"objects.0.rest_on": ["wall"]}, wall) == [
        "objects[0].rest_on[0] names edge 'wall', which is vertical: it carries no weight"
    ]
    assert errors("disk_push_small", {"objects.0.rest_on": ["far"]}, far) == [
        "objects[0].rest_on[0] names edge 'far', which is not under the object (x from 2 to 3; "
        "the object spans x from -0.05 to 0.05)"
    ]
    assert errors("disk_push_small", {"objects.0.rest_on": ["floor", "floor"]}) == [
        "objects[0].rest_on[1] names edge 'floor' again (its spring would count twice)"
    ]
    ts = {"objects.0.rest_on": ["floor"], "objects.0.pose.y": 0.0}
    assert errors("capsule_slide_small", ts)[0].startswith(
        "objects[0].rest_on places the object at the static equilibrium of the penalty "
        "model's springs: with contact_model.type 'time_stepping' put pose.y on the edge"
    )
    assert errors("disk_two_fingers", {}) == []  # the V-groove: both edges beside the centre


def test_a_position_box_must_hold_the_objects_start_and_goal():
    """The start and the terminal values are fixed knots, where the NLP drops the box: the
    plan converged and left the box in its last step."""
    box = {"x": [-0.1, 0.03]}  # disk_push_small pushes the disk from x = 0 to 0.05
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", {"task.position_box": box})
    assert [e["message"] for e in exc.value.errors] == [
        "task.position_box.x [-0.1, 0.03] leaves out task.terminal.x = 0.05"
    ]
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", {"task.position_box": {"x": [0.01, 0.1]}})
    assert "leaves out the object's start (x = 0)" in exc.value.errors[0]["message"]
    # y of an object placed by rest_on is computed, not the pose's: not held to the box
    load_scenario("disk_push_small", {"task.position_box": {"x": [-0.1, 0.1], "y": [0.0, 0.01]}})


def test_a_boolean_where_a_number_belongs_is_refused_saying_so():
    """pydantic reads true as 1: "horizon.N": true was refused as "must be in [2, 2000]",
    and a gravity of [true, 0] was taken as [1, 0]."""
    assert _errors(_set("horizon.N", True)) == ["horizon.N must be a number, not the boolean true"]
    assert _errors(_set("world.gravity", [False, -9.81])) == [
        "world.gravity[0] must be a number, not the boolean false"
    ]
    assert _errors(_set("objects.0.mass", True)) == [
        "objects[0].mass must be a number, not the boolean true"
    ]
    # where a field takes booleans, they stay booleans
    sc = parse_scenario(merge_overrides(BASE, {"task.terminal.zero_velocity": False}))
    assert sc.task.terminal.zero_velocity is False


def test_no_lax_conversion_of_strings_numbers_and_booleans():
    """pydantic's lax mode took "20" for 20, "no" for false, 1 for true and, inside
    solver.ipopt, true for 1.0 (a solve at tol 1), all against the JSON Schema."""
    assert _errors(_set("horizon.N", "20")) == ['horizon.N must be a number, not the string "20"']
    assert _errors(_set("objects.0.radius", "0.05")) == [
        'objects[0].radius must be a number, not the string "0.05"'
    ]
    assert _errors(_set("task.terminal.zero_velocity", "no")) == [
        'task.terminal.zero_velocity must be true or false, not the string "no"'
    ]
    assert _errors(_set("task.terminal.zero_velocity", 1)) == [
        "task.terminal.zero_velocity must be true or false, not the number 1"
    ]
    # what each IPOPT option takes: a real one no string (the message had said "or a string")
    assert _errors(_set("solver.ipopt", {"tol": True})) == [
        "solver.ipopt.tol must be a finite number, not the boolean true"
    ]
    assert _errors(_set("solver.cold_ipopt", {"max_iter": False, "mu_strategy": True})) == [
        "solver.cold_ipopt.max_iter must be an integer, not the boolean false",
        "solver.cold_ipopt.mu_strategy must be a string, not the boolean true",
    ]
    # a union's members are named once, at the value's own path (not at .int, .list[int])
    assert _errors(_set("solver.refine_from_N", "40")) == [
        'solver.refine_from_N must be an integer or a list of integers (got "40")'
    ]
    # a bound is written "Infinity" and reads back
    data = copy.deepcopy(BASE)
    _set("manipulators.0.workspace", {"x": ["-Infinity", "Infinity"], "y": [-1, 1]})(data)
    assert parse_scenario(data).manipulators[0].workspace.x == (-math.inf, math.inf)


def test_name_problems_name_the_json_path_that_gives_the_name():
    """Duplicates and clashes had the paths 'duplicate' and 'names' (the API's errors[].path),
    and a gripper pair with one of its own fingertips a wrong cause ("a '-' in a name")."""
    data = scenario_dict("capsule_gripper")
    data["objects"].append(copy.deepcopy(data["objects"][0]))
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    assert exc.value.errors[0]["path"] == "objects[1].name"
    data = scenario_dict("capsule_gripper")
    data["contacts"]["pairs"] = [{"a": "G", "b": "O"}, {"a": "G.0", "b": "O"}]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    assert {
        "path": "contacts.pairs[1]",
        "message": "contacts.pairs[1] repeats contact 'G.0-O' of contacts.pairs[0] (a "
        "gripper's pair stands for both its fingertips)",
    } in exc.value.errors, exc.value.errors
    # an end point named twice by two polygons (P with 11 points and P1 both make 'P10')
    data = scenario_dict("capsule_slide_small")
    data["environment"]["polygons"] = [
        {"points": [[0.5 + i, 1.0] for i in range(11)], "prefix": "P"},
        {"points": [[-1.0, 0.5], [-2.0, 0.5]], "prefix": "P1"},
    ]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    assert exc.value.errors[0]["path"] == "environment.polygons[1].prefix"
    assert "end point 'P10'" in exc.value.errors[0]["message"]


def test_a_gripper_pair_name_selects_both_fingertips_in_costs():
    data = scenario_dict("capsule_gripper")
    data["constraints"] = [
        {"kind": "normal_force_sum", "name": "grip", "contacts": ["G-O"], "min": 0.1}
    ]
    parse_scenario(data)  # "names unknown contact 'G-O'" before


def test_tracking_another_object_needs_its_own_goal():
    """The task's terminal value is the task object's: B's polynomial reference had run to
    O's goal."""
    data = scenario_dict("disk_push_small")
    data["objects"].append(
        {"type": "disk", "name": "B", "radius": 0.04, "mass": 0.1, "pose": {"x": 0.25, "y": 0.04}}
    )
    data["cost"].append(
        {
            "kind": "tracking",
            "name": "b_x",
            "object": "B",
            "component": "x",
            "weight": 1.0,
            "reference": {"kind": "polynomial"},
        }
    )
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    messages = [e["message"] for e in exc.value.errors]
    assert any("reference.goal is required: task.terminal is O's, not B's" in m for m in messages)


def test_an_unknown_contact_is_reported_beside_other_cross_section_problems():
    """Any other cross-check problem had turned the unknown-contact checks off."""
    with pytest.raises(ScenarioError) as exc:
        load_scenario(
            "disk_push_small",
            {"manipulators.0.position": [5, 5], "cost.0.contacts": ["H9-O"]},
        )
    assert [e["path"] for e in exc.value.errors] == [
        "manipulators[0].position",
        "cost[0].contacts[0]",
    ]


def test_a_cost_term_may_not_take_an_engine_terms_name_nor_constraints_repeat_one():
    """A time-stepping cost named 'gamma_regularisation' had been replaced by the engine's
    own term of that name: the plan ignored it and the job succeeded."""
    from worker.planning.scenario import ENGINE_COST_TERMS

    data = scenario_dict("capsule_slide_small")
    data["cost"] = [{"kind": "friction_work", "name": ENGINE_COST_TERMS[0], "weight": 1000}]
    data["constraints"] = [
        {"kind": "normal_force_sum", "name": "c", "contacts": ["O.0-floor"], "min": 0.1},
        {"kind": "normal_force_sum", "name": "c", "contacts": ["O.1-floor"], "min": 0.1},
    ]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    paths = {e["path"]: e["message"] for e in exc.value.errors}
    assert (
        "reserved: the time-stepping model adds a term of that name itself" in paths["cost[0].name"]
    )
    assert "repeats constraints[0].name" in paths["constraints[1].name"]


def test_overrides_replace_an_object_of_another_kind_and_an_empty_one_clears():
    """Objects always merged: a waypoint reference over the polynomial one kept its degree
    ("Extra inputs are not permitted"), {} could not clear solver.ipopt, and an index into
    an unset list made an object there ("Input should be a valid list")."""
    ref = {"kind": "waypoints", "points": [[0, 0], [2, 0.05]]}
    sc = load_scenario("disk_push_small", {"cost.3.reference": ref})
    assert sc.cost[3].reference.kind == "waypoints"
    assert load_scenario("disk_two_fingers", {"solver.ipopt": {}}).solver.ipopt == {}
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", {"contacts.pairs.0.mu": 0.5})
    assert "contacts.pairs is not set, so it has no element 0" in exc.value.errors[0]["message"]


def test_tracking_waypoints_lie_within_the_horizon():
    """Times in the wrong unit (ms) were clamped to the first waypoint's value: the term
    pulled x to 0 all the horizon."""
    ref = {"kind": "waypoints", "points": [[-1, 0], [2, 0.05], [50, 0.1]]}
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", {"cost.3.reference": ref})
    assert [e["path"] for e in exc.value.errors] == [
        "cost[3].reference.points[0]",
        "cost[3].reference.points[2]",
    ]
    assert "t = 50 lies outside the horizon [0, 2] s" in exc.value.errors[1]["message"]


def test_the_json_schema_requires_the_tags_the_validator_needs():
    """A capsule, a gripper or a time-stepping model without "type" are read as the union's
    first member (a disk, a point finger, the penalty model) by the validator, and a cost,
    reference or constraint without "kind" is refused; the JSON Schema had accepted them all
    (a capsule matched as a capsule)."""
    from worker.planning.scenario import scenario_json_schema

    defs = scenario_json_schema()["$defs"]
    for name in ("CapsuleObject", "ParallelGripper", "TimeSteppingModel"):
        assert "type" in defs[name]["required"], name
    for name in ("DiskObject", "PointFinger", "PenaltyModel"):  # the defaults need none
        assert "type" not in defs[name].get("required", []), name
    for name in ("ContactForceCost", "TrackingCost", "WaypointReference", "NormalForceSum"):
        assert "kind" in defs[name]["required"], name
    data = scenario_dict("capsule_slide_small")
    del data["objects"][0]["type"]
    with pytest.raises(ScenarioError):
        parse_scenario(data)


def test_an_environment_has_at_most_max_edges():
    """15 000 far-away segments (0.9 MB, under every request limit) had held a worker for
    minutes before its first iteration, its cancel unanswered."""
    from worker.planning.scenario import MAX_EDGES

    data = scenario_dict("disk_push_small")
    data["environment"]["polygons"] = [
        {"points": [[0.01 * i, 1.0] for i in range(MAX_EDGES + 1)], "prefix": "Q"}
    ]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    assert exc.value.errors[0]["message"] == (
        f"environment has {MAX_EDGES + 1} edges (segments and polygon edges together): at "
        f"most {MAX_EDGES}"
    )


def test_a_pair_of_a_body_whose_name_holds_a_dash_is_named_by_its_pair_name():
    """'my-cap-floor' (the capsule my-cap on floor: its two end caps) had been split at its
    first '-' and reported as an unknown contact; 'cap-floor' worked."""
    data = json.loads(json.dumps(scenario_dict("capsule_slide_small")).replace('"O"', '"my-cap"'))
    data["cost"] = [
        {"kind": "friction_work", "name": "fw", "weight": 1.0, "contacts": ["my-cap-floor"]}
    ]
    sc = parse_scenario(data)
    assert sc.resolve_contacts(["my-cap-floor"]) == ["my-cap.0-floor", "my-cap.1-floor"]


def test_an_empty_override_key_is_named():
    """{"": 5} had been "Extra inputs are not permitted" at $, the key unsaid."""
    for key in ("", "horizon..N"):
        with pytest.raises(ScenarioError) as exc:
            load_scenario("disk_push_small", {key: 5})
        assert exc.value.errors[0]["message"] == (
            f"override {key!r}: an empty key, or an empty part of a dotted one"
        )


def test_a_lone_surrogate_is_named_where_it_is():
    """JSON's "\\ud800" (a lone UTF-16 surrogate) as an override key, or in a name, had been
    pydantic's "unable to parse raw data as a unicode string", the key at $."""
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", {"horizon.\ud800": 5})
    assert exc.value.errors == [
        {
            "path": "horizon.\\ud800",
            "message": "override 'horizon.\\ud800': the key holds a lone UTF-16 surrogate",
        }
    ]
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", {"objects.0.name": "a\udc00"})
    assert exc.value.errors == [
        {
            "path": "objects[0].name",
            "message": "objects[0].name must be Unicode text: it holds a lone UTF-16 surrogate",
        }
    ]
    # free text too: a description with one had been accepted, and its result could not
    # be written (the job failed as "the worker process died each time")
    data = scenario_dict("disk_push_small")
    data["description"] = "x\ud800"
    data["objects"][0]["\udc00"] = 1
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    assert [e["path"] for e in exc.value.errors] == ["description", "objects[0].\\udc00"]


def test_pair_mistakes_say_what_is_wrong_and_gravity_is_bounded():
    """A reversed object-edge pair and an object-object pair were "unknown" with no word
    why; a gravity of 1e308 overflowed to inf and ended the solve Invalid_Number_Detected."""

    def errors(overrides: dict) -> list[str]:
        with pytest.raises(ScenarioError) as exc:
            load_scenario("disk_push_small", overrides)
        return [e["message"] for e in exc.value.errors]

    assert (
        "(write object-edge pairs as a=object, b=edge)"
        in errors({"contacts.pairs": [{"a": "floor", "b": "O"}]})[0]
    )
    pairs = [{"a": "H0", "b": "O"}, {"a": "O", "b": "floor"}, {"a": "O", "b": "O"}]
    assert any(
        "(neither contact model has contact between two objects)" in m
        for m in errors({"contacts.pairs": pairs})
    )
    assert errors({"world.gravity": [0, -1e308]}) == [
        "world.gravity[1] Input should be greater than or equal to -1000"
    ]


def test_a_constraint_may_not_take_an_engine_groups_name():
    """A constraint named 'spring' made a second group of that name in the solve report
    (and one named complementarity... lost its multipliers at the time-stepping polish)."""
    from worker.planning.scenario import ENGINE_GROUPS

    for name in ("spring", "complementarity_extra"):
        with pytest.raises(ScenarioError) as exc:
            load_scenario(
                "disk_push_small",
                {
                    "constraints": [
                        {
                            "kind": "normal_force_sum",
                            "name": name,
                            "contacts": ["O-floor"],
                            "min": 0.1,
                        }
                    ]
                },
            )
        assert "is reserved: the engine names a constraint group" in exc.value.errors[0]["message"]
    # every group the engine builds is one of them (both models, refined and screened grids)
    from worker.planning import solve_scenario

    seen: set[str] = set()
    for name, overrides in (
        ("disk_push_small", {"horizon.N": 6}),
        ("disk_three_fingers", {"horizon.N": 6, "solver.refine_from_N": None}),
        ("capsule_gripper", {"horizon.N": 6, "solver.refine_from_N": None}),
        ("capsule_slide_small", {"horizon.N": 6}),
    ):
        sc = load_scenario(name, overrides)
        own = {c.name for c in sc.constraints}
        seen |= {g.name for g in solve_scenario(sc).report.constraint_groups} - own
    assert seen <= ENGINE_GROUPS, seen - ENGINE_GROUPS


def test_the_review_of_the_no_lax_rule_and_the_overrides():
    """Nested number lists (waypoint and polygon points) had still converted true and "1.1";
    a list with one bad item had leaked the union's .int and .list[int] paths; an object of
    another type had merged into one whose type was left to its default; guess.waypoints
    errors had lost the 'waypoints' of their path."""

    def errors(overrides: dict) -> list[str]:
        with pytest.raises(ScenarioError) as exc:
            load_scenario("disk_push_small", overrides)
        return [e["message"] for e in exc.value.errors]

    ref = {"kind": "waypoints", "points": [[0, "0.0"], [2, True]]}
    assert errors({"cost.3.reference": ref}) == [
        'cost[3].reference.points[0][1] must be a number, not the string "0.0"',
        "cost[3].reference.points[1][1] must be a number, not the boolean true",
    ]
    assert errors({"solver.refine_from_N": [10, "15"]}) == [
        'solver.refine_from_N[1] must be a number, not the string "15"'
    ]
    points = [{"t": -1, "q": [0, 0.05, 0]}, {"t": 2, "q": [0.05, 0.05, 0]}]
    assert errors({"guess.waypoints": {"O": points}}) == [
        "guess.waypoints.O[0].t Input should be greater than or equal to 0"
    ]
    base = scenario_dict("disk_push_small")
    del base["contact_model"]["type"]  # read as the penalty model
    merged = merge_overrides(base, {"contact_model": {"type": "time_stepping"}})
    assert merged["contact_model"] == {"type": "time_stepping"}


def test_an_override_key_may_index_a_list_as_the_error_paths_do():
    """'objects[0].mass' (how every error message writes the path) had been refused as
    "objects[0] Extra inputs are not permitted"; only 'objects.0.mass' worked."""
    sc = load_scenario("disk_push_small", {"objects[0].mass": 0.4, "cost[3].weight": 2.0})
    assert sc.objects[0].mass == 0.4 and sc.cost[3].weight == 2.0


def test_a_terminal_pose_inside_an_edge_is_refused():
    """A terminal pose 2 cm into a wall had been queued, and ended Infeasible_Problem_Detected
    with the plan throwing the disk over the wall."""
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", {"task.terminal.y": 0.03})
    assert exc.value.errors[0]["message"] == (
        "task.terminal puts 'O' 20.0 mm into edge 'floor' (at most 0.1 of its radius): no plan "
        "can end there"
    )
    load_scenario("disk_push_small", {"task.terminal.y": 0.047})  # resting on its spring


def test_corner_points_are_the_end_points_no_end_cap_sees():
    from worker.planning.scenario import Environment

    env = Environment.model_validate(
        {
            "polygons": [{"points": [[0, 0], [1, 0], [2, 0], [2, 1]], "closed": True}],
            "segments": [{"name": "s", "a": [2, 1], "b": [3, 1]}],
        }
    )
    # P1 joins two collinear edges (left out); P3 is s.a's point (named once, first)
    assert env.corner_points() == {"s.a": (2, 1), "s.b": (3, 1), "P0": (0, 0), "P2": (2, 0)}
    sc = load_scenario("capsule_slide_small", {"contacts.pairs": None})  # the default ones
    assert sc.contact_names() == ["O.0-floor", "O.1-floor", "O-floor.a", "O-floor.b"]


def test_an_edge_named_as_a_polygon_s_end_point_is_one_problem():
    """A segment 'P0' beside a polygon of prefix 'P' is a name clash, said once: the default
    capsule-corner pair (O, P0) then shares its name with the capsule-edge ones, which is not
    another problem (it had been said too, blaming a '-' in a name)."""
    d = scenario_dict("capsule_slide_small")
    d["contacts"].pop("pairs")
    d["environment"]["segments"].append({"name": "P0", "a": [0.6, 0.0], "b": [0.7, 0.1]})
    d["environment"]["polygons"] = [{"points": [[1.0, 0.0], [1.0, 1.0]]}]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d)
    messages = [e["message"] for e in exc.value.errors]
    assert len(messages) == 1 and "names must be unique" in messages[0], messages


def test_two_end_points_at_one_point_are_not_both_paired_with_a_capsule():
    """A post's end and a leg's start at one point: listing both for one capsule had made
    two identical contacts (twice the iterations); one of them is asked for."""
    d = scenario_dict("capsule_slide_small")
    d["environment"]["segments"] = [
        {"name": "post", "a": [-0.01, 0.0], "b": [0.01, 0.0]},
        {"name": "leg", "a": [0.01, 0.0], "b": [0.01, -0.05]},
    ]
    d["objects"][0]["pose"]["y"] = 0.05
    d["contacts"]["pairs"] = [
        {"a": "O", "b": "post"},
        {"a": "O", "b": "post.b"},
        {"a": "O", "b": "leg.a"},
    ]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d)
    assert [e["message"] for e in exc.value.errors] == [
        "contacts.pairs[2] pairs 'O' with the end point 'leg.a', at the point of 'post.b' "
        "that contacts.pairs[1] pairs it with: one contact there, list one of them"
    ]
    d["contacts"]["pairs"].pop()
    parse_scenario(d)


def test_a_cost_naming_an_end_point_the_defaults_merged_is_told_the_kept_name():
    """A polygon starting at the floor's end: the default contacts pair the capsule with that
    point once, as 'O-floor.b'; a cost naming 'O-P0' is told so."""
    d = scenario_dict("capsule_slide_small")
    d["contacts"].pop("pairs")
    d["environment"]["polygons"] = [{"points": [[0.5, 0.0], [0.5, 0.3]]}]
    d["cost"] = [{"kind": "contact_force", "name": "cf", "weight": 1.0, "contacts": ["O-P0"]}]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d)
    assert [e["message"] for e in exc.value.errors] == [
        "cost[0].contacts[0] names unknown contact 'O-P0' (the end point 'P0' coincides "
        "with 'floor.b': the default contacts name that contact 'O-floor.b')"
    ]
    d["cost"][0]["contacts"] = ["O-floor.b"]
    parse_scenario(d)


def test_a_misspelt_field_is_told_the_field_it_is_close_to():
    """'raduis' had been only "Extra inputs are not permitted" (IPOPT options had a "did
    you mean"): the model at the field's path is found through lists and tagged unions."""

    def mutate(d):
        d["objects"][0]["raduis"] = 0.1
        d["contact_model"]["f_hatt"] = 1.0
        d["cost"][0]["weigth"] = 1.0
        d["task"]["terminal"]["zero_velocty"] = True
        d["horizonn"] = 1
        d["horizon"]["NN"] = 40  # a short name's slip (difflib's ratio 0.67)
        d["manipulators"][0]["workspace"]["qq"] = 1  # nothing close: no hint
        d["manipulators"][0]["workspace"]["z"] = 1  # one letter from both x and y: no hint
        d["objects[x]"] = 1  # a path, not a misspelt name: no hint ('objects' had been one)

    assert sorted(_errors(mutate)) == sorted(
        [
            "objects[0].raduis Extra inputs are not permitted (did you mean 'radius'?)",
            "contact_model.f_hatt Extra inputs are not permitted (did you mean 'f_hat'?)",
            "cost[0].weigth Extra inputs are not permitted (did you mean 'weight'?)",
            "task.terminal.zero_velocty Extra inputs are not permitted "
            "(did you mean 'zero_velocity'?)",
            "horizonn Extra inputs are not permitted (did you mean 'horizon'?)",
            "horizon.NN Extra inputs are not permitted (did you mean 'N'?)",
            "manipulators[0].workspace.qq Extra inputs are not permitted",
            "manipulators[0].workspace.z Extra inputs are not permitted",
            "objects[x] Extra inputs are not permitted",
        ]
    )


@pytest.mark.parametrize(
    ("over", "message"),
    [
        (
            {"task.terminal.x": None},
            "task.terminal.rest_on needs task.terminal.x: the rest height is computed there",
        ),
        (
            {"contact_model": {"type": "time_stepping"}},
            "task.terminal.rest_on ends the object at the static equilibrium of the penalty "
            "model's springs: with contact_model.type 'time_stepping' give task.terminal.y on "
            "the edge instead",
        ),
        (
            {"task.terminal.rest_on": ["floor", "floor"]},
            "task.terminal.rest_on[1] names edge 'floor' again (its spring would count twice)",
        ),
        ({"task.terminal.rest_on": ["roof"]}, "task.terminal.rest_on[0] names unknown edge 'roof'"),
        (
            {"task.terminal.x": 0.9},
            "task.terminal.rest_on[0] names edge 'floor', which is not under the object (x from "
            "-0.4 to 0.4; the object spans x from 0.85 to 0.95 at the end)",
        ),
    ],
)
def test_terminal_rest_on_that_cannot_place_the_end_is_refused(over, message):
    base = {"task.terminal.rest_on": ["floor"], **over}
    if "contact_model" in over:
        base["objects.0.rest_on"] = []
    with pytest.raises(ScenarioError) as exc:
        load_scenario("disk_push_small", base)
    assert message in [e["message"] for e in exc.value.errors]


def test_a_terminal_rest_on_end_is_held_to_the_overlap_rule_once_placed():
    """With task.terminal.rest_on the given y is replaced: y = 0 (50 mm into the floor) had
    been refused, while an end placed 20 mm into a wall was accepted (the rule needs y,
    which only guess.settle computes)."""
    from worker.planning.guess import settle

    over = {"task.terminal.rest_on": ["floor"], "task.terminal.y": 0.0}
    settle(load_scenario("disk_push_small", over))  # accepted: y is computed
    wall = {
        "environment.segments": [
            {"name": "floor", "a": [-0.4, 0.0], "b": [0.4, 0.0]},
            {"name": "wall", "a": [0.08, 0.0], "b": [0.08, 0.3]},
        ],
        "task.terminal.rest_on": ["floor"],
    }
    with pytest.raises(ScenarioError) as exc:
        settle(load_scenario("disk_push_small", wall))
    assert any("into edge 'wall'" in e["message"] for e in exc.value.errors), exc.value.errors


def test_a_terminal_rest_that_cannot_hold_names_the_end_s_fields():
    """equilibrium_height's reasons name the start's fields (pose.y): for the end they are
    task.terminal's."""
    from worker.planning.guess import settle

    over = {
        "environment.segments": [
            {"name": "floor", "a": [-0.5, 0.0], "b": [0.5, 0.0]},
            {"name": "ramp", "a": [0.2, 0.0], "b": [0.6, 0.2]},
        ],
        "contacts.pairs": None,
        "contacts.default_mu": 0.05,
        "task.terminal.rest_on": ["ramp"],
        "task.terminal.x": 0.4,
    }
    with pytest.raises(ScenarioError) as exc:
        settle(load_scenario("disk_push_small", over))
    (msg,) = [e["message"] for e in exc.value.errors]
    assert msg.startswith("task.terminal.rest_on: on edge 'ramp' gravity rolls the object")
    assert msg.endswith("place it with task.terminal.y instead")


def test_a_start_and_an_end_rest_that_cannot_hold_are_both_said():
    """settle had stopped at the first rest it could not place (a helper's world without
    gravity heard only of objects[0].rest_on)."""
    from worker.planning.guess import settle

    over = {"world.gravity": [0.0, 0.0], "task.terminal.rest_on": ["floor"]}
    with pytest.raises(ScenarioError) as exc:
        settle(load_scenario("disk_push_small", over))
    assert [e["path"] for e in exc.value.errors] == ["objects[0].rest_on", "task.terminal.rest_on"]


def test_a_tag_set_alone_replaces_only_a_union_member_object():
    """(review) Relaxation.kind is a field of one model, not a union's tag: setting it had
    cleared the relaxation's other fields; a list as a type had raised TypeError (HTTP 500);
    a typo'd type on a model without one had cleared it (spurious "Field required")."""
    import typing

    from worker.planning import scenario as sm

    tags = {"type": set(), "kind": set()}
    for m in vars(sm).values():
        if isinstance(m, type) and issubclass(m, sm.BaseModel) and m is not sm.Relaxation:
            for tag in tags:
                f = m.model_fields.get(tag) if hasattr(m, "model_fields") else None
                if f is not None and typing.get_origin(f.annotation) is typing.Literal:
                    tags[tag] |= set(typing.get_args(f.annotation))
    assert {k: set(v) for k, v in sm.UNION_TAGS.items()} == tags
    base = {"solver": {"relaxation": {"kind": "scholtes", "rho_end": 1e6}}, "horizon": {"N": 3}}
    merged = merge_overrides(base, {"solver.relaxation.kind": "penalty"})
    assert merged["solver"]["relaxation"] == {"kind": "penalty", "rho_end": 1e6}
    assert merge_overrides(base, {"horizon.type": "x"})["horizon"] == {"N": 3, "type": "x"}
    assert merge_overrides(base, {"horizon.type": ["x"]})["horizon"]["N"] == 3
    assert merge_overrides(base, {"horizon": {"type": ["x"]}})["horizon"]["N"] == 3

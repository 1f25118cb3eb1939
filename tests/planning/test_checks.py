"""The independent checks and the result's fit to its scenario, against plans made wrong on
purpose: each check must fail on the plan it exists to catch."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError

from worker.planning import solve_scenario
from worker.planning.checks import check_result
from worker.planning.library import load_scenario
from worker.planning.result import PlanResult
from worker.planning.scenario import NormalForceSum


@pytest.fixture(scope="module")
def push() -> PlanResult:
    return solve_scenario(load_scenario("disk_push_small"))


@pytest.fixture(scope="module")
def slide() -> PlanResult:
    return solve_scenario(load_scenario("capsule_slide_small"))


def _items(checks) -> dict:  # noqa: ANN001
    return {i.name: i for i in checks.items}


def _edited(result: PlanResult, edit) -> dict:  # noqa: ANN001
    data = json.loads(result.model_dump_json())
    edit(data)
    return data


def test_the_shipped_plans_pass_the_new_checks(push, slide):
    for r in (push, slide):
        assert r.report.success and r.checks.passed, r.problem()
        items = _items(r.checks)
        assert items["reported_contact_values"].value < 1e-12
        assert items["initial_state"].value < 1e-12
    assert _items(push.checks)["penetration_between_knots"].passed


def test_a_finger_inside_the_disk_at_a_knot_fails_the_penalty_checks():
    """Pushed further, the finger zig-zags about its midpoints, where alone the model measures
    its gap: 3 mm there, 14 mm inside the disk at a knot (the spring there would push with
    10^6 N). IPOPT converges; the checks must not pass the plan."""
    r = solve_scenario(load_scenario("disk_push_small", {"task.terminal.x": 0.35}))
    assert r.report.success
    items = _items(r.checks)
    assert not items["penetration"].passed and items["penetration"].value > 0.01
    assert not items["penetration_between_knots"].passed
    assert "H0-O" in items["penetration_between_knots"].where
    assert not r.checks.passed and "penetration" in r.problem()


def _shelf(radius: float) -> dict:
    """A disk dropped from 1 m onto a shelf at 0.5 m, its goal on the floor below: N = 5,
    so that in one step it moves 45 cm and can pass the shelf between two knots."""
    return {
        "name": "shelf",
        "environment": {
            "segments": [
                {"name": "floor", "a": [-0.5, 0], "b": [0.5, 0]},
                {"name": "shelf", "a": [-0.3, 0.5], "b": [0.3, 0.5]},
            ]
        },
        "objects": [{"name": "O", "radius": radius, "mass": 0.2, "pose": {"x": 0, "y": 1.0}}],
        "contacts": {"default_mu": 0.5},
        "contact_model": {"type": "time_stepping"},
        "horizon": {"T": 1.0, "N": 5},
        "task": {"object": "O", "terminal": {"x": 0, "y": radius, "zero_velocity": True}},
        "solver": {"tol": 1e-8},
    }


def test_a_disk_passing_through_an_edge_within_one_step_fails_the_checks():
    """It lands on the shelf, and in the next step its centre moves from above the shelf to
    below it: the samples at a quarter, half and three quarters of that step were all clear
    of the thin shelf, and the plan passed every check."""
    r = solve_scenario(_shelf(0.05))
    q = np.array(r.body("O").q)
    k = int(np.flatnonzero((q[:-1, 1] > 0.5) & (q[1:, 1] < 0.5))[0])  # it crosses in step k
    items = _items(r.checks)
    assert items["penetration"].passed  # at the knots it is clear
    item = items["penetration_between_knots"]
    assert not item.passed and item.value == pytest.approx(0.05)  # the centre on the shelf
    assert f"O-shelf within step {k}" in item.where
    assert not r.checks.passed


def test_a_finger_in_an_object_it_has_no_contact_with_fails_the_time_stepping_checks():
    """No contact models H0 against O; the finger starts 1.5 mm inside the disk and stays:
    the time-stepping penetration check measured edges and objects only."""
    sc = load_scenario("disk_push_small").model_dump(mode="json")
    sc["objects"][0]["rest_on"] = []
    sc["manipulators"][0]["position"] = [0.0, 0.0985]
    sc.update(
        contacts={"default_mu": 1.0, "pairs": [{"a": "O", "b": "floor"}]},
        contact_model={"type": "time_stepping"},
        task={"object": "O", "terminal": {"x": 0.0, "zero_velocity": True}},
        cost=[{"kind": "acceleration", "name": "acc", "weight": 0.01}],
    )
    r = solve_scenario(sc)
    item = _items(r.checks)["penetration"]
    assert not item.passed and item.value > 1e-3
    assert not r.checks.passed


def test_a_capsule_through_a_corner_is_told_the_corner_contacts_its_pairs_left_out(slide):
    """Explicit contacts.pairs drop the default pairs of a capsule's side with the edges' end
    points: a capsule that sank into a shelf's corner was told only "penetration at
    O-shelf", not that listing the pairs had left those contacts out."""
    assert slide.scenario.left_out_corners() == ["O-floor.a", "O-floor.b"]
    assert load_scenario("capsule_slide_small", {"contacts.pairs": None}).left_out_corners() == []
    assert slide.problem() is None  # passing: nothing to say
    failed = slide.model_copy(deep=True)
    failed.checks.passed = _items(failed.checks)["penetration"].passed = False
    assert failed.problem().endswith(
        "; contacts.pairs leaves out O-floor.a, O-floor.b, which the default contacts add (a "
        "capsule's side against an edge's end point: its end caps alone can pass through a "
        "corner)"
    )
    other = slide.model_copy(deep=True)  # another check: no word of corners
    other.checks.passed = _items(other.checks)["terminal_error"].passed = False
    assert "contacts.pairs" not in other.problem()


def test_a_start_faster_than_the_scenario_says_fails_initial_state(push, slide):
    for r, name in ((push, "O"), (slide, "O")):
        sc = r.scenario.model_copy(deep=True)
        obj = next(o for o in sc.objects if o.name == name)
        obj.velocity.vx += 0.3
        items = _items(check_result(sc, r.trajectory))
        assert not items["initial_state"].passed
        assert items["initial_state"].value == pytest.approx(0.3)
    # a finger's first velocity too (the penalty model's hands are controlled from v_0)
    sc = push.scenario.model_copy(deep=True)
    sc.manipulators[0].velocity = (0.05, 0.0)
    assert _items(check_result(sc, push.trajectory))["initial_state"].value == pytest.approx(0.05)


def test_friction_is_checked_against_the_scenarios_mu(push, slide):
    """The checks take μ from the scenario, not from the contact records."""
    for r, key in ((push, "friction_cone_eq3"), (slide, "friction_cone_eq9c")):
        sc = r.scenario.model_copy(deep=True)
        sc.contacts.default_mu = 0.01
        assert not _items(check_result(sc, r.trajectory))[key].passed, key
    # a finger on its cone with forces of ~1.5 % of m g: 3 % less friction than it uses
    # fails (an absolute 1e-3 m g had passed down to 0.94 of the μ solved with)
    sc = push.scenario.model_copy(deep=True)
    sc.contacts.default_mu *= 0.97
    item = _items(check_result(sc, push.trajectory))["friction_cone_eq3"]
    assert not item.passed and "H0-O" in item.where


def test_reported_contact_values_must_be_the_plans_own(push, slide):
    for r in (push, slide):
        for field in ("gap", "sliding_velocity"):
            data = _edited(
                r, lambda d, f=field: d["trajectory"]["contacts"][0][f].__setitem__(3, 0.5)
            )
            rr = PlanResult.model_validate(data)
            assert not _items(check_result(rr.scenario, rr.trajectory))[
                "reported_contact_values"
            ].passed
    # time stepping: ``tangential`` is λ_T+ − λ_T−; the sign flipped is another plan

    def flip(d: dict) -> None:
        for c in d["trajectory"]["contacts"]:
            c["tangential"] = [-x for x in c["tangential"]]

    rr = PlanResult.model_validate(_edited(slide, flip))
    item = _items(check_result(rr.scenario, rr.trajectory))["reported_contact_values"]
    assert not item.passed and item.value > 0.1


@pytest.mark.parametrize(
    ("which", "edit", "message"),
    [
        (
            "slide",
            lambda d: [c.update(tangential_pm=[], gamma=[]) for c in d["trajectory"]["contacts"]],
            "trajectory.contacts[0].tangential_pm (O.0-floor) must hold 40 values",
        ),
        (
            "push",
            lambda d: d["trajectory"]["bodies"][1].update(u=None),
            "trajectory.bodies[1].u (H0) is missing: a hand's accelerations",
        ),
        (
            "push",
            lambda d: d["trajectory"]["contacts"][0].update(a="O", b="H0"),
            "trajectory.contacts[0].a (H0-O) is 'O'; the scenario's is 'H0'",
        ),
        (
            "push",
            lambda d: d["scenario"]["contacts"].update(default_mu=0.05),
            "trajectory.contacts[0].mu (H0-O) is 1; the scenario's is 0.05",
        ),
        (
            "slide",
            lambda d: d["trajectory"]["contacts"][1].update(feature=0),
            "trajectory.contacts[1].feature (O.1-floor) is 0; it is 1",
        ),
        (
            "push",
            lambda d: d["trajectory"]["contacts"][1].update(quantity="impulse"),
            "trajectory.contacts[1].quantity (O-floor) is impulse; this model's is force",
        ),
        (
            "push",
            lambda d: d["trajectory"]["bodies"][0].update(kind="capsule"),
            "trajectory.bodies[0].kind (O) is capsule; it is a disk",
        ),
        (  # relabelled: every check passed, the CSV put x under O.y
            "push",
            lambda d: d["trajectory"]["bodies"][0].update(coordinates=["y", "x", "theta"]),
            "trajectory.bodies[0].coordinates (O) are ['y', 'x', 'theta']; a disk's are",
        ),
        (  # short rows: ecplan check's IndexError
            "push",
            lambda d: d["trajectory"]["bodies"][0].update(
                coordinates=["x", "y"],
                q=[row[:2] for row in d["trajectory"]["bodies"][0]["q"]],
                v=[row[:2] for row in d["trajectory"]["bodies"][0]["v"]],
            ),
            "trajectory.bodies[0].coordinates (O) are ['x', 'y']; a disk's are",
        ),
        (  # the viewer drew every arrow of a capsule's contacts at one wrong point
            "slide",
            lambda d: [
                c.update(point=[], normal_direction=[]) for c in d["trajectory"]["contacts"]
            ],
            "trajectory.contacts[0].point (O.0-floor) must hold 40 values",
        ),
        (
            "push",
            lambda d: d["trajectory"]["suggested"][0].update(object="Z"),
            "trajectory.suggested[0].object is 'Z', not an object of the scenario",
        ),
        (
            "push",
            lambda d: d["trajectory"]["suggested"][0].update(
                values=d["trajectory"]["suggested"][0]["values"][:3]
            ),
            "trajectory.suggested[0].values (O.x) must hold 21 values",
        ),
        (  # the checks take each step as h = T / N; an uneven grid had loaded
            "push",
            lambda d: d["trajectory"]["t"].__setitem__(1, 1e-6),
            "trajectory.t must be the uniform grid k T / N (step 0.1 s): t[1] = 1e-06, not 0.1",
        ),
    ],
)
def test_a_result_whose_records_do_not_fit_its_scenario_is_refused(request, which, edit, message):
    """What the checks would skip or misread (no λ_T± or γ: the friction complementarity
    unevaluated; no u: a hand's dynamics read as NaN, which max() passes over; swapped
    bodies: a traceback) is refused on load, naming the path."""
    r = request.getfixturevalue(which)
    assert r.trajectory.bodies[0].name == "O"
    with pytest.raises(ValidationError) as exc:
        PlanResult.model_validate(_edited(r, edit))
    assert message in str(exc.value)


def test_time_stepping_velocity_is_held_over_each_step(slide):
    """Backward Euler (8a): q moves at v_{k+1} over (t_k, t_{k+1}]."""
    t = slide.trajectory.t
    v = np.asarray(slide.body("O").v)
    mid = 0.5 * (t[0] + t[1])
    assert slide.sample("O", mid, "v") == pytest.approx(list(v[1]))
    assert slide.sample("O", t[0], "v") == pytest.approx(list(v[0]))
    assert slide.sample("O", t[1], "v") == pytest.approx(list(v[1]))
    q0, q1 = (np.asarray(slide.sample("O", x)) for x in (t[0] + 1e-3, t[0] + 2e-3))
    assert (q1 - q0) / 1e-3 == pytest.approx(list(v[1]), rel=1e-6, abs=1e-9)


def test_time_stepping_contacts_are_sampled_over_the_steps_velocity_is(slide):
    """At a knot t_k sample(v) is v_k, the step ending there, while sample_contact gave
    the next step's impulse: a velocity and an impulse of different steps."""
    t = slide.trajectory.t
    c = slide.trajectory.contacts[0]
    for k in (1, 2, len(t) - 1):
        assert slide.sample_contact(c.name, t[k], "normal") == c.normal[k - 1]
        assert slide.sample_contact(c.name, t[k], "gap") == c.gap[k - 1]
    mid = 0.5 * (t[1] + t[2])
    assert slide.sample_contact(c.name, mid, "normal") == c.normal[1]
    assert slide.sample_contact(c.name, t[0], "normal") == c.normal[0]  # the first step


def test_a_time_stepping_hands_u_is_checked_against_its_velocities():
    """u (Δv/h of a velocity-controlled hand) was never read: u of 1000 m/s² against a
    bound of 5, or any other, passed every check and went into the CSV."""
    sc = load_scenario("disk_push_small").model_dump(mode="json")
    sc["objects"][0]["rest_on"] = []
    sc.update(contact_model={"type": "time_stepping"}, horizon={"T": 2.0, "N": 10})
    sc["cost"] = [c for c in sc["cost"] if c["kind"] != "contact_force_rate"]
    r = solve_scenario(sc)
    assert _items(r.checks)["hand_controls"].value < 1e-9
    bad = _edited(r, lambda d: d["trajectory"]["bodies"][1]["u"].__setitem__(3, [1000, -1000]))
    edited = PlanResult.model_validate(bad)
    item = _items(check_result(edited.scenario, edited.trajectory))["hand_controls"]
    assert not item.passed and item.value > 50


def test_a_failed_check_says_where(push):
    """Which contact or body, which interval or knot: a failed check had named only itself
    and its value (and the CLI printed no more)."""
    data = _edited(
        push,
        lambda d: d["trajectory"]["bodies"][0]["q"][10].__setitem__(
            1, d["trajectory"]["bodies"][0]["q"][10][1] - 0.006
        ),
    )
    r = PlanResult.model_validate(data)
    items = _items(check_result(r.scenario, r.trajectory))
    assert items["penetration"].where == "O-floor, knot 10 (t = 1.000 s)"
    assert items["dynamics_residual_eq6"].where.startswith("body O, interval ")
    r = r.model_copy(update={"checks": check_result(r.scenario, r.trajectory)})
    assert "penetration 0.00947 > 0.008 (O-floor, knot 10 (t = 1.000 s))" in r.problem()


def test_the_scenarios_normal_force_sums_are_checked(push, slide):
    """Sec. 4.1's sums of normal forces >= min (scenario ``constraints``) were enforced in
    the NLP only: a plan breaking them passed every check."""
    for r, contact in ((push, "H0-O"), (slide, "O.0-floor")):
        assert "normal_force_sums" not in _items(r.checks)  # the scenario has none
        sc = r.scenario.model_copy(deep=True)
        sc.constraints = [NormalForceSum(name="always", contacts=[contact], min=50.0)]
        item = _items(check_result(sc, r.trajectory))["normal_force_sums"]
        assert not item.passed and item.where.startswith("constraint always, interval ")
        weight = sc.force_scale()
        assert item.value == pytest.approx(50.0 / weight, rel=0.2)


def test_time_stepping_midstep_penetration_is_checked(slide):
    """contact_model.midstep_penetration bounds each contact's gap at the steps' midpoints
    in the NLP; the checks took the general 2 mm between the knots for it."""
    assert "midstep_penetration" not in _items(slide.checks)
    sc = slide.scenario.model_copy(deep=True)
    sc.contact_model.midstep_penetration = 1e-3
    assert _items(check_result(sc, slide.trajectory))["midstep_penetration"].passed

    def sink(d: dict) -> None:  # knot 8 2 mm lower, knot 9 too: their midpoint 2 mm in
        for k in (8, 9):
            d["trajectory"]["bodies"][0]["q"][k][1] -= 0.002

    r = PlanResult.model_validate(_edited(slide, sink))
    item = _items(check_result(sc, r.trajectory))["midstep_penetration"]
    assert not item.passed and item.value > 1.5e-3
    assert "interval 8 " in item.where and "-floor" in item.where

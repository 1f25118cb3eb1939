"""Hands kept off the environment (``environment_clearance``): rows, solve, checks."""

import json

import casadi as ca
import numpy as np
import pytest

from worker.planning import reference as ref
from worker.planning import solve_scenario
from worker.planning.checks import check_result
from worker.planning.library import load_scenario, scenario_dict
from worker.planning.result import Trajectory
from worker.planning.scenario import ScenarioError, parse_scenario
from worker.planning.solve import Planner
from worker.planning.system import System
from worker.planning.timestepping import TimeSteppingTranscription


def _with_clearance(name: str, clearance: float, N: int | None = None):
    """A bundled scenario whose hands all keep ``clearance`` from the environment."""
    d = scenario_dict(name)
    for m in d["manipulators"]:
        m["environment_clearance"] = clearance
    if N is not None:
        d["horizon"]["N"] = N
        d["solver"].pop("refine_from_N", None)
    return parse_scenario(d)


def test_off_by_default_adds_no_rows_and_no_check_items():
    sc = load_scenario("disk_two_fingers", {"horizon.N": 6, "solver.refine_from_N": None})
    p = Planner(sc)
    assert "hand_clearance" not in [g.name for g in p.tr.groups]
    assert p.tr.n_clearance_rows == 0


@pytest.fixture(scope="module")
def pushes():
    """disk_push_small without a clearance (its finger dips to ~6.6 cm above the floor) and
    with 7 cm."""
    return solve_scenario(load_scenario("disk_push_small")), solve_scenario(
        _with_clearance("disk_push_small", 0.07)
    )


def test_the_constraint_keeps_the_finger_off_the_floor(pushes):
    free, kept = pushes
    assert free.report.success and kept.report.success and kept.checks.passed
    assert np.asarray(free.body("H0").q)[:, 1].min() < 0.069  # it binds
    assert np.asarray(kept.body("H0").q)[:, 1].min() >= 0.07 - 1e-6  # floor: y = 0
    items = {c.name: c for c in kept.checks.items}
    assert items["hand_clearance"].passed and items["hand_path_crosses_environment"].passed
    assert "hand_clearance" not in {c.name for c in free.checks.items}
    assert o_reaches_goal(kept)


def o_reaches_goal(r) -> bool:
    return abs(np.asarray(r.body("O").q)[-1, 0] - 0.05) < 1e-6


@pytest.mark.parametrize(
    ("y", "failed"),
    [
        (0.05, {"hand_clearance"}),  # above the floor, too close
        (-0.02, {"hand_clearance", "hand_path_crosses_environment"}),  # through the floor
    ],
)
def test_checks_catch_a_finger_too_close_or_through_the_floor(pushes, y, failed):
    _, kept = pushes
    bad = json.loads(kept.trajectory.model_dump_json())
    h0 = next(b for b in bad["bodies"] if b["name"] == "H0")
    h0["q"][10][1] = y
    checks = check_result(kept.scenario, Trajectory.model_validate(bad))
    clearance_failed = {c.name for c in checks.items if not c.passed and c.name.startswith("hand_")}
    assert clearance_failed == failed and not checks.passed


def test_gripper_rows_are_the_fingertips_distances_to_every_edge():
    """Time-stepping model: per step, per fingertip, at s points of its straight path from
    q_k and at q_{k+1}, per edge, (distance − c) / L, against the numpy reference at the
    initial guess; s makes the sub-steps shorter than 2 c under the hand's speed bound."""
    sc = _with_clearance("capsule_gripper", 0.05, N=12)
    tr = TimeSteppingTranscription(System.of(sc))
    nlp = tr.build()
    edges = sc.edges()
    g_spec = sc.manipulators[0]
    s = tr.clearance_samples(g_spec)
    v_tip = np.sqrt(2) * g_spec.max_velocity + g_spec.max_opening_velocity
    v_tip += g_spec.opening_range[1] * g_spec.max_angular_velocity
    assert g_spec.max_tip_speed() == pytest.approx(v_tip)
    assert s >= 1 and tr.h * v_tip / (s + 1) < 2 * 0.05 <= tr.h * v_tip / s
    grp = next(g for g in tr.groups if g.name == "hand_clearance")
    assert grp.rows.size == 12 * 2 * (s + 1) * len(edges)
    assert np.all(grp.lb == 0) and np.all(grp.ub > 1e9)
    params = tr.stage_params()[0][1]  # (σ, ε) of the first stage
    v = tr.initial_guess(params)
    g = np.array(ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])(v, params)).ravel()
    q = np.asarray(tr.decode(v, params).bodies[1].q)  # the gripper's knots
    L = tr.system.scaling.length
    want = []
    for k in range(12):
        for j in (0, 1):
            a, b = ref.gripper_fingertip(q[k], j), ref.gripper_fingertip(q[k + 1], j)
            for i in range(1, s + 2):
                p = a + (b - a) * i / (s + 1)
                for e in edges:
                    d = np.linalg.norm(p - ref.closest_on_segment(e.a, e.b, p))
                    want.append((d - 0.05) / L)
    # the engine's closest point is smoothed within 2 mm inside a segment's ends
    assert g[grp.rows] == pytest.approx(want, abs=1e-4)


def test_a_clearance_needing_too_many_points_per_step_is_rejected_with_the_minimum():
    """capsule_gripper at N = 4: h = 1.25 s, fingertip speed bound 1.37 m/s, so 5 cm would
    need 17 points per step; the message gives the smallest clearance that fits."""
    with pytest.raises(ScenarioError) as exc:
        _with_clearance("capsule_gripper", 0.05, N=4)
    (msg,) = [e["message"] for e in exc.value.errors]
    assert "manipulators[0].environment_clearance 0.05 m needs 17 points per step" in msg
    c_min = float(msg.split("use at least ")[1].split(" m")[0])
    # the value given fits as it is written (it had been rounded to nearest: below the bound)
    assert _with_clearance("capsule_gripper", c_min, N=4).manipulators[0]
    assert c_min == pytest.approx(1.25 * 1.367 / (2 * 9), rel=1e-3)
    # disk_push_small: 0.0039 m was suggested for 0.001 m and then refused in turn
    sc = scenario_dict("disk_push_small")
    sc["manipulators"][0].update(max_velocity=0.5, environment_clearance=0.001)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(sc)
    msg = " ".join(e["message"] for e in exc.value.errors)
    fits = msg.split("use at least ")[1].split(" m")[0]
    sc["manipulators"][0]["environment_clearance"] = float(fits)
    assert parse_scenario(sc).manipulators[0].environment_clearance == float(fits)

"""Paper tasks A.2 (sec. 6.1.2), B.1 and B.2 (sec. 6.2) end to end through the CLI.

Each must exit 0 (converged, every independent check passed), with the behaviour issue 4 asks
for visible in the trajectory: A.2 pushes on at least two different environment edges; B.1 and
B.2 turn the disk by 2 pi with a finger gait (every finger breaks and remakes contact); B.1
keeps every pairwise normal-force sum >= epsilon.
"""

import numpy as np
import pytest
from cli_plan import plan_via_cli

from worker.planning.result import PlanResult

pytestmark = [pytest.mark.paper, pytest.mark.timeout(3000)]  # A.2 takes ~6 min alone


_PLANS: dict[str, tuple[int, PlanResult]] = {}


def _plan(name: str, tmp_path_factory) -> tuple[int, PlanResult]:
    """One CLI solve per scenario and test session, shared by the tests of that task."""
    if name not in _PLANS:
        _PLANS[name] = plan_via_cli(name, tmp_path_factory.mktemp(name), timeout=3000)
    return _PLANS[name]


def _gait(on: np.ndarray) -> bool:
    """An interval without contact between two intervals with contact."""
    idx = np.nonzero(on)[0]
    return idx.size > 0 and bool(np.any(~on[idx[0] : idx[-1] + 1]))


def _assert_converged(code: int, r: PlanResult) -> None:
    failed = [c.name for c in r.checks.items if not c.passed]
    assert r.report.success, r.report.status
    assert not failed, failed
    assert code == 0
    items = {c.name: c for c in r.checks.items}
    assert items["terminal_error"].value <= 1e-3
    assert items["terminal_velocity"].value <= 1e-3


def test_a2_capsule_gripper_converges(tmp_path_factory):
    code, r = _plan("capsule_gripper", tmp_path_factory)
    _assert_converged(code, r)
    assert r.report.complementarity_residual <= 1e-6
    assert r.report.stages[-1].params["sigma"] <= 1e-8
    impulse0 = r.scenario.objects[0].mass * 9.81 * r.scenario.horizon.h  # m g h
    floor = [c for c in r.trajectory.contacts if c.b == "P2P3"]
    assert max(max(c.normal) for c in floor) > 0.1 * impulse0  # the floor carries it
    fingers = [c for c in r.trajectory.contacts if c.kind == "finger"]
    assert all(max(c.normal) > 0.1 * impulse0 for c in fingers)  # both fingertips push


def test_a2_capsule_gripper_exploits_the_environment(tmp_path_factory):
    """Impulses from at least two different edges (the step corner's own contact O-P4 is
    not counted as an edge), each above 1 % of m g h."""
    code, r = _plan("capsule_gripper", tmp_path_factory)
    _assert_converged(code, r)
    impulse0 = r.scenario.objects[0].mass * 9.81 * r.scenario.horizon.h  # m g h
    edges = {e.name for e in r.scenario.edges()}
    pushed = {
        c.b
        for c in r.trajectory.contacts
        if c.kind == "environment" and c.b in edges and max(c.normal) > 1e-2 * impulse0
    }
    assert len(pushed) >= 2, pushed
    assert "P2P3" in pushed  # the floor


def _assert_disk_turned(code: int, r: PlanResult) -> None:
    _assert_converged(code, r)
    theta = np.asarray(r.body("O").q)[:, 2]
    assert theta[-1] == pytest.approx(2 * np.pi, abs=1e-3)
    if r.scenario.contact_model.type == "penalty":
        for con in r.scenario.constraints:
            total = sum(np.asarray(r.contact(n).normal) for n in con.contacts)
            assert total.min() >= con.min * (1 - 1e-6)
    else:
        assert r.report.complementarity_residual <= 1e-6
        h = r.scenario.horizon.h
        for con in r.scenario.constraints:  # impulses: the mean force over a step >= ε
            total = sum(np.asarray(r.contact(n).normal) for n in con.contacts)
            assert total.min() >= con.min * h * (1 - 1e-6)


def _assert_finger_gait(r: PlanResult) -> None:
    for c in r.trajectory.contacts:
        # no contact: the finger is off the disk (penalty model: a positive gap, where the
        # spring force is below f_N0; time-stepping: a positive gap and no impulse)
        on = np.asarray(c.gap) <= 0.0
        if c.quantity == "impulse":
            on = on | (np.asarray(c.normal) > 0)
        assert _gait(on), f"{c.name} never breaks and remakes contact"


def test_b1_disk_three_fingers_finger_gait(tmp_path_factory):
    code, r = _plan("disk_three_fingers", tmp_path_factory)
    _assert_disk_turned(code, r)
    _assert_finger_gait(r)


def test_b2_disk_three_fingers_sliding_converges(tmp_path_factory):
    code, r = _plan("disk_three_fingers_sliding", tmp_path_factory)
    _assert_disk_turned(code, r)
    slid = [  # sliding is allowed and used: a finger moving on the disk while it pushes
        c.name
        for c in r.trajectory.contacts
        if np.any((np.asarray(c.normal) > 0) & (np.abs(c.sliding_velocity) > 1e-3))
    ]
    assert slid, "no finger slides on the disk"


def test_b2_disk_three_fingers_sliding_finger_gait(tmp_path_factory):
    """Every finger steps (the friction-work term of the scenario makes sliding under load
    cost what it dissipates; without it H1 slides back along the disk instead)."""
    code, r = _plan("disk_three_fingers_sliding", tmp_path_factory)
    _assert_disk_turned(code, r)
    _assert_finger_gait(r)
    assert r.report.cost_terms["friction_work"] > 0


def _path(r: PlanResult) -> list:
    return [(s.name, s.iterations) for s in r.report.stages] + [r.report.objective]


@pytest.mark.parametrize(
    "name", ["capsule_gripper", "disk_three_fingers", "disk_three_fingers_sliding"]
)
def test_the_same_path_where_numpy_computes_as_on_a_generic_cpu(
    name, tmp_path_factory, generic_cpu_env
):
    """The plan does not depend on what numpy chooses by the CPU (worker/planning/libm.py):
    with numpy's loops and BLAS kernels as on a generic x86-64 CPU, the same iterations in
    every stage and the same objective to the bit."""
    _, r = _plan(name, tmp_path_factory)
    code, g = plan_via_cli(
        name, tmp_path_factory.mktemp(f"{name}-generic"), timeout=3000, env=generic_cpu_env
    )
    assert code == 0
    assert _path(g) == _path(r)

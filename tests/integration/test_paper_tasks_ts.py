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

pytestmark = pytest.mark.paper

# Acceptance tests of issue 4 that do not pass yet. They are deselected from the default run
# (pyproject: -m "not open_issue") because they are known to fail. A.2 (~8 min) ends with a
# physically valid plan (every independent check passes, complementarity ~1e-10) but IPOPT
# stops at its acceptable level on the N = 160 grid, and only the floor carries impulses.
# B.2 (~2.5 min) converges; fingers H0 and H2 break and remake contact, H1 slides throughout.
# Run them with `pytest -m open_issue`.
OPEN_A2 = pytest.mark.open_issue(reason="issue 4: capsule_gripper (A.2) stops at acceptable level")
OPEN_B2 = pytest.mark.open_issue(reason="issue 4: B.2 converges, but finger H1 never lifts off")


def _plan(name: str, tmp_path) -> tuple[int, PlanResult]:
    return plan_via_cli(name, tmp_path, timeout=3000)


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


@OPEN_A2
def test_a2_capsule_gripper_exploits_the_environment(tmp_path):
    code, r = _plan("capsule_gripper", tmp_path)
    _assert_converged(code, r)
    assert r.report.complementarity_residual <= 1e-6
    assert r.report.stages[-1].params["sigma"] <= 1e-8
    impulse0 = r.scenario.objects[0].mass * 9.81 * r.scenario.horizon.h  # m g h
    pushed = {
        c.b
        for c in r.trajectory.contacts
        if c.kind == "environment" and max(c.normal) > 1e-3 * impulse0
    }
    assert len(pushed) >= 2, pushed
    assert "P2P3" in pushed  # the floor


@pytest.mark.parametrize(
    "name", ["disk_three_fingers", pytest.param("disk_three_fingers_sliding", marks=OPEN_B2)]
)
def test_b_disk_three_fingers_finger_gait(tmp_path, name):
    code, r = _plan(name, tmp_path)
    _assert_converged(code, r)
    theta = np.asarray(r.body("O").q)[:, 2]
    assert theta[-1] == pytest.approx(2 * np.pi, abs=1e-3)
    for c in r.trajectory.contacts:
        # no contact: the finger is off the disk (penalty model: a positive gap, where the
        # spring force is below f_N0; time-stepping: a positive gap and no impulse)
        on = np.asarray(c.gap) <= 0.0
        if c.quantity == "impulse":
            on = on | (np.asarray(c.normal) > 0)
        assert _gait(on), f"{c.name} never breaks and remakes contact"
    if r.scenario.contact_model.type == "penalty":
        for con in r.scenario.constraints:
            total = sum(np.asarray(r.contact(n).normal) for n in con.contacts)
            assert total.min() >= con.min * (1 - 1e-6)
    else:
        assert r.report.complementarity_residual <= 1e-6

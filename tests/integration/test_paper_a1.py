"""Paper task A.1 (sec. 6.1.1) end to end through the CLI, as a user runs it.

`ecplan plan disk_two_fingers` must converge with every independent check passing, and the
emergent behaviour of the paper must show in the trajectory: H0 reaches the disk first and
rolls it up e1, H1 takes over and carries it at the end.
"""

import json

import numpy as np
import pytest
from cli_plan import plan_via_cli

from worker.planning.reference import funnel_bound
from worker.planning.result import PlanResult

pytestmark = pytest.mark.paper


def _plan(name: str, tmp_path) -> tuple[int, PlanResult]:
    return plan_via_cli(name, tmp_path, timeout=1500)


@pytest.fixture(scope="module")
def a1(tmp_path_factory):
    return _plan("disk_two_fingers", tmp_path_factory.mktemp("a1"))


def _onset(contact, threshold):
    t = None
    for k, f in enumerate(contact.normal):
        if f > threshold:
            t = k
            break
    return t


def test_a1_converges_and_checks_pass(a1):
    code, r = a1
    assert code == 0
    assert r.report.success and r.report.status == "Solve_Succeeded"
    assert r.checks.passed
    items = {c.name: c for c in r.checks.items}
    assert items["terminal_error"].value <= 1e-3
    assert items["terminal_velocity"].value <= 1e-3
    # the fine grid's NLP (N = 180): 14 states per knot, 20 controls per interval (finger
    # accelerations, f_N, f_T, lifted g_N and slip of four contacts; midpoints not lifted)
    assert r.report.n_variables == 181 * 14 + 180 * 20


def test_a1_h0_first_then_h1_carries(a1):
    _, r = a1
    mg = r.scenario.objects[0].mass * 9.81
    h0, h1 = r.contact("H0-O"), r.contact("H1-O")
    k0, k1 = _onset(h0, 0.05 * mg), _onset(h1, 0.05 * mg)
    assert k0 is not None and k1 is not None and k0 < k1  # H0's force is positive first
    assert max(h0.normal[-10:]) < 1e-3 * mg  # H0 has let go at the end
    assert min(h1.normal[-10:]) > 0.02 * mg  # H1 holds the disk at the end


def test_a1_rolls_on_e1_inside_the_funnel(a1):
    _, r = a1
    cm = r.scenario.contact_model
    mg = r.scenario.objects[0].mass * 9.81
    e1 = r.contact("O-e1")
    q = np.array(r.body("O").q)
    moving = np.abs(np.diff(q[:, 0])) > 1e-5
    fn = np.array(e1.normal)
    gap = np.array(e1.gap)
    # e1 supports the disk while it moves: never more than 2 mm (0.02 r) above it, and
    # loaded on most intervals (during the hand-over H1 briefly takes most of the weight)
    assert gap[moving].max() < 0.02 * r.scenario.objects[0].radius
    assert (fn[moving] > 0.05 * mg).mean() > 0.8
    slip = np.abs(np.array(e1.sliding_velocity))
    assert np.all(slip <= funnel_bound(np.array(e1.gap), cm.c1, cm.c2, cm.c3) + 1e-6)
    assert q[-1, 2] < -2.0  # it rolled (clockwise, up the slope), not slid


def test_a1_takes_the_same_path_where_numpy_computes_as_on_a_generic_cpu(
    a1, tmp_path, generic_cpu_env
):
    """With numpy's loops and BLAS kernels as on a generic x86-64 CPU: the same iterations in
    every stage and the same objective to the bit (worker/planning/libm.py)."""
    _, r = a1
    code, g = plan_via_cli("disk_two_fingers", tmp_path, timeout=1500, env=generic_cpu_env)
    assert code == 0
    path = [(s.name, s.iterations) for s in r.report.stages] + [r.report.objective]
    assert [(s.name, s.iterations) for s in g.report.stages] + [g.report.objective] == path


def test_a1_lift_variant_converges(tmp_path):
    code, r = _plan("disk_two_fingers_lift", tmp_path)
    assert r.report.success, r.report.status
    assert r.checks.passed
    assert code == 0
    mg = r.scenario.objects[0].mass * 9.81
    e1 = np.array(r.contact("O-e1").normal)
    h0, h1 = np.array(r.contact("H0-O").normal), np.array(r.contact("H1-O").normal)
    mid = slice(len(e1) // 4, 3 * len(e1) // 4)
    e0 = np.array(r.contact("O-e0").normal)
    assert max(e0[mid].max(), e1[mid].max()) < 0.05 * mg  # lifted: no edge carries the disk
    # lifted by the fingers: with no edge loaded, the checks (eq. 6) say their forces carry
    # the weight; both take part (a re-grasp, one finger letting go briefly, is allowed)
    assert np.all(h0[mid] + h1[mid] > 0.05 * mg)
    assert min((h0[mid] > 0.01 * mg).mean(), (h1[mid] > 0.01 * mg).mean()) > 0.5
    json.dumps(r.report.model_dump())

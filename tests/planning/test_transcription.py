"""Structure of the penalty transcription, without solving."""

import casadi as ca
import numpy as np
import pytest

from worker.planning.library import load_scenario
from worker.planning.penalty import PenaltyTranscription
from worker.planning.system import System


@pytest.fixture(scope="module", params=["disk_push_small", "disk_two_fingers"])
def built(request):
    sc = load_scenario(request.param)
    tr = PenaltyTranscription(System.of(sc))
    nlp = tr.build()
    return sc, tr, nlp


def test_variable_and_constraint_counts(built):
    sc, tr, nlp = built
    nb = len(sc.objects)
    nf = len(sc.manipulators)
    nc = len(sc.contact_pairs())
    nx = 6 * nb + 4 * nf
    nu = 2 * nf + 4 * nc  # accelerations, f_N, f_T, lifted g_N and slip
    N = sc.horizon.N
    # midpoint states are variables (with their rows) unless the grid is refined
    lifted = sc.solver.refine_from_N is None
    assert tr.layout.lift_mid is lifted
    nm = nx if lifted else 0
    assert tr.n == (N + 1) * nx + N * (nm + nu) == nlp["x"].numel()
    per_stage = nx + nm + nc + nc + nc + 2 * nc + 2 * nc
    assert nlp["g"].numel() == N * per_stage + N * len(sc.constraints)
    assert tr.lbg.size == tr.ubg.size == nlp["g"].numel()


def test_groups_partition_the_constraints(built):
    _, tr, nlp = built
    rows = np.concatenate([g.rows for g in tr.groups])
    assert np.array_equal(np.sort(rows), np.arange(nlp["g"].numel()))
    names = [g.name for g in tr.groups]
    mid = ["midpoint"] if tr.layout.lift_mid else []
    expected = ["dynamics", *mid, "gap", "slip", "spring", "friction_cone", "funnel"]
    assert names[: len(expected)] == expected


def test_jacobian_is_sparse_and_banded(built):
    sc, tr, nlp = built
    jac = ca.jacobian(nlp["g"], nlp["x"]).sparsity()
    density = jac.nnz() / (jac.size1() * jac.size2())
    assert density < 0.05
    # stage k's constraints only touch stage k's block and x_{k+1}: bandwidth ~ 2 blocks
    rows, cols = np.array(jac.get_triplet())
    nw = tr.layout.nw
    ng = (tr.lbg.size - sc.horizon.N * len(sc.constraints)) // sc.horizon.N
    stage_of_row = rows // ng
    stage_of_col = cols // nw
    mask = rows < sc.horizon.N * ng
    assert np.all(stage_of_col[mask] - stage_of_row[mask] <= 1)
    assert np.all(stage_of_col[mask] >= stage_of_row[mask])


def test_initial_state_and_terminal_task_are_bounds(built):
    sc, tr, _ = built
    X_lo, _, _ = tr.layout.split(tr.lbx)
    X_hi, _, _ = tr.layout.split(tr.ubx)
    np.testing.assert_array_equal(X_lo[:, 0], X_hi[:, 0])
    obj_x = 0  # the object's x is the first state
    assert X_lo[obj_x, -1] == X_hi[obj_x, -1] == pytest.approx(sc.task.terminal.x / tr.x_scale[0])


def test_equilibrium_initial_state_balances_gravity():
    """rest_on: the computed height makes the springs carry the weight (eq. 2)."""
    from worker.planning.guess import settle
    from worker.planning.reference import disk_segment, spring_force

    sc = settle(load_scenario("disk_two_fingers"))
    o = sc.objects[0]
    cm = sc.contact_model
    total = np.zeros(2)
    for e in sc.edges():
        gap, n, _ = disk_segment(np.array([o.pose.x, o.pose.y]), o.radius, e.a, e.b)
        total += spring_force(gap, cm.f_N0, cm.f_hat, cm.g_hat) * n
    assert total[1] == pytest.approx(o.mass * 9.81, rel=1e-9)
    assert abs(total[0]) < 1e-9  # symmetric groove
    assert 0.0 < (o.radius / np.cos(np.arctan(0.35 / 0.6))) - o.pose.y < 0.01


def test_decoded_contact_values_are_the_knots_midpoints_not_the_lifted_ones():
    """A plan that did not converge can hold its lifted midpoints x̄_k off (x_k + x_{k+1})/2:
    the result's contact values had been those of x̄_k, so reported_contact_values (against
    the result's q) failed beside the violated midpoint group, cluttering the report."""
    from worker.planning.checks import check_result
    from worker.planning.guess import settle

    sc = settle(load_scenario("disk_push_small"))
    tr = PenaltyTranscription(System.of(sc))
    tr.build()
    assert tr.layout.lift_mid
    params = tr.stage_params()[-1][1]
    v = tr.initial_guess(params)
    X, U = tr.layout.split(v)[0], tr.layout.split(v)[2]
    Xm = 0.5 * (X[:, :-1] + X[:, 1:])
    Xm[:2] += 0.3  # the object's and a finger's lifted midpoints moved off
    traj = tr.decode(tr.layout.join(X, U, Xm), params)
    rep = next(c for c in check_result(sc, traj).items if c.name == "reported_contact_values")
    assert rep.passed, rep

"""Independent verification of a returned trajectory, numpy only.

Re-evaluates the physics of the penalty model from the trajectory (knot states, finger
accelerations, contact forces) with the exact geometry of ``reference`` — not the CasADi
graph that was optimised. Each check has a value, a tolerance and a verdict.
"""

from __future__ import annotations

import numpy as np

from worker.planning import reference as ref
from worker.planning.result import CheckItem, Checks, Trajectory
from worker.planning.scenario import Scenario

# Tolerances, in physical units (documented per check below).
TOL_DYNAMICS = 1e-4  # m, m/s, rad, rad/s per interval, relative to L for lengths
TOL_FORCE = 1e-3  # fraction of m g
TOL_SLIP = 1e-4  # m/s above the funnel bound
TOL_BOUNDS = 1e-6
TOL_TERMINAL = 1e-3  # m, rad, m/s


def _item(name: str, value: float, tol: float, detail: str = "") -> CheckItem:
    value = float(value)
    return CheckItem(
        name=name, value=value, tolerance=tol, passed=bool(value <= tol), detail=detail
    )


def check_result(sc: Scenario, traj: Trajectory) -> Checks:
    t = np.asarray(traj.t)
    h = np.diff(t)
    bodies = {b.name: b for b in traj.bodies}
    edges = {e.name: e for e in sc.edges()}
    obj_specs = {o.name: o for o in sc.objects}
    finger_specs = {m.name: m for m in sc.manipulators}
    cm = sc.contact_model
    g = np.asarray(sc.world.gravity, float)
    task_obj = sc.task_object()
    L = task_obj.size
    F = task_obj.mass * float(np.hypot(*g))
    items: list[CheckItem] = []

    q = {n: np.asarray(b.q, float) for n, b in bodies.items()}
    v = {n: np.asarray(b.v, float) for n, b in bodies.items()}
    qm = {n: 0.5 * (a[:-1] + a[1:]) for n, a in q.items()}  # x̄_k of the midpoint rule
    vm = {n: 0.5 * (a[:-1] + a[1:]) for n, a in v.items()}

    # contact geometry at midpoints, exact
    wrench = {n: np.zeros((len(h), 3)) for n in obj_specs}
    spring_err = cone_err = slip_err = 0.0
    min_gap = np.inf
    for c in traj.contacts:
        fN, fT = np.asarray(c.normal), np.asarray(c.tangential)
        if c.kind == "finger":
            o = obj_specs[c.b]
            gap, n, p = ref.disk_point(qm[c.b][:, :2], o.radius, qm[c.a])
            v_other = vm[c.a]
            oname = c.b
        else:
            o = obj_specs[c.a]
            e = edges[c.b]
            gap, n, p = ref.disk_segment(qm[c.a][:, :2], o.radius, e.a, e.b)
            v_other = np.zeros((len(h), 2))
            oname = c.a
        center = qm[oname][:, :2]
        slip = ref.slip(n, p, v_other, center, vm[oname][:, :2], vm[oname][:, 2])
        force = fN[:, None] * n + fT[:, None] * ref.perp(n)
        r = p - center
        wrench[oname][:, :2] += force
        wrench[oname][:, 2] += r[:, 0] * force[:, 1] - r[:, 1] * force[:, 0]
        spring = ref.spring_force(gap, cm.f_N0, cm.f_hat, cm.g_hat)  # eq. (2)
        spring_err = max(spring_err, float(np.max(np.abs(fN - spring)) / F))
        cone_err = max(cone_err, float(np.max(np.abs(fT) - c.mu * fN)) / F)  # eq. (3)
        bound = ref.funnel_bound(gap, cm.c1, cm.c2, cm.c3)  # eq. (5)
        slip_err = max(slip_err, float(np.max(np.abs(slip) - bound)))  # eq. (4)
        min_gap = min(min_gap, float(gap.min()))

    # dynamics residual of eq. (6): x_{k+1} - x_k - h F(x̄_k, u_k)
    dyn = 0.0
    for name, spec in obj_specs.items():
        m, inertia = spec.mass, spec.inertia_value
        acc = np.column_stack(
            [
                wrench[name][:, 0] / m + g[0],
                wrench[name][:, 1] / m + g[1],
                wrench[name][:, 2] / inertia,
            ]
        )
        rq = q[name][1:] - q[name][:-1] - h[:, None] * vm[name]
        rv = v[name][1:] - v[name][:-1] - h[:, None] * acc
        rq[:, :2] /= L
        rv[:, :2] /= L
        dyn = max(dyn, float(np.abs(rq).max()), float(np.abs(rv).max()))
    for name in finger_specs:
        a = np.asarray(bodies[name].u, float)
        rq = (q[name][1:] - q[name][:-1] - h[:, None] * vm[name]) / L
        rv = (v[name][1:] - v[name][:-1] - h[:, None] * a) / L
        dyn = max(dyn, float(np.abs(rq).max()), float(np.abs(rv).max()))
    items.append(
        _item(
            "dynamics_residual_eq6",
            dyn,
            TOL_DYNAMICS,
            "implicit midpoint rule, lengths relative to L",
        )
    )
    items.append(_item("spring_law_eq2", spring_err, TOL_FORCE, "|f_N - f_N(g_N(x̄))| / (m g)"))
    items.append(_item("friction_cone_eq3", max(cone_err, 0.0), TOL_FORCE, "(|f_T| - μ f_N)/(m g)"))
    items.append(
        _item(
            "sliding_funnel_eq4", max(slip_err, 0.0), TOL_SLIP, "|ġ_T| above the funnel bound, m/s"
        )
    )
    pen = max(0.0, -min_gap) if np.isfinite(min_gap) else 0.0
    items.append(
        _item(
            "penetration",
            pen,
            2 * abs(cm.g_hat),
            "largest penetration, m (tolerance: twice the calibration gap)",
        )
    )

    # workspace, velocity and acceleration bounds of the fingers
    bviol = 0.0
    for name, spec in finger_specs.items():
        ws = spec.workspace
        qq = q[name]
        bviol = max(
            bviol,
            float(np.max(ws.x[0] - qq[:, 0], initial=0)),
            float(np.max(qq[:, 0] - ws.x[1], initial=0)),
            float(np.max(ws.y[0] - qq[:, 1], initial=0)),
            float(np.max(qq[:, 1] - ws.y[1], initial=0)),
            float(np.max(np.abs(v[name]) - spec.max_velocity, initial=0)),
            float(np.max(np.abs(np.asarray(bodies[name].u)) - spec.max_acceleration, initial=0)),
        )
    if sc.task.position_box is not None:
        bx, qq = sc.task.position_box, q[task_obj.name]
        bviol = max(
            bviol,
            float(np.max(bx.x[0] - qq[:, 0], initial=0)),
            float(np.max(qq[:, 0] - bx.x[1], initial=0)),
            float(np.max(bx.y[0] - qq[:, 1], initial=0)),
            float(np.max(qq[:, 1] - bx.y[1], initial=0)),
        )
    items.append(_item("workspace_and_actuator_bounds", bviol, TOL_BOUNDS))

    # initial state and task
    init = 0.0
    for name, spec in obj_specs.items():
        want = [spec.pose.x, spec.pose.y, spec.pose.theta]
        init = max(init, float(np.abs(q[name][0] - want).max()))
    for name, spec in finger_specs.items():
        init = max(init, float(np.abs(q[name][0] - spec.position).max()))
    items.append(_item("initial_state", init, TOL_BOUNDS))
    term = sc.task.terminal
    err = 0.0
    qN = q[task_obj.name][-1]
    for j, comp in enumerate(("x", "y", "theta")):
        want = getattr(term, comp)
        if want is not None:
            err = max(err, abs(qN[j] - want))
    items.append(_item("terminal_error", err, TOL_TERMINAL, "object components, m / rad"))
    if term.zero_velocity:
        items.append(
            _item(
                "terminal_velocity",
                float(np.abs(v[task_obj.name][-1]).max()),
                TOL_TERMINAL,
                "object velocity at T",
            )
        )
    return Checks(passed=all(i.passed for i in items), items=items)

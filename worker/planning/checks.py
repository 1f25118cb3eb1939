"""Independent verification of a returned trajectory, numpy only.

Re-evaluates the physics of the contact model from the trajectory (knot states, finger
accelerations, contact forces or impulses) with the exact geometry of ``reference`` — not
the CasADi graph that was optimised. Each check has a value, a tolerance and a verdict.
Penalty model: eqs. (2)-(6). Time-stepping model: eqs. (8a), (8b), non-penetration, each
complementarity product of (9a)-(9c) and the friction cone of (9c) (``check_time_stepping``).
"""

from __future__ import annotations

import numpy as np

from worker.planning import reference as ref
from worker.planning.result import CheckItem, Checks, Trajectory
from worker.planning.scenario import PENALTY_PENETRATION_TOLERANCE, Scenario

# Tolerances, in physical units (documented per check below).
TOL_DYNAMICS = 1e-4  # m, m/s, rad, rad/s per interval, relative to L for lengths
TOL_FORCE = 1e-3  # fraction of m g
TOL_CONE = 1e-5  # fraction of m g above the cone, beyond CONE_SLACK of μ f_N
CONE_SLACK = 1e-3  # the cone's share allowed: an absolute 1e-3 m g had let a finger's small
# forces (1.5 % of m g) break the cone by 6-10 % and pass
TOL_SLIP = 1e-4  # m/s above the funnel bound
TOL_BOUNDS = 1e-6
TOL_TERMINAL = 1e-3  # m, rad, m/s
TOL_CLEARANCE = 1e-5  # m below a hand's environment_clearance
TOL_REPORTED = 1e-4  # a contact's reported geometry against its recomputed one, relative (the
# lifted gaps and slips are NLP variables, equal to their geometry to IPOPT's tolerance)


def _item(name: str, value: float, tol: float, detail: str = "", where: str = "") -> CheckItem:
    value = float(value)
    return CheckItem(
        name=name,
        value=value,
        tolerance=tol,
        passed=bool(value <= tol),
        detail=detail,
        where=where,
    )


class _Worst:
    """The largest value a check has seen so far, and where: a contact, body or constraint,
    and the interval (t_k to t_k+1) or knot of it."""

    def __init__(self, t: np.ndarray) -> None:
        self.t, self.value, self.where = t, 0.0, ""

    def interval(self, values: np.ndarray, what: str) -> None:
        """``values`` per interval k (the penalty model's midpoints; the time-stepping
        model's step k, evaluated at t_k+1)."""
        values = np.asarray(values, float)
        if values.size and np.nanmax(values) > self.value:
            k = int(np.nanargmax(values))
            self.value = float(values[k])
            self.where = f"{what}, interval {k} ({self.t[k]:.3f}-{self.t[k + 1]:.3f} s)"

    def knot(self, values: np.ndarray, what: str, first: int = 0) -> None:
        """``values`` per knot, the first of them knot ``first``."""
        values = np.asarray(values, float)
        if values.size and np.nanmax(values) > self.value:
            k = int(np.nanargmax(values))
            self.value = float(values[k])
            self.where = f"{what}, knot {k + first} (t = {self.t[k + first]:.3f} s)"

    def item(self, name: str, tol: float, detail: str) -> CheckItem:
        return _item(name, self.value, tol, detail, self.where)


def _terminal_items(sc: Scenario, q: np.ndarray, v: np.ndarray) -> list[CheckItem]:
    """The task's terminal error of the object (and its velocity at T when required)."""
    term = sc.task.terminal
    err = 0.0
    for j, comp in enumerate(("x", "y", "theta")):
        want = getattr(term, comp)
        if want is not None:
            err = max(err, abs(q[-1][j] - want))
    out = [_item("terminal_error", err, TOL_TERMINAL, "object components, m / rad")]
    if term.zero_velocity:
        k = term.rest_intervals(sc.horizon.T, sc.horizon.N)  # and over the rest before T
        vmax = float(np.abs(np.asarray(v)[-1 - k :]).max())
        at = "at T" if not k else f"over the last {k} intervals"
        out.append(_item("terminal_velocity", vmax, TOL_TERMINAL, f"object velocity {at}"))
    return out


def _excess(x: np.ndarray, lo: float, hi: float) -> float:
    """How far the values x leave [lo, hi] (0 inside)."""
    x = np.asarray(x, dtype=float)
    return max(float(np.max(lo - x, initial=0.0)), float(np.max(x - hi, initial=0.0)), 0.0)


def _box_excess(qq: np.ndarray, box) -> float:
    """How far positions qq[:, :2] leave an axis-aligned box (``.x``, ``.y`` intervals)."""
    return max(_excess(qq[:, 0], *box.x), _excess(qq[:, 1], *box.y))


def _position_box_excess(sc: Scenario, q: dict[str, np.ndarray]) -> float:
    bx = sc.task.position_box
    return 0.0 if bx is None else _box_excess(q[sc.task_object().name], bx)


def _initial_state_item(
    sc: Scenario, q: dict[str, np.ndarray], v: dict[str, np.ndarray]
) -> CheckItem:
    """Every body starts where and as fast as the scenario says (x_0 of sec. 4.1: objects'
    poses and twists, hands' configurations and velocities)."""
    err = 0.0
    for o in sc.objects:
        err = max(err, float(np.abs(q[o.name][0] - [o.pose.x, o.pose.y, o.pose.theta]).max()))
        twist = [o.velocity.vx, o.velocity.vy, o.velocity.omega]
        err = max(err, float(np.abs(v[o.name][0] - twist).max()))
    for m in sc.manipulators:
        want = list(m.position)
        if m.type == "parallel_gripper":
            want += [m.orientation, m.opening]
        err = max(err, float(np.abs(q[m.name][0] - want).max()))
        err = max(err, float(np.abs(v[m.name][0] - list(m.velocity)).max()))
    return _item("initial_state", err, TOL_BOUNDS, "configurations and velocities at t_0")


def _hand_tip_paths(sc: Scenario, q: dict[str, np.ndarray]) -> list[tuple[str, float, np.ndarray]]:
    """(tip name, environment_clearance, knot positions (N+1, 2)) of every hand that asks
    for a clearance."""
    out = []
    for m in sc.manipulators:
        c = m.environment_clearance
        if c is None:
            continue
        if m.type == "parallel_gripper":
            for j, tip in enumerate(m.fingertips()):
                out.append((tip, c, ref.gripper_fingertip(q[m.name], j)))
        else:
            out.append((m.name, c, q[m.name][:, :2]))
    return out


def _clearance_items(sc: Scenario, q: dict[str, np.ndarray]) -> list[CheckItem]:
    """Hands with ``environment_clearance``: their distance to every edge at the knots, and
    the straight path of each fingertip between consecutive knots against every edge (a
    crossing is a hand passing through the environment)."""
    paths = _hand_tip_paths(sc, q)
    edges = sc.edges()
    if not paths or not edges:
        return []
    short, where, crossings = 0.0, "", []
    for tip, c, p in paths:
        for e in edges:
            d = np.linalg.norm(p - ref.closest_on_segment(e.a, e.b, p), axis=-1)
            k = int(np.argmin(d))
            if c - d[k] > short:
                short, where = c - float(d[k]), f"{tip} {d[k]:.4f} m from {e.name} at knot {k}"
            swept = ref.segment_distance(p[:-1], p[1:], e.a, e.b)
            crossings += [f"{tip} through {e.name} in step {j}" for j in np.flatnonzero(swept == 0)]
    return [
        _item(
            "hand_clearance",
            short,
            TOL_CLEARANCE,
            "m closer to an edge than environment_clearance",
            where,
        ),
        _item(
            "hand_path_crosses_environment",
            len(crossings),
            0,
            "steps whose straight fingertip path meets an edge",
            crossings[0] if crossings else "",
        ),
    ]


def _finite_item(traj: Trajectory) -> CheckItem:
    """Every number of the trajectory is finite. The other checks take maxima, which pass
    over a NaN (max(0.0, nan) is 0.0): a trajectory of NaN would pass them all."""
    values = [traj.t]
    for b in traj.bodies:
        values += [np.ravel(b.q), np.ravel(b.v), np.ravel(b.u or [])]
    for c in traj.contacts:
        values += [c.normal, c.tangential, c.gap, c.sliding_velocity, c.gamma]
        values += [np.ravel(c.point), np.ravel(c.normal_direction), np.ravel(c.tangential_pm)]
    bad = sum(int(np.count_nonzero(~np.isfinite(np.asarray(v, dtype=float)))) for v in values)
    return _item("trajectory_finite", bad, 0, "NaN or infinite values in the trajectory")


def _reported_error(
    c, gap: np.ndarray, slip: np.ndarray, p: np.ndarray, n: np.ndarray, L: float, vel: float
) -> float:  # noqa: ANN001 - c: a ContactTrajectory
    """How far a contact's reported gap, sliding velocity, point and normal direction lie
    from the ones recomputed here (lengths relative to L, velocities to ``vel``): what
    ``PlanResult.sample_contact`` and the viewer show must be the plan's own."""
    err = max(
        float(np.max(np.abs(np.asarray(c.gap) - gap), initial=0.0)) / L,
        float(np.max(np.abs(np.asarray(c.sliding_velocity) - slip), initial=0.0)) / vel,
    )
    if c.point:
        err = max(err, float(np.max(np.abs(np.asarray(c.point) - p))) / L)
    if c.normal_direction:
        err = max(err, float(np.max(np.abs(np.asarray(c.normal_direction) - n))))
    return err


def _reported_item(value: float, more: str = "") -> CheckItem:
    """``reported_contact_values``: the largest ``_reported_error`` (and what ``more`` says)."""
    return _item(
        "reported_contact_values",
        value,
        TOL_REPORTED,
        "gap, sliding velocity, point and normal of each contact against their recomputed "
        f"values (lengths / L, velocities / (L/h)){more}",
    )


def check_result(sc: Scenario, traj: Trajectory) -> Checks:
    if sc.contact_model.type == "time_stepping":
        checks = check_time_stepping(sc, traj)
    else:
        checks = check_penalty(sc, traj)
    items = [_finite_item(traj), *checks.items]
    return Checks(passed=all(i.passed for i in items), items=items)


def _normal_sum_items(
    sc: Scenario, t: np.ndarray, normal: dict[str, np.ndarray], F: float, tol: float, what: str
) -> list[CheckItem]:
    """``normal_force_sums``: each scenario constraint of sec. 4.1 (the sum of its contacts'
    normal forces >= min at every interval), its shortfall / (m g); none without one."""
    if not sc.constraints:
        return []
    short = _Worst(t)
    for con in sc.constraints:
        total = sum(normal[n] for n in sc.resolve_contacts(con.contacts))
        short.interval((con.min - total) / F, f"constraint {con.name}")
    return [
        short.item(
            "normal_force_sums",
            tol,
            f"sec. 4.1: each constraint's min less the sum of its contacts' {what}, / (m g)",
        )
    ]


def check_penalty(sc: Scenario, traj: Trajectory) -> Checks:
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
    F = sc.force_scale()
    items: list[CheckItem] = []

    q = {n: np.asarray(b.q, float) for n, b in bodies.items()}
    v = {n: np.asarray(b.v, float) for n, b in bodies.items()}
    qm = {n: 0.5 * (a[:-1] + a[1:]) for n, a in q.items()}  # x̄_k of the midpoint rule
    vm = {n: 0.5 * (a[:-1] + a[1:]) for n, a in v.items()}

    # contact geometry at midpoints, exact
    wrench = {n: np.zeros((len(h), 3)) for n in obj_specs}
    spring_err, cone_err, slip_err, pen = _Worst(t), _Worst(t), _Worst(t), _Worst(t)
    reported = 0.0
    normal = {}  # each contact's f_N per interval
    mu = {p.name: p.mu for p in sc.contact_points()}  # the scenario's, not the result's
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
            gap, n, p = ref.disk_segment(qm[c.a][:, :2], o.radius, e.a, e.b, ref.SEGMENT_SMOOTHING)
            v_other = np.zeros((len(h), 2))
            oname = c.a
        center = qm[oname][:, :2]
        slip = ref.slip(n, p, v_other, center, vm[oname][:, :2], vm[oname][:, 2])
        force = fN[:, None] * n + fT[:, None] * ref.perp(n)
        r = p - center
        wrench[oname][:, :2] += force
        wrench[oname][:, 2] += r[:, 0] * force[:, 1] - r[:, 1] * force[:, 0]
        where = f"contact {c.name}"
        spring = ref.spring_force(gap, cm.f_N0, cm.f_hat, cm.g_hat)  # eq. (2)
        spring_err.interval(np.abs(fN - spring) / F, where)
        cone_err.interval((np.abs(fT) - (1 + CONE_SLACK) * mu[c.name] * fN) / F, where)  # (3)
        bound = ref.funnel_bound(gap, cm.c1, cm.c2, cm.c3)  # eq. (5)
        slip_err.interval(np.abs(slip) - bound, where)  # eq. (4)
        pen.interval(-gap, f"{where} at the midpoint")
        normal[c.name] = fN
        reported = max(reported, _reported_error(c, gap, slip, p, n, L, L / float(h.mean())))

    # dynamics residual of eq. (6): x_{k+1} - x_k - h F(x̄_k, u_k)
    dyn = _Worst(t)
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
        dyn.interval(np.abs(np.hstack([rq, rv])).max(axis=1), f"body {name}")
    for name in finger_specs:
        a = np.asarray(bodies[name].u, float)
        rq = (q[name][1:] - q[name][:-1] - h[:, None] * vm[name]) / L
        rv = (v[name][1:] - v[name][:-1] - h[:, None] * a) / L
        dyn.interval(np.abs(np.hstack([rq, rv])).max(axis=1), f"body {name}")
    items.append(
        dyn.item("dynamics_residual_eq6", TOL_DYNAMICS, "implicit midpoint rule, lengths / L")
    )
    items.append(spring_err.item("spring_law_eq2", TOL_FORCE, "|f_N - f_N(g_N(x̄))| / (m g)"))
    items.append(cone_err.item("friction_cone_eq3", TOL_CONE, "(|f_T| - (1 + 1e-3) μ f_N)/(m g)"))
    items.append(slip_err.item("sliding_funnel_eq4", TOL_SLIP, "|ġ_T| above the funnel bound, m/s"))
    items += _normal_sum_items(sc, t, normal, F, TOL_FORCE, "f_N")
    # also at the knots, where the model measures no gap (eq. 2 at the midpoints), and what
    # no contact models (contacts.pairs leaving a pair out, two objects): exact distances of
    # every finger and edge to every object, and between the objects
    for pair, gk in _exact_gaps(sc, q).items():
        pen.knot(-gk, pair)
    items.append(
        pen.item(
            "penetration",
            PENALTY_PENETRATION_TOLERANCE * abs(cm.g_hat),
            "largest penetration, m, of the contacts at the midpoints and of every finger, "
            "edge and object against every object at the knots (tolerance: twice the "
            "calibration gap)",
        )
    )
    items.append(_between_knots_item(sc, traj, PENALTY_PENETRATION_TOLERANCE * abs(cm.g_hat)))
    items.append(_reported_item(reported))

    # workspace, velocity and acceleration bounds of the fingers
    bviol = _position_box_excess(sc, q)
    for name, spec in finger_specs.items():
        vmax, amax = spec.max_velocity, spec.max_acceleration
        bviol = max(
            bviol,
            _box_excess(q[name], spec.workspace),
            _excess(v[name], -vmax, vmax),
            _excess(np.asarray(bodies[name].u), -amax, amax),
        )
    items.append(_item("workspace_and_actuator_bounds", bviol, TOL_BOUNDS))
    items += _clearance_items(sc, q)
    items.append(_initial_state_item(sc, q, v))
    items += _terminal_items(sc, q[task_obj.name], v[task_obj.name])
    return Checks(passed=all(i.passed for i in items), items=items)


# ----------------------------------------------------------------------------- time stepping
TOL_TS_RESIDUAL = 1e-6  # (8a) relative to L, (8b) relative to m g h (and m g h L)
TOL_TS_COMPLEMENTARITY = 1e-6  # each product, impulses / (m g h) times gap / L or v / (L/h)
TOL_TS_PENETRATION = 1e-5  # m, exact distances (also capsule sides against edge ends)
TOL_TS_SWEPT = 2e-3  # m, penetration between the knots (the plan's motion within a step)
SUBSTEPS = (0.25, 0.5, 0.75)  # fractions of a step sampled by ``gaps_between_knots``
TOL_TS_CONE = 1e-6  # (|λ_T+ − λ_T−| − μ λ_N) / (m g h) above the cone, plus 27/256 ε
CONE_DEFICIT = 27 / 256  # the smoothed magnitude of (9c) falls short of |f| by <= this * ε


def _smooth_magnitude(f: np.ndarray, eps: float) -> np.ndarray:
    """The model's differentiable (λ_T^T H λ_T)^(1/2) (see ``timestepping``), re-derived:
    |f| for |f| >= ε, ε (3u² − 3u³ + u⁴) with u = |f|/ε below."""
    u = np.abs(f) / eps
    return np.where(u >= 1, np.abs(f), eps * u**2 * (3 - 3 * u + u**2))


def _tip_velocity(q: np.ndarray, v: np.ndarray, j: int) -> np.ndarray:
    """Velocity of fingertip j of a gripper (x, y, ψ, w): (ẋ, ẏ) ∓ (ẇ e + w ψ̇ perp(e))."""
    e = np.stack([np.cos(q[:, 2]), np.sin(q[:, 2])], axis=1)
    return v[:, :2] + (2 * j - 1) * (v[:, 3:4] * e + q[:, 3:4] * v[:, 2:3] * ref.perp(e))


def _edge_gaps(sc: Scenario, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Exact signed distances of every object against every edge at poses q
    (name -> (K, nq)), also where no contact point models the pair."""
    out: dict[str, np.ndarray] = {}
    for o in sc.objects:
        qo = q[o.name]
        for e in sc.edges():
            if o.type == "capsule":
                gap = ref.capsule_segment_gap(
                    qo[:, :2], qo[:, 2], o.half_length, o.radius, e.a, e.b
                )
            else:
                gap = ref.disk_segment(qo[:, :2], o.radius, e.a, e.b)[0]
            out[f"{o.name}-{e.name}"] = gap
    return out


def _object_gaps(sc: Scenario, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Exact signed distances between every two objects at poses q (name -> (K, nq)): the
    distance between their axes (a disk's is its centre) minus both radii. Neither contact
    model has object-object contacts, so a plan may pass one object through another."""

    def axis(o) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001 - a scenario object
        qo = q[o.name]
        if o.type == "capsule":
            return ref.capsule_ends(qo[:, :2], qo[:, 2], o.half_length)
        return qo[:, :2], qo[:, :2]

    out: dict[str, np.ndarray] = {}
    for i, o in enumerate(sc.objects):
        for o2 in sc.objects[i + 1 :]:
            d = ref.segment_distance(*axis(o), *axis(o2))
            out[f"{o.name}-{o2.name}"] = d - o.radius - o2.radius
    return out


def _body_gaps(sc: Scenario, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``_edge_gaps`` and ``_object_gaps``: every object against every edge and object."""
    return {**_edge_gaps(sc, q), **_object_gaps(sc, q)}


def _least_body_gap(sc: Scenario, q: dict[str, np.ndarray]) -> float:
    """The smallest of ``_body_gaps`` at poses q (inf without any pair)."""
    return min((float(np.min(g)) for g in _body_gaps(sc, q).values()), default=np.inf)


def _finger_gaps(sc: Scenario, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Exact signed distances of every finger (point finger or gripper fingertip) against
    every object at poses q (name -> (K, nq)), named like their contacts (``H0-O``)."""
    out: dict[str, np.ndarray] = {}
    tips: dict[str, np.ndarray] = {}
    for m in sc.manipulators:
        if m.type == "parallel_gripper":
            for j, tip in enumerate(m.fingertips()):
                tips[tip] = ref.gripper_fingertip(q[m.name], j)
        else:
            tips[m.name] = q[m.name][:, :2]
    for o in sc.objects:
        qo = q[o.name]
        for tip, p in tips.items():
            if o.type == "capsule":
                dist = ref.capsule_point_distance(qo[:, :2], qo[:, 2], o.half_length, p)
                out[f"{tip}-{o.name}"] = dist - o.radius
            else:
                out[f"{tip}-{o.name}"] = ref.disk_point(qo[:, :2], o.radius, p)[0]
    return out


def _exact_gaps(sc: Scenario, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Exact signed distances at poses q (name -> (K, nq)): ``_finger_gaps``,
    ``_edge_gaps`` and ``_object_gaps``."""
    return {**_finger_gaps(sc, q), **_body_gaps(sc, q)}


def _swept_gaps(sc: Scenario, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Exact least gaps over each step (name -> (K - 1,)) of the pairs whose gap is a
    distance between points moving straight: a disk's centre against an edge, a point
    finger and another disk's centre (their relative position moves straight too). A body
    that passes through an edge, a finger or a disk within one step is seen however fast;
    samples inside the step can all fall clear of a thin edge it crossed."""
    disks = [o for o in sc.objects if o.type != "capsule"]
    out: dict[str, np.ndarray] = {}
    origin = np.zeros(2)
    for i, o in enumerate(disks):
        c = q[o.name][:, :2]
        for e in sc.edges():
            out[f"{o.name}-{e.name}"] = ref.segment_distance(c[:-1], c[1:], e.a, e.b) - o.radius
        for m in sc.manipulators:
            if m.type == "point_finger":
                rel = q[m.name][:, :2] - c
                d = ref.segment_distance(rel[:-1], rel[1:], origin, origin)
                out[f"{m.name}-{o.name}"] = d - o.radius
        for o2 in disks[i + 1 :]:
            rel = q[o2.name][:, :2] - c
            d = ref.segment_distance(rel[:-1], rel[1:], origin, origin)
            out[f"{o.name}-{o2.name}"] = d - o.radius - o2.radius
    return out


def gaps_between_knots(
    sc: Scenario, traj: Trajectory, taus: tuple[float, ...] = SUBSTEPS
) -> tuple[float, str]:
    """The smallest exact gap inside the steps, and where: under (8a) every body moves
    linearly in q within a step (q_k + τ h v_{k+1} = (1 − τ) q_k + τ q_{k+1}; the midpoint
    rule's q_{k+1} = q_k + h v̄_k alike), so the poses at the fractions ``taus`` of each step
    are the plan's own, and the pairs of ``_swept_gaps`` are exact over the whole step. The
    knots constrain gaps only at t_k (eq. 9a); a body can pass through another between them."""
    q = {b.name: np.asarray(b.q, float) for b in traj.bodies}
    worst, where = np.inf, ""
    for tau in taus:
        qt = {n: (1 - tau) * qq[:-1] + tau * qq[1:] for n, qq in q.items()}
        for pair, gap in _exact_gaps(sc, qt).items():
            k = int(np.argmin(gap))
            if gap[k] < worst:
                t = (1 - tau) * traj.t[k] + tau * traj.t[k + 1]
                worst, where = float(gap[k]), f"{pair} at t = {t:.3f} s (step {k}, tau {tau})"
    for pair, gap in _swept_gaps(sc, q).items():
        k = int(np.argmin(gap))
        if gap[k] < worst:
            span = f"{traj.t[k]:.3f}-{traj.t[k + 1]:.3f} s"
            worst, where = float(gap[k]), f"{pair} within step {k} ({span}, straight path)"
    return worst, where


def _between_knots_item(sc: Scenario, traj: Trajectory, tol: float) -> CheckItem:
    """``penetration_between_knots``: ``gaps_between_knots`` against ``tol``."""
    swept, where = gaps_between_knots(sc, traj)
    return _item(
        "penetration_between_knots",
        max(0.0, -swept),
        tol,
        "largest penetration inside each step (bodies moving straight between the knots), "
        "m: exact over the step for disks against edges, point fingers and disks, at "
        f"{len(SUBSTEPS)} samples for capsules and gripper fingertips",
        where if swept < 0 else "",
    )


CONE_BRACKET = {  # the (9c) bracket of each contact_model.friction_cone, as modelled
    "metric": "γ (μ λ_N − (λ_T^T H λ_T)^(1/2)), the square root smoothed below ε",
    "linear": "γ (μ λ_N − E^T λ_T), the linear bracket",
    "polyhedral": "γ (μ λ_N − |λ_T+ − λ_T−|), exact",
}


def _ts_geometry(
    sc: Scenario, c, at: dict[str, np.ndarray], tips: dict[str, tuple[str, int | None]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # noqa: ANN001 - c: a ContactTrajectory
    """A time-stepping contact's gap, normal and point at poses ``at`` (name -> (K, nq)),
    with the model's rounded edge ends; ``tips``: each fingertip's hand and index."""
    blend = ref.SEGMENT_SMOOTHING  # the model's rounded edge ends: its impulse directions
    tip = None
    if c.kind == "finger":
        oname, (hand, j) = c.b, tips[c.a]
        tip = at[hand][:, :2] if j is None else ref.gripper_fingertip(at[hand], j)
    else:
        oname = c.a
    o = next(ob for ob in sc.objects if ob.name == oname)
    qo = at[oname]
    edges = {e.name: e for e in sc.edges()}
    if o.type == "capsule":
        vertices = sc.environment.vertices()
        if tip is None and c.b in vertices:  # the capsule's side on an edge's end point
            tip = np.broadcast_to(np.asarray(vertices[c.b], float), qo[:, :2].shape)
        if tip is not None:
            return ref.capsule_point(qo[:, :2], qo[:, 2], o.half_length, o.radius, tip)
        e = edges[c.b]
        return ref.capsule_cap_segment(
            qo[:, :2], qo[:, 2], o.half_length, o.radius, c.feature or 0, e.a, e.b, blend
        )
    if tip is not None:
        return ref.disk_point(qo[:, :2], o.radius, tip)
    e = edges[c.b]
    return ref.disk_segment(qo[:, :2], o.radius, e.a, e.b, blend)


def check_time_stepping(sc: Scenario, traj: Trajectory) -> Checks:
    """Eqs. (8)-(9) re-evaluated at the knots t_{k+1} from states and impulses."""
    t = np.asarray(traj.t)
    h = np.diff(t)
    bodies = {b.name: b for b in traj.bodies}
    objs = {o.name: o for o in sc.objects}
    hands = {m.name: m for m in sc.manipulators}
    tips = {}
    for m in sc.manipulators:
        if m.type == "parallel_gripper":
            tips.update({tip: (m.name, j) for j, tip in enumerate(m.fingertips())})
        else:
            tips[m.name] = (m.name, None)
    g = np.asarray(sc.world.gravity, float)
    task = sc.task_object()
    L = task.size
    lam0 = sc.force_scale() * float(h.mean())  # Λ = m g h
    vel0 = L / float(h.mean())
    eps = sc.contact_model.cone_epsilon
    linear_cone = sc.contact_model.friction_cone == "linear"
    polyhedral_cone = sc.contact_model.friction_cone == "polyhedral"
    q = {n: np.asarray(b.q, float) for n, b in bodies.items()}
    v = {n: np.asarray(b.v, float) for n, b in bodies.items()}
    knots = {n: qq[1:] for n, qq in q.items()}  # t_1 ... t_N, where (8)-(9) hold
    items: list[CheckItem] = []

    impulse = {n: np.zeros((len(h), 3)) for n in objs}
    c_n, c_t, c_f = _Worst(t), _Worst(t), _Worst(t)  # complementarity products (9a)-(9c)
    neg_side, cone, pen, midstep = _Worst(t), _Worst(t), _Worst(t), _Worst(t)
    reported = 0.0
    normal = {}  # each contact's λ_N / h per step
    qmid = {n: 0.5 * (qq[:-1] + qq[1:]) for n, qq in q.items()}  # (8a): q at t_k + h/2
    mu = {p.name: p.mu for p in sc.contact_points()}  # the scenario's, not the result's
    for c in traj.contacts:
        lN = np.asarray(c.normal)
        lpm = np.asarray(c.tangential_pm) if c.tangential_pm else None
        gam = np.asarray(c.gamma) if c.gamma else None
        mu_c = mu[c.name]

        if c.kind == "finger":
            oname, (hand, j) = c.b, tips[c.a]
            qh, vh = q[hand][1:], v[hand][1:]
            v_other = vh[:, :2] if j is None else _tip_velocity(qh, vh, j)
        else:
            oname, v_other = c.a, np.zeros((len(h), 2))
        o = objs[oname]
        qo, vo = q[oname][1:], v[oname][1:]
        gap, n, p = _ts_geometry(sc, c, knots, tips)
        if sc.contact_model.midstep_penetration is not None:
            midstep.interval(-_ts_geometry(sc, c, qmid, tips)[0], f"contact {c.name}")
        tan = ref.perp(n)
        D = -ref.slip(n, p, v_other, qo[:, :2], vo[:, :2], vo[:, 2])  # object rel. other
        f_net = lpm[:, 0] - lpm[:, 1] if lpm is not None else np.asarray(c.tangential)
        reported = max(
            reported,
            _reported_error(c, gap, -D, p, n, L, vel0),  # reported: ġ_T of the other body
            float(np.max(np.abs(np.asarray(c.tangential) - f_net), initial=0.0)) / lam0,
        )
        force = lN[:, None] * n + f_net[:, None] * tan
        r = p - qo[:, :2]
        impulse[oname][:, :2] += force
        impulse[oname][:, 2] += r[:, 0] * force[:, 1] - r[:, 1] * force[:, 0]
        where = f"contact {c.name}"
        pen.knot(-gap, where, first=1)
        normal[c.name] = lN / h
        c_n.interval(np.abs(lN / lam0 * gap / L), where)  # (9a)
        neg_side.interval(-lN / lam0, f"{where}: λ_N")
        phi_exact = (mu_c * lN - np.abs(f_net)) / lam0  # (9c) bracket, exact H metric
        cone.interval(-phi_exact, where)
        if linear_cone and lpm is not None:  # (9c) as modelled: E^T λ_T
            phi = (mu_c * lN - lpm[:, 0] - lpm[:, 1]) / lam0
        elif polyhedral_cone:  # s_F <= μ λ_N − |f|, the bracket's upper end
            phi = phi_exact
        else:  # (9c) as modelled: the smoothed H metric
            phi = mu_c * lN / lam0 - _smooth_magnitude(f_net / lam0, eps)
        if lpm is not None and gam is not None:
            for sgn, col, side in ((1.0, 0, "+"), (-1.0, 1, "−")):
                psi = (sgn * D + gam) / vel0  # (9b)
                c_t.interval(np.abs(lpm[:, col] / lam0 * psi), f"{where}: λ_T{side}")
                neg_side.interval(-psi, f"{where}: ψ_T{side}")
                neg_side.interval(-lpm[:, col] / lam0, f"{where}: λ_T{side}")
            c_f.interval(np.abs(gam / vel0 * phi), where)
            neg_side.interval(-gam / vel0, f"{where}: γ")
    # every object against every edge and object, exactly (also what no contact point
    # models), and every finger against every object no contact models (the modelled ones
    # are their contacts' gaps above)
    for pair, gap in _body_gaps(sc, knots).items():
        pen.knot(-gap, pair, first=1)
    modelled = {c.name for c in traj.contacts}
    for pair, gap in _finger_gaps(sc, knots).items():
        if pair not in modelled:
            pen.knot(-gap, pair, first=1)

    kin, dyn = _Worst(t), _Worst(t)
    for name, b in bodies.items():
        scale = np.array([L if c in ("x", "y", "w") else 1.0 for c in b.coordinates])
        r8a = (q[name][1:] - q[name][:-1] - h[:, None] * v[name][1:]) / scale  # (8a)
        kin.interval(np.abs(r8a).max(axis=1), f"body {name}")
    for name, o in objs.items():
        dv = v[name][1:] - v[name][:-1]
        P = impulse[name]
        rt = o.mass * dv[:, :2] - h[:, None] * o.mass * g - P[:, :2]  # (8b)
        rr = o.inertia_value * dv[:, 2] - P[:, 2]
        residual = np.column_stack([np.abs(rt) / lam0, np.abs(rr) / (lam0 * L)])
        dyn.interval(residual.max(axis=1), f"body {name}")
    items.append(kin.item("kinematics_residual_eq8a", TOL_TS_RESIDUAL, "lengths relative to L"))
    items.append(dyn.item("dynamics_residual_eq8b", TOL_TS_RESIDUAL, "relative to m g h"))
    items += _normal_sum_items(sc, t, normal, sc.force_scale(), TOL_TS_RESIDUAL, "λ_N / h")
    items.append(
        pen.item(
            "penetration",
            TOL_TS_PENETRATION,
            "largest penetration at the knots, m: the contacts' gaps, and exact distances of "
            "every object to every edge and object and of every finger no contact models",
        )
    )
    if sc.contact_model.midstep_penetration is not None:
        items.append(
            midstep.item(
                "midstep_penetration",
                sc.contact_model.midstep_penetration + TOL_TS_PENETRATION,
                "largest penetration of the contacts at each step's midpoint (q_k + "
                "q_k+1) / 2, m, against contact_model.midstep_penetration",
            )
        )
    items.append(_between_knots_item(sc, traj, TOL_TS_SWEPT))
    items.append(_reported_item(reported, ", tangential against λ_T+ − λ_T− / (m g h)"))
    items.append(c_n.item("complementarity_normal_eq9a", TOL_TS_COMPLEMENTARITY, "λ_N g_N"))
    items.append(
        c_t.item("complementarity_tangential_eq9b", TOL_TS_COMPLEMENTARITY, "λ_T (ġ_T + E γ)")
    )
    items.append(
        c_f.item(
            "complementarity_cone_eq9c",
            TOL_TS_COMPLEMENTARITY,
            CONE_BRACKET[sc.contact_model.friction_cone],
        )
    )
    items.append(
        neg_side.item(
            "complementarity_signs",
            TOL_TS_COMPLEMENTARITY,
            "λ, γ, ġ_T + E γ >= 0 (largest negative part)",
        )
    )
    items.append(
        cone.item(
            "friction_cone_eq9c",
            TOL_TS_CONE + CONE_DEFICIT * eps,
            "exact (|λ_T+ − λ_T−| − μ λ_N)/(m g h); tolerance includes the smoothing's bound",
        )
    )

    bviol = _position_box_excess(sc, q)
    controls = 0.0  # a hand's reported u against the Δv/h it stands for
    for name, spec in hands.items():
        qq, vv = q[name], v[name]
        acc = np.diff(vv, axis=0) / h[:, None]
        if bodies[name].u:
            u = np.asarray(bodies[name].u, float)
            controls = max(controls, float(np.max(np.abs(u - acc))) / float(np.hypot(*g) or 9.81))
        if spec.type == "parallel_gripper":
            vmax = [spec.max_velocity] * 2 + [spec.max_angular_velocity, spec.max_opening_velocity]
            amax = [spec.max_acceleration] * 2 + [
                spec.max_angular_acceleration,
                spec.max_opening_acceleration,
            ]
            bviol = max(bviol, _excess(qq[:, 3], *spec.opening_range))
            if spec.orientation_range is not None:
                bviol = max(bviol, _excess(qq[:, 2], *spec.orientation_range))
        else:
            vmax, amax = [spec.max_velocity] * 2, [spec.max_acceleration] * 2
        bviol = max(
            bviol,
            _box_excess(qq, spec.workspace),
            _excess(np.abs(vv) - np.array(vmax), -np.inf, 0.0),
            _excess(np.abs(acc) - np.array(amax), -np.inf, 0.0) * h.mean(),
        )
    items.append(
        _item(
            "workspace_and_actuator_bounds",
            bviol,
            TOL_BOUNDS,
            "positions, velocities (m/s), accelerations times h",
        )
    )
    items.append(
        _item(
            "hand_controls",
            controls,
            TOL_TS_RESIDUAL,
            "each hand's u against Δv/h of its velocities, relative to g",
        )
    )
    items += _clearance_items(sc, q)
    items.append(_initial_state_item(sc, q, v))
    items += _terminal_items(sc, q[task.name], v[task.name])
    return Checks(passed=all(i.passed for i in items), items=items)

"""Static equilibrium of resting objects and the initial guess of the NLP (paper sec. 4.3).

Both in numpy, on the exact geometry of ``reference``.
"""

from __future__ import annotations

import math

import numpy as np

from worker.planning import libm
from worker.planning import reference as ref
from worker.planning.scenario import (
    PENALTY_PENETRATION_TOLERANCE,
    START_OVERLAP_SHARE,
    DiskObject,
    PenaltyParams,
    Scenario,
    ScenarioError,
    Segment,
    TrackingCost,
    placed_overlap_problems,
)


def waypoint_path(sc: Scenario, name: str, t: np.ndarray) -> np.ndarray | None:
    """Configuration (len(t), nq) of body ``name`` through its ``guess.waypoints``: rest to
    rest between each two (a quintic 10s^3 - 15s^4 + 6s^5 in time), held before the first
    and after the last. None when the body has no waypoints."""
    pts = sc.guess.waypoints.get(name)
    if not pts:
        return None
    tw = np.array([p.t for p in pts])
    qw = np.array([p.q for p in pts], dtype=float)
    if len(pts) == 1:
        return np.tile(qw[0], (len(t), 1))
    out = np.empty((len(t), qw.shape[1]))
    # knot by knot in scalar arithmetic: A.2's homotopy path is sensitive to the last bit of
    # its initial point, and the bundled scenario was verified with exactly these values
    for i, ti in enumerate(t):
        k = int(np.clip(np.searchsorted(tw, ti, side="right") - 1, 0, len(tw) - 2))
        s = np.clip((ti - tw[k]) / (tw[k + 1] - tw[k]), 0, 1)
        out[i] = qw[k] + (qw[k + 1] - qw[k]) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    return out


def _support_force(
    sc: Scenario, obj: DiskObject, x: float, y: float, p: PenaltyParams, edges: list[str]
) -> np.ndarray:
    by_name = {e.name: e for e in sc.edges()}
    total = np.zeros(2)
    for name in edges:
        e = by_name[name]
        gap, n, _ = ref.disk_segment(np.array([x, y]), obj.radius, e.a, e.b)
        total += ref.spring_force(gap, p.f_N0, p.f_hat, p.g_hat) * n
    return total


def _lone_edge_share(sc: Scenario, obj: DiskObject, y_touch: float) -> tuple[float, float] | None:
    """For a lone ``rest_on`` edge: (the share of the weight its spring carries upright, the
    friction share μ must reach). The spring pushes along the contact's normal n (the edge's
    own, or from its end point past it), carrying gravity's part along n, f_N = m (-g · n),
    of which n_y is upright; friction takes gravity's part along the edge, |g · t| of m,
    which also turns the disk: it rolls from rest, and without slipping (the penalty model's
    contacts stick, eq. 4) friction is I / (I + m r²) of that, so μ >= that share of |g · t|
    / (-g · n). None for several edges (they carry the weight upright, a sideways remainder
    left to friction) or a level edge's middle under upright gravity (all of it, no friction).
    Raises ValueError when gravity does not press the object onto the edge."""
    if len(obj.rest_on) != 1:
        return None
    e = next(e for e in sc.edges() if e.name == obj.rest_on[0])
    g = np.asarray(sc.world.gravity, float)
    _, n, _ = ref.disk_segment(np.array([obj.pose.x, y_touch]), obj.radius, e.a, e.b)
    n = np.asarray(n, float).reshape(2)
    if g[0] == 0.0 and n[0] == 0.0 and n[1] == 1.0:
        return None
    g_n, g_t = float(-g @ n), float(g @ ref.perp(n))
    if g_n <= 0.0:
        raise ValueError(
            f"gravity does not press the object onto edge '{e.name}' (it pulls it away from "
            "the edge, or along it): place it with pose.y instead"
        )
    inertia = obj.inertia_value
    rolling = inertia / (inertia + obj.mass * obj.radius**2)
    return g_n * n[1] / -g[1], rolling * abs(g_t) / g_n


def equilibrium_height(
    sc: Scenario, obj: DiskObject, p: PenaltyParams, submitted: bool = True
) -> float:
    """y such that the springs of the ``rest_on`` edges carry the object's weight (eq. 2),
    with x fixed, by bisection: the object starts with no spring bounce.

    On several edges the springs carry the weight upright; a sideways remainder (an
    asymmetric support, an object off a groove's middle) is left to static friction, which
    can carry it only in part (the checks and the solve then tell). On a lone edge the
    spring carries gravity's part along the contact's normal, f_N = m g cos α on a slope at
    angle α (carrying the whole weight upright had made f_N = m g / cos α: the object had
    bounced on the undamped spring for the whole horizon); on a slope the disk then rolls
    down from rest unless something holds it, which needs μ >= tan α / 3 for a uniform disk
    to roll without slipping (``_lone_edge_share``). Gravity off the vertical counts the
    same way; without gravity there is no rest (refused).

    ``submitted``: the scenario's own spring (``settle``), where what no plan could start
    from is refused too (an unlisted edge bearing on the object, a rest deeper than the
    checks allow); a softer homotopy stage's spring (``submitted`` False) only places the
    object, as deep as that spring needs."""
    weight = -obj.mass * sc.world.gravity[1]
    if not any(sc.world.gravity):  # it had been left where it was put, pushed off by f_N0
        raise ValueError(
            "there is no gravity to press the object onto its edges: place it with pose.y instead"
        )
    y_touch = _lowest_touching_y(sc, obj)
    y_normal = y_touch  # where the lone edge's contact normal is taken
    lone = next(e for e in sc.edges() if e.name == obj.rest_on[0])
    for _ in range(MAX_NORMAL_PASSES):
        carry = weight
        share = _lone_edge_share(sc, obj, y_normal)
        if share is None and weight <= 0:
            raise ValueError(
                f"gravity does not press the object onto {obj.rest_on} (its upright part is "
                f"{sc.world.gravity[1]:g} m/s²): place it with pose.y instead"
            )
        if share is not None:
            carry = weight * share[0]  # f_N = m (-g · n), of which n_y is upright
        y, deepest = _balance_height(sc, obj, p, y_touch, carry)
        # past an edge's end the normal from the end point turns as the object sinks: taken
        # at the touching height, it had given another rest height and μ bound
        if share is None or _turned_by(obj, lone, y_normal, y) <= 1e-12:
            break
        y_normal = y
    if share is not None:
        friction = share[1]
        mu = next(c.mu for c in sc.contact_points() if c.name == f"{obj.name}-{obj.rest_on[0]}")
        if mu < friction:
            raise ValueError(
                f"on edge '{obj.rest_on[0]}' gravity rolls the object from rest: rolling "
                f"without slipping (the penalty model's contacts stick) needs μ >= "
                f"{friction:.3g} (its contact's μ is {mu:g}): place it with pose.y instead"
            )
    by_name = {e.name: e for e in sc.edges()}

    def gap_at_rest(e: Segment) -> float:  # the object's gap to edge e at its rest height
        return float(ref.disk_segment(np.array([[obj.pose.x, y]]), obj.radius, e.a, e.b)[0][0])

    for j, name in enumerate(obj.rest_on):  # each listed edge must bear on the object there
        e = by_name[name]
        share = _support_force(sc, obj, obj.pose.x, y, p, [name])[1] / carry
        if share < 0.01 and len(obj.rest_on) > 1:  # (a light object rests at a positive gap)
            gap = gap_at_rest(e)
            others = [n for n in obj.rest_on if n != name]
            raise ValueError(
                f"edge '{name}' (rest_on[{j}]) carries {share:.1%} of the object's weight, "
                f"{gap * 1e3:.1f} mm away from it at its rest height y = {y:.4g} on {others}: "
                "list only the edges under it that it rests on together"
            )
    carried = _support_force(sc, obj, obj.pose.x, y, p, obj.rest_on)[1]
    if abs(carried - carry) > 1e-3 * carry:  # the bracket held no balance: a steep edge
        most = _support_force(sc, obj, obj.pose.x, deepest, p, obj.rest_on)[1]
        raise ValueError(
            f"the springs of {obj.rest_on} carry at most {most:.3g} N of the object's weight "
            f"of {weight:.3g} N (as deep as {5 * abs(p.g_hat) * 1e3:g} mm in): place it with "
            "pose.y instead"
        )
    if not submitted:
        return y
    # an edge it touches there but that is not listed carries part of the weight too: the
    # object had started with that much more upright spring force than its weight, bouncing
    # (a wall's sideways push leaves the rest height as it is)
    paired = {c.b for c in sc.contact_pairs() if c.a == obj.name}
    for name in sorted(paired - set(obj.rest_on), key=str):
        e = by_name.get(name)
        if e is None:
            continue  # an end point (a capsule's corner contact), not an edge
        gap = gap_at_rest(e)
        if gap < -START_OVERLAP_SHARE * obj.radius:
            continue  # the object starts inside it: the start-overlap rule says so (settle)
        push = _support_force(sc, obj, obj.pose.x, y, p, [name])
        upright, sideways = abs(float(push[1])), abs(float(push[0]))
        if upright >= 0.01 * carry:  # (0 from a wall's flat side)
            advice = (
                "move the object off its end (pose.x), or place it with pose.y: rest_on "
                "takes no vertical edge"
                if e.a[0] == e.b[0]
                else "list it in rest_on too, or place the object with pose.y"
            )
            raise ValueError(
                f"edge '{name}' also bears on the object at its rest height y = {y:.4g} "
                f"({upright / carry:.1%} of the weight its rest_on springs carry "
                f"upright): {advice}"
            )
        # pressed into an edge beside it (a wall): that spring throws it sideways at the
        # start (touching it, at a gap of 0 or more, f_N0 pushes: the model's own contact)
        if gap < 0 and sideways >= SIDEWAYS_SHARE * carry:
            raise ValueError(
                f"edge '{name}' pushes the object sideways with {sideways:.3g} N at its rest "
                f"height, {-gap * 1e3:.2f} mm into it ({sideways / carry:.0%} of its weight): "
                "move it off that edge (pose.x)"
            )
    # a spring that needs more depth than the checks let any plan have: no plan could pass
    tol = PENALTY_PENETRATION_TOLERANCE * abs(p.g_hat)
    for name in obj.rest_on:
        e = by_name[name]
        gap = gap_at_rest(e)
        if -gap > tol:
            raise ValueError(
                f"at its rest height the object is {-gap * 1e3:.2f} mm into edge '{name}' (the "
                f"depth at which the spring carries it), beyond the penetration the checks "
                f"allow, {tol * 1e3:.2f} mm (twice |g_hat|): a stiffer spring "
                "(contact_model.f_hat, g_hat) or a lighter object"
            )
    return y


SIDEWAYS_SHARE = 0.1  # of the weight: an unlisted edge pushing harder at the start is refused
MAX_NORMAL_PASSES = 60  # rest heights with the lone edge's normal taken at the last one


def _balance_height(
    sc: Scenario, obj: DiskObject, p: PenaltyParams, y_touch: float, carry: float
) -> tuple[float, float]:
    """(the height at which the rest_on springs carry ``carry`` upright, by bisection; the
    bracket's deepest end)."""
    # bracket: from deep penetration (large support) to well above (no support)
    lo, hi = y_touch - 5 * abs(p.g_hat), y_touch + obj.radius
    deepest = lo
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        fy = _support_force(sc, obj, obj.pose.x, mid, p, obj.rest_on)[1]
        if fy > carry:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi), deepest


def _turned_by(obj: DiskObject, e: Segment, y0: float, y1: float) -> float:
    """How far the contact normal of the lone rest_on edge ``e`` turns between heights y0
    and y1."""
    n0 = ref.disk_segment(np.array([obj.pose.x, y0]), obj.radius, e.a, e.b)[1]
    n1 = ref.disk_segment(np.array([obj.pose.x, y1]), obj.radius, e.a, e.b)[1]
    return float(np.max(np.abs(np.asarray(n1, float) - np.asarray(n0, float))))


def _lowest_touching_y(
    sc: Scenario,
    obj: DiskObject,
    x: float | None = None,
    edges: list[str] | None = None,
    clearance: float = 0.0,
) -> float:
    """Lowest centre height at abscissa x at which the disk is at distance ``clearance``
    from every listed edge (default: rest_on), found by bisection from above."""
    x = obj.pose.x if x is None else x
    return float(_lowest_touching_ys(sc, obj, np.array([x]), edges, clearance)[0])


def _lowest_touching_ys(
    sc: Scenario,
    obj: DiskObject,
    xs: np.ndarray,
    edges: list[str] | None = None,
    clearance: float = 0.0,
) -> np.ndarray:
    """``_lowest_touching_y`` at every abscissa of ``xs`` at once: each edge's scan and
    bisection run on all abscissae together (point by point the same arithmetic)."""
    xs = np.asarray(xs, float)
    names = obj.rest_on if edges is None else edges
    by_name = {e.name: e for e in sc.edges()}
    best = np.full(xs.shape, -np.inf)

    def gap(e, y: np.ndarray) -> np.ndarray:  # noqa: ANN001 (an edge of sc.edges())
        return ref.disk_segment(np.column_stack([xs, y]), obj.radius, e.a, e.b)[0]

    for name in names:
        e = by_name[name]
        ys = [e.a[1], e.b[1]]
        lo, hi = min(ys) - 2 * obj.radius - 1.0, max(ys) + 2 * obj.radius + 1.0
        above = gap(e, np.full(xs.shape, hi)) >= clearance
        # the highest y below `hi` where gap == clearance, scanning down a grid
        ygrid = np.linspace(hi, lo, 400)
        centres = np.stack(np.broadcast_arrays(xs[:, None], ygrid[None, :]), axis=-1)
        gaps = ref.disk_segment(centres.reshape(-1, 2), obj.radius, e.a, e.b)[0]
        below = gaps.reshape(xs.size, ygrid.size) < clearance
        found = above & below.any(axis=1)
        j = np.where(found, below.argmax(axis=1), 1)
        a, b = ygrid[j], ygrid[j - 1]
        for _ in range(60):
            m = 0.5 * (a + b)
            inside = gap(e, m) < clearance
            a, b = np.where(inside, m, a), np.where(inside, b, m)
        best = np.where(found, np.maximum(best, 0.5 * (a + b)), best)
    return np.where(np.isfinite(best), best, obj.pose.y)


def settle(sc: Scenario) -> Scenario:
    """Replace pose.y of objects with ``rest_on`` by their static equilibrium height, and
    task.terminal.y by the task object's at task.terminal.x where the terminal has one."""
    cm = sc.contact_model
    p = PenaltyParams(**{k: getattr(cm, k) for k in ("f_N0", "f_hat", "g_hat", "c1", "c2", "c3")})
    objects, errors = [], []  # every rest that cannot hold, not only the first
    for i, o in enumerate(sc.objects):
        if o.rest_on:
            try:
                y = equilibrium_height(sc, o, p)
            except ValueError as exc:
                path = f"objects[{i}].rest_on"
                errors.append({"path": path, "message": f"{path}: {exc}"})
            else:
                o = o.model_copy(update={"pose": o.pose.model_copy(update={"y": y})})
        objects.append(o)
    settled = sc.model_copy(update={"objects": objects})
    term = sc.task.terminal
    if (at_goal := sc.terminal_rest_object()) is not None:  # the end's height, as the start's
        try:
            y = equilibrium_height(sc, at_goal, p)
        except ValueError as exc:  # said of the start's fields: the end's instead
            path = "task.terminal.rest_on"
            why = str(exc).replace("pose.y", "task.terminal.y").replace("pose.x", "task.terminal.x")
            errors.append({"path": path, "message": f"{path}: {why}"})
        else:
            task = sc.task.model_copy(update={"terminal": term.model_copy(update={"y": y})})
            settled = settled.model_copy(update={"task": task})
    if errors:
        raise ScenarioError(errors)
    if problems := placed_overlap_problems(settled):  # the start-overlap rule, now placed
        raise ScenarioError([{"path": m.split(" ", 1)[0], "message": m} for m in problems])
    return settled


def smoothstep(s: np.ndarray) -> np.ndarray:
    """3 s^2 - 2 s^3 (s in [0, 1]): a blend with zero slope at both ends."""
    return 3 * s**2 - 2 * libm.power(s, 3)


def smootherstep(s: np.ndarray) -> np.ndarray:
    """10 s^3 - 15 s^4 + 6 s^5 (s in [0, 1]): zero slope and curvature at both ends."""
    return 10 * libm.power(s, 3) - 15 * libm.power(s, 4) + 6 * libm.power(s, 5)


def reference_path(sc: Scenario, term: TrackingCost, t: np.ndarray) -> np.ndarray:
    """The suggested trajectory of a tracking term at times t (physical units)."""
    obj = next(o for o in sc.objects if o.name == (term.object or sc.task_object().name))
    ref = term.reference
    if ref.kind == "waypoints":
        pts = np.array(ref.points, dtype=float)
        return np.interp(t, pts[:, 0], pts[:, 1])
    start = ref.start if ref.start is not None else getattr(obj.pose, term.component)
    goal = ref.goal if ref.goal is not None else getattr(sc.task.terminal, term.component)
    s = np.clip(t / sc.horizon.T, 0.0, 1.0)
    blend = smoothstep(s) if ref.degree == 3 else smootherstep(s)
    return start + (goal - start) * blend


def arrival_time(sc: Scenario) -> float:
    """When the task object's guess reaches its terminal values: T, or the start of the
    intervals it rests over (``task.terminal.rest_for``)."""
    k = sc.task.terminal.rest_intervals(sc.horizon.T, sc.horizon.N)
    return sc.horizon.T - k * sc.horizon.h


def object_path_guess(sc: Scenario, obj: DiskObject, t: np.ndarray) -> np.ndarray:
    """(x, y, theta) at times t: the suggested x (or a smooth blend to the goal), the disk
    resting on whatever edge lies below it, and theta rolling without slip."""
    s = np.clip(t / arrival_time(sc), 0, 1)
    blend = smootherstep(s)
    term = sc.task.terminal
    paths = {}
    for comp in ("x", "y", "theta"):
        goal = getattr(term, comp)
        start = getattr(obj.pose, comp)
        paths[comp] = start + ((goal - start) * blend if goal is not None else 0.0 * s)
    for c in sc.cost:
        if isinstance(c, TrackingCost) and (c.object or sc.task_object().name) == obj.name:
            paths[c.component] = reference_path(sc, c, t)
    x = paths["x"]
    edges = [e.name for e in sc.edges()]
    penetration = _rest_penetration(sc, obj)
    if edges and sc.task.terminal.y is None:
        y = _lowest_touching_ys(sc, obj, x, edges, -penetration)  # finite: pose.y at worst
    else:
        y = paths["y"]
    theta = paths["theta"]
    if term.theta is None and not any(
        isinstance(c, TrackingCost) and c.component == "theta" for c in sc.cost
    ):
        # rolling without slip: dtheta = -(displacement along the surface) / r
        dx, dy = np.diff(x), np.diff(y)
        ds = np.sign(dx) * np.hypot(dx, dy)
        theta = obj.pose.theta - np.concatenate([[0.0], np.cumsum(ds)]) / obj.radius
    return np.stack([x, y, theta], axis=1)


def _rest_penetration(sc: Scenario, obj: DiskObject) -> float:
    """Penetration at which one spring carries the object's weight."""
    cm = sc.contact_model
    w = obj.mass * float(np.hypot(*sc.world.gravity))
    return max(0.0, -cm.g_hat * math.log(max(w / cm.f_N0, 1.0)) / math.log(cm.f_hat / cm.f_N0))


def finger_path_guess(
    sc: Scenario,
    finger,
    obj_path: np.ndarray,
    obj: DiskObject,
    t: np.ndarray,
    approach: float = 0.15,
) -> np.ndarray:
    """(x, y) of a point finger at times t: it moves (over the first ``approach`` fraction
    of the horizon, longer if the finger's velocity and acceleration bounds need it) from
    its start to the object's surface on the side it starts from, then follows that surface
    point as the object moves, clipped to its workspace."""
    p0 = np.asarray(finger.position, float)
    c0 = obj_path[0, :2]
    d = p0 - c0
    d = d / max(np.linalg.norm(d), 1e-9)
    target = obj_path[:, :2] + obj.radius * d[None, :]
    ws = finger.workspace
    target[:, 0] = np.clip(target[:, 0], ws.x[0], ws.x[1])
    target[:, 1] = np.clip(target[:, 1], ws.y[0], ws.y[1])
    # the smoothstep over a time Ta peaks at 1.5 D / Ta in velocity and 6 D / Ta² in
    # acceleration: 0.2 m in 0.075 s (1 m/s and 5 m/s² allowed) had started the NLP far from
    # its bounds, and a "hold still" task ended infeasible
    dist = float(np.max(np.abs(target[0] - p0)))
    needed = max(1.5 * dist / finger.max_velocity, math.sqrt(6 * dist / finger.max_acceleration))
    if needed > approach * sc.horizon.T:
        approach = min(needed / sc.horizon.T, 1.0)
    s = np.clip(t / (approach * sc.horizon.T), 0.0, 1.0)
    blend = smoothstep(s)[:, None]
    return (1 - blend) * p0[None, :] + blend * target

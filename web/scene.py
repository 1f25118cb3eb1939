"""Pure scene builder: what to draw of a plan, and where, at time t.

No viser, no casadi: a :class:`SceneModel` turns a scenario and a trajectory into

- static nodes (environment edges and their labels, object bodies, fingers, the object's path
  and the suggested path as a ghost), each a :class:`StaticNode` with a name, a kind and the
  geometry needed to draw it, and
- a :class:`Frame` at any time t (object poses, finger positions, contact force arrows),
  whose :meth:`Frame.nodes` maps scene-node names to :class:`NodeState` (position, wxyz, arrow
  end points, visibility).

``web.draw`` applies both to a viser scene; the tests check them directly.

Conventions follow the engine (``worker.planning.geometry``): a contact's ``normal_direction``
is the unit normal pointing into the object (the direction of the normal force acting on the
object); the tangent is ``perp(n) = (-n_y, n_x)``. Knot quantities (q) are interpolated
linearly in t; interval quantities (forces, contact points) are piecewise constant on
[t_k, t_{k+1}). Force arrows end at the contact point, their tail outside the object, with a
length proportional to the force. Finger and environment contacts have a scale each (the
largest force of the kind over the plan is drawn a quarter of the scene's extent long; see
:attr:`SceneModel.force_scale`), so that light finger touches remain visible next to weight-
bearing edge contacts; arrows below 0.1 % of their kind's peak are hidden.

Capsules are drawn as their outline (a closed polyline in the body frame, a child of the
object's frame; the axis is the body's y axis, as in ``worker.planning.scenario``), their
ghost likewise. A parallel gripper is drawn as its two fingertips (finger nodes ``G.0``,
``G.1``, turned by ψ) each carrying its jaw, a segment of ``jaw_length`` along the gripper's
+y axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from worker.planning.result import ContactTrajectory, PlanResult, Trajectory
from worker.planning.scenario import Scenario

# Colours (RGB 0-255).
EDGE_COLOR = (60, 60, 60)
OBJECT_COLOR = (70, 130, 220)
#: the objects' colours in turn (the first object's is OBJECT_COLOR): two disks had been
#: drawn alike and unnamed, while the plots named both
OBJECT_COLORS = [OBJECT_COLOR, (46, 160, 120), (150, 90, 200), (200, 120, 40)]
MARK_COLOR = (250, 250, 250)
GHOST_COLOR = (160, 160, 160)
PATH_COLOR = (70, 130, 220)
FINGER_COLORS = [(220, 90, 40), (40, 160, 90), (150, 80, 200), (200, 160, 20)]
NORMAL_COLOR = (220, 30, 30)
TANGENTIAL_COLOR = (30, 160, 220)

# Heights (z) that layer the planar scene when seen from +z.
Z_EDGE, Z_PATH, Z_OBJECT, Z_MARK, Z_FINGER, Z_ARROW = 0.0, 0.004, 0.0, 0.012, 0.02, 0.03
OBJECT_THICKNESS = 0.02

NodeKind = Literal[
    "edge", "label", "frame", "object", "mark", "finger", "path", "ghost_path", "ghost"
]


def rot_z(theta: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``theta`` about +z."""
    return (math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2))


def perp(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


@dataclass(frozen=True)
class StaticNode:
    """A node drawn once. ``geometry`` holds what the drawer needs (points, radius, text)."""

    name: str
    kind: NodeKind
    color: tuple[int, int, int]
    geometry: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class NodeState:
    """The time-dependent state of a node: pose, or the arrow's (start, end) points."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    visible: bool = True
    points: np.ndarray | None = None  # (1, 2, 3) for arrows


@dataclass(frozen=True)
class ForceArrow:
    contact: str
    component: Literal["normal", "tangential"]
    point: np.ndarray  # contact point (arrow head), (2,)
    vector: np.ndarray  # force on the object, (2,), N
    magnitude: float
    scale: float  # drawn length per newton, m/N
    visible: bool

    @property
    def tail(self) -> np.ndarray:
        return self.point - self.vector * self.scale


@dataclass(frozen=True)
class Frame:
    t: float
    interval: int
    object_poses: dict[str, tuple[float, float, float]]  # x, y, theta
    ghost_poses: dict[str, tuple[float, float, float]]
    fingers: dict[str, tuple[float, float]]
    arrows: list[ForceArrow]
    finger_angles: dict[str, float] = field(default_factory=dict)  # gripper tips: ψ

    def nodes(self) -> dict[str, NodeState]:
        out: dict[str, NodeState] = {}
        for name, (x, y, th) in self.object_poses.items():
            out[f"/objects/{name}"] = NodeState(position=(x, y, Z_OBJECT), wxyz=rot_z(th))
        for name, (x, y, th) in self.ghost_poses.items():
            out[f"/ghost/{name}"] = NodeState(position=(x, y, Z_OBJECT - 0.002), wxyz=rot_z(th))
        for name, (x, y) in self.fingers.items():
            wxyz = rot_z(self.finger_angles.get(name, 0.0))
            out[f"/fingers/{name}"] = NodeState(position=(x, y, Z_FINGER), wxyz=wxyz)
        for a in self.arrows:
            pts = np.array([[[*a.tail, Z_ARROW], [*a.point, Z_ARROW]]], dtype=np.float32)
            out[f"/forces/{a.contact}/{a.component}"] = NodeState(visible=a.visible, points=pts)
        return out


class SceneModel:
    """What to draw of a plan. Build it from a :class:`PlanResult`, or from a scenario and a
    trajectory (a live iterate snapshot)."""

    def __init__(self, scenario: Scenario, trajectory: Trajectory):
        self.scenario = scenario
        self.trajectory = trajectory
        self.t = np.asarray(trajectory.t, dtype=float)
        if self.t.size < 2:
            raise ValueError("a trajectory needs at least two knots")
        self._objects = {o.name: o for o in scenario.objects}
        self._bodies = {b.name: b for b in trajectory.bodies}
        self._q = {b.name: np.asarray(b.q, dtype=float) for b in trajectory.bodies}
        self._coord = {
            b.name: {c: i for i, c in enumerate(b.coordinates)} for b in trajectory.bodies
        }
        self.object_names = [o.name for o in scenario.objects if o.name in self._bodies]
        self.finger_names = [b.name for b in trajectory.bodies if b.kind == "point_finger"]
        # gripper fingertips: name -> (gripper, j)
        self._tips: dict[str, tuple[str, int]] = {}
        self._grippers = {m.name: m for m in scenario.manipulators if m.type == "parallel_gripper"}
        for b in trajectory.bodies:
            if b.kind == "parallel_gripper" and b.name in self._grippers:
                for j, tip in enumerate(self._grippers[b.name].fingertips()):
                    self._tips[tip] = (b.name, j)
                    self.finger_names.append(tip)
        self._contacts = [self._resolve_contact(c) for c in trajectory.contacts]
        self.peak_force: dict[str, float] = {"finger": 0.0, "environment": 0.0}
        for c in trajectory.contacts:
            peak = float(
                max(
                    np.max(np.abs(c.normal), initial=0.0), np.max(np.abs(c.tangential), initial=0.0)
                )
            )
            self.peak_force[c.kind] = max(self.peak_force.get(c.kind, 0.0), peak)
        extent = self.extent
        self.force_scale = {
            k: 0.25 * extent / p if p > 0 else 0.0 for k, p in self.peak_force.items()
        }
        self.min_force = {k: 1e-3 * p if p > 0 else math.inf for k, p in self.peak_force.items()}

    @classmethod
    def from_result(cls, result: PlanResult) -> SceneModel:
        return cls(result.scenario, result.trajectory)

    # ------------------------------------------------------------------ geometry helpers
    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def coordinate(self, body: str, component: str) -> np.ndarray:
        """Knot values of one coordinate of a body."""
        return self._q[body][:, self._coord[body][component]]

    def finger_xy(self, name: str) -> np.ndarray:
        """(N+1, 2) knot positions of a point finger or a gripper fingertip."""
        if name in self._tips:
            g, j = self._tips[name]
            q = self._q[g]
            c = self._coord[g]
            e = np.column_stack([np.cos(q[:, c["psi"]]), np.sin(q[:, c["psi"]])])
            return q[:, [c["x"], c["y"]]] + (2 * j - 1) * q[:, c["w"]][:, None] * e
        return np.column_stack([self.coordinate(name, "x"), self.coordinate(name, "y")])

    def _xyth(self, body: str, row: np.ndarray) -> tuple[float, float, float]:
        c = self._coord[body]
        th = float(row[c["theta"]]) if "theta" in c else 0.0
        return float(row[c["x"]]), float(row[c["y"]]), th

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of edges, object paths (with radius) and fingers."""
        xs: list[float] = []
        ys: list[float] = []
        for e in self.scenario.edges():
            xs += [e.a[0], e.b[0]]
            ys += [e.a[1], e.b[1]]
        for name in self.object_names:
            r = self._objects[name].size
            xs += [
                float(self.coordinate(name, "x").min() - r),
                float(self.coordinate(name, "x").max() + r),
            ]
            ys += [
                float(self.coordinate(name, "y").min() - r),
                float(self.coordinate(name, "y").max() + r),
            ]
        for name in self.finger_names:
            xy = self.finger_xy(name)
            xs += list(xy[:, 0])
            ys += list(xy[:, 1])
        return min(xs), max(xs), min(ys), max(ys)

    @property
    def extent(self) -> float:
        x0, x1, y0, y1 = self.bounds
        return max(x1 - x0, y1 - y0, 1e-3)

    @property
    def center(self) -> tuple[float, float]:
        x0, x1, y0, y1 = self.bounds
        return 0.5 * (x0 + x1), 0.5 * (y0 + y1)

    def camera(self, fov: float = math.radians(50)) -> dict[str, tuple[float, float, float]]:
        """A camera on +z that looks down on the whole plane, y up on screen. It aims a little
        right of the scene's centre so that the scene is not hidden by viser's GUI panel."""
        cx, cy = self.center
        cx += 0.15 * self.extent
        dist = 0.5 * self.extent / math.tan(fov / 2) + 0.1
        return {"position": (cx, cy, dist), "look_at": (cx, cy, 0.0), "up": (0.0, 1.0, 0.0)}

    def _edge_normal_towards_object(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = (b - a) / np.linalg.norm(b - a)
        n = perp(d)
        if self.object_names:
            x, y, _ = self._xyth(self.object_names[0], self._q[self.object_names[0]][0])
            if np.dot(np.array([x, y]) - a, n) < 0:
                n = -n
        return n

    def object_color(self, name: str) -> tuple[int, int, int]:
        """The object's colour, in the scene and in the static figure."""
        return OBJECT_COLORS[self.object_names.index(name) % len(OBJECT_COLORS)]

    # ------------------------------------------------------------------ static nodes
    def static_nodes(self) -> list[StaticNode]:
        out: list[StaticNode] = []
        for e in self.scenario.edges():
            a, b = np.asarray(e.a, float), np.asarray(e.b, float)
            n = self._edge_normal_towards_object(a, b)
            pts = np.array([[[*a, Z_EDGE], [*b, Z_EDGE]]], dtype=np.float32)
            out.append(StaticNode(f"/edges/{e.name}", "edge", EDGE_COLOR, {"points": pts}))
            # Label below the edge's midpoint (the side away from the object).
            mid = 0.5 * (a + b) - n * 0.04 * self.extent
            out.append(
                StaticNode(
                    f"/labels/{e.name}",
                    "label",
                    EDGE_COLOR,
                    {"text": e.name, "position": (*mid, 0.0)},
                )
            )
        for name in self.object_names:
            obj = self._objects[name]
            r = obj.size
            color = self.object_color(name)
            out.append(StaticNode(f"/objects/{name}", "frame", color, {"text": name}))
            if len(self.object_names) > 1:  # which is which (one object needs no name)
                at = (0.0, 0.0, Z_MARK)
                label = {"text": name, "position": at}
                out.append(StaticNode(f"/objects/{name}/label", "label", color, label))
            if obj.type == "capsule":
                r = obj.radius
                out.append(
                    StaticNode(
                        f"/objects/{name}/body",
                        "mark",
                        color,
                        {"shape": "capsule", "points": capsule_outline(obj, Z_OBJECT)},
                    )
                )
            else:
                out.append(
                    StaticNode(
                        f"/objects/{name}/body",
                        "object",
                        color,
                        {"shape": obj.type, "radius": r, "height": OBJECT_THICKNESS},
                    )
                )
            # Rotation mark: a spoke from the centre to the rim along the body's x axis.
            # (light on a filled disk; a capsule is an outline on the white page: its colour)
            spoke = np.array([[[0.0, 0.0, Z_MARK], [0.95 * r, 0.0, Z_MARK]]], dtype=np.float32)
            mark = color if obj.type == "capsule" else MARK_COLOR
            out.append(StaticNode(f"/objects/{name}/mark", "mark", mark, {"points": spoke}))
            path = np.column_stack([self.coordinate(name, "x"), self.coordinate(name, "y")])
            out.append(
                StaticNode(
                    f"/paths/{name}", "path", PATH_COLOR, {"points": _polyline(path, Z_PATH)}
                )
            )
            ghost = self.ghost_path(name)
            if ghost is not None:
                out.append(
                    StaticNode(
                        f"/ghost_paths/{name}",
                        "ghost_path",
                        GHOST_COLOR,
                        {"points": _polyline(ghost[:, :2], Z_PATH - 0.001)},
                    )
                )
                if obj.type == "capsule":
                    ghost_node = StaticNode(
                        f"/ghost/{name}",
                        "ghost_path",
                        GHOST_COLOR,
                        {"shape": "capsule", "points": capsule_outline(obj, Z_OBJECT - 0.002)},
                    )
                else:
                    ghost_node = StaticNode(
                        f"/ghost/{name}",
                        "ghost",
                        GHOST_COLOR,
                        {"shape": obj.type, "radius": r, "height": OBJECT_THICKNESS * 0.5},
                    )
                out.append(ghost_node)
        for i, name in enumerate(self.finger_names):
            out.append(
                StaticNode(
                    f"/fingers/{name}",
                    "finger",
                    FINGER_COLORS[i % len(FINGER_COLORS)],
                    {"radius": 0.012 * self.extent, "text": name},
                )
            )
            if name in self._tips:  # the jaw rising from the fingertip along +y (turned by ψ)
                jaw = self._grippers[self._tips[name][0]].jaw_length
                pts = np.array([[[0.0, 0.0, 0.0], [0.0, jaw, 0.0]]], dtype=np.float32)
                out.append(
                    StaticNode(
                        f"/fingers/{name}/jaw",
                        "mark",
                        FINGER_COLORS[i % len(FINGER_COLORS)],
                        {"points": pts},
                    )
                )
        return out

    def ghost_path(self, name: str) -> np.ndarray | None:
        """(N+1, 3) suggested x, y, theta of an object; components without a suggestion follow
        the actual trajectory. ``None`` if nothing is suggested for this object."""
        paths = [s for s in self.trajectory.suggested if s.object == name]
        if not paths:
            return None
        n = self.t.size
        g = np.column_stack(
            [
                self.coordinate(name, c) if c in self._coord[name] else np.zeros(n)
                for c in ("x", "y", "theta")
            ]
        )
        for s in paths:
            v = np.asarray(s.values, dtype=float)
            if v.size == n:
                g[:, ("x", "y", "theta").index(s.component)] = v
        return g

    # ------------------------------------------------------------------ time-dependent
    def interval_at(self, t: float) -> int:
        """Index k of the interval [t_k, t_{k+1}) containing t (the last one at t = T)."""
        k = int(np.searchsorted(self.t, t, side="right")) - 1
        return min(max(k, 0), self.t.size - 2)

    def contact_entry_at(self, t: float) -> int:
        """Index k of the contact values shown at time t, as ``PlanResult.sample_contact``
        has them: the penalty model's interval [t_k, t_{k+1}) (its midpoint forces); the
        time-stepping model's step ending at t_{k+1}, over (t_k, t_{k+1}] (its impulses act
        at q_{k+1}: at a knot t_k the step ending there, not the next one, drawn a step ahead
        of the bodies)."""
        if self.scenario.contact_model.type != "time_stepping":
            return self.interval_at(t)
        k = int(np.searchsorted(self.t, t, side="left")) - 1
        return min(max(k, 0), self.t.size - 2)

    def _interp(self, arr: np.ndarray, t: float) -> np.ndarray:
        t = min(max(t, float(self.t[0])), float(self.t[-1]))
        k = self.interval_at(t)
        t0, t1 = self.t[k], self.t[k + 1]
        w = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
        return (1 - w) * arr[k] + w * arr[k + 1]

    def frame_at(self, t: float) -> Frame:
        k = self.contact_entry_at(t)
        poses = {n: self._xyth(n, self._interp(self._q[n], t)) for n in self.object_names}
        ghosts: dict[str, tuple[float, float, float]] = {}
        for n in self.object_names:
            g = self.ghost_path(n)
            if g is not None:
                x, y, th = self._interp(g, t)
                ghosts[n] = (float(x), float(y), float(th))
        fingers = {}
        angles = {}
        for n in self.finger_names:
            x, y = (float(c) for c in self._interp(self.finger_xy(n), t))
            fingers[n] = (x, y)
            if n in self._tips:
                g = self._tips[n][0]
                angles[n] = float(self._interp(self._q[g], t)[self._coord[g]["psi"]])
        arrows: list[ForceArrow] = []
        for c, points, normals in self._contacts:
            if k >= len(c.normal):
                continue
            p, nrm = points[k], normals[k]
            fn, ft = float(c.normal[k]), float(c.tangential[k])
            sc, lo = self.force_scale[c.kind], self.min_force[c.kind]
            arrows.append(ForceArrow(c.name, "normal", p, fn * nrm, abs(fn), sc, abs(fn) >= lo))
            arrows.append(
                ForceArrow(c.name, "tangential", p, ft * perp(nrm), abs(ft), sc, abs(ft) >= lo)
            )
        return Frame(
            t=float(t),
            interval=k,
            object_poses=poses,
            ghost_poses=ghosts,
            fingers=fingers,
            arrows=arrows,
            finger_angles=angles,
        )

    def _resolve_contact(
        self, c: ContactTrajectory
    ) -> tuple[ContactTrajectory, np.ndarray, np.ndarray]:
        """Contact points and normals per interval; reconstructed from the geometry if the
        trajectory does not carry them."""
        n_int = len(c.normal)
        if len(c.point) == n_int and len(c.normal_direction) == n_int and n_int > 0:
            return c, np.asarray(c.point, float), np.asarray(c.normal_direction, float)
        obj_name = c.b if c.kind == "finger" else c.a
        mid = 0.5 * (self.t[:-1] + self.t[1:])[:n_int]
        if obj_name not in self._q:
            return c, np.zeros((n_int, 2)), np.tile([0.0, 1.0], (n_int, 1))
        r = self._objects[obj_name].size
        centres = np.array(
            [self._xyth(obj_name, self._interp(self._q[obj_name], t))[:2] for t in mid]
        )
        if c.kind == "finger" and c.a in self._q:
            tips = np.array([self._xyth(c.a, self._interp(self._q[c.a], t))[:2] for t in mid])
            d = centres - tips
            nrm = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        else:
            edge = next((e for e in self.scenario.edges() if e.name == c.b), None)
            if edge is None:
                nrm = np.tile([0.0, 1.0], (n_int, 1))
            else:
                a, b = np.asarray(edge.a, float), np.asarray(edge.b, float)
                nrm = np.tile(self._edge_normal_towards_object(a, b), (n_int, 1))
        return c, centres - r * nrm, nrm


def _polyline(xy: np.ndarray, z: float) -> np.ndarray:
    """(M, 2) points -> (M-1, 2, 3) line segments at height z."""
    p = np.column_stack([xy, np.full(len(xy), z)]).astype(np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def capsule_points(obj: Any, n_arc: int = 17) -> np.ndarray:
    """Closed outline of a capsule in its body frame (axis along +y) as (M, 2) points: the
    two semicircular end caps, joined by the straight sides; the first point again last."""
    l_half, r = obj.half_length, obj.radius
    top = np.linspace(0.0, math.pi, n_arc)  # cap at +l: from +x over the top to -x
    bottom = np.linspace(math.pi, 2 * math.pi, n_arc)
    pts = np.vstack(
        [
            np.column_stack([r * np.cos(top), l_half + r * np.sin(top)]),
            np.column_stack([r * np.cos(bottom), -l_half + r * np.sin(bottom)]),
        ]
    )
    return np.vstack([pts, pts[:1]])


def capsule_outline(obj: Any, z: float, n_arc: int = 17) -> np.ndarray:
    """``capsule_points`` as (M, 2, 3) segments at height z."""
    return _polyline(capsule_points(obj, n_arc), z)

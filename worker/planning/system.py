"""The multibody system of a scenario: bodies, their state layout, candidate contacts, scaling.

State x stacks, per body, its configuration q and velocity v (objects first, then
manipulators). Controls u stack the finger accelerations, then one block per contact as
the contact model asks (the penalty model: normal forces f_N, then tangential f_T).
Physical values are recovered from the scaled decision variables by the diagonal scalings
``x_scale`` and ``u_scale``: lengths by the object size L, forces by m g, accelerations by
g (see ``Scaling``).

Bodies: disks and capsules (x, y, θ), point fingers (x, y), parallel grippers (x, y, ψ, w).
A contact point is a finger (or a gripper's fingertip ``G.j``) on an object, or an object on
an edge; a capsule on an edge is two contact points, one per end cap (``O.0-e``, ``O.1-e``),
and a capsule's flat side meets an edge's end point as a point contact (``O-P4``).
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from worker.planning import geometry as geo
from worker.planning.scenario import (
    COORDS,
    CapsuleObject,
    DiskObject,
    ParallelGripper,
    PointFinger,
    Scenario,
)

OBJECT_KINDS = ("disk", "capsule")
HAND_KINDS = ("point_finger", "parallel_gripper")


@dataclass(frozen=True)
class Scaling:
    length: float  # L: the task object's size (m)
    force: float  # F: the task object's weight m |g| (N)
    accel: float  # |g| (m/s^2)

    @classmethod
    def of(cls, sc: Scenario) -> Scaling:
        obj = sc.task_object()
        return cls(length=obj.size, force=sc.force_scale(), accel=sc.gravity_scale())


@dataclass
class BodyBlock:
    name: str
    kind: str  # "disk" | "capsule" | "point_finger" | "parallel_gripper"
    coords: list[str]
    q_offset: int  # index of q in x; v follows at q_offset + nq
    spec: DiskObject | CapsuleObject | PointFinger | ParallelGripper

    @property
    def nq(self) -> int:
        return len(self.coords)

    def q(self, x: ca.SX) -> ca.SX:
        return x[self.q_offset : self.q_offset + self.nq]

    def v(self, x: ca.SX) -> ca.SX:
        return x[self.q_offset + self.nq : self.q_offset + 2 * self.nq]


@dataclass
class ContactBlock:
    name: str
    a: str
    b: str
    kind: str  # "finger" (finger a on object b) | "environment" (object a on edge b)
    mu: float
    obj: BodyBlock
    finger: BodyBlock | None = None
    edge: tuple[tuple[float, float], tuple[float, float]] | None = None
    tip: int | None = None  # fingertip j of a parallel gripper
    cap: int | None = None  # end cap j of a capsule on an edge
    vertex: tuple[float, float] | None = None  # an edge's end point against a capsule's side

    def hand_point(self, x: ca.SX) -> ca.SX:
        """The finger's contact point: a point finger's position or a gripper fingertip."""
        if self.finger.kind == "parallel_gripper":
            return geo.gripper_fingertip(self.finger.q(x), self.tip)
        return self.finger.q(x)

    def hand_point_velocity(self, x: ca.SX) -> ca.SX:
        if self.finger.kind == "parallel_gripper":
            return geo.gripper_fingertip_velocity(self.finger.q(x), self.finger.v(x), self.tip)
        return self.finger.v(x)

    def frame(self, x: ca.SX) -> geo.ContactFrame:
        q = self.obj.q(x)
        center = q[:2]
        spec = self.obj.spec
        r = spec.radius
        if self.obj.kind == "capsule":
            l_half = spec.half_length
            if self.kind == "finger":
                return geo.capsule_point_frame(center, q[2], l_half, r, self.hand_point(x))
            if self.vertex is not None:
                return geo.capsule_point_frame(center, q[2], l_half, r, ca.DM(self.vertex))
            return geo.capsule_cap_segment_frame(center, q[2], l_half, r, self.cap, *self.edge)
        if self.kind == "finger":
            return geo.disk_point_frame(center, r, self.hand_point(x))
        return geo.disk_segment_frame(center, r, *self.edge)

    def slip(self, x: ca.SX, frame: geo.ContactFrame) -> ca.SX:
        """ġ_T: the other side's contact-point velocity relative to the object's, along t."""
        vo = self.obj.v(x)
        v_other = self.hand_point_velocity(x) if self.kind == "finger" else ca.DM.zeros(2)
        return geo.sliding_velocity(frame, v_other, vo[:2], vo[2], self.obj.q(x)[:2])


@dataclass
class System:
    scenario: Scenario
    scaling: Scaling
    bodies: list[BodyBlock] = field(default_factory=list)
    contacts: list[ContactBlock] = field(default_factory=list)
    #: environment contacts screened out of this NLP (``solver.screen_distance``): they have
    #: no impulse or slack variables, only their gaps as non-penetration rows
    screened: list[ContactBlock] = field(default_factory=list)
    contact_order: list[str] = field(default_factory=list)  # every contact's name, in order

    @classmethod
    def of(cls, sc: Scenario, screened: Collection[str] = ()) -> System:
        """The scenario's system; the contacts named in ``screened`` (environment contacts)
        go to ``System.screened`` instead of ``System.contacts``."""
        system = cls(scenario=sc, scaling=Scaling.of(sc))
        offset = 0
        for spec in [*sc.objects, *sc.manipulators]:
            coords = COORDS[spec.type]
            system.bodies.append(BodyBlock(spec.name, spec.type, list(coords), offset, spec))
            offset += 2 * len(coords)
        by_name = {b.name: b for b in system.bodies}
        tips: dict[str, tuple[BodyBlock, int | None]] = {b.name: (b, None) for b in system.bodies}
        for b in system.bodies:
            if b.kind == "parallel_gripper":
                tips.update({t: (b, j) for j, t in enumerate(b.spec.fingertips())})
        edges = {e.name: (tuple(e.a), tuple(e.b)) for e in sc.edges()}
        vertices = sc.environment.vertices()
        for p in sc.contact_pairs():
            if p.b in vertices:  # a capsule's side on an edge's end point
                system.contacts.append(
                    ContactBlock(
                        p.name, p.a, p.b, "environment", p.mu, by_name[p.a], vertex=vertices[p.b]
                    )
                )
            elif p.a in edges or p.b in edges:
                obj = by_name[p.a]
                caps = [0, 1] if obj.kind == "capsule" else [None]
                for j in caps:
                    name = p.name if j is None else f"{p.a}.{j}-{p.b}"
                    system.contacts.append(
                        ContactBlock(
                            name, p.a, p.b, "environment", p.mu, obj, edge=edges[p.b], cap=j
                        )
                    )
            else:
                hand, j = tips[p.a]
                system.contacts.append(
                    ContactBlock(p.name, p.a, p.b, "finger", p.mu, by_name[p.b], finger=hand, tip=j)
                )
        system.contact_order = [c.name for c in system.contacts]
        if screened:
            unknown = set(screened) - {c.name for c in system.contacts if c.kind == "environment"}
            if unknown:
                raise ValueError(f"only environment contacts can be screened: {sorted(unknown)}")
            system.screened = [c for c in system.contacts if c.name in screened]
            system.contacts = [c for c in system.contacts if c.name not in screened]
        return system

    @property
    def all_contacts(self) -> list[ContactBlock]:
        """The scenario's contacts in its order, screened ones included."""
        if not self.screened:
            return self.contacts
        every = {c.name: c for c in [*self.contacts, *self.screened]}
        return [every[name] for name in self.contact_order]

    # -- layout ---------------------------------------------------------------------------
    @property
    def objects(self) -> list[BodyBlock]:
        return [b for b in self.bodies if b.kind in OBJECT_KINDS]

    @property
    def fingers(self) -> list[BodyBlock]:
        """Point fingers (the penalty model's actuators)."""
        return [b for b in self.bodies if b.kind == "point_finger"]

    @property
    def hands(self) -> list[BodyBlock]:
        """Every manipulator: point fingers and grippers."""
        return [b for b in self.bodies if b.kind in HAND_KINDS]

    @property
    def nx(self) -> int:
        return sum(2 * b.nq for b in self.bodies)

    @property
    def n_accel(self) -> int:
        return 2 * len(self.fingers)

    @property
    def nc(self) -> int:
        return len(self.contacts)

    def hand_tips(self, x: ca.SX) -> list[tuple[BodyBlock, ca.SX]]:
        """Every hand's contact points at state x (physical units): a point finger's
        position, a gripper's two fingertips."""
        out = []
        for b in self.hands:
            if b.kind == "parallel_gripper":
                out += [(b, geo.gripper_fingertip(b.q(x), j)) for j in (0, 1)]
            else:
                out.append((b, b.q(x)[:2]))
        return out

    def body(self, name: str) -> BodyBlock:
        return next(b for b in self.bodies if b.name == name)

    def x_scale(self) -> np.ndarray:
        L = self.scaling.length
        out = []
        for b in self.bodies:
            qs = [L if c in ("x", "y", "w") else 1.0 for c in b.coords]
            out += qs + qs
        return np.array(out)

    def x_initial(self) -> np.ndarray:
        """Initial state x_0 (physical units)."""
        out: list[float] = []
        for b in self.bodies:
            s = b.spec
            if isinstance(s, ParallelGripper):
                out += [*s.position, s.orientation, s.opening, *s.velocity]
            elif isinstance(s, DiskObject | CapsuleObject):
                out += [
                    s.pose.x,
                    s.pose.y,
                    s.pose.theta,
                    s.velocity.vx,
                    s.velocity.vy,
                    s.velocity.omega,
                ]
            else:
                out += [*s.position, *s.velocity]
        return np.array(out, dtype=float)

    # -- dynamics -------------------------------------------------------------------------
    def gravity(self) -> np.ndarray:
        return np.array(self.scenario.world.gravity, dtype=float)

    def xdot(self, x: ca.SX, accel: ca.SX, wrenches: list[ca.SX]) -> ca.SX:
        """F(x, u) of eq. (1): objects under gravity and contact wrenches, fingers as double
        integrators driven by their accelerations."""
        g = ca.DM(self.gravity())
        parts = []
        ia = 0
        for b in self.bodies:
            q, v = b.q(x), b.v(x)
            if b.kind in OBJECT_KINDS:
                wrench = ca.DM.zeros(3)
                for c, w in zip(self.contacts, wrenches, strict=True):
                    if c.obj is b:
                        wrench = wrench + w
                m, inertia = b.spec.mass, b.spec.inertia_value
                acc = ca.vertcat(wrench[0] / m + g[0], wrench[1] / m + g[1], wrench[2] / inertia)
                parts += [v, acc]
            else:
                parts += [v, accel[ia : ia + 2]]
                ia += 2
            del q
        return ca.vertcat(*parts)

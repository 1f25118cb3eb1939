"""What the solve loop needs from a contact model's transcription, and the dispatch.

A transcription turns a ``System`` into NLP (13): decision vector V, parameters P (the
homotopy parameters of the model), objective f (a sum of named terms), constraints g in
named groups with bounds, variable bounds, an initial guess, and a decoder from V to a
``Trajectory``. ``solve.Planner`` drives IPOPT over ``stage_params()`` using only this.
``TranscriptionBase`` gives the optional hooks of the solve loop their neutral defaults; a
model overrides the ones it needs (the time-stepping homotopy uses all of them).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import casadi as ca
import numpy as np

from worker.planning.geometry import point_segment_distance
from worker.planning.guess import reference_path
from worker.planning.result import SuggestedPath, Trajectory
from worker.planning.scenario import (
    CapsuleObject,
    DiskObject,
    Scenario,
    TrackingCost,
    clearance_samples,
)
from worker.planning.system import BodyBlock, System

OBJECT_SPEED_LIMIT = 5.0  # m/s (and per object size in rad/s): sanity bounds on objects
FALL_SPEED_MARGIN = 1.25  # a free object's speed bound: this times its free fall's speed at T


@dataclass
class Group:
    """A named block of constraints: rows ``rows`` of g, with bounds."""

    name: str
    rows: np.ndarray
    lb: np.ndarray
    ub: np.ndarray


def fix_boundary_states(
    Xlo: np.ndarray, Xhi: np.ndarray, system: System, obj: BodyBlock, x_scale: np.ndarray
) -> None:
    """Bounds (scaled, in place) that fix the initial state x_0 and the task's terminal
    components of the object at x_N (sec. 4.1: initial and terminal equality constraints)."""
    Xlo[:, 0] = Xhi[:, 0] = system.x_initial() / x_scale
    term = system.scenario.task.terminal
    for j, comp in enumerate(obj.coords):
        val = getattr(term, comp)
        if val is not None:
            i = obj.q_offset + j
            Xlo[i, -1] = Xhi[i, -1] = val / x_scale[i]
    if term.zero_velocity:
        vo = slice(obj.q_offset + obj.nq, obj.q_offset + 2 * obj.nq)
        k = term.rest_intervals(system.scenario.horizon.T, system.scenario.horizon.N)
        Xlo[vo, -1 - k :] = Xhi[vo, -1 - k :] = 0.0  # at rest over the last k intervals too


class Transcription(Protocol):
    system: System
    t: np.ndarray  # knot times
    groups: list[Group]  # named constraint groups
    cost_terms: dict[str, ca.MX]  # named cost terms (each a function of V)
    lbg: np.ndarray
    ubg: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray

    @property
    def n(self) -> int: ...

    def build(self) -> dict[str, ca.MX]: ...

    def stage_params(self) -> list[tuple[str, np.ndarray]]: ...

    def initial_guess(self, params: np.ndarray) -> np.ndarray: ...

    def transfer(self, v: np.ndarray, old: np.ndarray, new: np.ndarray) -> np.ndarray: ...

    def resample(self, coarse: Trajectory, params: np.ndarray) -> np.ndarray: ...

    def decode(self, v: np.ndarray, params: np.ndarray) -> Trajectory: ...

    def param_names(self) -> tuple[str, ...]: ...

    # optional hooks of the solve loop (defaults in TranscriptionBase)
    def ipopt_options(self) -> dict[str, object]: ...

    refine_mu_init: float  # IPOPT mu_init of the fine grid's first stage

    @property
    def min_refine_stages(self) -> int: ...

    def stage_bounds(
        self, name: str, params: np.ndarray, v: np.ndarray, solved: bool, resampled: bool = False
    ) -> tuple[np.ndarray, np.ndarray]: ...

    def rescue_stage(self) -> tuple[str, np.ndarray] | None: ...

    def stage_multipliers(self, name: str, lam_g: np.ndarray) -> np.ndarray: ...

    def reported_params(self, name: str, params: np.ndarray) -> dict[str, float]: ...

    def complementarity_residual(self, v: np.ndarray) -> float | None: ...


class TranscriptionBase:
    """Neutral defaults of the solve loop's optional hooks."""

    lbx: np.ndarray
    ubx: np.ndarray
    N: int
    h: float
    t: np.ndarray
    sc: Scenario
    system: System

    def param_names(self) -> tuple[str, ...]:
        raise NotImplementedError

    def normal_sums(self) -> list[tuple[str, list[int], float]]:
        """Sec. 4.1's sums of normal forces (penalty) or impulses / h (time-stepping) >= ε,
        one per scenario constraint: its name, the contacts it adds (indices into
        ``system.contacts``) and ε in units of m g."""
        names = [c.name for c in self.system.contacts]
        return [
            (
                con.name,  # (solver.screen_distance screens none of these contacts)
                [names.index(n) for n in self.sc.resolve_contacts(con.contacts)],
                con.min / self.system.scaling.force,
            )
            for con in self.sc.constraints
        ]

    def object_region(self, size: float) -> tuple[np.ndarray, np.ndarray]:
        """A sanity box for object centres: everything the scenario mentions (edges, initial
        poses, finite hand workspaces), enlarged by 5 object sizes (a disk's radius, a
        capsule's ``size``), and reaching past where the scenario sends an object (gravity's
        free fall over T among it, unless it comes to rest). Meant never to be active at a
        plan; an object thrown, or pushed down by a hand, can still meet it (README,
        Engine)."""
        pts = [p for e in self.sc.edges() for p in (e.a, e.b)]
        pts += [(o.pose.x, o.pose.y) for o in self.sc.objects]
        for m in self.sc.manipulators:
            pts.append(m.position)
            ws = m.workspace
            pts += [(x, y) for x in ws.x for y in ws.y if np.isfinite(x) and np.isfinite(y)]
        arr = np.array(pts, dtype=float)
        lo, hi = arr.min(axis=0) - 5 * size, arr.max(axis=0) + 5 * size
        # where the scenario sends an object beyond that box (its terminal values, a guess's
        # waypoints, its initial velocity kept for T and, for an object not brought to rest,
        # gravity's fall over T), the box reaches one size past it: a free disk drifting at
        # 1 m/s for 1 s had been infeasible, and so had a capsule sliding off a ledge and
        # falling for 0.3 s or more (the box's floor 5 sizes, 0.45 m, under the ledge). An
        # object at rest at T rests on an edge, inside the box.
        T, objects = self.sc.horizon.T, self.sc.objects
        obj, term = self.sc.task_object(), self.sc.task.terminal
        gx, gy = (0.5 * g * T**2 for g in self.sc.world.gravity)
        ext = [(o.pose.x + o.velocity.vx * T, o.pose.y + o.velocity.vy * T) for o in objects]
        ext += [
            (x + gx, y + gy)
            for (x, y), o in zip(ext, objects, strict=True)
            if not self.comes_to_rest(o)
        ]
        ext.append(
            (obj.pose.x if term.x is None else term.x, obj.pose.y if term.y is None else term.y)
        )
        for o in objects:  # the objects' waypoints (a hand's lie in its workspace, above)
            ext += [(w.q[0], w.q[1]) for w in self.sc.guess.waypoints.get(o.name, [])]
        far = np.array(ext, dtype=float)
        return np.minimum(lo, far.min(axis=0) - size), np.maximum(hi, far.max(axis=0) + size)

    def object_speed_limits(
        self, o: DiskObject | CapsuleObject, size: float
    ) -> tuple[float, float]:
        """Sanity bounds on an object's speed (m/s) and turning rate (rad/s):
        OBJECT_SPEED_LIMIT and OBJECT_SPEED_LIMIT / size, or twice its initial ones where
        those are more (a disk thrown at 6 m/s had been infeasible from its first knot), or,
        for an object not brought to rest, FALL_SPEED_MARGIN times the speed a free fall over
        T reaches (a capsule falling off a ledge for 0.5 s had been infeasible at 5 m/s)."""
        v = o.velocity
        speed = float(np.hypot(v.vx, v.vy))
        vmax = max(OBJECT_SPEED_LIMIT, 2 * speed)
        if not self.comes_to_rest(o):
            g = float(np.hypot(*self.sc.world.gravity))
            vmax = max(vmax, FALL_SPEED_MARGIN * (speed + g * self.sc.horizon.T))
        return vmax, max(OBJECT_SPEED_LIMIT / size, 2 * abs(v.omega))

    def comes_to_rest(self, o: DiskObject | CapsuleObject) -> bool:
        """Whether the task brings object ``o`` to rest at T (terminal.zero_velocity on the
        task object): it then rests on an edge, inside the sanity box."""
        return o.name == self.sc.task_object().name and self.sc.task.terminal.zero_velocity

    def suggested_paths(self) -> list[SuggestedPath]:
        """The tracking terms' suggested trajectories at this grid's knots, for decoding."""
        return [
            SuggestedPath(
                object=c.object or self.sc.task_object().name,
                component=c.component,
                values=reference_path(self.sc, c, self.t).tolist(),
            )
            for c in self.sc.cost
            if isinstance(c, TrackingCost)
        ]

    def clearance_samples(self, spec) -> int:
        """``scenario.clearance_samples`` on this grid's step."""
        return clearance_samples(spec, self.h)

    def clearance_rows(self, x_k: ca.SX, x_next: ca.SX) -> list[ca.SX]:
        """Rows of the ``hand_clearance`` group of step k (states in physical units): for
        every fingertip of a hand with ``environment_clearance`` c, at x_{k+1} and at the
        ``clearance_samples`` points of its straight path from x_k, and every environment
        edge, (distance to the edge − c) / L >= 0. Empty unless some hand asks for it."""
        L = self.system.scaling.length
        edges = self.sc.edges()
        rows = []
        for (b, tip0), (_, tip1) in zip(
            self.system.hand_tips(x_k), self.system.hand_tips(x_next), strict=True
        ):
            c = b.spec.environment_clearance
            if c is None:
                continue
            s = self.clearance_samples(b.spec)
            for j in range(1, s + 2):
                p = tip1 if j == s + 1 else tip0 + (tip1 - tip0) * (j / (s + 1))
                for e in edges:
                    rows.append((point_segment_distance(tuple(e.a), tuple(e.b), p) - c) / L)
        return rows

    @cached_property
    def n_clearance_rows(self) -> int:
        """Size of the ``hand_clearance`` group per step (0: no group), counted on the rows
        themselves at symbolic states."""
        nx = self.system.nx
        return len(self.clearance_rows(ca.SX.sym("x", nx), ca.SX.sym("x_next", nx)))

    def diagnostics_function(self) -> ca.Function:
        raise NotImplementedError

    @cached_property
    def diagnostics_map(self) -> ca.Function:
        """``diagnostics_function`` mapped over the N intervals, built once: the guess, the
        grid refinement and every decode (also the progress snapshots) evaluate it."""
        return self.diagnostics_function().map(self.N)

    def ipopt_options(self) -> dict[str, object]:
        """IPOPT options the model needs on top of the scenario's."""
        return {}

    #: IPOPT mu_init of the fine grid's first stage (``solver.refine_mu_init`` overrides)
    refine_mu_init: float = 1e-3

    @property
    def min_refine_stages(self) -> int:
        """Stages the fine grid must re-solve at least after a coarse solve."""
        return 1

    def stage_bounds(
        self, name: str, params: np.ndarray, v: np.ndarray, solved: bool, resampled: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds of one stage, from its start point ``v`` (``solved``: ``v``
        solves the previous stage; ``resampled``: ``v`` is a coarser grid's plan resampled
        onto this one)."""
        return self.lbx, self.ubx

    def rescue_stage(self) -> tuple[str, np.ndarray] | None:
        """The stage to run instead of the rest of the homotopy when a stage fails."""
        return None

    def stage_multipliers(self, name: str, lam_g: np.ndarray) -> np.ndarray:
        """The constraint multipliers a warm-started stage starts from, given the previous
        stage's ``lam_g``."""
        return lam_g

    def reported_params(self, name: str, params: np.ndarray) -> dict[str, float]:
        """A stage's parameters as the report shows them."""
        return dict(zip(self.param_names(), np.asarray(params).tolist(), strict=True))

    def complementarity_residual(self, v: np.ndarray) -> float | None:
        """Largest complementarity product at ``v`` (models without complementarity: None)."""
        return None


def make_transcription(system: System) -> Transcription:
    kind = system.scenario.contact_model.type
    if kind == "penalty":
        from worker.planning.penalty import PenaltyTranscription

        return PenaltyTranscription(system)
    if kind == "time_stepping":
        from worker.planning.timestepping import TimeSteppingTranscription

        return TimeSteppingTranscription(system)
    raise ValueError(f"contact_model.type '{kind}' has no transcription")

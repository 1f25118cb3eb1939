"""Result contract: what a solve returns, serialised as JSON. Pydantic only (no casadi).

Knots are t_0 .. t_N (N+1 values); intervals k = 0 .. N-1 carry the controls and contact
forces (constant over the interval, evaluated at the midpoint t̄_k, paper eq. 6-7).

Time-stepping results (``quantity = "impulse"``, paper eqs. 8-9): interval k carries the
impulse λ_{k+1} over [t_k, t_{k+1}] (N·s), and the contact geometry (gap, slip, point,
normal) at the end knot t_{k+1}, where the backward-Euler scheme evaluates it.
"""

from __future__ import annotations

import bisect
import copy
import json
import math
import numbers
from collections.abc import Iterable, Sequence
from typing import Annotated, Any, Literal, overload

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    WithJsonSchema,
    model_validator,
)

from worker.planning.scenario import COORDS, Scenario

RESULT_SCHEMA_VERSION = 1

#: A result's number: JSON has none for NaN and the infinities, which a result holds (the
#: objective of a stage IPOPT could not start) and writes as the strings below.
Real = Annotated[
    float,
    WithJsonSchema({"anyOf": [{"type": "number"}, {"enum": ["NaN", "Infinity", "-Infinity"]}]}),
]


class Model(BaseModel):
    # NaN and infinities are results too (the objective of a stage IPOPT could not start,
    # an iteration without IPOPT's dual infeasibility): JSON has no number for them, and
    # pydantic's default writes null, which a float field then refuses to read back. As the
    # strings "NaN", "Infinity", "-Infinity" they round-trip.
    model_config = ConfigDict(extra="forbid", ser_json_inf_nan="strings")

    # Results written before that hold null where a number was NaN or infinite: read as NaN,
    # so they still load. Only where validation fails (a valid document pays nothing), and
    # only a result's own floats (a scenario's null is an error of the scenario).
    @classmethod
    def model_validate_json(cls, json_data: str | bytes | bytearray, **kw: Any) -> Any:
        try:
            return super().model_validate_json(json_data, **kw)
        except ValidationError as exc:
            try:
                data = json.loads(json_data)
            except ValueError:  # not JSON at all (pydantic's json_invalid says where)
                raise exc from None
            return cls._mended(data, exc, kw)

    @classmethod
    def model_validate(cls, obj: Any, **kw: Any) -> Any:
        try:
            return super().model_validate(obj, **kw)
        except ValidationError as exc:
            return cls._mended(copy.deepcopy(obj), exc, kw)

    @classmethod
    def _mended(cls, data: Any, exc: ValidationError, kw: dict[str, Any]) -> Any:
        """``data`` validated with NaN for its old nulls; ``exc`` again if that is not all."""
        if (mended := _nan_for_nulls(data, exc)) is None:
            raise exc
        return super().model_validate(mended, **kw)


def _nan_for_nulls(data: Any, exc: ValidationError) -> Any:
    """``data`` with NaN at each null that ``exc`` says a result's float field refused; None if
    any error is another (the document is invalid for other reasons than old NaNs)."""
    errors = exc.errors()
    if not all(
        e["type"] == "float_type" and e["input"] is None and e["loc"][:1] != ("scenario",)
        for e in errors
    ):
        return None
    for e in errors:
        *parents, last = e["loc"]
        target = data
        for key in parents:
            target = target[key]
        target[last] = math.nan
    return data


class IterationInfo(Model):
    """One IPOPT iteration, as passed to ``on_iteration`` and streamed to clients."""

    iteration: int
    objective: Real
    inf_pr: Real
    inf_du: Real
    mu: Real
    stage: int = 0
    stage_name: str = ""
    guess: int = Field(0, description="The initial guess being solved (solver.guesses).")


class HomotopyStage(Model):
    index: int
    name: str
    params: dict[str, Real] = Field(default_factory=dict)
    iterations: int
    status: str
    success: bool
    objective: Real
    wall_time_s: Real


class ConstraintGroup(Model):
    """A named constraint group and its largest violation at the returned point."""

    name: str
    size: int
    max_violation: Real


class GuessOutcome(Model):
    """How the homotopy ended from one initial guess (``solver.guesses``)."""

    index: int = Field(description="0: the scenario's own guess; k: perturbed, seed k.")
    success: bool
    status: str
    checks_passed: bool
    objective: Real
    max_constraint_violation: Real
    iterations: int
    wall_time_s: Real
    time_in_function_evaluations_s: Real = 0.0

    @property
    def accepted(self) -> bool:
        """Converged with every check passing: a plan ``solver.guesses`` may return."""
        return self.success and self.checks_passed

    def describe(self) -> str:
        """One line for reports: status, checks, objective, iterations, wall."""
        checks = "checks pass" if self.checks_passed else "checks fail"
        return (
            f"{self.status}, {checks}, objective {self.objective:.6g}, "
            f"{self.iterations} it, {self.wall_time_s:.1f} s"
        )


class SolveReport(Model):
    success: bool = Field(description="IPOPT converged to tolerance on the final stage.")
    status: str = Field(description="IPOPT's return status of the final stage.")
    message: str = ""
    iterations: int = Field(description="IPOPT iterations summed over all stages.")
    objective: Real
    wall_time_s: Real
    time_in_function_evaluations_s: Real
    time_in_solver_s: Real = Field(0.0, description="Time inside IPOPT minus evaluations.")
    build_time_s: Real = 0.0
    n_variables: int
    n_constraints: int
    nnz_jacobian: int = 0
    nnz_hessian: int = 0
    max_constraint_violation: Real
    constraint_groups: list[ConstraintGroup] = Field(default_factory=list)
    cost_terms: dict[str, Real] = Field(default_factory=dict)
    stages: list[HomotopyStage] = Field(default_factory=list)
    complementarity_residual: Real | None = Field(
        None,
        description="Time-stepping: largest complementarity product at the returned point, "
        "scaled units (impulses by m g h, gaps by L, velocities by L/h).",
    )
    guesses: list[GuessOutcome] = Field(
        default_factory=list,
        description="With solver.guesses > 1: every guess's outcome, in order. The rest of "
        "the report describes the chosen guess's solve (chosen_guess), except wall_time_s, "
        "which covers all of them.",
    )
    chosen_guess: int = Field(0, description="The guess whose plan this is.")
    screened_contacts: list[str] = Field(
        default_factory=list,
        description="With solver.screen_distance: the environment contacts screened out of "
        "the final grid's NLP (apart throughout the coarser grid's plan; only their gaps "
        "constrained). n_variables and the other sizes are that NLP's.",
    )
    software: dict[str, str] = Field(
        default_factory=dict,
        description="What the plan's bits depend on besides the scenario: the versions of "
        "ecplan, CasADi (with its IPOPT and MUMPS), numpy and Python, and the BLAS under "
        "MUMPS. With the same ones a scenario takes the same path on every CPU tested "
        "(README, Engine).",
    )


class BodyTrajectory(Model):
    name: str
    kind: Literal["disk", "capsule", "point_finger", "parallel_gripper"]
    coordinates: list[str] = Field(description="Names of q's components, e.g. x, y, theta.")
    q: list[list[Real]] = Field(description="Configuration at each knot, (N+1) x nq.")
    v: list[list[Real]] = Field(description="Velocity at each knot, (N+1) x nq.")
    u: list[list[Real]] | None = Field(
        None,
        description="Hand accelerations per interval, N x nq (penalty: the controls; "
        "time-stepping: Δv/h of the velocity-controlled hands).",
    )


class ContactTrajectory(Model):
    name: str
    a: str
    b: str
    kind: Literal["finger", "environment"]
    mu: Real
    quantity: Literal["force", "impulse"] = Field(
        "force",
        description="What normal and tangential hold: 'force' (N; penalty model, per interval "
        "k its midpoint's, eq. 7) or 'impulse' (N s; time stepping, per step k the impulse "
        "λ_{k+1} over (t_k, t_{k+1}], the geometry at q_{k+1}).",
    )
    normal: list[Real] = Field(
        description="Normal force (N) or impulse (N s) per interval, N values, >= 0."
    )
    tangential: list[Real] = Field(
        description="Tangential force or impulse per interval along the tangent "
        "t = (-n_y, n_x), n the normal_direction."
    )
    gap: list[Real] = Field(
        description="Normal gap (m, negative: penetration) per interval: at its midpoint "
        "(penalty) or at q_{k+1} (time stepping)."
    )
    sliding_velocity: list[Real] = Field(
        description="ġ_T (m/s) per interval, where gap is taken: the velocity of the other "
        "body's contact point relative to the object's material point, along t."
    )
    point: list[list[Real]] = Field(
        default_factory=list,
        description="Contact point on the object per interval, where gap is taken, N x 2.",
    )
    normal_direction: list[list[Real]] = Field(
        default_factory=list,
        description="Unit normal per interval, the direction of the normal force on the object "
        "(into it), N x 2.",
    )
    tangential_pm: list[list[Real]] = Field(
        default_factory=list,
        description="Time-stepping: impulses along +t and -t (λ_T, d = 2), N x 2; "
        "``tangential`` is their difference.",
    )
    gamma: list[Real] = Field(
        default_factory=list, description="Time-stepping: γ of eqs. (9b)-(9c), m/s."
    )
    feature: int | None = Field(
        None, description="Fingertip of a gripper, or end cap of a capsule on an edge."
    )


class SuggestedPath(Model):
    object: str
    component: Literal["x", "y", "theta"]
    values: list[Real] = Field(description="Reference value at each knot.")


class Trajectory(Model):
    t: list[Real] = Field(description="Knot times, N+1 values.")
    bodies: list[BodyTrajectory]
    contacts: list[ContactTrajectory]
    suggested: list[SuggestedPath] = Field(default_factory=list)


class CheckItem(Model):
    name: str
    value: Real
    tolerance: Real
    passed: bool
    detail: str = ""
    where: str = Field(
        "",
        description="Where the value was found, when the check locates it: the contact, "
        "body or constraint, and the knot or interval (e.g. 'contact O-floor, interval 9 "
        "(0.450-0.500 s)').",
    )


class Checks(Model):
    passed: bool
    items: list[CheckItem]


def trajectory_problems(sc: Scenario, traj: Trajectory) -> list[str]:
    """Where the trajectory does not fit its scenario: the knot times of horizon.N and T, a
    body per object and hand with a row per knot of its coordinates, a contact per contact
    point with a value per interval. Each problem starts with its JSON path."""
    N, T = sc.horizon.N, sc.horizon.T
    out: list[str] = []
    t = traj.t
    if len(t) != N + 1:
        out.append(f"trajectory.t holds {len(t)} knot times; horizon.N = {N} needs {N + 1}")
    elif not (
        t[0] == 0.0
        and abs(t[-1] - T) <= 1e-9 * T
        and all(a < b for a, b in zip(t, t[1:], strict=False))
    ):
        out.append(
            f"trajectory.t must rise from 0 to horizon.T = {T:g} (got {t[0]:g} ... {t[-1]:g})"
        )
    else:  # both models have one fixed step h = T / N (the checks take each step as h)
        k = max(range(N + 1), key=lambda i: abs(t[i] - i * T / N))
        if abs(t[k] - k * T / N) > 1e-9 * T:
            out.append(
                f"trajectory.t must be the uniform grid k T / N (step {T / N:g} s): "
                f"t[{k}] = {t[k]:g}, not {k * T / N:g}"
            )
    want = [o.name for o in sc.objects] + [m.name for m in sc.manipulators]
    have = [b.name for b in traj.bodies]
    if sorted(have) != sorted(want):
        out.append(f"trajectory.bodies are {have}; the scenario's bodies are {want}")
    for i, b in enumerate(traj.bodies):
        width = len(b.coordinates)
        rows = [("q", b.q, N + 1), ("v", b.v, N + 1)] + ([("u", b.u, N)] if b.u else [])
        for what, values, n in rows:
            if len(values) != n or any(len(row) != width for row in values):
                out.append(
                    f"trajectory.bodies[{i}].{what} ({b.name}) must be {n} rows of "
                    f"{width} ({', '.join(b.coordinates)})"
                )
    time_stepping = sc.contact_model.type == "time_stepping"
    kinds = {o.name: o.type for o in [*sc.objects, *sc.manipulators]}
    for i, b in enumerate(traj.bodies):
        if b.name in kinds and b.kind != kinds[b.name]:
            out.append(
                f"trajectory.bodies[{i}].kind ({b.name}) is {b.kind}; it is a {kinds[b.name]}"
            )
        elif b.name in kinds and b.coordinates != COORDS[kinds[b.name]]:
            # the checks read q by position: x, y, theta of an object (a relabelled or
            # short row had passed, or crashed them)
            out.append(
                f"trajectory.bodies[{i}].coordinates ({b.name}) are {b.coordinates}; a "
                f"{kinds[b.name]}'s are {COORDS[kinds[b.name]]}"
            )
        if not time_stepping and kinds.get(b.name) in HANDS and not b.u:
            # the penalty model's controls: its dynamics and bounds are checked on them
            out.append(f"trajectory.bodies[{i}].u ({b.name}) is missing: a hand's accelerations")
    objects = {o.name for o in sc.objects}
    for i, sg in enumerate(traj.suggested):
        where = f"trajectory.suggested[{i}]"
        if sg.object not in objects:
            out.append(f"{where}.object is {sg.object!r}, not an object of the scenario")
        if len(sg.values) != N + 1:
            out.append(f"{where}.values ({sg.object}.{sg.component}) must hold {N + 1} values")
    points = {p.name: p for p in sc.contact_points()}
    have = [c.name for c in traj.contacts]
    if sorted(have) != sorted(points):
        out.append(f"trajectory.contacts are {have}; the scenario's contacts are {list(points)}")
    quantity = "impulse" if time_stepping else "force"
    fingertips = {
        t for m in sc.manipulators if m.type == "parallel_gripper" for t in m.fingertips()
    }
    for i, c in enumerate(traj.contacts):
        where = f"trajectory.contacts[{i}]"
        p = points.get(c.name)
        if p is not None:
            for what in ("a", "b", "kind"):
                if getattr(c, what) != getattr(p, what):
                    out.append(
                        f"{where}.{what} ({c.name}) is {getattr(c, what)!r}; the scenario's "
                        f"is {getattr(p, what)!r}"
                    )
            if not math.isclose(c.mu, p.mu, rel_tol=1e-12, abs_tol=1e-15):
                out.append(f"{where}.mu ({c.name}) is {c.mu:g}; the scenario's is {p.mu:g}")
            # the penalty model writes no feature; time stepping names each one
            if c.feature != p.feature and (time_stepping or c.feature is not None):
                out.append(f"{where}.feature ({c.name}) is {c.feature}; it is {p.feature}")
        if c.quantity != quantity:
            out.append(f"{where}.quantity ({c.name}) is {c.quantity}; this model's is {quantity}")
        for what in ("normal", "tangential", "gap", "sliding_velocity"):
            if len(getattr(c, what)) != N:
                out.append(f"{where}.{what} ({c.name}) must hold {N} values")
        # the viewer rebuilds a disk's contact points and normals where a result lacks them,
        # not a capsule's or a gripper fingertip's (it drew them all at one wrong point)
        drawn_as_given = p is not None and (p.a in fingertips or _capsule(sc, p))
        for what in ("point", "normal_direction", "tangential_pm", "gamma"):
            values = getattr(c, what)
            # the time-stepping checks need the impulses along ±t and γ; else optional
            needed = (time_stepping and what in ("tangential_pm", "gamma")) or (
                drawn_as_given and what in ("point", "normal_direction")
            )
            if (values or needed) and len(values) != N:
                out.append(f"{where}.{what} ({c.name}) must hold {N} values")
        for what, width in (("point", 2), ("normal_direction", 2), ("tangential_pm", 2)):
            if any(len(row) != width for row in getattr(c, what)):
                out.append(f"{where}.{what} ({c.name}) must be rows of {width}")
    return out


HANDS = ("point_finger", "parallel_gripper")


def _capsule(sc: Scenario, p: Any) -> bool:  # p: a Scenario.contact_points() entry
    obj = p.b if p.kind == "finger" else p.a
    return any(o.name == obj and o.type == "capsule" for o in sc.objects)


CONTACT_SAMPLES = ("normal", "tangential", "gap", "sliding_velocity")


def _at_times(at: Any, t: Any) -> Any:
    """``at(t)`` for one time (a real number, a numpy scalar or 0-d array), else a list of
    ``at`` for each of the times ``t``; TypeError for anything else (a string)."""
    if isinstance(t, numbers.Real) or (getattr(t, "shape", None) == () and _real(t)):
        return at(float(t))
    if isinstance(t, str | bytes) or not isinstance(t, Iterable):
        raise TypeError(f"t must be a time or a sequence of times, got {t!r}")
    times = list(t)
    if not all(_real(x) for x in times):
        raise TypeError(f"t must be a time or a sequence of times, got {t!r}")
    return [at(float(x)) for x in times]


def _real(x: Any) -> bool:
    try:
        return isinstance(x, numbers.Real) or isinstance(x.item(), numbers.Real)
    except (AttributeError, ValueError):
        return False


class PlanResult(Model):
    schema_version: Literal[1] = RESULT_SCHEMA_VERSION
    scenario: Scenario
    report: SolveReport
    trajectory: Trajectory
    checks: Checks

    @model_validator(mode="after")
    def _fits_its_scenario(self) -> PlanResult:
        problems = trajectory_problems(self.scenario, self.trajectory)
        if problems:
            raise ValueError("the trajectory does not fit the scenario: " + "; ".join(problems))
        return self

    def problem(self) -> str | None:
        """Why this is not a valid plan, or None: IPOPT did not converge, or it did and an
        independent check failed (each named with its value and tolerance)."""
        if not self.report.success:
            return f"not converged: {self.report.message or self.report.status}"
        failed = [c for c in self.checks.items if not c.passed]
        if failed or not self.checks.passed:
            named = ", ".join(
                f"{c.name} {c.value:.3g} > {c.tolerance:.3g}" + (f" ({c.where})" if c.where else "")
                for c in failed
            )
            why = f"IPOPT converged, but independent checks failed: {named or 'see checks'}"
            corners = self.scenario.left_out_corners()
            if corners and any(c.name.startswith("penetration") for c in failed):
                why += (
                    f"; contacts.pairs leaves out {', '.join(corners)}, which the default "
                    "contacts add (a capsule's side against an edge's end point: its end caps "
                    "alone can pass through a corner)"
                )
            return why
        return None

    def body(self, name: str) -> BodyTrajectory:
        """The trajectory of the object or manipulator ``name``; KeyError naming those there are."""
        for b in self.trajectory.bodies:
            if b.name == name:
                return b
        raise KeyError(f"no body {name!r}: {', '.join(b.name for b in self.trajectory.bodies)}")

    @overload
    def sample(self, name: str, t: float, what: Literal["q", "v"] = "q") -> list[float]: ...
    @overload
    def sample(
        self, name: str, t: Sequence[float], what: Literal["q", "v"] = "q"
    ) -> list[list[float]]: ...
    def sample(
        self, name: str, t: float | Sequence[float], what: Literal["q", "v"] = "q"
    ) -> list[float] | list[list[float]]:
        """Body ``name``'s configuration (``q``) or velocity (``v``) at time(s) ``t`` in
        [t_0, t_N], as the plan moves within an interval: q linear between the knots (both
        transcriptions advance q by h times one velocity over it); v linear too under the
        penalty model's midpoint rule, and under time stepping's backward Euler (8a) the
        interval's own v_{k+1} on (t_k, t_{k+1}] (the knot's value at t_k). One list of its
        coordinates (``body(name).coordinates``) per time."""
        if what not in ("q", "v"):
            raise ValueError(f"what must be 'q' or 'v', got {what!r}")
        values = getattr(self.body(name), what)
        held = what == "v" and self.scenario.contact_model.type == "time_stepping"

        def at(time: float) -> list[float]:
            k, w = self._interval(time)
            if held:
                return list(values[k + 1] if w > 0 else values[k])
            return [(1 - w) * a + w * b for a, b in zip(values[k], values[k + 1], strict=True)]

        return _at_times(at, t)

    def sample_contact(
        self,
        name: str,
        t: float | Sequence[float],
        what: Literal["normal", "tangential", "gap", "sliding_velocity"] = "normal",
    ) -> float | list[float]:
        """Contact ``name``'s ``what`` at time(s) ``t`` in [t_0, t_N]: the value of the
        interval holding t (constant over it, as the NLP has it). Penalty model: interval k
        is [t_k, t_{k+1}) (its midpoint's values; t_N belongs to the last). Time stepping:
        (t_k, t_{k+1}], the step whose impulse λ_{k+1} and gap at q_{k+1} the value is, as
        ``sample(v)`` holds v_{k+1} (a knot takes the step ending there; t_0 the first)."""
        if what not in CONTACT_SAMPLES:
            raise ValueError(f"what must be one of {', '.join(CONTACT_SAMPLES)}, got {what!r}")
        values = getattr(self.contact(name), what)
        left_open = self.scenario.contact_model.type == "time_stepping"

        def at(time: float) -> float:
            k, w = self._interval(time)
            return values[k - 1 if left_open and w == 0 and k > 0 else k]

        return _at_times(at, t)

    def _interval(self, t: float) -> tuple[int, float]:
        """The interval k with t_k <= t <= t_{k+1} (the last for t_N) and t's share of it;
        ValueError outside the horizon."""
        knots = self.trajectory.t
        if not knots[0] <= t <= knots[-1]:
            raise ValueError(f"t = {t} lies outside the plan's horizon [{knots[0]}, {knots[-1]}]")
        k = min(max(bisect.bisect_right(knots, t) - 1, 0), len(knots) - 2)
        return k, (t - knots[k]) / (knots[k + 1] - knots[k])

    def contact(self, name: str) -> ContactTrajectory:
        """The contact ``name`` (``a-b``, e.g. ``H0-O``); KeyError naming those there are."""
        for c in self.trajectory.contacts:
            if c.name == name:
                return c
        names = ", ".join(c.name for c in self.trajectory.contacts)
        raise KeyError(f"no contact {name!r}: {names}")

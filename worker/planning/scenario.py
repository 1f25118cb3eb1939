"""Scenario contract: the JSON document a user submits, validated with pydantic only.

This module must import nothing but pydantic and the standard library: the API (`service/`)
and the viewer (`web/`) use it without pulling in casadi.

Units are SI (m, kg, s, N, rad). The plane is vertical: x to the right, y up, theta
counter-clockwise. Contacts are named ``"<a>-<b>"``, e.g. ``"H0-O"`` (finger H0 on object O)
or ``"O-e1"`` (object O on environment edge e1).
"""

from __future__ import annotations

import copy
import difflib
import functools
import json
import math
import re
import types
from collections.abc import Callable, Sequence
from typing import Annotated, Any, ClassVar, Literal, NamedTuple, Union, get_args, get_origin

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError

from worker.planning.ipopt_options import option_problems
from worker.planning.ipopt_options import table as ipopt_table

SCHEMA_VERSION = 1
USER_INPUT = "user_input"  # validation context key set by parse_scenario
N_MIN, N_MAX = 2, 2000
# the Solver fields of extra IPOPT options (every stage's, then each stage kind's)
IPOPT_FIELDS = ("ipopt", "cold_ipopt", "warm_ipopt", "fine_warm_ipopt")

Vec2 = tuple[float, float]
Interval = tuple[float, float]
# a bound that may be infinite (a box unbounded on a side); every other number of a scenario
# must be finite (``Model``)
Bound = Annotated[
    float,
    Field(allow_inf_nan=True),
    # as results write an infinite bound, and as it reads back
    WithJsonSchema({"anyOf": [{"type": "number"}, {"enum": ["-Infinity", "Infinity"]}]}),
]
BoundInterval = tuple[Bound, Bound]


class JsonMismatch:
    """A JSON value of a kind its field takes none of, which pydantic's lax mode would
    convert: a boolean or a string where a number belongs (true read as 1, "20" as 20), a
    number or a string where a boolean does ("no" read as false). No type accepts it, and
    ``format_errors`` says what it is."""

    KINDS: ClassVar[dict[type, str]] = {bool: "the boolean", str: "the string"}

    def __init__(self, value: Any, want: str, precise: bool = False) -> None:
        # precise: ``want`` is what this value's own key takes (an IPOPT option's type),
        # more than the union of what its field's values may be
        self.value, self.want, self.precise = value, want, precise

    def __repr__(self) -> str:
        return json.dumps(self.value)

    def message(self) -> str:
        got = self.KINDS.get(type(self.value), "the number")
        return f"must be {self.want}, not {got} {self!r}"


#: the strings a bound (a float that may be infinite) is written as, and reads back
_INFINITIES = ("Infinity", "-Infinity", "+Infinity")


@functools.cache
def _numeric_fields(cls: type[BaseModel]) -> tuple[str, ...]:
    """The fields of a model whose types take no boolean (worked out once per model)."""
    return tuple(n for n, f in cls.model_fields.items() if not _admits(f.annotation, bool))


@functools.cache
def _stringless_fields(cls: type[BaseModel]) -> tuple[str, ...]:
    """The fields of a model whose types take no string (numbers, lists of them)."""
    return tuple(n for n, f in cls.model_fields.items() if not _admits(f.annotation, str))


@functools.cache
def _boolean_fields(cls: type[BaseModel]) -> tuple[str, ...]:
    """The fields of a model that take a boolean and nothing else (but null)."""
    return tuple(
        n
        for n, f in cls.model_fields.items()
        if f.annotation is bool or set(get_args(f.annotation)) == {bool, type(None)}
    )


@functools.cache
def _lax_rules(cls: type[BaseModel]) -> tuple[tuple[str, Callable[[Any], bool], str], ...]:
    """(field, what is of the wrong kind for it, what it wants) of each lax conversion
    ``Model._no_lax_conversions`` refuses, worked out once per model: booleans first, then
    booleans where numbers belong, then strings where no string belongs."""
    booleans = _boolean_fields(cls)
    texts = set(_numeric_fields(cls)) - set(_stringless_fields(cls))

    def want(name: str) -> str | Callable[[str], str]:
        if name in booleans:
            return "true or false"
        if get_origin(cls.model_fields[name].annotation) is dict and name.endswith("ipopt"):
            return _ipopt_want  # what each option takes: a real one no string
        return "a number or a string" if name in texts else "a number"

    stringless = [n for n in _stringless_fields(cls) if n not in booleans]
    return (
        *((n, _is_not_bool, want(n)) for n in booleans),
        *((n, _is_bool, want(n)) for n in _numeric_fields(cls)),
        *((n, _is_text, want(n)) for n in stringless),
    )


def _admits(annotation: Any, kind: type) -> bool:
    """Whether a field's type takes values of ``kind`` (bool or str) anywhere: that type,
    a Literal of such values, a union with one, Any, a model (its own fields decide)."""
    if annotation is kind or annotation is Any:
        return True
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return True
    args = get_args(annotation)
    if get_origin(annotation) is Literal:
        return any(isinstance(a, kind) for a in args)
    return any(_admits(a, kind) for a in args if not isinstance(a, FieldInfo))


def _ipopt_want(option: str) -> str:
    """What an IPOPT option's value must be, by the option's type."""
    spec = ipopt_table().get(option)
    if spec is None:
        return "a number or a string"  # not an option: option_problems says so
    return {"real": "a finite number", "integer": "an integer"}.get(spec["type"], "a string")


def _ipopt_value_message(option: str, value: Any, got: str) -> str:
    """What is wrong with ``value`` for an IPOPT option of a scenario's ``*ipopt`` field:
    an unknown option first (as option_problems says it), else what that option takes (a
    union's "a finite number or a string" had been said of every option)."""
    if option not in ipopt_table():
        return option_problems("", {option: 0.0})[0].split(" ", 1)[1]
    if isinstance(value, JsonMismatch):
        return value.message()
    return f"must be {_ipopt_want(option)} (got {got})"


def _mismatch(
    value: Any, wrong: Callable[[Any], bool], want: str | Callable[[str], str], depth: int = 0
) -> Any:
    """``value`` with every part ``wrong`` says is of the wrong kind wrapped in a
    ``JsonMismatch``: the value itself, the items of a list (and of its lists: polygon and
    waypoint points), the values of an object (``want`` may then depend on the key)."""
    if wrong(value):
        return JsonMismatch(value, want if isinstance(want, str) else "an object")
    if isinstance(value, list | tuple) and depth < 3:
        fixed = [_mismatch(v, wrong, want, depth + 1) for v in value]
        if any(a is not b for a, b in zip(fixed, value, strict=True)):
            return fixed
    if isinstance(value, dict) and depth == 0 and any(wrong(v) for v in value.values()):
        return {
            k: (JsonMismatch(v, want) if isinstance(want, str) else JsonMismatch(v, want(k), True))
            if wrong(v)
            else v
            for k, v in value.items()
        }
    return value


def _is_bool(v: Any) -> bool:
    return isinstance(v, bool)


def _is_text(v: Any) -> bool:
    return isinstance(v, str) and v not in _INFINITIES


def _is_not_bool(v: Any) -> bool:
    return isinstance(v, str | int | float) and not isinstance(v, bool)


#: Between the problems of one cross-reference error (one line each; a problem may hold "; ").
PROBLEM_SEPARATOR = "\n"


class Model(BaseModel):
    # Numbers are finite (JSON's 1e400 parses as an infinity: a gravity of -inf would only
    # make NaNs), except a ``Bound``: a workspace box is unbounded by default. Written as
    # "Infinity" / "-Infinity" those read back; pydantic's default null did not.
    model_config = ConfigDict(
        extra="forbid", validate_default=True, ser_json_inf_nan="strings", allow_inf_nan=False
    )

    @model_validator(mode="before")
    @classmethod
    def _no_lax_conversions(cls, data: Any) -> Any:
        """JSON's true and false are no numbers, nor "20" one, nor "no" a boolean, but
        pydantic's lax mode reads them so (``"horizon.N": true`` had been refused as "must
        be in [2, 2000]", ``solver.ipopt {"tol": true}`` solved at tol 1, ``"N": "20"``
        passed): such a value goes on as a ``JsonMismatch``, which the field refuses at its
        path."""
        if not isinstance(data, dict):
            return data
        out = None
        for name, wrong, want in _lax_rules(cls):
            value = (out or data).get(name)
            if value is None or isinstance(value, JsonMismatch):
                continue
            fixed = _mismatch(value, wrong, want)
            if fixed is not value:
                out = dict(data) if out is None else out
                out[name] = fixed
        return data if out is None else out


def _schema_requires(*names: str) -> ConfigDict:
    """A config whose JSON Schema lists ``names`` as required although the model gives
    them defaults: the tag of a union member. The validator takes an object without
    ``type`` for the union's first member (the JSON Schema had matched it to whichever
    member it fitted: a capsule without type, "contact_model": {}), and requires the
    ``kind`` of a discriminated union."""

    def extra(schema: dict[str, Any]) -> None:
        schema["required"] = [*schema.get("required", []), *names]

    return ConfigDict(json_schema_extra=extra)


# ----------------------------------------------------------------------------- world


G_MAX = 1000.0  # m/s², per component (Jupiter's is ~25; 1e308 had overflowed to inf)


class World(Model):
    gravity: tuple[
        Annotated[float, Field(ge=-G_MAX, le=G_MAX)], Annotated[float, Field(ge=-G_MAX, le=G_MAX)]
    ] = Field((0.0, -9.81), description="Gravity vector in the plane, m/s^2.")


# ----------------------------------------------------------------------------- environment


def _coincide(p: Sequence[float], q: Sequence[float]) -> bool:
    """Whether two points of the environment are one (a zero-length edge, a shared end)."""
    return math.dist(p, q) < 1e-9


class Segment(Model):
    """A fixed edge of the environment from end point ``a`` to end point ``b``."""

    name: str = Field(min_length=1, max_length=32)
    a: Vec2
    b: Vec2

    @model_validator(mode="after")
    def _non_degenerate(self) -> Segment:
        if _coincide(self.a, self.b):
            raise ValueError(f"segment '{self.name}' has zero length")
        return self


class Polygon(Model):
    """A polyline P0, P1, ... that expands into edges named ``P0P1``, ``P1P2``, ..."""

    points: list[Vec2] = Field(min_length=2)
    prefix: str = Field("P", min_length=1, max_length=8)
    closed: bool = False

    @model_validator(mode="after")
    def _no_zero_length_edge(self) -> Polygon:
        for i, j in self._pairs():
            if _coincide(self.points[i], self.points[j]):
                p, q = f"{self.prefix}{i}", f"{self.prefix}{j}"
                raise PydanticCustomError(
                    "zero_length",
                    "points[{j}] repeats points[{i}]: the edge {edge} would have zero length",
                    {"i": i, "j": j, "edge": p + q},
                )
        return self

    def _pairs(self) -> list[tuple[int, int]]:
        n = len(self.points)
        pairs = [(i, i + 1) for i in range(n - 1)]
        if self.closed and n > 2:
            pairs.append((n - 1, 0))
        return pairs

    def edges(self) -> list[Segment]:
        pairs = self._pairs()
        return [
            Segment(name=f"{self.prefix}{i}{self.prefix}{j}", a=self.points[i], b=self.points[j])
            for i, j in pairs
        ]


#: Edges an environment may have (segments and polygon edges together). A.2 has 13; every
#: edge is measured against every object when the engine places the objects and builds the
#: initial guess, before the first iteration that could see a cancel or the time limit
#: (15 000 far-away segments had held a worker for minutes, its cancel unanswered).
MAX_EDGES = 200


class Environment(Model):
    segments: list[Segment] = Field(default_factory=list, max_length=MAX_EDGES)
    polygons: list[Polygon] = Field(default_factory=list, max_length=MAX_EDGES)

    @model_validator(mode="after")
    def _edges_within_bound(self) -> Environment:
        n = len(self.segments) + sum(len(p.edges()) for p in self.polygons)
        if n > MAX_EDGES:
            raise PydanticCustomError(
                "too_many",
                "has {n} edges (segments and polygon edges together): at most {m}",
                {"n": n, "m": MAX_EDGES},
            )
        return self

    def edges(self) -> list[Segment]:
        out = list(self.segments)
        for p in self.polygons:
            out.extend(p.edges())
        return out

    def vertices(self) -> dict[str, tuple[float, float]]:
        """End points of the edges by name: ``<prefix><i>`` for a polygon's points,
        ``<segment>.a`` and ``<segment>.b`` for a lone segment's ends. A capsule's flat side
        can touch an edge only at such a point; its caps are the edges' own contacts."""
        out: dict[str, tuple[float, float]] = {}
        for s in self.segments:
            out[f"{s.name}.a"], out[f"{s.name}.b"] = tuple(s.a), tuple(s.b)
        for p in self.polygons:
            out.update({f"{p.prefix}{i}": tuple(pt) for i, pt in enumerate(p.points)})
        return out

    def corner_points(self) -> dict[str, tuple[float, float]]:
        """The end points a capsule's flat side can meet where no edge's end-cap contacts
        see it (``vertices``, by name): every end point, coincident ones once (the first
        name), except the straight join of two collinear edges (a floor drawn in two
        pieces). The default contacts pair every capsule with these."""
        ends: list[tuple[tuple[float, float], tuple[float, float]]] = []  # (point, other end)
        for e in self.edges():
            ends += [(tuple(e.a), tuple(e.b)), (tuple(e.b), tuple(e.a))]
        out: dict[str, tuple[float, float]] = {}
        for name, pt in self.vertices().items():
            if any(_coincide(pt, seen) for seen in out.values()):
                continue
            away = [(o[0] - pt[0], o[1] - pt[1]) for p, o in ends if _coincide(p, pt)]
            if len(away) == 2:
                (ux, uy), (wx, wy) = away
                scale = math.hypot(ux, uy) * math.hypot(wx, wy)
                if abs(ux * wy - uy * wx) <= 1e-9 * scale and ux * wx + uy * wy < 0:
                    continue  # a straight join: the two edges' caps see the point
            out[name] = pt
        return out


# ----------------------------------------------------------------------------- bodies


class Pose(Model):
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0


class Twist(Model):
    vx: float = 0.0
    vy: float = 0.0
    omega: float = 0.0


def _unbounded(schema: dict[str, Any]) -> None:
    """The JSON Schema of an interval unbounded by default: (-inf, inf) is no JSON number (a
    result writes it "-Infinity", "Infinity"), so the schema names no default but says so."""
    schema.pop("default", None)
    schema["description"] = "Default: unbounded."


class Box(Model):
    """Axis-aligned box ``x in [x0, x1]``, ``y in [y0, y1]``."""

    x: BoundInterval = Field((-math.inf, math.inf), json_schema_extra=_unbounded)
    y: BoundInterval = Field((-math.inf, math.inf), json_schema_extra=_unbounded)

    @field_validator("x", "y")
    @classmethod
    def _real_bounds(cls, v: tuple[float, float]) -> tuple[float, float]:
        lo, hi = v
        if math.isnan(lo) or math.isnan(hi):
            raise ValueError(f"holds NaN ({lo}, {hi}): each bound is a number or +-Infinity")
        if lo == math.inf or hi == -math.inf:
            raise ValueError(
                f"({lo}, {hi}) holds no number: a lower bound below +Infinity and an upper "
                "bound above -Infinity"
            )
        if lo > hi:  # at the axis's own path: "workspace is empty" had not said which
            raise PydanticCustomError(
                "empty_box",
                "({lo}, {hi}) is empty: its lower bound is above its upper bound",
                {"lo": lo, "hi": hi},
            )
        return v

    def contains(self, x: float, y: float, tol: float = 1e-9) -> bool:
        return self.x[0] - tol <= x <= self.x[1] + tol and self.y[0] - tol <= y <= self.y[1] + tol


class DiskObject(Model):
    """A rigid disk (the manipulandum). Configuration (x, y, theta)."""

    type: Literal["disk"] = "disk"
    name: str = Field("O", min_length=1, max_length=32)
    radius: float = Field(gt=0, le=10)
    mass: float = Field(gt=0, le=1e4)
    inertia: float | None = Field(None, gt=0, description="Default: uniform disk, m r^2 / 2.")
    pose: Pose = Field(default_factory=Pose)
    velocity: Twist = Field(default_factory=Twist)
    rest_on: list[str] = Field(
        default_factory=list,
        description="Edges the object initially rests on: the engine replaces pose.y by the "
        "static equilibrium of the contact springs against gravity (x and theta kept).",
    )

    @property
    def inertia_value(self) -> float:
        return self.inertia if self.inertia is not None else 0.5 * self.mass * self.radius**2

    @property
    def size(self) -> float:
        return self.radius


class CapsuleObject(Model):
    """A rigid capsule: the points within ``radius`` of its axis, a segment of half-length
    ``half_length`` through the centre. Configuration (x, y, theta).

    Body frame: the axis is the body's y axis, a(theta) = (-sin theta, cos theta), so that
    theta = +-pi/2 is a capsule lying horizontally (paper Fig. 5: q_o(0) = pi/2 lying on the
    floor). Its two end caps are the circles of radius ``radius`` at c -+ half_length a."""

    model_config = _schema_requires("type")

    type: Literal["capsule"] = "capsule"
    name: str = Field("O", min_length=1, max_length=32)
    half_length: float = Field(
        ge=2e-3,  # twice the side-to-cap blend (geometry.CAPSULE_BLEND, 1 mm): below it the
        # two ends' blends overlap and a fingertip's gap is off by up to a third of a mm
        le=10,
        description="Half the distance between the end caps' centres, m (at least 2 mm; a "
        "shorter capsule is a disk).",
    )
    radius: float = Field(gt=0, le=10)
    mass: float = Field(gt=0, le=1e4)
    inertia: float | None = Field(None, gt=0, description="Default: uniform planar capsule.")
    pose: Pose = Field(default_factory=Pose)
    velocity: Twist = Field(default_factory=Twist)
    rest_on: list[str] = Field(
        default_factory=list,
        description="As for disks, under the penalty model only, which plans disks only: "
        "for a capsule it is refused (under time stepping, give pose.y on the edge).",
    )

    @property
    def inertia_value(self) -> float:
        """Uniform planar density: a 2l x 2r rectangle plus two half disks (parallel axes)."""
        if self.inertia is not None:
            return self.inertia
        l, r = self.half_length, self.radius
        a_rect, a_caps = 4 * l * r, math.pi * r**2
        m_rect = self.mass * a_rect / (a_rect + a_caps)
        m_caps = self.mass - m_rect
        d = 4 * r / (3 * math.pi)  # centroid of a half disk from its flat side
        return m_rect * (4 * l**2 + 4 * r**2) / 12 + m_caps * (r**2 / 2 + l**2 + 2 * l * d)

    @property
    def size(self) -> float:
        """Half of the capsule's length, l + r (the length scale L)."""
        return self.half_length + self.radius


def _type_of(default: str):
    """Callable discriminator: the ``type`` of a dict or model, ``default`` if missing (JSON
    written before the union existed stays valid)."""

    def tag(v: Any) -> str:
        if isinstance(v, dict):
            return v.get("type", default)
        return getattr(v, "type", default)

    return tag


def _union(*members: tuple[type, str], default: str) -> Any:
    tags = ", ".join(f"'{t}'" for _, t in members)
    return Annotated[
        Annotated[members[0][0], Tag(members[0][1])] | Annotated[members[1][0], Tag(members[1][1])],
        Discriminator(
            _type_of(default),
            custom_error_type="invalid_type",
            custom_error_message=f"type must be one of {tags}",
        ),
    ]


ObjectSpec = _union((DiskObject, "disk"), (CapsuleObject, "capsule"), default="disk")


#: Points between two knots at which a hand's environment_clearance is imposed, at most.
CLEARANCE_MAX_SAMPLES = 8


def clearance_points_needed(hand: PointFinger | ParallelGripper, h: float) -> int:
    """Points of each step's straight fingertip path, besides the knot, at which a hand with
    ``environment_clearance`` c must be kept off the edges: its fingertip moves at most
    D = h v_tip per step (``max_tip_speed``), and sub-steps shorter than 2 c whose ends all
    keep c from an edge cannot cross it (a crossing point lies within half a sub-step of one
    end): floor(D / (2 c))."""
    return int(math.floor(h * hand.max_tip_speed() / (2 * hand.environment_clearance)))


def clearance_samples(hand: PointFinger | ParallelGripper, h: float) -> int:
    """``clearance_points_needed``, at most ``CLEARANCE_MAX_SAMPLES`` (scenarios needing
    more on horizon.N are rejected; coarser grids, which only warm-start, are capped)."""
    return min(clearance_points_needed(hand, h), CLEARANCE_MAX_SAMPLES)


def _clearance_field() -> Any:
    return Field(
        None,
        gt=0,
        le=1,
        description="Keep the fingertip(s) at least this far (m) from every edge of the "
        "environment, at every knot and at enough points between them that no straight "
        "path from knot to knot crosses an edge (constraint group hand_clearance). "
        "Default: no constraint, as in the paper, whose hands do not interact with the "
        "environment and may pass through it.",
    )


class PointFinger(Model):
    """An independent point finger: a double integrator in the plane, controlled by its
    acceleration."""

    type: Literal["point_finger"] = "point_finger"
    name: str = Field(min_length=1, max_length=32)
    position: Vec2
    velocity: Vec2 = (0.0, 0.0)
    workspace: Box = Field(default_factory=Box)
    max_velocity: float = Field(1.0, gt=0, description="Bound on each velocity component, m/s.")
    max_acceleration: float = Field(
        10.0, gt=0, description="Bound on each acceleration component, m/s^2."
    )
    environment_clearance: float | None = _clearance_field()

    def tip_positions(self) -> list[tuple[str, Vec2]]:
        """The contact points at the initial configuration: (name, position)."""
        return [(self.name, self.position)]

    def max_tip_speed(self) -> float:
        """Largest speed of the finger under its bounds: |(v_x, v_y)| <= sqrt(2) v_max."""
        return math.sqrt(2.0) * self.max_velocity


class ParallelGripper(Model):
    """An underactuated parallel gripper with symmetric jaws, velocity controlled (sec. 4.2).

    Configuration q = (x, y, psi, w): the midpoint between the fingertips, the orientation and
    the half-opening. Fingertip j (named ``<name>.0``, ``<name>.1``) is at
    (x, y) -+ w (cos psi, sin psi); the jaws (drawn ``jaw_length`` long) rise from the
    fingertips along (-sin psi, cos psi). Four degrees of freedom (paper: q in R^{4+3})."""

    model_config = _schema_requires("type")

    type: Literal["parallel_gripper"] = "parallel_gripper"
    name: str = Field(min_length=1, max_length=30)
    position: Vec2
    orientation: float = 0.0
    opening: float = Field(gt=0, description="Initial half-opening w, m.")
    velocity: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    workspace: Box = Field(default_factory=Box)
    opening_range: Interval = Field((0.0, 0.1), description="Bounds on w, m.")
    orientation_range: Interval | None = Field(
        None,
        description="Bounds on psi, rad (a wrist's range; e.g. [-pi/2, pi/2] keeps the jaws "
        "from pointing downwards). Default: unbounded.",
    )
    jaw_length: float = Field(0.08, gt=0, description="Drawn length of the jaws, m.")
    max_velocity: float = Field(1.0, gt=0, description="|vx|, |vy| bound, m/s.")
    max_angular_velocity: float = Field(3.0, gt=0, description="|psi dot| bound, rad/s.")
    max_opening_velocity: float = Field(0.5, gt=0, description="|w dot| bound, m/s.")
    max_acceleration: float = Field(10.0, gt=0, description="|dv/dt| of x, y, m/s^2.")
    max_angular_acceleration: float = Field(30.0, gt=0, description="rad/s^2.")
    max_opening_acceleration: float = Field(5.0, gt=0, description="m/s^2.")
    environment_clearance: float | None = _clearance_field()

    @model_validator(mode="after")
    def _opening_in_range(self) -> ParallelGripper:
        lo, hi = self.opening_range
        if not 0 <= lo <= self.opening <= hi:
            raise ValueError("opening must lie in opening_range, which must start at >= 0")
        if self.orientation_range is not None:
            olo, ohi = self.orientation_range
            if not olo <= self.orientation <= ohi:
                raise ValueError(
                    f"orientation {self.orientation} must lie in orientation_range [{olo}, {ohi}]"
                )
        return self

    def fingertips(self) -> list[str]:
        return [f"{self.name}.0", f"{self.name}.1"]

    def max_tip_speed(self) -> float:
        """Largest fingertip speed under the bounds: the centre's sqrt(2) v_max, plus the
        opening rate, plus the largest opening times the turning rate (tips at
        (x, y) ∓ w e(ψ))."""
        w_max = self.opening_range[1]
        v = math.sqrt(2.0) * self.max_velocity + self.max_opening_velocity
        return v + w_max * self.max_angular_velocity

    def tip_positions(self) -> list[tuple[str, Vec2]]:
        """The fingertips at the initial configuration: (name, position)."""
        c, s_ = math.cos(self.orientation), math.sin(self.orientation)
        x, y, w = self.position[0], self.position[1], self.opening
        return [
            (n, (x + (2 * j - 1) * w * c, y + (2 * j - 1) * w * s_))
            for j, n in enumerate(self.fingertips())
        ]


ManipulatorSpec = _union(
    (PointFinger, "point_finger"), (ParallelGripper, "parallel_gripper"), default="point_finger"
)


# ----------------------------------------------------------------------------- contacts


class ContactPair(Model):
    """A candidate contact between ``a`` and ``b``: finger-object or object-edge."""

    a: str
    b: str
    mu: float | None = Field(None, ge=0, le=100, description="Default: contacts.default_mu.")

    @property
    def name(self) -> str:
        return f"{self.a}-{self.b}"


class Contacts(Model):
    default_mu: float = Field(1.0, ge=0, le=100)
    pairs: list[ContactPair] | None = Field(
        None,
        description="Candidate contacts; default: every finger-object and object-edge pair. "
        "b may also name an edge's end point (a polygon's P4, a segment's floor.a) for a "
        "capsule, whose flat side can touch a convex corner without either end cap touching "
        "its edges; the independent checks measure exact distances and report a corner left "
        "out as penetration.",
    )


class PenaltyParams(Model):
    """Exponential spring, eq. (2), and sliding-velocity funnel, eq. (5)."""

    f_N0: float = Field(gt=0, description="Normal force at zero gap, N.")
    f_hat: float = Field(gt=0, description="Normal force at the calibration gap g_hat, N.")
    g_hat: float = Field(lt=0, description="Calibration gap (a penetration, negative), m.")
    c1: float = Field(gt=0, description="Funnel steepness, 1/m.")
    c2: float = Field(description="Funnel offset, m.")
    c3: float = Field(ge=0, description="Funnel floor (sliding allowed in contact), m/s.")

    @model_validator(mode="after")
    def _stiffening(self) -> PenaltyParams:
        if self.f_hat <= self.f_N0:
            raise ValueError("f_hat must exceed f_N0 (the spring stiffens with penetration)")
        return self


class PenaltyModel(PenaltyParams):
    """Penalty-based contact model (paper sec. 3.1/4.1), integrated by the implicit midpoint
    rule. ``homotopy`` lists softer parameter sets solved first (sec. 4.3), each stage
    warm-starting the next; the calibrated parameters above are always solved last."""

    type: Literal["penalty"] = "penalty"
    homotopy: list[PenaltyParams] = Field(default_factory=list, max_length=10)


class TimeSteppingModel(Model):
    """Velocity-based time-stepping scheme (paper secs. 3.2 and 4.2): backward-Euler
    kinematics (8a) and impulse dynamics (8b), unilateral contact with Coulomb friction as the
    complementarity conditions (9a)-(9c), relaxed by the homotopy of ``solver.relaxation``.
    Hands are velocity controlled. ``d = 2`` friction directions (+t, -t) per contact."""

    model_config = _schema_requires("type")

    type: Literal["time_stepping"] = "time_stepping"
    friction_cone: Literal["metric", "linear", "polyhedral"] = Field(
        "polyhedral",
        description="The friction bracket of (9c), 'polyhedral' by default (the paper's "
        "solution set with linear rows; the metric form's smoothed square root made every "
        "contact that carries nothing cost iterations: a capsule slide 155 iterations with "
        "two such contacts against the metric form's 467, and sliding off a ledge converged "
        "where the metric form did not). 'metric' is the paper's mu lambda_N - "
        "(lambda_T^T H lambda_T)^(1/2), the magnitude of the net friction impulse; 'linear' "
        "is mu lambda_N - E^T lambda_T = mu lambda_N - (lambda_T+ + lambda_T-), the common "
        "form the paper's footnote 4 sets aside. Both admit the same net friction impulses "
        "(|lambda_T+ - lambda_T-| <= mu lambda_N) and select the same sliding impulse, but "
        "'linear' charges cone capacity for lambda_T+ and lambda_T- both positive; its row "
        "is linear, so it adds no curvature to the Lagrangian's Hessian. 'polyhedral' keeps the "
        "metric form's solutions with linear rows: |lambda_T+ - lambda_T-| <= mu lambda_N - "
        "s_F <= lambda_T+ + lambda_T- (three inequalities per contact instead of the "
        "equality), which at gamma > 0 (sliding, one direction unloaded by (9b)) is the "
        "equality.",
    )
    cone_epsilon: float = Field(
        1e-4,
        gt=0,
        le=0.1,
        description="Smoothing of the square root of (9c) at lambda_T = 0: exact for a net "
        "friction impulse |f| >= eps, the C2 quartic eps (3u^2 - 3u^3 + u^4), u = |f| / eps, "
        "below; in impulse units of m g h.",
    )
    cone_epsilon_start: float | None = Field(
        None,
        gt=0,
        le=0.1,
        description="A smoothing homotopy beside the relaxation's: the first sigma stage "
        "smooths (9c)'s square root over this eps, each later one over eps proportional to "
        "sigma, down to cone_epsilon (which the last stages and the polish use). Off (None) by "
        "default; metric cone, Scholtes relaxation.",
    )
    cone_epsilon_exponent: float = Field(
        1.0,
        gt=0,
        le=1,
        description="With cone_epsilon_start: the later stages' eps proportional to sigma to "
        "this power (1: proportional to sigma; 0.5: eps falls by sqrt(10) where sigma falls "
        "by 10, so each stage tightens (9c) less at once); the last sigma stage always uses "
        "cone_epsilon.",
    )
    impulse_limit: float = Field(
        100.0,
        gt=0,
        description="Bound on each impulse, in units of m g h with m the heaviest object's "
        "mass (safety limit).",
    )
    gamma_weight: float = Field(
        1e-3,
        ge=0,
        le=1,
        description="Weight of sum h (gamma / (L/h))^2 in the cost: selects gamma = |slip| "
        "where (9b)-(9c) leave it free (a contact carrying nothing, footnote 3).",
    )
    midstep_penetration: float | None = Field(
        None,
        gt=0,
        le=0.05,
        description="If set, every contact's gap is also constrained half-way through each "
        "step, g_N((q_k + q_{k+1}) / 2) >= -midstep_penetration (m; ecplan's addition): "
        "(9a) holds at the knots only, so without it a fingertip can pass through the object "
        "within one step. Bodies move linearly in q within a step (8a); a contact sliding "
        "on a curved surface cuts the chord, by up to d^2 / (8 r) for a slide d per step.",
    )


ContactModel = _union(
    (PenaltyModel, "penalty"), (TimeSteppingModel, "time_stepping"), default="penalty"
)


# ----------------------------------------------------------------------------- task, cost


class Horizon(Model):
    T: float = Field(gt=0, le=3600, description="Final time, s.")
    N: int = Field(
        description=f"Number of intervals, in [{N_MIN}, {N_MAX}].",
        # in the JSON Schema too (the validator below gives the message with the range)
        json_schema_extra={"minimum": N_MIN, "maximum": N_MAX},
    )

    @field_validator("N")
    @classmethod
    def _n_range(cls, v: int) -> int:
        if not N_MIN <= v <= N_MAX:
            raise PydanticCustomError("range", f"must be in [{N_MIN}, {N_MAX}]")
        return v

    @property
    def h(self) -> float:
        return self.T / self.N


class Terminal(Model):
    """Terminal constraints on the object; ``None`` means "any"."""

    x: float | None = None
    y: float | None = None
    theta: float | None = None
    zero_velocity: bool = True
    rest_on: list[str] = Field(
        default_factory=list,
        description="Edges the object rests on at T (penalty model, x given): the engine "
        "sets y to the static equilibrium height of their springs at x, as objects[].rest_on "
        "does for the start (a y given too is replaced).",
    )
    rest_for: float = Field(
        0.0,
        ge=0,
        description="Seconds over which the object is also at rest before T (needs "
        "zero_velocity; from one interval h to T - h): its velocity is 0 at every "
        "knot from T - rest_for on, so the forces on it balance there and it ends held or "
        "resting, not merely at a turning point (zero_velocity alone holds v(T) = 0 only, "
        "which a toss's apex meets). 0: v(T) only.",
    )

    def rest_intervals(self, T: float, N: int) -> int:
        """K: the object's velocity is 0 at knots N - K ... N, those from T - rest_for on
        (0 without ``rest_for``; a coarser grid of a refinement may have none)."""
        if not self.zero_velocity or self.rest_for <= 0:
            return 0
        return min(N - 1, math.floor(self.rest_for / (T / N) + 1e-9))


class Task(Model):
    object: str | None = Field(None, description="Default: the first object.")
    terminal: Terminal = Field(default_factory=Terminal)
    position_box: Box | None = Field(None, description="Box on the object centre, all knots.")


Component = Literal["x", "y", "theta"]


class PolynomialReference(Model):
    """Smooth (quintic, rest-to-rest) path from the initial value to ``goal`` over [0, T]."""

    model_config = _schema_requires("kind")

    kind: Literal["polynomial"] = "polynomial"
    goal: float | None = Field(None, description="Default: the task's terminal value.")
    start: float | None = Field(None, description="Default: the object's initial value.")
    degree: Literal[3, 5] = 5


class WaypointReference(Model):
    """Piecewise-linear path through ``(t, value)`` waypoints."""

    model_config = _schema_requires("kind")

    kind: Literal["waypoints"] = "waypoints"
    points: list[tuple[float, float]] = Field(min_length=2)

    @field_validator("points")
    @classmethod
    def _increasing(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if any(b[0] <= a[0] for a, b in zip(v, v[1:], strict=False)):
            raise PydanticCustomError("order", "waypoint times must be strictly increasing")
        return v


Reference = Annotated[PolynomialReference | WaypointReference, Field(discriminator="kind")]


class _Cost(Model):
    model_config = _schema_requires("kind")
    name: str = Field(min_length=1, max_length=64)
    weight: float = Field(ge=0, le=1e8)


class ContactForceCost(_Cost):
    """Squared contact forces (scaled by m g), summed over intervals."""

    kind: Literal["contact_force"] = "contact_force"
    contacts: list[str] | None = Field(None, description="Default: all contacts.")
    tangential: bool = True


class ContactForceRateCost(_Cost):
    """Squared variation of contact forces from one interval to the next."""

    kind: Literal["contact_force_rate"] = "contact_force_rate"
    contacts: list[str] | None = None


class FrictionWorkCost(_Cost):
    """Time-stepping model: work done by sliding friction, sum over steps of mu lambda_N gamma
    (by (9b)-(9c) the friction impulse times the sliding speed where a contact slides, zero
    where it sticks or is open); impulses in units of m g h, gamma in L / h."""

    kind: Literal["friction_work"] = "friction_work"
    contacts: list[str] | None = Field(None, description="Default: all contacts.")


class AccelerationCost(_Cost):
    """Squared actuator accelerations."""

    kind: Literal["acceleration"] = "acceleration"
    manipulators: list[str] | None = None


class TrackingCost(_Cost):
    """Squared deviation of an object component from a suggested trajectory."""

    kind: Literal["tracking"] = "tracking"
    object: str | None = None
    component: Component
    reference: Reference


CostTerm = Annotated[
    ContactForceCost | ContactForceRateCost | FrictionWorkCost | AccelerationCost | TrackingCost,
    Field(discriminator="kind"),
]


class NormalForceSum(Model):
    """Sum of the chosen normal forces >= ``min`` at every interval (sec. 4.1)."""

    model_config = _schema_requires("kind")

    kind: Literal["normal_force_sum"] = "normal_force_sum"
    name: str = Field(min_length=1, max_length=64)
    contacts: list[str] = Field(min_length=1)
    min: float = Field(gt=0, description="epsilon, N.")


ExtraConstraint = Annotated[NormalForceSum, Field(discriminator="kind")]


class GuessPoint(Model):
    t: float = Field(ge=0, description="Time, s (within the horizon).")
    q: list[float] = Field(
        min_length=2,
        max_length=4,
        description="The body's configuration: an object (x, y, theta), a point finger "
        "(x, y), a gripper (x, y, psi, w).",
    )


class Guess(Model):
    """Hints for the initial point (paper sec. 4.3): a path to start from, not a
    constraint. Bodies listed move through their waypoints (rest to rest, a quintic
    between each two; held before the first and after the last); the others keep ecplan's
    default guess (objects along the task's blend or tracking references, grippers
    closing on the task object, fingers approaching it). Objects are lifted clear of the
    edges. The optimiser is free to leave the path: it only picks the local optimum."""

    waypoints: dict[str, list[GuessPoint]] = Field(default_factory=dict)


class Relaxation(Model):
    """Homotopy on the complementarity conditions of the time-stepping model, each solve
    warm-started from the last. Products are in scaled units (impulses by m g h, gaps by L,
    velocities by L / h).

    ``scholtes``: each product lambda g <= sigma, solved for sigma_start, sigma_start * factor,
    ... down to sigma_end (always included); ``schedule``, when given, replaces the geometric
    sequence. ``penalty``: no product constraints; rho * (sum of all products) joins the cost
    (lambda, g >= 0 are bounds, so every product is >= 0 and the penalty is exact once rho
    exceeds the multipliers), solved for rho_start, rho_start * rho_factor, ... up to rho_end;
    the interior point keeps each product near its barrier parameter."""

    kind: Literal["scholtes", "penalty"] = "scholtes"

    sigma_start: float = Field(
        1e-2,
        gt=0,
        le=100,
        description="First sigma. In these units a full weight impulse at a gap of sigma L is "
        "allowed: sigma = 1 lets objects hover and leave the physical branch.",
    )
    sigma_end: float = Field(1e-8, gt=0, le=100)
    factor: float = Field(0.1, gt=0, lt=1)
    schedule: list[float] | None = Field(None, min_length=1, max_length=30)

    @model_validator(mode="after")
    def _decreasing(self) -> Relaxation:
        if self.sigma_end > self.sigma_start:
            raise ValueError("sigma_end must not exceed sigma_start")
        if self.rho_end < self.rho_start:
            raise ValueError("rho_end must not be below rho_start")
        if self.schedule is not None and any(
            b >= a for a, b in zip(self.schedule, self.schedule[1:], strict=False)
        ):
            raise ValueError("schedule must be strictly decreasing")
        if self.schedule is not None and min(self.schedule) <= 0:
            raise ValueError("schedule values must be positive")
        return self

    polish: Literal["never", "on_failure", "always"] = Field(
        "on_failure",
        description="Scholtes: polishing stage (the MPCC's tightened NLP): fix the smaller "
        "factor of every complementary pair to 0 and solve without the product constraints, "
        "a point of exact complementarity. on_failure: instead of the rest of the homotopy "
        "when a sigma stage fails, from the latest stage that succeeded; always: after the "
        "last sigma.",
    )
    fix_from: float | None = Field(
        None,
        gt=0,
        description="Scholtes: from this sigma on, before each stage fix the pairs whose mode "
        "is already clear (one factor fix_ratio times the other) and relax only the rest.",
    )
    fix_ratio: float = Field(100.0, gt=1)
    fix_resampled_ratio: float | None = Field(
        None,
        ge=1,
        description="Scholtes with solver.refine_from_N: the fine grid's first stage starts with "
        "the pairs fixed whose mode is clear at the resampled coarse plan (fix_from's rule: one "
        "factor this many times the other; 1: every pair, by its larger factor). None: that "
        "stage relaxes every pair. The resampled products are interpolated, not a solved "
        "stage's, so a mode there is the coarse plan's guess; if the stage fails with them "
        "fixed, it runs again from the same point with every pair relaxed. On A.2 "
        "(bench/HISTORY.md, twenty-ninth session): 6-13 % fewer iterations in the median of "
        "five guesses, plans no better, and the fixed stage failed from one or two of them; "
        "off in every bundled scenario.",
    )
    rho_start: float = Field(1.0, gt=0, le=1e8, description="First penalty weight (penalty).")
    rho_end: float = Field(1e3, gt=0, le=1e8, description="Last penalty weight (penalty).")
    rho_factor: float = Field(10.0, gt=1, le=1e4)

    def rhos(self) -> list[float]:
        out, r = [], self.rho_start
        while r < self.rho_end * (1 - 1e-9):
            out.append(r)
            r *= self.rho_factor
        return [*out, self.rho_end]

    def sigmas(self) -> list[float]:
        if self.schedule is not None:
            return list(self.schedule)
        out, s = [], self.sigma_start
        while s > self.sigma_end * (1 + 1e-9):
            out.append(s)
            s *= self.factor
        return [*out, self.sigma_end]


def _as_grids(v: int | list[int] | None) -> list[int]:
    """``solver.refine_from_N`` (one grid, a list, or none) as a list."""
    return [v] if isinstance(v, int) else list(v or [])


class Solver(Model):
    tol: float = Field(1e-6, gt=0, le=1)
    stage_tol: float = Field(
        1e-3,
        gt=0,
        le=1,
        description="IPOPT tol of the stages before the final one (and of the coarse grid "
        "with refine_from_N): they only warm-start the next stage.",
    )
    acceptable_tol: float = Field(1e-4, gt=0, le=1)
    max_iter: int = Field(3000, ge=1, le=100000)
    stage_max_iter: int | None = Field(
        None,
        ge=1,
        le=100000,
        description="IPOPT max_iter of the stages before the final one (default: max_iter). "
        "A stage that runs into it has failed: the time-stepping homotopy then polishes "
        "from the latest stage that succeeded instead of spending max_iter on it.",
    )
    max_wall_time_s: float | None = Field(
        None,
        gt=0,
        description="IPOPT's max_wall_time: a bound on each IPOPT call (every homotopy stage, "
        "grid and guess), not on the whole solve. A service job's time_limit_s bounds the "
        "whole job.",
    )
    linear_solver: Literal["mumps", "ma27", "ma57", "ma86", "ma97", "pardiso", "spral"] = "mumps"
    print_level: int = Field(0, ge=0, le=12)
    iterate_every: int = Field(10, ge=1, description="Decode a snapshot every k iterations.")
    ipopt: dict[str, float | int | str] = Field(
        default_factory=dict,
        description="Extra IPOPT options, applied to every stage after ecplan's own "
        '(e.g. {"mu_oracle": "probing"}); names as in IPOPT\'s documentation.',
    )
    cold_ipopt: dict[str, float | int | str] = Field(
        default_factory=dict,
        description="Extra IPOPT options of the cold first stage only (the one from the "
        "initial guess, on the coarsest grid), applied after ipopt. E.g. "
        '{"bound_push": 1e-3, "bound_frac": 1e-3}: IPOPT moves the guess less far into the '
        "interior of the variable bounds (its default 1e-2 each). On B.1 and B.2 that "
        "shortened the cold stage (medians over six nearby guesses: 395 -> 330 and 172 -> "
        "132 iterations); on A.1 and A.1-lift it was longer or failed, and A.2's shipped "
        "guess no longer converged (bench/HISTORY.md, twenty-seventh session).",
    )
    warm_ipopt: dict[str, float | int | str] = Field(
        default_factory=dict,
        description="Extra IPOPT options of the warm stages only (the homotopy's later stages, "
        "each from the previous stage's primal-dual point; not the fine grid's first, "
        "refined stage), applied after ipopt. ecplan starts them with a monotone barrier "
        'from mu_init = 1e-4; e.g. {"mu_strategy": "adaptive"} lets IPOPT choose the '
        "barrier parameter as in the cold stage (B.1's fine calibrated stage: a median of 187 "
        "against 254 iterations over six nearby guesses; B.2's sigma stages took twice as many; "
        "bench/HISTORY.md, twenty-eighth session).",
    )
    fine_warm_ipopt: dict[str, float | int | str] = Field(
        default_factory=dict,
        description="Extra IPOPT options of the warm stages on a refined grid only (those "
        "after the fine grid's first stage, with refine_from_N), applied after warm_ipopt. "
        "A warm stage starts its barrier at mu_init = 1e-4, far above the last sigma stages' "
        "relaxation (1e-7, 1e-8): a product row's slack is then at most sigma, so the "
        "barrier's centrality asks for its multiplier to reach mu / sigma, and the first "
        'iterations move the plan away from its warm start. {"mu_init": 1e-6} on A.2 '
        "(bench/HISTORY.md, thirty-first session): a median of 905 against 915 iterations "
        "over five nearby guesses, plans of objective 0.024-0.028 against 0.028-0.044.",
    )
    refine_from_N: int | list[int] | None = Field(
        None,
        description="Grid refinement: solve every homotopy stage on this coarser grid first, "
        "then resample the plan onto horizon.N and solve the last refine_stages stages there. "
        "A list of increasing grids (e.g. [40, 80]) refines through each in turn.",
    )

    @field_validator(*IPOPT_FIELDS)
    @classmethod
    def _ipopt_names_and_values(
        cls, v: dict[str, float | int | str], info: ValidationInfo
    ) -> dict[str, float | int | str]:
        # against the installed IPOPT's documented options, each problem with its own JSON
        # path (a Solver is always a scenario's "solver")
        problems = option_problems(f"solver.{info.field_name}", v)
        if problems:
            raise PydanticCustomError(
                "cross_reference", "{summary}", {"summary": PROBLEM_SEPARATOR.join(problems)}
            )
        return v

    #: the field of extra IPOPT options of each stage kind that has its own (``stage_ipopt``)
    STAGE_IPOPT_FIELDS: ClassVar[dict[str, str]] = {"cold": "cold_ipopt", "warm": "warm_ipopt"}

    def stage_ipopt(self, mode: str, fine: bool = False) -> dict[str, float | int | str]:
        """Extra IPOPT options of one stage kind (cold, warm), applied after ipopt; the
        refined stage has none of its own. ``fine``: the stage is on a refined grid, where a
        warm stage also takes fine_warm_ipopt (last)."""
        name = self.STAGE_IPOPT_FIELDS.get(mode)
        extra = dict(getattr(self, name)) if name else {}
        if fine and mode == "warm":
            extra.update(self.fine_warm_ipopt)
        return extra

    def refine_grids(self) -> list[int]:
        """refine_from_N as a list of increasing grids (empty: no refinement)."""
        return _as_grids(self.refine_from_N)

    def coarser_grids(self, N: int) -> list[int]:
        """The grids of refine_from_N below N, increasing: solved before a grid of N, which
        then starts from the last one's plan (empty: N is solved from the initial guess)."""
        return [n for n in self.refine_grids() if n < N]

    @field_validator("refine_from_N")
    @classmethod
    def _grids(cls, v: int | list[int] | None) -> int | list[int] | None:
        grids = _as_grids(v)
        if isinstance(v, list) and not v:
            raise PydanticCustomError("empty", "must name at least one grid")
        if any(n < 2 for n in grids):
            raise PydanticCustomError("range", "grids must have N >= 2")
        if any(b <= a for a, b in zip(grids, grids[1:], strict=False)):
            raise PydanticCustomError("order", "grids must be strictly increasing")
        return v

    refine_stages: int = Field(1, ge=1, le=10, description="Stages re-solved on the fine grid.")
    derivatives: Literal["nlp", "stages", "compiled"] = Field(
        "compiled",
        description="How the constraint Jacobian and Lagrangian Hessian are generated. "
        "'compiled' (default): the stage function is differentiated once, its Jacobian and "
        "Hessian are compiled to C by the system's C compiler (cc, gcc or $CC; 1-10 s per "
        "grid) and mapped over the horizon; 3-4x faster to evaluate than 'nlp'. 'stages': the "
        "same in CasADi's virtual machine, bit-identical to 'compiled' (what 'compiled' falls "
        "back to, with a warning in the log, where there is no compiler). 'nlp': CasADi "
        "differentiates the whole expanded NLP (the default until the eighteenth session). "
        "All are exact and agree to round-off, but the homotopy paths are sensitive to "
        "round-off, so 'nlp' takes other paths than the other two (bench/HISTORY.md).",
    )
    cone_curvature: Literal["exact", "absolute"] = Field(
        "exact",
        description="Time-stepping model with derivatives 'stages' or 'compiled': 'absolute' puts "
        "|y m''(f)| instead of y m''(f) into the Lagrangian Hessian for each cone row (9c) "
        "(m the smoothed magnitude of the net friction impulse f, curvature up to 6/eps at "
        "f = 0; y the row's multiplier), a positive semidefinite term, so those rows no longer "
        "make IPOPT correct the Hessian's inertia. Only the steps change: IPOPT's convergence "
        "test uses exact gradients, the result is a KKT point of the same NLP. On B.2 "
        "(bench/HISTORY.md, eleventh session): better plans from four of five guesses, cheaper "
        "iterations, but more of them (about twice the time).",
    )
    fine_cone_curvature: Literal["exact", "absolute"] | None = Field(
        None,
        description="cone_curvature on a refined grid only (one solved after a coarser one, "
        "with refine_from_N; without refine_from_N no grid is, as with fine_warm_ipopt); "
        "None: cone_curvature there too. The fine grid's first stage "
        "starts from the resampled coarse plan, where the exact cone curvature (down to "
        "-1e9 on A.2) has IPOPT shift the Hessian by up to 1e8 and crawl for ~170 "
        "iterations; 'absolute' there, exact on the coarse grid. On A.2 (bench/HISTORY.md, "
        "thirty-second session): a median of 797 against 905 iterations over five nearby "
        "guesses (the fine grid's: 229 against 397 from the shipped one), plans of objective "
        "0.024-0.029 against 0.024-0.028. Not Newton's steps, so slower close to a solution: "
        "a fine grid that solves only the last sigma from the resampled plan may end at "
        "IPOPT's acceptable level (capsule_slide_small with refine_from_N 20).",
    )

    def cone_curvature_on(self, N: int) -> Literal["exact", "absolute"]:
        """The cone curvature of the grid of N (fine_cone_curvature on a refined grid)."""
        if self.fine_cone_curvature is not None and self.coarser_grids(N):
            return self.fine_cone_curvature
        return self.cone_curvature

    hessian_regularization: Literal["zero_first", "carry", "carry_warm"] = Field(
        "zero_first",
        description="How IPOPT regularises an indefinite Lagrangian Hessian (W + δ_w I, until "
        "the KKT matrix has the right inertia). 'zero_first' (IPOPT's own): every iteration "
        "first factorises with δ_w = 0, then from δ_w,last / 3 up by 8x; on the penalty "
        "tasks δ_w = 0 fails in most iterations (lg(rg) 1-3 on A.1's cold stage), so an "
        "iteration costs 2-3 factorisations. 'carry': once regularised, every iteration "
        "starts from δ_w,last / 3, never 0 (δ_w decays by 1/3 an iteration where the Hessian "
        "needs less; 1.2-1.7 factorisations an iteration). The engine gets it by giving IPOPT "
        "one more variable that nothing depends on: without regularisation the KKT matrix is "
        "singular, so IPOPT concludes within three iterations that the Hessian is "
        "structurally degenerate. The NLP's solution is unchanged; the paths change "
        "(bench/HISTORY.md, nineteenth session, medians over five guesses: A.1 7 % and A.1-lift "
        "17 % faster, B.1 as fast with 33 % more iterations, B.2's plans worse from every "
        "guess; A.2 ~38 % faster from two of three guesses, 2.3x longer from the third). "
        "'carry_warm': 'zero_first' in the cold first stage (where 'carry' led B.2 to worse "
        "plans), 'carry' in every warm-started stage after it (warm, refined; bench/HISTORY.md, "
        "twentieth session).",
    )
    refine_mu_init: float | None = Field(
        None,
        gt=0,
        le=1,
        description="IPOPT mu_init of the fine grid's first stage after a grid refinement "
        "(monotone barrier from the resampled plan). Default: the contact model's (penalty "
        "1e-5, time-stepping 1e-3).",
    )
    relaxation: Relaxation = Field(
        default_factory=Relaxation, description="Complementarity homotopy (time-stepping)."
    )
    guesses: int = Field(
        1,
        ge=1,
        le=16,
        description="Best of several initial guesses: solve the whole homotopy from this many "
        "guesses, one after the other, and return the plan of lowest objective among those "
        "that converged with every check passing (if none did, the least bad one, reported "
        "as not converged). Guess 0 is the scenario's own; guess k multiplies it elementwise "
        "by 1 + guess_perturbation N(0, 1) from a generator seeded with k, so every guess is "
        "reproducible. The homotopy's paths are sensitive to round-off-sized changes, and "
        "nearby guesses can end at plans of half the objective (bench/HISTORY.md, twenty-second "
        "session: A.1 0.42 from its own guess and 0.18 from each of four nearby ones on one "
        "machine). Costs about this many solves; the report lists every guess's outcome.",
    )
    guess_perturbation: float = Field(
        1e-6,
        gt=0,
        le=0.1,
        description="Relative size of the perturbation of guesses 1, 2, ... (solver.guesses).",
    )
    screen_distance: float | None = Field(
        None,
        gt=0,
        le=10,
        description="Time-stepping model with refine_from_N: contact screening on the finer "
        "grids. An environment contact whose gap stays above this distance (m) at every knot "
        "of the coarser grid's plan is screened out of the finer grid's NLP: its impulse, "
        "slip and slack variables and their rows (9a)-(9c) are left out, and only its gap "
        "remains, as g_N >= 0 at every knot (and the mid-step gap bound). The plan is then "
        "one of the full model with that contact apart (zero impulse), and the checks run on "
        "the full model; the report names the screened contacts. Contacts of a scenario "
        "constraint are never screened. Fewer variables per step make IPOPT's factorisations "
        "cheaper (bench/HISTORY.md, twenty-third session). Without a coarser grid "
        "(refine_from_N at or above horizon.N) it has no plan to screen on and does nothing.",
    )


# ----------------------------------------------------------------------------- scenario


class Scenario(Model):
    schema_version: Literal[1] = SCHEMA_VERSION
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    description: str = ""
    world: World = Field(default_factory=World)
    environment: Environment = Field(default_factory=Environment)
    objects: list[ObjectSpec] = Field(min_length=1, max_length=8)
    manipulators: list[ManipulatorSpec] = Field(default_factory=list, max_length=16)
    contacts: Contacts = Field(default_factory=Contacts)
    contact_model: ContactModel
    horizon: Horizon
    task: Task = Field(default_factory=Task)
    cost: list[CostTerm] = Field(default_factory=list)
    constraints: list[ExtraConstraint] = Field(default_factory=list)
    guess: Guess = Field(default_factory=Guess)
    solver: Solver = Field(default_factory=Solver)

    # -- derived views -------------------------------------------------------------------
    def edges(self) -> list[Segment]:
        return self.environment.edges()

    def task_object(self) -> DiskObject | CapsuleObject:
        name = self.task.object or self.objects[0].name
        return next(o for o in self.objects if o.name == name)

    def terminal_rest_object(self) -> DiskObject | CapsuleObject | None:
        """The task object placed at task.terminal.x and resting on task.terminal.rest_on
        (what the end's rest height is computed for), or None without such a terminal."""
        term = self.task.terminal
        if not term.rest_on or term.x is None:
            return None
        o = self.task_object()
        return o.model_copy(
            update={"pose": o.pose.model_copy(update={"x": term.x}), "rest_on": term.rest_on}
        )

    def gravity_scale(self) -> float:
        """|g| in m/s^2, the scale of accelerations and (times the task object's mass) of
        forces; 9.81 in a world without gravity, which is a valid world."""
        return math.hypot(*self.world.gravity) or 9.81

    def force_scale(self) -> float:
        """The task object's weight m |g| (N): forces are scaled by it."""
        return self.task_object().mass * self.gravity_scale()

    def weight_ratio(self) -> float:
        """The heaviest object's mass over the task object's (>= 1): the force and impulse
        safety limits, in units of the task object's m g (h), are raised by it, so that a
        heavier object can rest on its edges."""
        return max(o.mass for o in self.objects) / self.task_object().mass

    def contact_pairs(self) -> list[ContactPair]:
        """Candidate contacts with their friction coefficients resolved."""
        mu = self.contacts.default_mu
        grippers = {m.name: _tips(m) for m in self.manipulators}
        if self.contacts.pairs is not None:
            # a pair naming a gripper stands for both of its fingertips
            return [
                ContactPair(a=a, b=p.b, mu=mu if p.mu is None else p.mu)
                for p in self.contacts.pairs
                for a in grippers.get(p.a, [p.a])
            ]
        out = [
            ContactPair(a=tip, b=o.name, mu=mu)
            for m in self.manipulators
            for tip in _tips(m)
            for o in self.objects
        ]
        out += [ContactPair(a=o.name, b=e.name, mu=mu) for o in self.objects for e in self.edges()]
        # a capsule's flat side against the edges' corners and free ends, which its end
        # caps' contacts cannot see (without them it passes through a ledge's corner)
        corners = self.environment.corner_points()
        out += [
            ContactPair(a=o.name, b=v, mu=mu)
            for o in self.objects
            if o.type == "capsule"
            for v in corners
        ]
        return out

    def left_out_corners(self) -> list[str]:
        """The pairs of a capsule's flat side with an edge's corner or free end that the
        default contacts have and an explicit ``contacts.pairs`` leaves out (``O-shelf.a``):
        without them the capsule's end caps alone can pass through that corner."""
        if self.contacts.pairs is None:
            return []
        given = {(p.a, p.b) for p in self.contact_pairs()}
        caps = sorted(o.name for o in self.objects if o.type == "capsule")
        corners = self.environment.corner_points()
        return [f"{o}-{v}" for o in caps for v in corners if (o, v) not in given]

    def contact_points(self) -> list[ContactPoint]:
        """The contact points, as a plan's trajectory reports them. A capsule on an edge is
        two contacts, one per end cap: ``O.0-P2P3`` and ``O.1-P2P3`` (feature 0 and 1); every
        other pair is one, named as the pair (a capsule's side on an edge's end point:
        ``O-P4``; a gripper's fingertip ``G.1-O``, feature 1)."""
        caps = {o.name for o in self.objects if o.type == "capsule"}
        edges = {e.name for e in self.edges()}
        vertices = self.environment.vertices()
        tip_index: dict[str, int | None] = {}
        for m in self.manipulators:
            if m.type == "parallel_gripper":
                tip_index.update({tip: j for j, tip in enumerate(m.fingertips())})
            else:
                tip_index[m.name] = None
        out = []
        for p in self.contact_pairs():
            mu = float(p.mu if p.mu is not None else self.contacts.default_mu)
            if p.a in caps and p.b in edges:
                out += [
                    ContactPoint(f"{p.a}.{j}-{p.b}", p.a, p.b, "environment", mu, j) for j in (0, 1)
                ]
            elif p.b in edges or p.b in vertices:
                out.append(ContactPoint(p.name, p.a, p.b, "environment", mu, None))
            else:
                out.append(ContactPoint(p.name, p.a, p.b, "finger", mu, tip_index.get(p.a)))
        return out

    def contact_names(self) -> list[str]:
        """Names of the contact points (``contact_points``)."""
        return [c.name for c in self.contact_points()]

    def resolve_contacts(self, names: list[str] | None) -> list[str]:
        """Contact-point names from a list of contact or pair names (None: all)."""
        points = self.contact_names()
        if names is None:
            return points
        return [c for n in names for c in _points_named(n, points)]

    @model_validator(mode="after")
    def _cross_references(self, info: ValidationInfo) -> Scenario:
        # some rules only for what a user submits (parse_scenario): the engine's coarse
        # copies of a scenario (grid refinement) and a stored result's scenario skip them
        user = bool(info.context and info.context.get(USER_INPUT))
        problems = cross_check(self, submitted=user)
        if problems:
            raise PydanticCustomError(
                "cross_reference", "{summary}", {"summary": PROBLEM_SEPARATOR.join(problems)}
            )
        return self


def _points_named(name: str, points: list[str]) -> list[str]:
    """The contact points of ``points`` that ``name`` names: itself, or the two of a pair
    that stands for two (a capsule's end caps on an edge, a gripper's fingertips)."""
    if name in points:
        return [name]
    # at every '-': body names may hold one themselves ("my-cap-floor": my-cap on floor)
    for i in (i for i, ch in enumerate(name) if ch == "-"):
        a, b = name[:i], name[i + 1 :]
        found = [c for c in points if c in (f"{a}.0-{b}", f"{a}.1-{b}")]
        if found:
            return found
    return []


class ContactPoint(NamedTuple):
    """One contact point of a scenario: ``name``, the bodies ``a`` and ``b`` (a finger or
    fingertip and an object, or an object and an edge or edge end), ``kind`` ("finger" or
    "environment"), the resolved friction coefficient ``mu`` and ``feature`` (a gripper's
    fingertip, or a capsule's end cap on an edge; None for the rest)."""

    name: str
    a: str
    b: str
    kind: str
    mu: float
    feature: int | None


def _tips(m: PointFinger | ParallelGripper) -> list[str]:
    """The contact points of a manipulator: the finger itself, or a gripper's fingertips."""
    return m.fingertips() if m.type == "parallel_gripper" else [m.name]


def point_segment_distance(p: Vec2, a: Vec2, b: Vec2) -> float:
    """Euclidean distance from point p to the segment [a, b]."""
    ex, ey = b[0] - a[0], b[1] - a[1]
    ee = ex * ex + ey * ey
    t = 0.0 if ee == 0 else ((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / ee
    t = min(max(t, 0.0), 1.0)
    return math.hypot(p[0] - a[0] - t * ex, p[1] - a[1] - t * ey)


def _initial_velocity_problems(i: int, m: PointFinger | ParallelGripper) -> list[str]:
    """The hand's initial velocity within its bounds: x_0 is fixed, and a start beyond
    them left the solve infeasible from the first knot, with nothing naming the cause."""
    if isinstance(m, ParallelGripper):
        bounds = [m.max_velocity, m.max_velocity, m.max_angular_velocity, m.max_opening_velocity]
        names = ["max_velocity", "max_velocity", "max_angular_velocity", "max_opening_velocity"]
    else:
        bounds, names = [m.max_velocity] * 2, ["max_velocity"] * 2
    return [
        f"manipulators[{i}].velocity[{j}] = {v:g} exceeds {names[j]} {b:g} (|component|)"
        for j, (v, b) in enumerate(zip(m.velocity, bounds, strict=True))
        if abs(v) > b
    ]


def _initial_clearance_problems(
    s: Scenario, i: int, m: PointFinger | ParallelGripper, edges: list[Segment], grid_rules: bool
) -> list[str]:
    """A hand with ``environment_clearance`` must start at least that far from every edge
    (otherwise its first knots cannot satisfy the constraint), and (``grid_rules``) need at
    most CLEARANCE_MAX_SAMPLES points per step on horizon.N (``clearance_samples``)."""
    c = m.environment_clearance
    if c is None:
        return []
    out = []
    h = s.horizon.T / s.horizon.N
    need = clearance_points_needed(m, h)
    if grid_rules and need > CLEARANCE_MAX_SAMPLES:
        # floor(D / (2 c)) <= max holds for c > D / (2 (max + 1)): the next 0.1 mm above
        reach = h * m.max_tip_speed()
        fits = (math.floor(reach / (2 * (CLEARANCE_MAX_SAMPLES + 1)) / 1e-4) + 1) * 1e-4
        while math.floor(reach / (2 * fits)) > CLEARANCE_MAX_SAMPLES:  # round-off
            fits += 1e-4
        out.append(
            f"manipulators[{i}].environment_clearance {c} m needs {need} points per step "
            f"between the knots at h = {h:.4g} s (at most {CLEARANCE_MAX_SAMPLES}): use at "
            f"least {fits:.4f} m, or a larger horizon.N"
        )
    for tip, p in m.tip_positions():
        for e in edges:
            d = point_segment_distance(p, e.a, e.b)
            if d < c:
                out.append(
                    f"manipulators[{i}].environment_clearance {c} m: {tip} starts {d:.4f} m "
                    f"from edge '{e.name}'"
                )
    return out


#: How deep a body may start inside another, as a share of the object's radius. Deeper is a
#: misplaced body, not a contact: a penalty spring (eq. 2) would start it with a force orders
#: of magnitude above the object's weight, and the time-stepping model (eq. 9a: gaps >= 0)
#: has no state inside a body at all. (Objects with rest_on are placed by the engine.)
START_OVERLAP_SHARE = 0.1


def object_axis(o: DiskObject | CapsuleObject) -> tuple[Vec2, Vec2]:
    """The segment whose points within ``o.radius`` make up the object at its initial pose:
    a disk's centre (twice), a capsule's axis between its caps' centres."""
    c = (o.pose.x, o.pose.y)
    if o.type == "disk":
        return c, c
    ax, ay = -math.sin(o.pose.theta) * o.half_length, math.cos(o.pose.theta) * o.half_length
    return (c[0] - ax, c[1] - ay), (c[0] + ax, c[1] + ay)


def segment_segment_distance(a: Vec2, b: Vec2, c: Vec2, d: Vec2) -> float:
    """Euclidean distance between the segments [a, b] and [c, d] (0 where they cross)."""

    def side(p: Vec2, q: Vec2, r: Vec2) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    d1, d2, d3, d4 = side(c, d, a), side(c, d, b), side(a, b, c), side(a, b, d)
    if d1 * d2 < 0 and d3 * d4 < 0:
        return 0.0
    return min(
        point_segment_distance(a, c, d),
        point_segment_distance(b, c, d),
        point_segment_distance(c, a, b),
        point_segment_distance(d, a, b),
    )


def _initial_overlap_problems(s: Scenario, edges: list[Segment], placed: bool = False) -> list[str]:
    """Bodies that start inside one another by more than START_OVERLAP_SHARE of the object's
    radius: fingertips in objects, objects in edges (but those they rest on), objects in
    objects. An object with ``rest_on`` has its start height only once it is placed there
    (``guess.settle``): ``placed`` False checks the pairs without such an object, True
    (``s`` settled) only the pairs with one."""
    out = []
    at = "objects[{}].rest_on places" if placed else "objects[{}].pose puts"

    def depth_mm(d: float) -> str:
        return f"{-d * 1e3:.1f} mm"

    def wanted(*objs: Any) -> bool:
        return any(bool(o.rest_on) for o in objs) == placed

    for i, m in enumerate(s.manipulators):
        for tip, p in m.tip_positions():
            for o in s.objects:
                d = point_segment_distance(p, *object_axis(o)) - o.radius
                if wanted(o) and d < -START_OVERLAP_SHARE * o.radius:
                    out.append(
                        f"manipulators[{i}].position puts {tip} {depth_mm(d)} inside object "
                        f"'{o.name}' at the start{' (at its rest height)' if placed else ''} "
                        f"(at most {START_OVERLAP_SHARE:g} of its radius): start it on or off "
                        "the object's boundary"
                    )
    for i, o in enumerate(s.objects):
        axis = object_axis(o)
        if wanted(o):
            for e in edges:
                if e.name in o.rest_on:
                    continue
                d = segment_segment_distance(*axis, e.a, e.b) - o.radius
                if d < -START_OVERLAP_SHARE * o.radius:
                    hint = (
                        "move it, or the edge"
                        if placed
                        else "lift it, or list the edge in rest_on to have it placed there"
                    )
                    out.append(
                        f"{at.format(i)} '{o.name}' {depth_mm(d)} into edge "
                        f"'{e.name}' at the start (at most {START_OVERLAP_SHARE:g} of its "
                        f"radius): {hint}"
                    )
        for o2 in s.objects[i + 1 :]:
            d = segment_segment_distance(*axis, *object_axis(o2)) - o.radius - o2.radius
            if wanted(o, o2) and d < -START_OVERLAP_SHARE * min(o.radius, o2.radius):
                out.append(
                    f"{at.format(i)} '{o.name}' {depth_mm(d)} into object '{o2.name}' at the start"
                )
    return out


def _task_object_or_none(s: Scenario) -> DiskObject | CapsuleObject | None:
    try:
        return s.task_object()
    except (ValueError, KeyError, StopIteration):
        return None  # a task.object problem named elsewhere


def _rest_on_problems(
    s: Scenario,
    o: DiskObject | CapsuleObject,
    rest_on: list[str],
    at: str,
    by_edge: dict[str, Segment],
    when: str,
) -> list[str]:
    """What is wrong with the edges ``rest_on`` (at JSON path ``at``) that object ``o``, at
    the pose it is placed at, rests on at the ``when`` ('start' or 'end') of the plan."""
    out = []
    (ax, _), (bx, _) = object_axis(o)
    shadow = (min(ax, bx) - o.radius, max(ax, bx) + o.radius)  # the object's x-span
    for j, e in enumerate(rest_on):
        where = f"{at}[{j}]"
        if e not in by_edge:
            out.append(f"{where} names unknown edge '{e}'")
        elif e in rest_on[:j]:
            out.append(f"{where} names edge '{e}' again (its spring would count twice)")
        elif s.contacts.pairs is not None and not any(
            {p.a, p.b} == {o.name, e} for p in s.contacts.pairs
        ):
            out.append(
                f"{where} names edge '{e}', but contacts.pairs has no contact of "
                f"'{o.name}' with it: nothing would carry the weight the {when} is "
                f'computed for (add {{"a": "{o.name}", "b": "{e}"}})'
            )
        elif (seg := by_edge[e]).a[0] == seg.b[0]:
            out.append(f"{where} names edge '{e}', which is vertical: it carries no weight")
        elif max(seg.a[0], seg.b[0]) < shadow[0] or min(seg.a[0], seg.b[0]) > shadow[1]:
            lo, hi = sorted((seg.a[0], seg.b[0]))
            out.append(
                f"{where} names edge '{e}', which is not under the object (x from {lo:g} "
                f"to {hi:g}; the object spans x from {shadow[0]:g} to {shadow[1]:g}"
                + (" at the end)" if when == "end" else ")")
            )
    return out


def _terminal_overlap_problems(
    s: Scenario, edges: list[Segment], placed: bool = False
) -> list[str]:
    """A terminal pose (x and y given; a capsule's theta too) that puts the task object
    inside an edge by more than START_OVERLAP_SHARE of its radius: no plan can end there (a
    wall 2 cm into the disk had been queued and ended Infeasible_Problem_Detected)."""
    term = s.task.terminal
    try:
        o = s.task_object()
    except (ValueError, KeyError, StopIteration):
        return []  # a task.object problem named elsewhere
    if term.x is None or term.y is None or (o.type == "capsule" and term.theta is None):
        return []
    if term.rest_on and not placed:  # y is replaced by the rest height (guess.settle)
        return []
    pose = o.pose.model_copy(update={"x": term.x, "y": term.y, "theta": term.theta or 0.0})
    axis = object_axis(o.model_copy(update={"pose": pose}))
    out = []
    for e in edges:
        d = segment_segment_distance(*axis, e.a, e.b) - o.radius
        if d < -START_OVERLAP_SHARE * o.radius:
            out.append(
                f"task.terminal puts '{o.name}' {-d * 1e3:.1f} mm into edge '{e.name}' (at most "
                f"{START_OVERLAP_SHARE:g} of its radius): no plan can end there"
            )
    return out


def placed_overlap_problems(s: Scenario) -> list[str]:
    """The start-overlap rule for the objects with ``rest_on``, ``s`` settled (their start
    heights computed): ``guess.settle`` raises them."""
    try:
        segments = s.edges()
    except ValidationError:
        return []
    return _initial_overlap_problems(s, segments, placed=True) + (
        _terminal_overlap_problems(s, segments, placed=True) if s.task.terminal.rest_on else []
    )


def cross_check(s: Scenario, submitted: bool = True) -> list[str]:
    """Consistency between sections; each problem starts with its JSON path. ``submitted``:
    also the rules for a scenario as a user submits it, which say whether it is worth
    solving rather than whether it is well formed: those that depend on horizon.N (the
    engine's coarse grids skip them) and the start-overlap rule (a result's stored scenario
    skips it, so results solved before the rule existed still load)."""
    problems: list[str] = []
    objects = [o.name for o in s.objects]
    fingers = [m.name for m in s.manipulators]
    tips = [t for m in s.manipulators if m.type == "parallel_gripper" for t in _tips(m)]
    try:
        segments = s.edges()
        vertices = s.environment.vertices()
    except ValidationError:
        segments, vertices = [], {}
    edges = [e.name for e in segments]
    capsules = {o.name for o in s.objects if o.type == "capsule"}
    # every name with the JSON path that gives it, in order (a polygon's edges and end
    # points by its prefix)
    named: list[tuple[str, str, str]] = [  # (name, kind, path)
        *((o.name, "object", f"objects[{i}].name") for i, o in enumerate(s.objects)),
        *((m.name, "manipulator", f"manipulators[{i}].name") for i, m in enumerate(s.manipulators)),
        *(
            (t, "fingertip", f"manipulators[{i}].name")
            for i, m in enumerate(s.manipulators)
            if m.type == "parallel_gripper"
            for t in _tips(m)
        ),
        *(
            (g.name, "edge", f"environment.segments[{i}].name")
            for i, g in enumerate(s.environment.segments)
        ),
        *(
            (f"{g.name}.{end}", "end point", f"environment.segments[{i}].name")
            for i, g in enumerate(s.environment.segments)
            for end in "ab"
        ),
    ]
    for i, poly in enumerate(s.environment.polygons):
        where = f"environment.polygons[{i}].prefix"
        named += [(e.name, "edge", where) for e in poly.edges()]
        named += [(f"{poly.prefix}{j}", "end point", where) for j in range(len(poly.points))]
    first: dict[str, tuple[str, str]] = {}
    reported: set[str] = set()  # one problem per path (a segment's name and its ends)
    for name, kind, where in named:
        if name not in first:
            first[name] = (kind, where)
            continue
        kind0, where0 = first[name]
        if where0 == where or where in reported:  # a polygon's own names are distinct
            continue
        reported.add(where)
        problems.append(
            f"{where} makes the {kind} '{name}', as {where0} makes the {kind0} '{name}': "
            "names must be unique among bodies, edges and end points"
        )
    names_clash = bool(reported)  # then two contacts may share a name: already said

    by_edge = {e.name: e for e in segments}
    for i, o in enumerate(s.objects):
        if o.rest_on and s.contact_model.type != "penalty":
            problems.append(
                f"objects[{i}].rest_on places the object at the static equilibrium of the "
                "penalty model's springs: with contact_model.type "
                f"'{s.contact_model.type}' put pose.y on the edge instead"
            )
        problems += _rest_on_problems(s, o, o.rest_on, f"objects[{i}].rest_on", by_edge, "start")
    term = s.task.terminal
    if term.rest_on:
        if s.contact_model.type != "penalty":
            problems.append(
                "task.terminal.rest_on ends the object at the static equilibrium of the "
                "penalty model's springs: with contact_model.type "
                f"'{s.contact_model.type}' give task.terminal.y on the edge instead"
            )
        elif term.x is None:
            problems.append(
                "task.terminal.rest_on needs task.terminal.x: the rest height is computed there"
            )
        elif _task_object_or_none(s) is not None and (at_goal := s.terminal_rest_object()):
            problems += _rest_on_problems(
                s, at_goal, term.rest_on, "task.terminal.rest_on", by_edge, "end"
            )

    for i, m in enumerate(s.manipulators):
        if not m.workspace.contains(*m.position):
            problems.append(f"manipulators[{i}].position {m.position} lies outside its workspace")
        problems += _initial_velocity_problems(i, m)
        problems += _initial_clearance_problems(s, i, m, segments, submitted)
    if submitted:
        problems += _initial_overlap_problems(s, segments)
        problems += _terminal_overlap_problems(s, segments)

    before_pairs = len(problems)
    if s.contacts.pairs is not None:
        seen: dict[tuple[str, str], int] = {}  # contact point -> the pair that made it
        corner_seen: list[tuple[str, tuple[float, float], str, int]] = []  # capsule-end point
        gripper_tips = {m.name: _tips(m) for m in s.manipulators if m.type == "parallel_gripper"}
        for i, p in enumerate(s.contacts.pairs):
            where = f"contacts.pairs[{i}]"
            if p.a not in objects and p.b not in objects:
                problems.append(f"{where} must involve an object, got '{p.a}' and '{p.b}'")
                continue
            if p.a in fingers or p.a in tips:
                if p.b not in objects:
                    problems.append(f"{where} names unknown object '{p.b}'")
            elif p.a in objects:
                if p.b in vertices:
                    if p.a not in capsules:
                        problems.append(
                            f"{where} pairs disk '{p.a}' with the end point '{p.b}': a disk "
                            "meets an edge's end through the edge itself (vertex pairs are "
                            "for capsules)"
                        )
                    at = tuple(vertices[p.b])
                    same_point = [
                        (name, k)
                        for obj, pt, name, k in corner_seen
                        if obj == p.a and name != p.b and _coincide(pt, at)
                    ]
                    if same_point:
                        name, k = same_point[0]
                        problems.append(
                            f"{where} pairs '{p.a}' with the end point '{p.b}', at the point "
                            f"of '{name}' that contacts.pairs[{k}] pairs it with: one contact "
                            "there, list one of them"
                        )
                    corner_seen.append((p.a, at, p.b, i))
                elif p.b not in edges:
                    hint = (
                        " (write finger-object pairs as a=finger, b=object)"
                        if p.b in fingers
                        else " (neither contact model has contact between two objects)"
                        if p.b in objects
                        else ""
                    )
                    problems.append(f"{where} names unknown edge or end point '{p.b}'{hint}")
            else:
                hint = (
                    " (write object-edge pairs as a=object, b=edge)"
                    if p.a in edges or p.a in vertices
                    else ""
                )
                problems.append(f"{where} names unknown finger or object '{p.a}'{hint}")
            points = [(a, p.b) for a in gripper_tips.get(p.a, [p.a])]  # a gripper: both tips
            again = [pt for pt in points if pt in seen]
            if again:
                k = seen[again[0]]
                why = (
                    " (a gripper's pair stands for both its fingertips)"
                    if s.contacts.pairs[k].a in gripper_tips or p.a in gripper_tips
                    else ""
                )
                problems.append(
                    f"{where} repeats contact '{'-'.join(again[0])}' of contacts.pairs[{k}]{why}"
                )
            for pt in points:
                seen.setdefault(pt, i)

    # the contacts' names, unless the pairs that make them are wrong (the other problems
    # leave them well defined: costs and constraints naming unknown ones are reported too)
    every_contact: list[str] = []
    if len(problems) == before_pairs:
        try:
            every_contact = s.contact_names()
        except (ValueError, KeyError):  # a section these problems already name
            every_contact = []
    same = sorted({n for n in every_contact if every_contact.count(n) > 1})
    if same and not names_clash:  # e.g. finger 'O-x' on object 'O' and object 'O' on edge 'x-O'
        problems.append(
            f"contacts name two contact points {same[0]!r} (a '-' in a body's or an edge's "
            "name makes one pair's name another's): rename one of the bodies or edges"
        )

    def unknown(n: str) -> bool:  # as resolve_contacts reads it (none known with problems)
        return bool(every_contact) and not _points_named(n, every_contact)

    def kept_name(n: str) -> str:
        """For a default capsule-end point contact left out as coincident with another end
        point: which name the default contacts gave it."""
        if s.contacts.pairs is not None or "-" not in n:
            return ""
        a, b = n.rsplit("-", 1)
        try:
            kept, every = s.environment.corner_points(), s.environment.vertices()
        except ValidationError:
            return ""
        if b not in every or b in kept:
            return ""
        same = [k for k, pt in kept.items() if _coincide(pt, every[b])]
        return (
            f" (the end point '{b}' coincides with '{same[0]}': the default contacts name "
            f"that contact '{a}-{same[0]}')"
            if same
            else ""
        )

    if s.contact_model.type == "penalty":
        for i, o in enumerate(s.objects):
            if o.type != "disk":
                problems.append(f"objects[{i}] the penalty model supports disk objects only")
        for i, m in enumerate(s.manipulators):
            if m.type != "point_finger":
                problems.append(f"manipulators[{i}] the penalty model supports point fingers only")
    term = s.task.terminal
    if term.rest_for > 0 and not term.zero_velocity:
        problems.append(
            f"task.terminal.rest_for {term.rest_for:g} needs task.terminal.zero_velocity true"
        )
    elif term.rest_for > 0 and submitted:  # (a refinement's coarser copies rest less)
        h = s.horizon.h
        if term.rest_for < h * (1 - 1e-9):
            problems.append(
                f"task.terminal.rest_for {term.rest_for:g} is below one interval (h = {h:g} "
                "s): no knot but T's would rest, v(T) = 0 as zero_velocity alone; give at "
                "least h"
            )
        elif term.rest_for > (s.horizon.T - h) * (1 + 1e-9):
            problems.append(
                f"task.terminal.rest_for {term.rest_for:g} must be at most horizon.T - h = "
                f"{s.horizon.T - h:g} s (the velocity at t = 0 is the object's initial one)"
            )
    if s.task.object is not None and s.task.object not in objects:
        problems.append(f"task.object names unknown object '{s.task.object}'")
    elif (box := s.task.position_box) is not None:
        # the start and the goal are fixed knots: the box cannot hold there, IPOPT would
        # never see it, and the plan would leave it in one step at either end
        o = s.task_object()
        for comp, lo_hi in (("x", box.x), ("y", box.y)):
            lo, hi = lo_hi
            start = getattr(o.pose, comp)
            if not (comp == "y" and o.rest_on) and not lo <= start <= hi:
                problems.append(
                    f"task.position_box.{comp} [{lo:g}, {hi:g}] leaves out the object's start "
                    f"({comp} = {start:g})"
                )
            goal = getattr(s.task.terminal, comp)
            if goal is not None and not lo <= goal <= hi:
                problems.append(
                    f"task.position_box.{comp} [{lo:g}, {hi:g}] leaves out task.terminal.{comp} "
                    f"= {goal:g}"
                )
    for name in ("cone_curvature", "fine_cone_curvature"):
        if getattr(s.solver, name) in (None, "exact"):
            continue
        if s.contact_model.type != "time_stepping":
            problems.append(
                f"solver.{name} 'absolute' needs contact_model.type 'time_stepping' "
                "(the penalty model's friction cone, eq. 3, is linear)"
            )
        if s.solver.derivatives == "nlp":
            problems.append(
                f"solver.{name} 'absolute' needs solver.derivatives 'stages' or 'compiled' "
                "(the stage-wise Hessian carries the change)"
            )
        elif getattr(s.contact_model, "friction_cone", "metric") != "metric":
            problems.append(
                f"solver.{name} 'absolute' needs contact_model.friction_cone 'metric' "
                "(the other cone forms have linear rows, no curvature to change)"
            )
    if s.solver.screen_distance is not None and s.contact_model.type != "time_stepping":
        problems.append(
            "solver.screen_distance needs contact_model.type 'time_stepping' (the penalty "
            "model's forces are functions of the gaps, eq. 2: no variables to leave out)"
        )
    eps_start = getattr(s.contact_model, "cone_epsilon_start", None)
    if eps_start is not None:
        if s.contact_model.friction_cone != "metric":
            problems.append(
                "contact_model.cone_epsilon_start needs contact_model.friction_cone 'metric' "
                "(only its square root is smoothed)"
            )
        if eps_start < s.contact_model.cone_epsilon:
            problems.append(
                f"contact_model.cone_epsilon_start {eps_start:g} is below cone_epsilon "
                f"{s.contact_model.cone_epsilon:g}"
            )
        if s.solver.relaxation.kind != "scholtes":
            problems.append(
                "contact_model.cone_epsilon_start needs solver.relaxation.kind 'scholtes' "
                "(it follows sigma)"
            )
    if submitted:  # (the engine's coarse copy has no coarser grid)
        problems += _relaxation_problems(s)
    for i, c in enumerate(s.cost):
        where = f"cost[{i}]"
        if c.kind == "friction_work" and s.contact_model.type != "time_stepping":
            problems.append(
                f"{where} friction_work needs contact_model.type 'time_stepping' (the penalty "
                "model's contacts stick: their sliding is bounded by the funnel, eq. 4)"
            )
        if getattr(c, "contacts", None) is not None:  # terms that select contacts
            for j, n in enumerate(c.contacts):
                if unknown(n):
                    problems.append(
                        f"{where}.contacts[{j}] names unknown contact '{n}'{kept_name(n)}"
                    )
        if c.kind == "acceleration" and c.manipulators is not None:
            for j, n in enumerate(c.manipulators):
                if n not in fingers:
                    problems.append(f"{where}.manipulators[{j}] names unknown manipulator '{n}'")
        if c.kind == "tracking" and c.object is not None and c.object not in objects:
            problems.append(f"{where}.object names unknown object '{c.object}'")
        if c.kind == "tracking" and c.reference.kind == "waypoints":
            T = s.horizon.T  # beyond it the path would be clamped to its first or last value
            for j, (tj, _) in enumerate(c.reference.points):
                if tj < 0 or tj > T * (1 + 1e-9):
                    problems.append(
                        f"{where}.reference.points[{j}] t = {tj:g} lies outside the horizon "
                        f"[0, {T:g}] s"
                    )
        task_name = s.task.object or (objects[0] if objects else None)
        tracks_other = c.kind == "tracking" and c.object is not None and c.object != task_name
        if (
            tracks_other
            and c.reference.kind == "polynomial"
            and c.reference.goal is None
            and c.object in objects
        ):
            problems.append(
                f"{where}.reference.goal is required: task.terminal is {task_name}'s, not "
                f"{c.object}'s"
            )
        elif (
            c.kind == "tracking"
            and c.reference.kind == "polynomial"
            and c.reference.goal is None
            and getattr(s.task.terminal, c.component) is None
        ):
            problems.append(
                f"{where}.reference.goal is required: task.terminal.{c.component} is 'any'"
            )
    names = [c.name for c in s.cost]
    for i, n in enumerate(names):
        if n in names[:i]:
            problems.append(f"cost[{i}].name '{n}' repeats cost[{names.index(n)}].name")
        elif n in ENGINE_COST_TERMS:
            problems.append(
                f"cost[{i}].name '{n}' is reserved: the time-stepping model adds a term of "
                f"that name itself ({', '.join(ENGINE_COST_TERMS)}): choose another"
            )
    con_names = [c.name for c in s.constraints]
    for i, n in enumerate(con_names):
        if n in con_names[:i]:
            problems.append(
                f"constraints[{i}].name '{n}' repeats constraints[{con_names.index(n)}].name"
            )
        elif n in ENGINE_GROUPS or n.startswith("complementarity"):
            problems.append(
                f"constraints[{i}].name '{n}' is reserved: the engine names a constraint group "
                "of its own so (a solve report lists its groups by name): choose another"
            )
    for i, c in enumerate(s.constraints):
        for j, n in enumerate(c.contacts):
            if unknown(n):
                problems.append(
                    f"constraints[{i}].contacts[{j}] names unknown contact '{n}'{kept_name(n)}"
                )
        if not any(unknown(n) for n in c.contacts):
            problems += _reachable_sum_problems(s, i, c)
    problems += _guess_problems(s)
    return problems


#: the penalty model's bound on each contact force, in units of m g with m the heaviest
#: object's mass (a safety limit, sec. 4.1); time stepping's is contact_model.impulse_limit
PENALTY_FORCE_LIMIT = 100.0
#: the penalty checks' penetration tolerance, in units of the calibration gap |g_hat|
PENALTY_PENETRATION_TOLERANCE = 2.0


def _relaxation_problems(s: Scenario) -> list[str]:
    """Relaxation settings that would do nothing (they had been accepted and ignored)."""
    relax, out = s.solver.relaxation, []
    # fields away from their defaults (a stored result's scenario writes every field)
    given = [f for f, info in Relaxation.model_fields.items() if getattr(relax, f) != info.default]
    if s.contact_model.type != "time_stepping":
        if given:
            out.append(
                f"solver.relaxation ({', '.join(given)}) applies to the time-stepping model "
                "only: the penalty model has no complementarity to relax"
            )
        return out
    if relax.kind == "penalty":
        scholtes_only = [
            ("polish", relax.polish not in ("on_failure", "never")),
            ("fix_from", relax.fix_from is not None),
            *((f, f in given) for f in ("sigma_start", "sigma_end", "factor", "schedule")),
        ]
        for field, set_ in scholtes_only:
            if set_:
                out.append(
                    f"solver.relaxation.{field} applies to kind 'scholtes' only (kind "
                    "'penalty' has no σ stages and no complementarity rows to fix or polish)"
                )
    elif relax.fix_from is not None and relax.fix_from < min(relax.sigmas()) * (1 - 1e-9):
        out.append(
            f"solver.relaxation.fix_from {relax.fix_from:g} is below the last σ, "
            f"{min(relax.sigmas()):g}: no stage reaches it"
        )
    if relax.fix_resampled_ratio is not None:
        if relax.kind == "penalty":
            out.append("solver.relaxation.fix_resampled_ratio applies to kind 'scholtes' only")
        elif not s.solver.coarser_grids(s.horizon.N):
            out.append(
                "solver.relaxation.fix_resampled_ratio needs a coarser grid (solver."
                "refine_from_N): it fixes pairs at the fine grid's first stage"
            )
    return out


def _reachable_sum_problems(s: Scenario, i: int, c: NormalForceSum) -> list[str]:
    """A ``normal_force_sum`` minimum above what its contacts can carry at their bound (it
    had been queued, and no plan could meet it)."""
    cm = s.contact_model
    limit = PENALTY_FORCE_LIMIT if cm.type == "penalty" else cm.impulse_limit
    each = limit * max(o.mass for o in s.objects) * s.gravity_scale()
    k = len(s.resolve_contacts(c.contacts))
    if c.min <= k * each:
        return []
    bound = "" if cm.type == "penalty" else " (contact_model.impulse_limit)"
    return [
        f"constraints[{i}].min {c.min:g} N exceeds what its {k} contact point(s) can carry: "
        f"each normal force is bounded by {limit:g}{bound} times the heaviest object's weight, "
        f"{each:.4g} N"
    ]


#: the constraint groups the engine builds itself (a solve report names its groups; a
#: scenario constraint of one of these names would be a second group so called, and one
#: named complementarity... is taken for the relaxation's own rows by the time-stepping polish)
ENGINE_GROUPS = frozenset(
    {
        "dynamics", "midpoint", "gap", "slip", "spring", "friction_cone", "funnel",
        "hand_clearance", "kinematics", "cone", "complementarity_normal",
        "complementarity_tangential", "complementarity_cone", "hand_acceleration",
        "gap_midstep", "gap_screened", "variable_bounds",
    }
)  # fmt: skip

#: cost terms the time-stepping model adds to the objective itself, under these names
ENGINE_COST_TERMS = (
    "gamma_regularisation",
    "friction_split_regularisation",
    "complementarity_penalty",
)

# configuration coordinates of each body type (the engine's state layout uses the same)
COORDS = {
    "disk": ["x", "y", "theta"],
    "capsule": ["x", "y", "theta"],
    "point_finger": ["x", "y"],
    "parallel_gripper": ["x", "y", "psi", "w"],
}


def _guess_problems(s: Scenario) -> list[str]:
    """Waypoints name bodies, have one value per coordinate, lie within the horizon and
    (hands) within their workspace and ranges."""
    problems: list[str] = []
    bodies = {b.name: b for b in [*s.objects, *s.manipulators]}
    for name, pts in s.guess.waypoints.items():
        where = f"guess.waypoints.{name}"
        b = bodies.get(name)
        if b is None:
            problems.append(f"{where} names unknown body '{name}'")
            continue
        if not pts:
            problems.append(f"{where} has no waypoints")
        nq = len(COORDS[b.type])
        for k, p in enumerate(pts):
            at = f"{where}[{k}]"
            if k > 0 and p.t <= pts[k - 1].t:
                problems.append(
                    f"{at}.t = {p.t} is not after {where}[{k - 1}].t = {pts[k - 1].t} "
                    "(waypoint times increase)"
                )
            if len(p.q) != nq:
                problems.append(f"{at}.q has {len(p.q)} values, a {b.type} has {nq}")
                continue
            if p.t > s.horizon.T:
                problems.append(f"{at}.t = {p.t} lies beyond horizon.T = {s.horizon.T}")
            if not all(math.isfinite(v) for v in p.q):
                problems.append(f"{at}.q must be finite")
                continue
            if b.type in ("point_finger", "parallel_gripper") and not b.workspace.contains(
                *p.q[:2]
            ):
                problems.append(f"{at}.q {p.q[:2]} lies outside the workspace of '{name}'")
            if b.type == "parallel_gripper":
                lo, hi = b.opening_range
                if not lo <= p.q[3] <= hi:
                    problems.append(f"{at}.q[3] = {p.q[3]} lies outside opening_range [{lo}, {hi}]")
                if b.orientation_range is not None:
                    lo, hi = b.orientation_range
                    if not lo <= p.q[2] <= hi:
                        problems.append(
                            f"{at}.q[2] = {p.q[2]} lies outside orientation_range [{lo}, {hi}]"
                        )
    return problems


# ----------------------------------------------------------------------------- parsing


def json_path(loc: tuple[Any, ...]) -> str:
    """('manipulators', 1, 'workspace') -> 'manipulators[1].workspace'."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


class ScenarioError(ValueError):
    """An invalid scenario: ``errors`` is a list of ``{"path", "message"}``."""

    def __init__(self, errors: list[dict[str, str]]):
        self.errors = errors
        super().__init__("invalid scenario:\n" + "\n".join(f"  {e['message']}" for e in errors))


#: the tags of the discriminated unions' members, by tag field: only these name another kind
#: of object (Relaxation.kind is a plain field of one model: "penalty" there keeps the rest)
UNION_TAGS = {
    "type": frozenset(
        {"disk", "capsule", "point_finger", "parallel_gripper", "penalty", "time_stepping"}
    ),
    "kind": frozenset(
        {
            "polynomial",
            "waypoints",
            "contact_force",
            "contact_force_rate",
            "friction_work",
            "acceleration",
            "tracking",
            "normal_force_sum",
        }
    ),
}
_TAG_WORDS = UNION_TAGS["type"] | UNION_TAGS["kind"]


def _clean_loc(loc: tuple[Any, ...]) -> tuple[Any, ...]:
    """The location without the discriminator tags pydantic inserts (e.g. 'disk',
    'tracking'): a tag right after a list index (objects, manipulators, cost, constraints)
    or a union field (contact_model, reference). Elsewhere such a word is a name of the
    scenario's own (guess.waypoints, a body called 'disk') and stays."""
    out: list[Any] = []
    for i, p in enumerate(loc):
        before = loc[i - 1] if i else None
        after_union = isinstance(before, int) or before in ("contact_model", "reference")
        if isinstance(p, str) and p in _TAG_WORDS and after_union:
            continue
        out.append(p)
    return tuple(out)


# the tags pydantic appends to an error's location for each member of a plain union (an
# IPOPT option's float | int | str, a request's scenario object or name), and what each is
_UNION_MEMBERS = {
    "float": "a finite number",
    "int": "an integer",
    "str": "a string",
    "bool": "true or false",
    "dict[str,any]": "a JSON object",
    "list[int]": "a list of integers",
}


def merge_union_errors(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """pydantic's errors with those of one value that matched no member of a plain union
    (one error per member, each at the value's location plus the member's tag) merged into
    one error at the value's own location that names what it may be."""

    def tag_at(loc: tuple[Any, ...]) -> int | None:
        """Where a member's tag sits in the location, if it has one: the last such word,
        followed by list indices only (a body named 'str' in guess.waypoints is no tag)."""
        found = [
            i
            for i, p in enumerate(loc)
            if isinstance(p, str)
            and p in _UNION_MEMBERS
            and all(isinstance(q, int) for q in loc[i + 1 :])
        ]
        return found[-1] if found else None

    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for err in errors:
        loc = tuple(err.get("loc", ()))
        i = tag_at(loc)
        if i is not None:
            groups.setdefault(loc[:i], []).append(err)
    out, done = [], set()
    for err in errors:
        loc = tuple(err.get("loc", ()))
        i = tag_at(loc)
        key = loc[:i] if i is not None else None
        group = groups.get(key) if key is not None else None
        if group is None or len(group) < 2 or err not in group:
            out.append(err)
            continue
        if key in done:
            continue
        done.add(key)
        # a member the value took the shape of, wrong inside (a list with one bad item):
        # its own errors, at their paths without the tag, say more than "must be A or B"
        inner = [e for e in group if len(e["loc"]) > len(key) + 1]
        if inner:
            for e in inner:
                j = tag_at(tuple(e["loc"]))
                out.append({**e, "loc": tuple(e["loc"][:j]) + tuple(e["loc"][j + 1 :])})
            continue
        loc = (*key, loc[i])
        kinds = list(dict.fromkeys(_UNION_MEMBERS[str(e["loc"][-1])] for e in group))
        if "a finite number" in kinds and "an integer" in kinds:
            kinds.remove("an integer")  # an integer is a finite number
        try:
            got = json.dumps(err.get("input"), allow_nan=True)
        except (TypeError, ValueError, RecursionError):
            got = repr(err.get("input"))
        got = got if len(got) <= 40 else got[:37] + "..."
        msg = f"must be {' or '.join(kinds)} (got {got})"
        if len(key) >= 2 and isinstance(key[-1], str) and str(key[-2]).endswith("ipopt"):
            msg = _ipopt_value_message(key[-1], err.get("input"), got)  # by the option's type
        out.append({**err, "loc": loc[:-1], "msg": msg, "type": "union"})
    return out


def _field_step(t: Any, part: Any) -> Any:
    """The type one location part below type ``t`` (None where it cannot be told): a
    model's field, a list's or a dict's item, or the member of a tagged union that the tag
    ``part`` names (pydantic puts the tag into the location)."""
    while get_origin(t) is Annotated:
        t = get_args(t)[0]
    members = [a for a in get_args(t) if a is not type(None)] if _is_union(t) else None
    if members is not None:
        for m in members:  # a tag: the member whose Literal field holds it
            m = get_args(m)[0] if get_origin(m) is Annotated else m
            if isinstance(m, type) and issubclass(m, BaseModel) and isinstance(part, str):
                for f in m.model_fields.values():
                    if get_origin(f.annotation) is Literal and part in get_args(f.annotation):
                        return m
        return _field_step(members[0], part) if len(members) == 1 else None
    if isinstance(t, type) and issubclass(t, BaseModel) and isinstance(part, str):
        for name, f in t.model_fields.items():
            if part in (name, f.alias):
                return f.annotation
        return None
    origin = get_origin(t)
    if origin in (list, tuple, Sequence) and isinstance(part, int):
        return get_args(t)[0] if get_args(t) else None
    if origin is dict and isinstance(part, str):
        return get_args(t)[1]
    return None


def _is_union(t: Any) -> bool:
    return get_origin(t) in (Union, types.UnionType)


def field_hint(loc: tuple[Any, ...], root: type[BaseModel] | None = None) -> str:
    """ " (did you mean 'radius'?)" for a field name that pydantic refused as an extra input
    at ``loc`` (with its tags) of a ``root`` (default: a Scenario) and that is close to a
    field of the model there, else ""."""
    t: Any = root or Scenario
    for part in loc[:-1]:
        t = _field_step(t, part)
        if t is None:
            return ""
    while get_origin(t) is Annotated:
        t = get_args(t)[0]
    if not (isinstance(t, type) and issubclass(t, BaseModel)) or not isinstance(loc[-1], str):
        return ""
    if not loc[-1].isidentifier():  # an override path ("objects[x].mass"), not a field name
        return ""
    names = [n for name, f in t.model_fields.items() for n in (name, f.alias) if n]
    close = difflib.get_close_matches(loc[-1], names, n=1, cutoff=0.7)
    if not close:  # a short name's slip: "NN" for "N" is far by difflib's ratio (0.67)
        same = [n for n in names if n.lower() == loc[-1].lower()]  # "n" for "N": case alone
        near = same or [n for n in names if _one_edit_apart(loc[-1].lower(), n.lower())]
        close = near if len(near) == 1 else []
    return f" (did you mean '{close[0]}'?)" if close else ""


def _one_edit_apart(a: str, b: str) -> bool:
    """Whether one letter inserted, deleted or replaced makes ``a`` of ``b``."""
    if abs(len(a) - len(b)) > 1:
        return False
    if len(a) == len(b):
        return sum(x != y for x, y in zip(a, b, strict=True)) == 1
    short, long_ = sorted((a, b), key=len)
    return any(long_[:i] + long_[i + 1 :] == short for i in range(len(long_)))


def format_errors(
    exc: ValidationError, root: type[BaseModel] | None = None
) -> list[dict[str, str]]:
    """pydantic's errors of a ``root`` model (default: a Scenario) by JSON path."""
    out: list[dict[str, str]] = []
    for err in merge_union_errors(exc.errors(include_url=False)):
        path = json_path(_clean_loc(tuple(err["loc"])))
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg += field_hint(tuple(err["loc"]), root)
        if err["type"] == "invalid_type":  # a union on "type" with an unknown tag
            path = f"{path}.type" if path else "type"
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        if isinstance(err.get("input"), JsonMismatch) and err["type"] != "union":
            msg = err["input"].message()
        if err["type"] == "string_unicode":  # pydantic: "unable to parse raw data as ..."
            msg = "must be Unicode text: it (or a key in it) holds a lone UTF-16 surrogate"
        if err["type"] == "cross_reference":
            for part in msg.split(PROBLEM_SEPARATOR):
                out.append({"path": part.split(" ", 1)[0], "message": part})
            continue
        out.append({"path": path or "$", "message": f"{path} {msg}" if path else msg})
    return out


MAX_SURROGATE_ERRORS = 20


def surrogate_errors(data: Any, loc: tuple[Any, ...] = ()) -> list[dict[str, str]]:
    """An error for each text (value or key) in ``data`` that holds a lone UTF-16 surrogate
    (JSON's "\\ud800" parses so into Python): no UTF-8 can hold it, and a description with
    one had been accepted, solved three times and failed as "the worker process died"
    (the result could not be written), with every listing of its owner's jobs a 500."""
    out: list[dict[str, str]] = []
    stack: list[tuple[tuple[Any, ...], Any]] = [(loc, data)]
    while stack and len(out) < MAX_SURROGATE_ERRORS:
        at, value = stack.pop()
        if isinstance(value, str):
            bad = not _is_unicode(value)
        elif isinstance(value, dict):
            bad = False
            for k, v in reversed(list(value.items())):
                if isinstance(k, str) and not _is_unicode(k):
                    where = json_path((*at, ascii(k)[1:-1]))
                    out.append(
                        {
                            "path": where,
                            "message": f"{where}: the key holds a lone UTF-16 surrogate",
                        }
                    )
                else:
                    stack.append(((*at, k), v))
        elif isinstance(value, list | tuple):
            bad = False
            stack.extend(((*at, i), v) for i, v in reversed(list(enumerate(value))))
        else:
            bad = False
        if bad:
            where = json_path(at) or "$"
            msg = "must be Unicode text: it holds a lone UTF-16 surrogate"
            out.append({"path": where, "message": f"{where} {msg}" if at else msg})
    return out


def parse_scenario(data: dict[str, Any] | str | bytes) -> Scenario:
    """Validate a scenario given as a dict or JSON text; raise ScenarioError with paths."""
    if isinstance(data, dict) and (bad := surrogate_errors(data)):
        raise ScenarioError(bad)  # JSON text cannot hold one: pydantic's parser refuses it
    try:
        ctx = {USER_INPUT: True}
        if isinstance(data, str | bytes):
            return Scenario.model_validate_json(data, context=ctx)
        return Scenario.model_validate(data, context=ctx)
    except ValidationError as exc:
        raise ScenarioError(format_errors(exc)) from None


MAX_OVERRIDE_DEPTH = 32  # parts of a dotted override key (the deepest field is ~8 down)


def _child_key(target: Any, part: str, key: str) -> str | int:
    """The key ``part`` of an override path names in ``target``: a dict key or a list index."""
    if isinstance(target, list):
        if not (part.isascii() and part.isdigit()) or int(part) >= len(target):  # not '²'
            msg = f"override {key}: no element {part} in a list of {len(target)}"
            raise ScenarioError([{"path": key, "message": msg}])
        return int(part)
    if not isinstance(target, dict):
        raise ScenarioError([{"path": key, "message": f"override {key}: not an object"}])
    return part


#: what an object without "type" is read as: each union's first member
DEFAULT_TYPES = frozenset({"disk", "point_finger", "penalty"})


def _replaces(old: Any, value: Any) -> bool:
    """Whether an override's object replaces the object it lands on instead of merging
    into it: an empty object (``"solver.ipopt": {}`` clears the options), or one of another
    ``kind`` or ``type`` (a waypoint reference in place of a polynomial one)."""
    if not value:
        return True
    if "type" in value and "type" not in old:  # old is its union's default member
        tag = value["type"]  # any JSON value: a list or an object is no type (and unhashable)
        return isinstance(tag, str) and tag in UNION_TAGS["type"] and tag not in DEFAULT_TYPES
    return any(tag in value and tag in old and value[tag] != old[tag] for tag in ("kind", "type"))


def _dotted_key(given: str) -> str:
    """An override key as a dotted path: "objects[0].mass", as the error messages write
    paths, is "objects.0.mass"."""
    return re.sub(r"\[(\d+)\]", r".\1", given) if "[" in given else given


def _override_leaves(overrides: dict[str, Any]):  # noqa: ANN202 (a generator of pairs)
    """(the key as given, its normalised path) of each override: "objects[0].mass" and
    "objects.00.mass" are "objects.0.mass". (A nested object and a later dotted key into it
    layer, in order: {"task.terminal": {...}, "task.terminal.y": 0.04} adjusts one field.)"""
    for given in overrides:
        if not isinstance(given, str):
            continue
        parts = _dotted_key(given).split(".")
        yield given, ".".join(str(int(p)) if p.isascii() and p.isdigit() else p for p in parts)


def _is_unicode(text: str) -> bool:
    try:
        text.encode()
    except UnicodeEncodeError:
        return False
    return True


def merge_overrides(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Deep-merge ``overrides`` into a copy of ``base``: objects merge, except an empty
    one or one of another ``kind`` or ``type`` (``_replaces``), and everything else
    replaces; a ``kind`` or ``type`` of another value given alone replaces its object too,
    keeping only its ``name``.

    Keys may be dotted paths (``"horizon.N": 40``); a number indexes a list
    (``"manipulators.0.environment_clearance": 0.01``)."""
    out = json.loads(json.dumps(base))
    same: dict[str, str] = {}
    # "objects.0.mass", "objects[0].mass", "objects.00.mass": one field (the last had won)
    for given, leaf in _override_leaves(overrides):
        if leaf in same:
            msg = (
                f"overrides {same[leaf]!r} and {given!r} both set {leaf} (one field): give it once"
            )
            raise ScenarioError([{"path": leaf, "message": msg}])
        same[leaf] = given
    for given, value in overrides.items():
        key = _dotted_key(given)
        *path, last = key.split(".")
        if not _is_unicode(key):  # JSON's "\ud800": no field's name, nor printable as one
            msg = f"override {ascii(key)}: the key holds a lone UTF-16 surrogate"
            raise ScenarioError([{"path": ascii(key)[1:-1], "message": msg}])
        if "" in (*path, last):  # "" or "a..b": no field is named so
            msg = f"override {key!r}: an empty key, or an empty part of a dotted one"
            raise ScenarioError([{"path": key or "$", "message": msg}])
        if len(path) >= MAX_OVERRIDE_DEPTH:  # no scenario field lies that deep
            where = key[:64] + ("…" if len(key) > 64 else "")
            msg = f"override {where}: {len(path) + 1} levels deep (at most {MAX_OVERRIDE_DEPTH})"
            raise ScenarioError([{"path": where, "message": msg}])
        target: Any = out
        for i, part in enumerate([*path, last][:-1]):
            k = _child_key(target, part, key)
            if isinstance(target, dict) and k not in target and ([*path, last][i + 1]).isdigit():
                where = ".".join(path[: i + 1])
                msg = (
                    f"override {key}: {where} is not set, so it has no element "
                    f"{[*path, last][i + 1]}: give {where} whole (a list)"
                )
                raise ScenarioError([{"path": key, "message": msg}])
            target = target.setdefault(k, {}) if isinstance(target, dict) else target[k]
        k = _child_key(target, last, key)
        if (
            isinstance(target, dict)
            and k in UNION_TAGS
            and isinstance(value, str)
            and value in UNION_TAGS[k]  # a union's member: not a typo, nor Relaxation.kind
            and _replaces(target, {k: value})
        ):
            # another type set on its own replaces its object as a whole object of that type
            # would (its name kept): "contact_model.type" had kept the penalty model's fields,
            # seven "Extra inputs are not permitted"
            kept = {n: target[n] for n in ("name",) if n in target}
            target.clear()
            target.update(kept)
        old = target.get(k) if isinstance(target, dict) else target[k]
        target[k] = (
            merge_overrides(old, value)
            if isinstance(value, dict) and isinstance(old, dict) and not _replaces(old, value)
            else copy.deepcopy(value)  # a later key may write into it: not the caller's
        )
    return out


def scenario_json_schema() -> dict[str, Any]:
    return Scenario.model_json_schema()

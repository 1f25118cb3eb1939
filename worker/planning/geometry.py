"""Gap functions and contact kinematics in the plane, written for CasADi SX symbols.

Conventions (all pairs): ``n`` is the unit contact normal pointing *into the object* (the
direction of the normal force acting on the object), ``t = perp(n) = (-n_y, n_x)`` the
tangent. ``gap_normal`` is positive when apart and negative when penetrating (paper g_N).
``sliding_velocity`` is the time derivative of the tangential gap, ġ_T: the velocity of the
other body's contact point relative to the object's material point, projected on ``t``.

Capsules (half-length l, radius r) have their axis along the body's y axis,
a(θ) = (−sin θ, cos θ), end caps at c ∓ l a: a capsule against a point (a fingertip) is the
point's distance to the axis segment minus r; against a fixed edge it is two contact points,
one per end cap (each a disk of radius r). A parallel gripper q = (x, y, ψ, w) has its
fingertips at (x, y) ∓ w (cos ψ, sin ψ).

The numpy reference used by the independent checks lives in ``worker.planning.reference``;
it shares no code with this module.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

# Smoothing length (m) of the clamp that keeps the closest point on a segment.
SEGMENT_SMOOTHING = 1e-3
# Length (m, along the axis) over which a capsule's flat side blends into its end caps for
# the point-capsule gap (``closest_point_on_axis``); the numpy reference uses the same value.
CAPSULE_BLEND = 1e-3
# Regularisation (m) of the Euclidean norm, so that its derivative exists at 0.
NORM_EPS = 1e-9


def perp(v: ca.SX) -> ca.SX:
    """Rotate a planar vector by +90 degrees."""
    return ca.vertcat(-v[1], v[0])


def cross2(a: ca.SX, b: ca.SX) -> ca.SX:
    """z-component of a x b for planar vectors."""
    return a[0] * b[1] - a[1] * b[0]


def smooth_norm(v: ca.SX) -> ca.SX:
    return ca.sqrt(ca.dot(v, v) + NORM_EPS**2)


def soft_ramp(s: ca.SX, delta: float) -> ca.SX:
    """C1 ramp max(0, s): exact for |s| >= delta, the quadratic (s + delta)^2 / (4 delta)
    in between (value and slope continuous at both joins)."""
    return ca.if_else(s <= -delta, 0.0, ca.if_else(s >= delta, s, (s + delta) ** 2 / (4 * delta)))


def soft_ramp_c2(s: ca.SX, delta: float) -> ca.SX:
    """C2 ramp max(0, s): exact for |s| >= delta, 2 delta (u^3 - u^4 / 2) with
    u = (s + delta) / (2 delta) in between (its slope is the smoothstep 3u^2 - 2u^3: value,
    slope and curvature continuous at both joins)."""
    u = (s + delta) / (2 * delta)
    return ca.if_else(s <= -delta, 0.0, ca.if_else(s >= delta, s, 2 * delta * (u**3 - u**4 / 2)))


def _shifted_ramp(s: ca.SX, delta: float, ramp, step) -> ca.SX:
    """max(0, s) blended on 0 < s < 2 delta only: ramp(s - delta) + step(s / (2 delta), delta),
    exactly 0 for s <= 0 and exactly s for s >= 2 delta (``step(u, delta)`` rises from 0 to
    delta with flat ends, as smooth as ``ramp``)."""
    u = s / (2 * delta)
    blend = ramp(s - delta, delta) + step(u, delta)
    return ca.if_else(s <= 0, 0.0, ca.if_else(s >= 2 * delta, s, blend))


def inner_ramp(s: ca.SX, delta: float) -> ca.SX:
    """C1 ramp max(0, s) blended on the inside only: soft_ramp and the smoothstep."""
    return _shifted_ramp(s, delta, soft_ramp, lambda u, d: d * u * u * (3 - 2 * u))


def inner_ramp_c2(s: ca.SX, delta: float) -> ca.SX:
    """C2 ``inner_ramp``: soft_ramp_c2 and the smootherstep."""
    return _shifted_ramp(s, delta, soft_ramp_c2, lambda u, d: d * u**3 * (10 - 15 * u + 6 * u * u))


def inner_clamp01(s: ca.SX, delta: float, ramp=inner_ramp) -> ca.SX:
    """Clamp of s to [0, 1], exact on [2 delta, 1 - 2 delta] and outside [0, 1], blended
    (``inner_ramp``: C1, ``inner_ramp_c2``: C2) only inside the interval. A point beyond
    an end gets exactly the end: where a body touches an edge's end point (a convex corner,
    or a capsule's cap), every description of that contact has the same gap."""
    return 1.0 - ramp(1.0 - ramp(s, delta), delta)


@dataclass
class ContactFrame:
    """Gap, normal (into the object), tangent and contact point on the object."""

    gap: ca.SX
    normal: ca.SX
    tangent: ca.SX
    point: ca.SX  # contact point on the object's surface


def disk_point_frame(center: ca.SX, radius: float, p: ca.SX) -> ContactFrame:
    """Disk (centre, radius) and a point p (a fingertip): g_N = |p - c| - r.

    The normal on the object points from the finger to the centre."""
    d = p - center
    dist = smooth_norm(d)
    n = -d / dist
    return ContactFrame(gap=dist - radius, normal=n, tangent=perp(n), point=center - radius * n)


def closest_point_on_segment(a: tuple[float, float], b: tuple[float, float], c: ca.SX) -> ca.SX:
    """Closest point to c on the segment [a, b], with a smoothed clamp.

    The projection parameter s = (c - a)·(b - a)/|b - a|^2 is clamped to [0, 1] by
    ``inner_clamp01``: exact (the foot of the perpendicular) while the projection lies more
    than 2 SEGMENT_SMOOTHING metres inside the segment, exactly the end point wherever it
    lies beyond an end (the gap is then the distance to the end point: the segment's rounded
    end), and a blend within 2 SEGMENT_SMOOTHING inside each end. The exact clamp makes the
    closest point only continuous in c; the blend makes it C1, so the normal and the Hessian
    of the gap have no jumps where a contact rounds an end. The blend lies inside the segment
    so that at a corner the two edges' gaps and the vertex's are one function: a cap resting
    on the corner P4 of task A.2 is three contacts, and with a blend about the end their gaps
    differed by 1e-5 L, which no complementarity with all three loaded can satisfy.
    """
    ax, ay = a
    bx, by = b
    ex, ey = bx - ax, by - ay
    length2 = ex * ex + ey * ey
    s = ((c[0] - ax) * ex + (c[1] - ay) * ey) / length2
    s = inner_clamp01(s, SEGMENT_SMOOTHING / length2**0.5)
    return ca.vertcat(ax + s * ex, ay + s * ey)


def point_segment_distance(a: tuple[float, float], b: tuple[float, float], p: ca.SX) -> ca.SX:
    """Distance from point p to the segment [a, b] (a hand's clearance from an edge)."""
    return smooth_norm(p - closest_point_on_segment(a, b, p))


def disk_segment_frame(
    center: ca.SX, radius: float, a: tuple[float, float], b: tuple[float, float]
) -> ContactFrame:
    """Disk and a fixed segment: g_N = dist(c, [a, b]) - r; normal from the segment to c."""
    q = closest_point_on_segment(a, b, center)
    d = center - q
    dist = smooth_norm(d)
    n = d / dist
    return ContactFrame(gap=dist - radius, normal=n, tangent=perp(n), point=center - radius * n)


def material_velocity(center_vel: ca.SX, omega: ca.SX, r: ca.SX) -> ca.SX:
    """Velocity of the object's material point at offset r from its centre: v + ω × r."""
    return center_vel + omega * perp(r)


def sliding_velocity(
    frame: ContactFrame, v_other: ca.SX, obj_vel: ca.SX, obj_omega: ca.SX, obj_center: ca.SX
) -> ca.SX:
    """ġ_T = t · (v_other − (v_o + ω × (p − c))): tangential slip at the contact point."""
    v_obj = material_velocity(obj_vel, obj_omega, frame.point - obj_center)
    return ca.dot(frame.tangent, v_other - v_obj)


def wrench_on_object(frame: ContactFrame, obj_center: ca.SX, f_n: ca.SX, f_t: ca.SX) -> ca.SX:
    """(F_x, F_y, τ) on the object from normal force f_N along n and tangential f_T along t."""
    force = f_n * frame.normal + f_t * frame.tangent
    torque = cross2(frame.point - obj_center, force)
    return ca.vertcat(force, torque)


# ----------------------------------------------------------------------------- capsule


def capsule_axis(theta: ca.SX) -> ca.SX:
    """Unit axis of a capsule at orientation theta: the body's y axis (-sin θ, cos θ)."""
    return ca.vertcat(-ca.sin(theta), ca.cos(theta))


def capsule_cap_center(center: ca.SX, theta: ca.SX, half_length: float, j: int) -> ca.SX:
    """Centre of end cap j (0: c − l a, 1: c + l a)."""
    return center + (2 * j - 1) * half_length * capsule_axis(theta)


def closest_point_on_axis(p0: ca.SX, p1: ca.SX, c: ca.SX, length: float) -> ca.SX:
    """Closest point to c on the moving axis segment [p0, p1] of length ``length``, with the
    projection parameter clamped by a C2 ``inner_clamp01`` over CAPSULE_BLEND metres.

    With the exact clamp the point-capsule gap is C1 only: its Hessian jumps by 1/r where
    the closest point passes from the flat side to a cap (boundary curvature 0 to 1/r), and a
    fingertip pinching the capsule likes to rest right there. On task A.2 IPOPT then stalls
    at its acceptable level, the Hessian regularised every iteration. With the C2 clamp the
    gap is C2 (the curvature ramps from 0 to 1/r over the blend). The blend lies on the flat
    side, within 2 CAPSULE_BLEND of a junction, and moves the closest point by at most
    0.4 CAPSULE_BLEND along the axis: near the surface the normal turns by less than
    0.4 CAPSULE_BLEND / r and the gap grows by about (0.4 CAPSULE_BLEND)^2 / (2 r) (2.7e-6 m
    for the A.2 capsule); it is exact elsewhere, and exact on the caps, so a point touching a
    cap has the gap the cap's disk has against that point (one contact, one gap). The numpy
    reference blends the same way, so the independent checks see this model."""
    e = p1 - p0
    s = ca.dot(c - p0, e) / ca.dot(e, e)
    return p0 + inner_clamp01(s, CAPSULE_BLEND / length, inner_ramp_c2) * e


def capsule_point_frame(
    center: ca.SX, theta: ca.SX, half_length: float, radius: float, p: ca.SX
) -> ContactFrame:
    """Capsule and a point p (a fingertip): g_N = dist(p, axis) − r, the normal from the
    point to its closest axis point (into the object)."""
    q0 = capsule_cap_center(center, theta, half_length, 0)
    q1 = capsule_cap_center(center, theta, half_length, 1)
    q = closest_point_on_axis(q0, q1, p, 2 * half_length)
    d = p - q
    dist = smooth_norm(d)
    n = -d / dist
    return ContactFrame(gap=dist - radius, normal=n, tangent=perp(n), point=q - radius * n)


def capsule_cap_segment_frame(
    center: ca.SX,
    theta: ca.SX,
    half_length: float,
    radius: float,
    j: int,
    a: tuple[float, float],
    b: tuple[float, float],
) -> ContactFrame:
    """End cap j of a capsule and a fixed segment: the cap is a disk of radius r at the end of
    the axis. Torques and slip use the contact point relative to the capsule's *centre*."""
    return disk_segment_frame(capsule_cap_center(center, theta, half_length, j), radius, a, b)


# ----------------------------------------------------------------------------- gripper


def gripper_fingertip(q: ca.SX, j: int) -> ca.SX:
    """Fingertip j of a parallel gripper q = (x, y, ψ, w): (x, y) ∓ w (cos ψ, sin ψ)."""
    e = ca.vertcat(ca.cos(q[2]), ca.sin(q[2]))
    return q[:2] + (2 * j - 1) * q[3] * e


def gripper_fingertip_velocity(q: ca.SX, v: ca.SX, j: int) -> ca.SX:
    """Time derivative of ``gripper_fingertip``: (ẋ, ẏ) ∓ (ẇ e + w ψ̇ perp(e))."""
    e = ca.vertcat(ca.cos(q[2]), ca.sin(q[2]))
    return v[:2] + (2 * j - 1) * (v[3] * e + q[3] * v[2] * perp(e))

"""Numpy reference of the contact geometry and the penalty model's laws.

Independent of ``geometry.py`` (which builds CasADi graphs with a smoothed clamp): exact
Euclidean formulas, used by the independent checks and by the unit tests as ground truth.
Two exceptions are part of the model, not of its numerics, and are written here again in
numpy: a capsule's flat side blends into its caps over CAPSULE_BLEND metres for the
point-capsule gap (see ``geometry.closest_point_on_axis``), and a contact's closest point
on an edge rounds the edge's ends over 2 SEGMENT_SMOOTHING metres inside the edge (``blend`` of
``closest_on_segment``, see ``geometry.closest_point_on_segment``): the direction the model
gives a contact's impulse there, which the checks of (8b) need; exact distances (the
penetration checks) use the exact clamp.
Same conventions: normal into the object, tangent = perp(normal), gap < 0 penetrating.
"""

from __future__ import annotations

import numpy as np

from worker.planning import libm

# Side-to-cap blend length (m) of the point-capsule gap; equal to geometry.CAPSULE_BLEND.
CAPSULE_BLEND = 1e-3
# Rounding (m) of an edge's ends for a contact's closest point; geometry.SEGMENT_SMOOTHING.
SEGMENT_SMOOTHING = 1e-3


def perp(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def disk_point(center: np.ndarray, radius: float, p: np.ndarray):
    """Gap, normal, contact point for disk vs point (arrays of shape (..., 2))."""
    d = np.asarray(p, float) - np.asarray(center, float)
    dist = np.linalg.norm(d, axis=-1)
    n = -d / dist[..., None]
    return dist - radius, n, np.asarray(center) - radius * n


def closest_on_segment(a, b, c: np.ndarray, blend: float = 0.0) -> np.ndarray:
    """Closest point to c on the fixed segment [a, b]: exact, or (``blend`` metres) with
    the model's C1 rounding of the ends (``geometry.inner_clamp01`` with its C1
    ramp)."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    e = b - a
    # a sum, not a matrix product: a point alone and the same point in an array of them
    # (BLAS gemv) would round differently
    s = np.sum((np.asarray(c, float) - a) * e, axis=-1) / (e @ e)
    if blend == 0:
        s = np.clip(s, 0.0, 1.0)
    else:
        delta = blend / np.sqrt(e @ e)
        s = _clamp01(s, delta, _inner_ramp_c1)
    return a + s[..., None] * e


def _ramp_c1(s: np.ndarray, delta: float) -> np.ndarray:
    """max(0, s), on |s| < delta the quadratic (s + delta)^2 / (4 delta)."""
    return np.where(s <= -delta, 0.0, np.where(s >= delta, s, (s + delta) ** 2 / (4 * delta)))


def _shifted(s: np.ndarray, delta: float, ramp, step) -> np.ndarray:
    """max(0, s), on 0 < s < 2 delta the blend ramp(s - delta) + step(s / (2 delta), delta):
    exact for s <= 0, so a point beyond an end gets the end (``geometry._shifted_ramp``)."""
    s = np.asarray(s, float)
    u = s / (2 * delta)
    blend = ramp(s - delta, delta) + step(u, delta)
    return np.where(s <= 0, 0.0, np.where(s >= 2 * delta, s, blend))


def _inner_ramp_c1(s: np.ndarray, delta: float) -> np.ndarray:
    """C1: _ramp_c1 and the smoothstep 3u^2 - 2u^3."""
    return _shifted(s, delta, _ramp_c1, lambda u, d: d * u * u * (3 - 2 * u))


def _clamp01(s: np.ndarray, delta: float, ramp) -> np.ndarray:
    """Clamp of s to [0, 1] from a ramp max(0, s): 1 - ramp(1 - ramp(s))."""
    return 1.0 - ramp(1.0 - ramp(np.asarray(s, float), delta), delta)


def disk_segment(center: np.ndarray, radius: float, a, b, blend: float = 0.0):
    """Gap, normal (into the disk), contact point for a disk and a fixed segment."""
    q = closest_on_segment(a, b, center, blend)
    d = np.asarray(center, float) - q
    dist = np.linalg.norm(d, axis=-1)
    n = d / np.maximum(dist, 1e-300)[..., None]  # a centre on the segment: no normal (0, 0)
    return dist - radius, n, np.asarray(center) - radius * n


def slip(normal, point, v_other, center, v_center, omega):
    """ġ_T = t · (v_other − v_o − ω × (p − c))."""
    t = perp(normal)
    r = np.asarray(point) - np.asarray(center)
    v_obj = np.asarray(v_center) + np.asarray(omega)[..., None] * perp(r)
    return np.sum(t * (np.asarray(v_other) - v_obj), axis=-1)


def spring_force(gap, f_N0: float, f_hat: float, g_hat: float):
    """Eq. (2): f_N = f_N0 (f_hat / f_N0)^(g_N / g_hat)."""
    return f_N0 * libm.power(f_hat / f_N0, np.asarray(gap) / g_hat)


def funnel_bound(gap, c1: float, c2: float, c3: float):
    """Eq. (5): upper sliding-velocity bound exp(c1 (g_N + c2)) + c3."""
    return libm.exp(np.minimum(c1 * (np.asarray(gap) + c2), 700.0)) + c3


# ----------------------------------------------------------------------------- capsule
# Axis along the body's y axis: a(θ) = (−sin θ, cos θ); caps at c ∓ l a.


def capsule_ends(center, theta, half_length: float) -> tuple[np.ndarray, np.ndarray]:
    center = np.asarray(center, float)
    th = np.asarray(theta, float)
    axis = np.stack([-np.sin(th), np.cos(th)], axis=-1)
    return center - half_length * axis, center + half_length * axis


def _ramp(s: np.ndarray, delta: float) -> np.ndarray:
    """max(0, s), on |s| < delta the C2 blend 2 delta (u^3 - u^4 / 2), u = (s + delta)/(2 delta)."""
    u = (s + delta) / (2 * delta)
    blend = 2 * delta * (libm.power(u, 3) - libm.power(u, 4) / 2)
    return np.where(s <= -delta, 0.0, np.where(s >= delta, s, blend))


def _inner_ramp(s: np.ndarray, delta: float) -> np.ndarray:
    """C2: _ramp and the smootherstep 6u^5 - 15u^4 + 10u^3."""
    return _shifted(s, delta, _ramp, lambda u, d: d * libm.power(u, 3) * (10 - 15 * u + 6 * u * u))


def blended_clamp01(s: np.ndarray, delta: float) -> np.ndarray:
    """Clamp to [0, 1], exact outside [0, 1] and on [2 delta, 1 - 2 delta], C2 within."""
    return _clamp01(s, delta, _inner_ramp)


def closest_on_moving_segment(
    p0: np.ndarray, p1: np.ndarray, c: np.ndarray, blend: float = 0.0
) -> np.ndarray:
    """Closest point to c on the segment [p0, p1] (arrays (..., 2)): exact, or with the
    projection clamped by ``blended_clamp01`` over ``blend`` metres (the capsule axis)."""
    e = p1 - p0
    e2 = np.sum(e * e, axis=-1)
    s = np.sum((c - p0) * e, axis=-1) / np.maximum(e2, 1e-300)  # p0 = p1: s = 0
    s = np.clip(s, 0.0, 1.0) if blend == 0 else blended_clamp01(s, blend / np.sqrt(e2))
    return p0 + s[..., None] * e


def capsule_point(center, theta, half_length: float, radius: float, p):
    """Gap, normal (into the capsule), contact point for a capsule and a point."""
    p0, p1 = capsule_ends(center, theta, half_length)
    p = np.asarray(p, float)
    q = closest_on_moving_segment(p0, p1, p, CAPSULE_BLEND)
    d = p - q
    dist = np.linalg.norm(d, axis=-1)
    n = -d / dist[..., None]
    return dist - radius, n, q - radius * n


def capsule_point_distance(center, theta, half_length: float, p) -> np.ndarray:
    """Exact distance of point(s) p to the capsule's axis segment (the gap plus r)."""
    p0, p1 = capsule_ends(center, theta, half_length)
    p = np.asarray(p, float)
    return np.linalg.norm(p - closest_on_moving_segment(p0, p1, p), axis=-1)


def capsule_cap_segment(
    center, theta, half_length: float, radius: float, j: int, a, b, blend: float = 0.0
):
    """Gap, normal, contact point of end cap j (0: c − l a, 1: c + l a) and a segment."""
    ends = capsule_ends(center, theta, half_length)
    return disk_segment(ends[j], radius, a, b, blend)


def capsule_segment_gap(center, theta, half_length: float, radius: float, a, b) -> np.ndarray:
    """Exact distance between a capsule and a segment (>= 0 apart, < 0 overlapping): the
    distance between the axis and the segment minus r (crossing segments: −r)."""
    p0, p1 = capsule_ends(center, theta, half_length)
    return segment_distance(p0, p1, a, b) - radius


def segment_distance(p0, p1, a, b) -> np.ndarray:
    """Exact distance between the segments [p0, p1] (arrays (..., 2)) and [a, b]: 0 where
    they cross. Two planar segments that do not cross are closest at an end point of one of
    them."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    a = np.broadcast_to(np.asarray(a, float), p0.shape)
    b = np.broadcast_to(np.asarray(b, float), p0.shape)

    def dist(c, s0, s1):
        return np.linalg.norm(c - closest_on_moving_segment(s0, s1, c), axis=-1)

    d = np.minimum.reduce([dist(p0, a, b), dist(p1, a, b), dist(a, p0, p1), dist(b, p0, p1)])

    def orient(u, v, w):
        return np.sign(
            (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1])
            - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0])
        )

    cross = (orient(p0, p1, a) * orient(p0, p1, b) < 0) & (orient(a, b, p0) * orient(a, b, p1) < 0)
    return np.where(cross, 0.0, d)


# ----------------------------------------------------------------------------- gripper


def gripper_fingertip(q, j: int) -> np.ndarray:
    """Fingertip j of q = (x, y, ψ, w) (arrays (..., 4)): (x, y) ∓ w (cos ψ, sin ψ)."""
    q = np.asarray(q, float)
    e = np.stack([np.cos(q[..., 2]), np.sin(q[..., 2])], axis=-1)
    return q[..., :2] + (2 * j - 1) * q[..., 3:4] * e

"""Numpy reference of the contact geometry and the penalty model's laws.

Independent of ``geometry.py`` (which builds CasADi graphs with a smoothed clamp): exact
Euclidean formulas, used by the independent checks and by the unit tests as ground truth.
Same conventions: normal into the object, tangent = perp(normal), gap < 0 penetrating.
"""

from __future__ import annotations

import numpy as np


def perp(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def disk_point(center: np.ndarray, radius: float, p: np.ndarray):
    """Gap, normal, contact point for disk vs point (arrays of shape (..., 2))."""
    d = np.asarray(p, float) - np.asarray(center, float)
    dist = np.linalg.norm(d, axis=-1)
    n = -d / dist[..., None]
    return dist - radius, n, np.asarray(center) - radius * n


def closest_on_segment(a, b, c: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    e = b - a
    s = np.clip(((np.asarray(c, float) - a) @ e) / (e @ e), 0.0, 1.0)
    return a + s[..., None] * e


def disk_segment(center: np.ndarray, radius: float, a, b):
    q = closest_on_segment(a, b, center)
    d = np.asarray(center, float) - q
    dist = np.linalg.norm(d, axis=-1)
    n = d / dist[..., None]
    return dist - radius, n, np.asarray(center) - radius * n


def slip(normal, point, v_other, center, v_center, omega):
    """ġ_T = t · (v_other − v_o − ω × (p − c))."""
    t = perp(normal)
    r = np.asarray(point) - np.asarray(center)
    v_obj = np.asarray(v_center) + np.asarray(omega)[..., None] * perp(r)
    return np.sum(t * (np.asarray(v_other) - v_obj), axis=-1)


def spring_force(gap, f_N0: float, f_hat: float, g_hat: float):
    """Eq. (2): f_N = f_N0 (f_hat / f_N0)^(g_N / g_hat)."""
    return f_N0 * (f_hat / f_N0) ** (np.asarray(gap) / g_hat)


def funnel_bound(gap, c1: float, c2: float, c3: float):
    """Eq. (5): upper sliding-velocity bound exp(c1 (g_N + c2)) + c3."""
    return np.exp(np.minimum(c1 * (np.asarray(gap) + c2), 700.0)) + c3

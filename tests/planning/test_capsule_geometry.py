"""Capsule and gripper geometry: CasADi graphs against the numpy reference and against central
finite differences; the exact capsule-segment distance against brute force."""

import casadi as ca
import numpy as np
import pytest

from worker.planning import geometry as geo
from worker.planning import reference as ref

RNG = np.random.default_rng(11)
L_HALF, R = 0.06, 0.03
FLOOR = ((-0.5, 0.0), (0.5, 0.0))


def _capsule_point_fn():
    c, th, p = ca.SX.sym("c", 2), ca.SX.sym("th"), ca.SX.sym("p", 2)
    fr = geo.capsule_point_frame(c, th, L_HALF, R, p)
    return ca.Function("cp", [c, th, p], [fr.gap, fr.normal, fr.point])


def _cap_segment_fn(j):
    c, th = ca.SX.sym("c", 2), ca.SX.sym("th")
    fr = geo.capsule_cap_segment_frame(c, th, L_HALF, R, j, *FLOOR)
    return ca.Function("cs", [c, th], [fr.gap, fr.normal, fr.point])


def test_capsule_axis_convention():
    # theta = pi/2 lies horizontally: cap 0 at +x (c - l a, a = (-1, 0)), cap 1 at -x
    p0, p1 = ref.capsule_ends(np.zeros(2), np.pi / 2, L_HALF)
    np.testing.assert_allclose(p0, [L_HALF, 0.0], atol=1e-15)
    np.testing.assert_allclose(p1, [-L_HALF, 0.0], atol=1e-15)


def test_capsule_point_matches_reference_everywhere_also_at_the_cap_joins():
    f = _capsule_point_fn()
    checked = 0
    for i in range(200):
        c, th, p = RNG.uniform(-0.2, 0.2, 2), RNG.uniform(-np.pi, np.pi), RNG.uniform(-0.3, 0.3, 2)
        if i % 4 == 0:  # a point right at a side/cap junction (s within 1e-4 of an end)
            p0, p1 = ref.capsule_ends(c, th, L_HALF)
            nrm = np.array([-(p1 - p0)[1], (p1 - p0)[0]]) / (2 * L_HALF)
            p = p1 + RNG.uniform(-1e-4, 1e-4) * (p1 - p0) + 0.035 * nrm
        gap, n, pt = (np.array(v).ravel() for v in f(c, th, p))
        rg, rn, rp = ref.capsule_point(c, th, L_HALF, R, p)
        assert gap[0] == pytest.approx(rg, abs=1e-12)
        np.testing.assert_allclose(n, rn, atol=1e-12)
        np.testing.assert_allclose(pt, rp, atol=1e-12)
        checked += 1
    assert checked == 200


def _exact_capsule_point_gap(c, th, p):
    """Distance to the axis segment with the exact clamp, minus r (no blend)."""
    p0, p1 = ref.capsule_ends(c, th, L_HALF)
    return np.linalg.norm(p - ref.closest_on_moving_segment(p0, p1, p)) - R


def test_capsule_blend_is_the_same_in_both_modules():
    assert geo.CAPSULE_BLEND == ref.CAPSULE_BLEND


def test_capsule_point_blend_is_local_and_small():
    """Exact on the caps and on the flat side beyond 2 CAPSULE_BLEND of a junction; within,
    near the surface, the gap is off the exact capsule by < (0.4 delta)^2 / (2 r) and the
    normal by < 0.4 delta / r."""
    delta = ref.CAPSULE_BLEND
    c, th = np.array([0.01, 0.02]), 0.7
    p0, p1 = ref.capsule_ends(c, th, L_HALF)
    axis = (p1 - p0) / (2 * L_HALF)
    nrm = np.array([-axis[1], axis[0]])
    worst_gap = worst_angle = 0.0
    for along in np.linspace(-L_HALF - 0.02, L_HALF + 0.02, 801):
        for side in (R, R + 0.004, -R):
            p = c + along * axis + side * nrm
            gap, n, _ = ref.capsule_point(c, th, L_HALF, R, p)
            exact = _exact_capsule_point_gap(c, th, p)
            if abs(along) >= L_HALF or abs(along) < L_HALF - 2 * delta:
                assert gap == pytest.approx(exact, abs=1e-15)
            worst_gap = max(worst_gap, abs(gap - exact))
            foot = ref.closest_on_moving_segment(p0, p1, p)
            n_exact = (foot - p) / np.linalg.norm(foot - p)
            worst_angle = max(worst_angle, float(np.arccos(np.clip(n @ n_exact, -1, 1))))
    assert 0 < worst_gap < (0.4 * delta) ** 2 / (2 * R)
    assert 0 < worst_angle < 0.4 * delta / R


def test_point_on_a_cap_has_the_caps_disk_gap():
    """A point whose foot lies at or beyond a cap's centre (the cap's half-plane, e.g. a
    corner of the environment touching the cap) has the gap of the cap's disk against it,
    to round-off: the vertex contact and the cap's edge contacts are one function there."""
    c, th = np.array([0.17, 0.09]), np.pi / 2  # axis along -x; cap 1 centred at x = 0.11
    for j in (0, 1):
        cap = ref.capsule_ends(c, th, L_HALF)[j]
        out = cap - c
        out /= np.linalg.norm(out)
        side = np.array([-out[1], out[0]])
        for ang in np.linspace(-np.pi / 2, np.pi / 2, 13):  # the foot exactly at the cap: ±pi/2
            p = cap + (R + 1e-4) * (np.cos(ang) * out + np.sin(ang) * side)
            gap, _, _ = ref.capsule_point(c, th, L_HALF, R, p)
            assert gap == pytest.approx(np.linalg.norm(p - cap) - R, abs=1e-15)
            f = _capsule_point_fn()
            assert float(f(c, th, p)[0]) == pytest.approx(np.linalg.norm(p - cap) - R, abs=1e-15)


def test_capsule_point_gap_is_twice_differentiable_across_the_cap_junction():
    """The Hessian of the point-capsule gap changes continuously along a path through the
    side/cap junction (the exact clamp makes it jump by 1/r there)."""
    c, th, p = ca.SX.sym("c", 2), ca.SX.sym("th"), ca.SX.sym("p", 2)
    z = ca.vertcat(c, th, p)
    gap = geo.capsule_point_frame(c, th, L_HALF, R, p).gap
    hess = ca.Function("H", [z], [ca.hessian(gap, z)[0]])
    # capsule lying at the origin (theta = pi/2: cap 0 at +x); a point at height r moving
    # along x through the junction at x = l
    xs = np.linspace(L_HALF - 3e-3, L_HALF + 3e-3, 3001)
    H = np.array([np.array(hess([0, 0, np.pi / 2, x, R])).ravel() for x in xs])
    step = np.abs(np.diff(H, axis=0)).max()
    assert step < 0.05 * (1 / R)  # steps of 2e-6 m: no jump
    assert H[0, -1] == pytest.approx(0.0, abs=1e-9)  # on the flat side: no curvature in p_y
    assert np.abs(H[-1]).max() > 0.5 / R  # on the cap: curvature ~ 1/r


def test_capsule_point_side_and_cap_values():
    f = _capsule_point_fn()
    # capsule lying at the origin: a point 0.05 above the middle is 0.02 from its side,
    # a point 0.05 beyond its +x end is 0.05 - r from cap 0
    assert float(f([0, 0], np.pi / 2, [0.0, 0.05])[0]) == pytest.approx(0.02, abs=1e-12)
    gap = float(f([0, 0], np.pi / 2, [L_HALF + 0.05, 0.0])[0])
    assert gap == pytest.approx(0.05 - R, abs=1e-12)


@pytest.mark.parametrize("j", [0, 1])
def test_cap_segment_matches_reference(j):
    f = _cap_segment_fn(j)
    for _ in range(50):
        c = np.array([RNG.uniform(-0.3, 0.3), RNG.uniform(0.0, 0.2)])
        th = RNG.uniform(-np.pi, np.pi)
        gap, n, pt = (np.array(v).ravel() for v in f(c, th))
        rg, rn, rp = ref.capsule_cap_segment(c, th, L_HALF, R, j, *FLOOR)
        assert gap[0] == pytest.approx(rg, abs=1e-12)
        np.testing.assert_allclose(n, rn, atol=1e-12)
        np.testing.assert_allclose(pt, rp, atol=1e-12)


def test_lying_capsule_touches_with_both_caps():
    c, th = np.array([0.0, R]), np.pi / 2
    for j in (0, 1):
        gap, n, p = ref.capsule_cap_segment(c, th, L_HALF, R, j, *FLOOR)
        assert gap == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(n, [0, 1], atol=1e-12)
    assert ref.capsule_segment_gap(c, th, L_HALF, R, *FLOOR) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("which", ["point", "cap0", "cap1"])
def test_capsule_gap_gradients_match_finite_differences(which):
    z = ca.SX.sym("z", 5)  # (cx, cy, theta, px, py)
    if which == "point":
        gap = geo.capsule_point_frame(z[:2], z[2], L_HALF, R, z[3:]).gap
    else:
        j = int(which[-1])
        gap = geo.capsule_cap_segment_frame(z[:2], z[2], L_HALF, R, j, *FLOOR).gap + 0 * z[3]
    fg = ca.Function("g", [z], [gap, ca.gradient(gap, z)])
    for _ in range(20):
        z0 = np.concatenate([RNG.uniform(-0.1, 0.1, 2) + [0, 0.15], [RNG.uniform(-3, 3)]])
        z0 = np.concatenate([z0, RNG.uniform(-0.2, 0.2, 2)])
        grad = np.array(fg(z0)[1]).ravel()
        d = 1e-6
        fd = np.array(
            [(float(fg(z0 + d * e)[0]) - float(fg(z0 - d * e)[0])) / (2 * d) for e in np.eye(5)]
        )
        np.testing.assert_allclose(grad, fd, atol=1e-6)


def test_capsule_segment_gap_against_brute_force():
    """The exact distance (end points of either segment) against dense sampling."""
    a, b = np.array([0.2, 0.0]), np.array([0.2, 0.15])  # the wall P3P4 of task A.2
    s = np.linspace(0, 1, 401)
    for _ in range(40):
        c, th = RNG.uniform(-0.1, 0.4, 2), RNG.uniform(-np.pi, np.pi)
        p0, p1 = ref.capsule_ends(c, th, L_HALF)
        axis = p0[None] + s[:, None] * (p1 - p0)[None]
        wall = a[None] + s[:, None] * (b - a)[None]
        brute = np.min(np.linalg.norm(axis[:, None] - wall[None], axis=-1)) - R
        exact = float(ref.capsule_segment_gap(c, th, L_HALF, R, a, b))
        assert exact == pytest.approx(brute, abs=4e-4)
        assert exact <= brute + 1e-12


def test_gripper_fingertips_and_velocity():
    q, v = ca.SX.sym("q", 4), ca.SX.sym("v", 4)
    for j in (0, 1):
        tip = geo.gripper_fingertip(q, j)
        vel = geo.gripper_fingertip_velocity(q, v, j)
        f = ca.Function("t", [q, v], [tip, vel, ca.jtimes(tip, q, v)])
        q0, v0 = RNG.uniform(-1, 1, 4), RNG.uniform(-1, 1, 4)
        tip0, vel0, chain = (np.array(x).ravel() for x in f(q0, v0))
        np.testing.assert_allclose(tip0, ref.gripper_fingertip(q0, j), atol=1e-14)
        np.testing.assert_allclose(vel0, chain, atol=1e-14)  # d tip/dt = J(q) v
    # symmetric jaws: the tips are 2 w apart, mirrored about (x, y)
    q0 = np.array([0.1, 0.2, 0.3, 0.05])
    t0, t1 = ref.gripper_fingertip(q0, 0), ref.gripper_fingertip(q0, 1)
    assert np.linalg.norm(t1 - t0) == pytest.approx(0.1)
    np.testing.assert_allclose(0.5 * (t0 + t1), q0[:2])


def test_a_corner_under_the_flat_side_is_seen_by_the_vertex_contact_only():
    """A capsule lying across the step corner P4 of task A.2: neither end cap is near the
    step's edges, so the cap contacts report a clear gap while the corner pokes into the
    flat side; the contact O-P4 (point P4 against the capsule) gives the exact distance."""
    from worker.planning.library import load_scenario
    from worker.planning.system import System

    sc = load_scenario("capsule_gripper", {"horizon.N": 4})
    system = System.of(sc)
    obj = system.body("O")
    corner = np.array(sc.environment.vertices()["P4"])
    x = ca.SX.sym("x", system.nx)
    frames = {c.name: c.frame(x) for c in system.contacts}
    gaps = ca.Function("g", [x], [ca.vertcat(*[f.gap for f in frames.values()])])
    names = list(frames)
    e34, e45 = (e for e in sc.edges() if e.name in ("P3P4", "P4P5"))
    for depth in (0.01, -0.005, -0.02):  # gap of the flat side to the corner
        # axis at 45 degrees through a point at distance R + depth from P4, above-left of it
        normal = np.array([-1.0, 1.0]) / np.sqrt(2)
        centre = corner + (R + depth) * normal
        theta = -np.pi / 4  # axis (-sin, cos) = (0.71, 0.71), perpendicular to the normal
        xv = np.zeros(system.nx)
        xv[obj.q_offset : obj.q_offset + 3] = [*centre, theta]
        g = dict(zip(names, np.array(gaps(xv)).ravel(), strict=True))
        exact = min(ref.capsule_segment_gap(centre, theta, L_HALF, R, e.a, e.b) for e in (e34, e45))
        assert g["O-P4"] == pytest.approx(depth, abs=1e-9)
        assert float(exact) == pytest.approx(depth, abs=1e-9)
        for e in ("P3P4", "P4P5"):  # both caps stay clear of both edges
            assert min(g[f"O.0-{e}"], g[f"O.1-{e}"]) > 0.01

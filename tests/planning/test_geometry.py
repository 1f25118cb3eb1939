"""Gap functions and slip velocities: CasADi graphs against the numpy reference and
against central finite differences."""

import casadi as ca
import numpy as np
import pytest

from worker.planning import geometry as geo
from worker.planning import reference as ref

RNG = np.random.default_rng(7)
SEG = ((-0.6, 0.35), (0.0, 0.0))


def _disk_point_fn():
    c, p = ca.SX.sym("c", 2), ca.SX.sym("p", 2)
    fr = geo.disk_point_frame(c, 0.1, p)
    return ca.Function("dp", [c, p], [fr.gap, fr.normal, fr.point])


def _disk_segment_fn():
    c = ca.SX.sym("c", 2)
    fr = geo.disk_segment_frame(c, 0.1, *SEG)
    return ca.Function("ds", [c], [fr.gap, fr.normal, fr.point])


def test_disk_point_matches_reference():
    f = _disk_point_fn()
    for _ in range(50):
        c, p = RNG.uniform(-1, 1, 2), RNG.uniform(-1, 1, 2)
        gap, n, pt = (np.array(v).ravel() for v in f(c, p))
        rg, rn, rp = ref.disk_point(c, 0.1, p)
        assert gap[0] == pytest.approx(rg, abs=1e-12)
        np.testing.assert_allclose(n, rn, atol=1e-12)
        np.testing.assert_allclose(pt, rp, atol=1e-12)


def test_disk_segment_matches_reference_away_from_the_ends():
    f = _disk_segment_fn()
    a, b = np.array(SEG[0]), np.array(SEG[1])
    e = b - a
    normal = np.array([-e[1], e[0]]) / np.linalg.norm(e)
    for s in np.linspace(0.05, 0.95, 19):
        for off in (0.05, 0.099, 0.1, 0.3):
            c = a + s * e + off * normal
            gap = float(f(c)[0])
            assert gap == pytest.approx(ref.disk_segment(c, 0.1, *SEG)[0], abs=1e-12)
            assert gap == pytest.approx(off - 0.1, abs=1e-12)


def test_disk_segment_reference_rounds_the_ends_as_the_model_does():
    """Within 2 SEGMENT_SMOOTHING of an end the model's closest point is blended: the
    reference with ``blend`` reproduces gap, normal and point there (the checks of (8b) need
    the model's impulse directions); the exact reference differs."""
    assert ref.SEGMENT_SMOOTHING == geo.SEGMENT_SMOOTHING
    f = _disk_segment_fn()
    a, b = np.array(SEG[0]), np.array(SEG[1])
    e = b - a
    unit = e / np.linalg.norm(e)
    normal = np.array([-unit[1], unit[0]])
    worst_exact = 0.0
    for end, sgn in ((a, -1.0), (b, 1.0)):
        for along in np.linspace(-3e-3, 1e-3, 21):  # through the blend at either end
            c = end + sgn * along * unit + 0.1005 * normal
            gap, n, pt = (np.array(v).ravel() for v in f(c))
            rg, rn, rp = ref.disk_segment(c, 0.1, *SEG, ref.SEGMENT_SMOOTHING)
            assert gap[0] == pytest.approx(rg, abs=1e-12)
            np.testing.assert_allclose(n, rn, atol=1e-9)
            np.testing.assert_allclose(pt, rp, atol=1e-9)
            worst_exact = max(worst_exact, np.abs(n - ref.disk_segment(c, 0.1, *SEG)[1]).max())
    assert worst_exact > 1e-4


def test_disk_segment_rounded_end_is_distance_to_end_point():
    f = _disk_segment_fn()
    b = np.array(SEG[1])
    for ang in np.linspace(-1.0, 0.4, 8):  # centres beyond the end b
        c = b + 0.2 * np.array([np.cos(ang), np.sin(ang)])
        assert float(f(c)[0]) == pytest.approx(np.linalg.norm(c - b) - 0.1, abs=1e-9)


def test_disk_segment_gap_is_exact_at_and_beyond_the_ends():
    """The rounding lies inside the segment: a centre whose projection falls on an end or
    beyond it has exactly the distance to that end point (the blend about the end that
    this replaced was 1e-6 m off there, 1e-5 L on task A.2)."""
    f = _disk_segment_fn()
    a, b = np.array(SEG[0]), np.array(SEG[1])
    unit = (b - a) / np.linalg.norm(b - a)
    normal = np.array([-unit[1], unit[0]])
    for end, sgn in ((a, -1.0), (b, 1.0)):
        for along in (0.0, 1e-5, 5e-4, 1e-3, 2e-3):
            for off in (0.1, 0.1005, 0.13, -0.12):
                c = end + sgn * along * unit + off * normal
                exact = np.linalg.norm(c - end) - 0.1
                assert float(f(c)[0]) == pytest.approx(exact, abs=1e-14)
                assert ref.disk_segment(c, 0.1, *SEG, ref.SEGMENT_SMOOTHING)[0] == pytest.approx(
                    exact, abs=1e-14
                )


def test_edges_meeting_at_a_corner_give_a_disk_one_gap():
    """A.2's step: the wall P3P4 and the step top P4P5 meet at the convex corner P4. A disk
    (a capsule's cap) in the corner's region, including level with P4 against the wall, is
    touched at P4 by both edges: the two contacts have one gap, as the corner has."""
    wall, top = ((0.2, 0.0), (0.2, 0.15)), ((0.2, 0.15), (0.4, 0.15))
    corner = np.array([0.2, 0.15])
    c = ca.SX.sym("c", 2)
    gaps = ca.Function(
        "g", [c], [ca.vertcat(*(geo.disk_segment_frame(c, 0.03, *e).gap for e in (wall, top)))]
    )
    for ang in np.linspace(np.pi / 2, np.pi, 9):  # from above P4 to level with it, left of it
        for dist in (0.03 - 1e-5, 0.03, 0.0301):
            centre = corner + dist * np.array([np.cos(ang), np.sin(ang)])
            exact = np.linalg.norm(centre - corner) - 0.03
            np.testing.assert_allclose(np.array(gaps(centre)).ravel(), exact, atol=1e-14, rtol=0)


def test_disk_segment_gap_is_c1_across_the_end_blend():
    """Finite differences of the gradient stay bounded across the smoothing zone."""
    c = ca.SX.sym("c", 2)
    gap = geo.disk_segment_frame(c, 0.1, *SEG).gap
    grad = ca.Function("g", [c], [ca.gradient(gap, c)])
    a, b = np.array(SEG[0]), np.array(SEG[1])
    e = (b - a) / np.linalg.norm(b - a)
    nrm = np.array([-e[1], e[0]])
    s_vals = np.linspace(-0.01, 0.01, 401)  # along the segment, through its end b
    grads = np.array([np.array(grad(b + s * e + 0.12 * nrm)).ravel() for s in s_vals])
    jumps = np.abs(np.diff(grads, axis=0)).max()
    assert jumps < 0.05  # continuous gradient: no jump between neighbouring samples


@pytest.mark.parametrize("which", ["point", "segment"])
def test_gap_gradient_matches_finite_differences(which):
    c = ca.SX.sym("c", 2)
    p = ca.SX.sym("p", 2)
    if which == "point":
        gap = geo.disk_point_frame(c, 0.1, p).gap
    else:
        gap = geo.disk_segment_frame(c, 0.1, *SEG).gap + 0 * ca.sum1(p)
    z = ca.vertcat(c, p)
    fn = ca.Function("f", [z], [gap, ca.gradient(gap, z)])
    eps = 1e-6
    for _ in range(20):
        z0 = RNG.uniform(-0.5, 0.5, 4)
        _, gr = fn(z0)
        fd = np.array(
            [
                (float(fn(z0 + eps * np.eye(4)[i])[0]) - float(fn(z0 - eps * np.eye(4)[i])[0]))
                / (2 * eps)
                for i in range(4)
            ]
        )
        np.testing.assert_allclose(np.array(gr).ravel(), fd, atol=1e-6)


def test_slip_velocity_zero_for_rolling_and_matches_reference():
    """A disk rolling on the segment without slip has ġ_T = 0; a sliding one does not."""
    c, v, w = ca.SX.sym("c", 2), ca.SX.sym("v", 2), ca.SX.sym("w")
    fr = geo.disk_segment_frame(c, 0.1, *SEG)
    slip = ca.Function("s", [c, v, w], [geo.sliding_velocity(fr, ca.DM.zeros(2), v, w, c)])
    a, b = np.array(SEG[0]), np.array(SEG[1])
    e = (b - a) / np.linalg.norm(b - a)
    nrm = np.array([-e[1], e[0]])
    centre = a + 0.4 * (b - a) + 0.1 * nrm
    speed = 0.3
    tangent = np.array([-nrm[1], nrm[0]])
    omega = speed * (tangent @ e) / 0.1  # rolling: the contact point is at rest
    for om, expect_zero in ((omega, True), (omega + 1.0, False)):
        val = float(slip(centre, speed * e, om))
        g, n, p = ref.disk_segment(centre, 0.1, *SEG)
        assert val == pytest.approx(ref.slip(n, p, np.zeros(2), centre, speed * e, om), abs=1e-12)
        assert (abs(val) < 1e-12) == expect_zero


def test_finger_slip_matches_reference():
    c, v, w = ca.SX.sym("c", 2), ca.SX.sym("v", 2), ca.SX.sym("w")
    pf, vf = ca.SX.sym("pf", 2), ca.SX.sym("vf", 2)
    fr = geo.disk_point_frame(c, 0.1, pf)
    fn = ca.Function("s", [c, v, w, pf, vf], [geo.sliding_velocity(fr, vf, v, w, c)])
    for _ in range(20):
        cc, vv, pp, vp = (RNG.uniform(-1, 1, 2) for _ in range(4))
        ww = RNG.uniform(-3, 3)
        g, n, p = ref.disk_point(cc, 0.1, pp)
        assert float(fn(cc, vv, ww, pp, vp)) == pytest.approx(
            ref.slip(n, p, vp, cc, vv, ww), abs=1e-12
        )


def test_wrench_torque_is_minus_radius_times_tangential_force():
    c, f_n, f_t = ca.SX.sym("c", 2), ca.SX.sym("fn"), ca.SX.sym("ft")
    pf = ca.SX.sym("pf", 2)
    fr = geo.disk_point_frame(c, 0.1, pf)
    w = ca.Function("w", [c, pf, f_n, f_t], [geo.wrench_on_object(fr, c, f_n, f_t)])
    out = np.array(w([0, 0], [0.3, 0.4], 2.0, 0.5)).ravel()
    n = -np.array([0.3, 0.4]) / 0.5
    np.testing.assert_allclose(out[:2], 2.0 * n + 0.5 * np.array([-n[1], n[0]]), atol=1e-12)
    assert out[2] == pytest.approx(-0.1 * 0.5)  # r = -R n, so τ = r × f_T t = -R f_T


def test_a_disk_centred_on_a_segment_has_a_gap_and_no_normal_without_a_warning():
    """The start-height scan of a polygon step puts a centre on the vertical riser: numpy's
    'invalid value encountered in divide' was printed even under --quiet."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gap, n, _ = ref.disk_segment(np.array([[0.0, 0.02]]), 0.05, (0.0, 0.0), (0.0, 0.04))
    assert gap[0] == pytest.approx(-0.05)
    assert np.all(n == 0.0)

"""The penalty model's constitutive laws in the transcription against numpy reference."""

import casadi as ca
import numpy as np
import pytest

from worker.planning.library import load_scenario
from worker.planning.penalty import PenaltyTranscription
from worker.planning.reference import funnel_bound, spring_force
from worker.planning.system import System

P = np.array([0.1, 20.0, -0.005, 300.0, -0.02, 0.001])


@pytest.fixture(scope="module")
def tr():
    return PenaltyTranscription(System.of(load_scenario("disk_push_small")))


def test_spring_force_eq2(tr):
    g = ca.SX.sym("g")
    f = ca.Function("f", [g], [tr.spring_force(g, ca.DM(P))])
    for gap in (-0.006, -0.005, -0.002, 0.0, 0.01, 0.05):
        assert float(f(gap)) == pytest.approx(spring_force(gap, *P[:3]), rel=1e-12)
    assert float(f(P[2])) == pytest.approx(P[1])  # f(ĝ) = f̂
    assert float(f(0.0)) == pytest.approx(P[0])  # f(0) = f_N0


def test_spring_continues_linearly_beyond_the_force_limit(tr):
    g = ca.SX.sym("g")
    f = ca.Function(
        "f", [g], [tr.spring_force(g, ca.DM(P)), ca.jacobian(tr.spring_force(g, ca.DM(P)), g)]
    )
    v1, d1 = (float(x) for x in f(-0.05))
    v2, d2 = (float(x) for x in f(-0.10))
    assert d1 == pytest.approx(d2)  # linear: constant slope
    assert np.isfinite(v2) and v2 < 1e6


def test_funnel_scaled_form_equivalent_to_eq4(tr):
    s, g = ca.SX.sym("s"), ca.SX.sym("g")
    f = ca.Function("f", [s, g], [tr.funnel_scaled(s, g, ca.DM(P))])
    for gap in (-0.004, 0.0, 0.01, 0.03):
        bound = funnel_bound(gap, *P[3:])
        for slip in (0.5 * bound, 0.99 * bound, 1.01 * bound, -1.01 * bound):
            inside = bool(np.all(np.array(f(slip, gap)).ravel() <= 1.0))
            assert inside == (abs(slip) <= bound)

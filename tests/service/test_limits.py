"""service.limits: the size of a job's NLP, estimated before it is queued."""

from __future__ import annotations

import pytest

from worker.planning.library import load_scenario


@pytest.mark.parametrize(
    "name, overrides",
    [
        ("disk_push_small", {"horizon.N": 10}),
        ("disk_push_small", {"horizon.N": 20, "solver.refine_from_N": 10}),
        ("capsule_slide_small", {"horizon.N": 10}),
        ("capsule_gripper", {"horizon.N": 12, "solver.refine_from_N": None}),
        ("disk_three_fingers_sliding", {"horizon.N": 10}),
    ],
)
def test_the_variable_estimate_is_the_engines_count(name, overrides):
    """It counted 4 per contact pair for both models: 2-3 times short under time stepping
    (a gripper pair is two fingertips, a capsule on an edge two end caps, 8 each)."""
    from service.limits import estimate_variables
    from worker.planning.solve import Planner

    sc = load_scenario(name, overrides)
    assert estimate_variables(sc) == Planner(sc).tr.n

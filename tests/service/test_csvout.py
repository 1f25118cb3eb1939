"""service.csvout: a result as CSV, each interval's values on the row of the knot they belong
to (as PlanResult.sample_contact holds them), numbers as in the result JSON."""

from __future__ import annotations

import csv
import io
import json
import math

import pytest

from service.csvout import result_csv
from worker.planning import solve_scenario
from worker.planning.library import load_scenario
from worker.planning.result import PlanResult


def _rows(result: PlanResult) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(result_csv(result))))


@pytest.fixture(scope="module")
def slide() -> PlanResult:
    return solve_scenario(load_scenario("capsule_slide_small", {"horizon.N": 10}))


@pytest.fixture(scope="module")
def push() -> PlanResult:
    return solve_scenario(load_scenario("disk_push_small", {"horizon.N": 10}))


def test_time_stepping_values_sit_on_the_knot_they_end_at(slide):
    """A step's impulse and its gap at q_{k+1} had sat on row k, beside q_k: a closed
    contact on the row of a finger still 2.7 cm away."""
    rows, t = _rows(slide), slide.trajectory.t
    c = slide.trajectory.contacts[0]
    assert rows[0][f"{c.name}.gap"] == ""  # no step ends at t_0
    for k in range(1, len(t)):
        assert float(rows[k][f"{c.name}.normal"]) == slide.sample_contact(c.name, t[k])
        assert float(rows[k][f"{c.name}.gap"]) == c.gap[k - 1]


def test_penalty_values_sit_on_the_knot_they_start_at(push):
    rows, t = _rows(push), push.trajectory.t
    c = push.trajectory.contacts[0]
    for k in range(len(t) - 1):
        assert float(rows[k][f"{c.name}.normal"]) == push.sample_contact(c.name, t[k])
    assert rows[-1][f"{c.name}.normal"] == ""
    u = push.body("H0").u
    assert float(rows[0]["H0.u0"]) == u[0][0]


def test_nan_and_infinities_are_written_as_in_the_json(push):
    data = json.loads(push.model_dump_json())
    data["trajectory"]["contacts"][0]["normal"][0] = "NaN"
    data["trajectory"]["contacts"][0]["normal"][1] = "Infinity"
    rows = _rows(PlanResult.model_validate(data))
    name = push.trajectory.contacts[0].name
    assert rows[0][f"{name}.normal"] == "NaN" and rows[1][f"{name}.normal"] == "Infinity"
    assert math.isnan(float(rows[0][f"{name}.normal"]))  # still a number to a reader

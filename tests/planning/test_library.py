"""Bundled scenarios and the command lines' ``--set`` overrides (worker/planning/library.py)."""

import json

import pytest

from worker.planning.library import load_scenario, parse_overrides, scenario_problems
from worker.planning.scenario import ScenarioError


def test_overrides_are_json_where_they_parse_and_strings_elsewhere():
    got = parse_overrides(["horizon.N=40", 'solver.ipopt={"tol": 1e-6}', "name=a=b", " x =on"])
    assert got == {"horizon.N": 40, "solver.ipopt": {"tol": 1e-6}, "name": "a=b", "x": "on"}
    assert load_scenario("disk_push_small", parse_overrides(["horizon.N=41"])).horizon.N == 41


def test_a_repeated_item_applies_in_its_last_place():
    """--set items apply in order: a key given again after a nested object that sets the
    same field wins (its first place had put it before the object, whose value then won)."""
    items = ["horizon.N=30", 'horizon={"N": 1}', "horizon.N=30"]
    assert list(parse_overrides(items)) == ["horizon", "horizon.N"]
    assert load_scenario("capsule_slide_small", parse_overrides(items)).horizon.N == 30


def test_items_without_a_key_are_refused_together():
    with pytest.raises(ScenarioError) as exc:
        parse_overrides(["horizon.N", "horizon.N=40", "=3"])
    assert [e["message"] for e in exc.value.errors] == [
        "--set 'horizon.N': expected key=value, e.g. horizon.N=40",
        "--set '=3': expected key=value, e.g. horizon.N=40",
    ]


def test_problems_name_the_scenario_the_items_and_the_paths(tmp_path):
    assert scenario_problems("disk_push_small", ["horizon.N=40"]) == []
    assert scenario_problems("disk_push_small", ["horizon.N=1"]) == [
        "horizon.N must be in [2, 2000]"
    ]
    unknown = scenario_problems("no_such", ["horizon.N"])
    assert unknown[0].startswith("--set 'horizon.N'")
    assert "'no_such' is neither a bundled scenario" in unknown[1]
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert "not valid JSON" in scenario_problems(str(bad))[0]
    data = json.loads(json.dumps(load_scenario("disk_push_small").model_dump(mode="json")))
    data["horizon"]["N"] = 1
    bad.write_text(json.dumps(data))
    assert scenario_problems(str(bad), ["x"]) == [
        "--set 'x': expected key=value, e.g. horizon.N=40",
        "horizon.N must be in [2, 2000]",
    ]


def test_a_scenario_file_that_cannot_be_read_is_named_with_why(tmp_path):
    (tmp_path / "dir.json").mkdir()
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe{}")
    assert scenario_problems(str(tmp_path / "dir.json")) == [
        f"{tmp_path / 'dir.json'}: cannot be read (Is a directory)"
    ]
    assert scenario_problems(str(tmp_path / "bin.json")) == [
        f"{tmp_path / 'bin.json'}: not UTF-8 text, so not JSON (invalid start byte)"
    ]


def test_a_file_that_holds_no_object_is_told_what_it_holds(tmp_path):
    """A JSON array had been "Input should be a valid dictionary or instance of Scenario",
    naming neither the file nor what it held."""
    for text, kind in (
        ("[1, 2]", "an array"),
        ('"x"', "a string"),
        ("null", "null"),
        ("3", "a number"),
    ):
        f = tmp_path / "bad.json"
        f.write_text(text)
        with pytest.raises(ScenarioError) as exc:
            load_scenario(str(f))
        assert exc.value.errors == [
            {"path": "$", "message": f"{f} holds {kind}: a scenario (or a result) is a JSON object"}
        ]


def test_a_result_of_another_schema_version_is_not_planned_again(tmp_path):
    """`ecplan check` refused a result of schema_version 99 and `ecplan plan` planned it."""
    f = tmp_path / "r.json"
    f.write_text(json.dumps({"schema_version": 99, "scenario": {}, "report": {}, "trajectory": {}}))
    with pytest.raises(ScenarioError) as exc:
        load_scenario(str(f))
    assert exc.value.errors == [
        {
            "path": "schema_version",
            "message": f"{f} is a result of schema_version 99; this ecplan reads 1",
        }
    ]

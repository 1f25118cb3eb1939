"""Bundled scenarios shipped with the package (``worker/planning/scenarios/*.json``)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from worker.planning.result import RESULT_SCHEMA_VERSION
from worker.planning.scenario import Scenario, ScenarioError, merge_overrides, parse_scenario

_PACKAGE = "worker.planning"


def _dir() -> Path:
    return Path(str(resources.files(_PACKAGE).joinpath("scenarios")))


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in _dir().glob("*.json"))


def scenario_dict(name: str) -> dict[str, Any]:
    path = _dir() / f"{name}.json"
    if name not in list_scenarios():
        raise KeyError(f"unknown scenario '{name}'; bundled: {', '.join(list_scenarios())}")
    return json.loads(path.read_text())


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``key=value`` items (the command lines' ``--set``) as overrides for
    :func:`load_scenario`: each value as JSON where it parses (``40``, ``true``, ``[1, 2]``),
    else the string itself. Raises ScenarioError naming every item without a key."""
    out, bad = split_overrides(items)
    if bad:
        raise ScenarioError(bad)
    return out


def split_overrides(items: Iterable[str]) -> tuple[dict[str, Any], list[dict[str, str]]]:
    """``parse_overrides``' overrides of the well-formed items, and the errors of the others."""
    out: dict[str, Any] = {}
    bad: list[dict[str, str]] = []
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            bad.append(
                {"path": "$", "message": f"--set {item!r}: expected key=value, e.g. horizon.N=40"}
            )
            continue
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        # a repeated key takes its last place as well as its last value: items apply in order
        out.pop(key.strip(), None)
        out[key.strip()] = value
    return out, bad


def scenario_problems(name_or_path: str, items: Iterable[str] = ()) -> list[str]:
    """What is wrong with a scenario name or file and its ``--set`` items, one line each
    (malformed items, an unknown scenario, invalid values with their JSON paths); empty if
    it loads. Malformed items do not hide what is wrong with the scenario itself."""
    overrides, bad = split_overrides(items)
    out = [e["message"] for e in bad]
    try:
        load_scenario(name_or_path, overrides)
    except KeyError as exc:
        out.append(str(exc.args[0]))
    except ScenarioError as exc:
        out += [str(e["message"]) for e in exc.errors]
    return out


def as_scenario(scenario: Scenario | Mapping[str, Any] | str) -> Scenario:
    """``scenario`` validated now, whatever it came as: a Scenario (which may have been
    changed since it was validated: pydantic does not check assignments), a dict of scenario
    JSON, or a bundled scenario's name or a JSON file's path. Raises ScenarioError with the
    JSON paths of every problem, or TypeError for anything else."""
    if isinstance(scenario, Scenario):
        return parse_scenario(scenario.model_dump(mode="json"))
    if isinstance(scenario, Mapping):
        return parse_scenario(dict(scenario))
    if isinstance(scenario, str):
        return load_scenario(scenario)
    raise TypeError(f"a Scenario, a dict of scenario JSON or a name, not {type(scenario).__name__}")


def _json_kind(data: Any) -> str:
    """JSON's name of what ``data`` is: an array, a string, ..."""
    kinds = ((bool, "a boolean"), (list, "an array"), (str, "a string"), (int | float, "a number"))
    return next((name for t, name in kinds if isinstance(data, t)), "null")


def load_scenario(name_or_path: str, overrides: dict[str, Any] | None = None) -> Scenario:
    """A bundled scenario by name, or a scenario JSON file by path (or a result file's, whose
    scenario it plans again), with optional overrides."""
    p = Path(name_or_path)
    if name_or_path in list_scenarios():
        data = scenario_dict(name_or_path)
    elif p.suffix == ".json" and p.exists():
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ScenarioError(
                [{"path": "$", "message": f"{p}: not valid JSON ({exc})"}]
            ) from None
        except UnicodeDecodeError as exc:
            raise ScenarioError(
                [{"path": "$", "message": f"{p}: not UTF-8 text, so not JSON ({exc.reason})"}]
            ) from None
        except OSError as exc:  # a directory, no permission
            raise ScenarioError(
                [{"path": "$", "message": f"{p}: cannot be read ({exc.strerror})"}]
            ) from None
    else:
        raise KeyError(
            f"'{name_or_path}' is neither a bundled scenario ({', '.join(list_scenarios())}) "
            "nor an existing .json file"
        )
    if not isinstance(data, dict):  # it had been "Input should be a valid dictionary or
        # instance of Scenario", naming neither the file nor what it held
        msg = f"{p} holds {_json_kind(data)}: a scenario (or a result) is a JSON object"
        raise ScenarioError([{"path": "$", "message": msg}])
    if {"scenario", "report", "trajectory"} <= data.keys():
        version = data.get("schema_version", RESULT_SCHEMA_VERSION)
        if version != RESULT_SCHEMA_VERSION:  # `ecplan check` refuses it: planned, it had not been
            msg = (
                f"{p} is a result of schema_version {version!r}; this ecplan reads "
                f"{RESULT_SCHEMA_VERSION}"
            )
            raise ScenarioError([{"path": "schema_version", "message": msg}])
        data = data["scenario"]  # a result file (a plan, a job's download): its scenario
    if overrides:
        data = merge_overrides(data, overrides)
    return parse_scenario(data)

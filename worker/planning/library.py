"""Bundled scenarios shipped with the package (``worker/planning/scenarios/*.json``)."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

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


def load_scenario(name_or_path: str, overrides: dict[str, Any] | None = None) -> Scenario:
    """A bundled scenario by name, or a scenario JSON file by path, with optional overrides."""
    p = Path(name_or_path)
    if name_or_path in list_scenarios():
        data = scenario_dict(name_or_path)
    elif p.suffix == ".json" and p.exists():
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise ScenarioError(
                [{"path": "$", "message": f"{p}: not valid JSON ({exc})"}]
            ) from None
    else:
        raise KeyError(
            f"'{name_or_path}' is neither a bundled scenario ({', '.join(list_scenarios())}) "
            "nor an existing .json file"
        )
    if overrides:
        data = merge_overrides(data, overrides)
    return parse_scenario(data)

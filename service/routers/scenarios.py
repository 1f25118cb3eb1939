"""Bundled scenarios."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException

from service.deps import OwnerDep
from service.schemas import ERROR_RESPONSES, ScenarioInfo, error
from worker.planning.library import list_scenarios, scenario_dict

router = APIRouter(prefix="/v1/scenarios", tags=["scenarios"], responses=ERROR_RESPONSES)


@router.get("", summary="List the bundled scenarios")
async def scenarios(_: OwnerDep) -> list[ScenarioInfo]:
    return [
        ScenarioInfo(name=n, description=scenario_dict(n).get("description", ""))
        for n in list_scenarios()
    ]


@router.get(
    "/{name}",
    summary="One bundled scenario, as a full scenario object",
    responses={404: error("No such bundled scenario")},
)
async def scenario(name: str, _: OwnerDep) -> dict[str, Any]:
    try:
        return scenario_dict(name)
    except KeyError as exc:
        raise HTTPException(404, exc.args[0]) from None

"""ecplan's planning engine: scenario -> sparse NLP (CasADi) -> IPOPT -> checked trajectory.

The scenario and result models (``scenario``, ``result``) import only pydantic. Everything
that needs casadi is imported lazily by ``solve_scenario``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from worker.planning.result import PlanResult
    from worker.planning.scenario import Scenario


def solve_scenario(scenario: Scenario, on_iteration: Any = None, processes: int = 1) -> PlanResult:
    """Plan ``scenario``; never raises on non-convergence (see ``worker.planning.solve``)."""
    from worker.planning.solve import solve_scenario as _solve

    return _solve(scenario, on_iteration=on_iteration, processes=processes)


__all__ = ["solve_scenario"]

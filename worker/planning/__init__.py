"""ecplan's planning engine: scenario -> sparse NLP (CasADi) -> IPOPT -> checked trajectory.

The scenario and result models (``scenario``, ``result``) import only pydantic. Everything
that needs casadi is imported lazily by ``solve_scenario``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

# One BLAS thread, as the CLI, the workers and the benchmark have (they set these before
# anything loads): a threaded BLAS under MUMPS sums in another order, and IPOPT takes
# another homotopy path (a notebook's solve had differed from the service's plan of the same
# scenario). Set here, before casadi loads its BLAS at the first solve; one loaded before
# keeps its threads, and report.software records the setting.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
for _var in THREAD_VARS:
    os.environ.setdefault(_var, "1")

if TYPE_CHECKING:
    from worker.planning.result import PlanResult
    from worker.planning.scenario import Scenario


def solve_scenario(
    scenario: Scenario | Mapping[str, Any] | str, on_iteration: Any = None, processes: int = 1
) -> PlanResult:
    """Plan ``scenario``: a Scenario, a dict of scenario JSON, or a bundled scenario's name
    (or a JSON file's path), validated here in any case (a ScenarioError names every
    problem's JSON path: a Scenario changed after its validation is checked again). Never
    raises on non-convergence (see ``worker.planning.solve``)."""
    from worker.planning.library import as_scenario
    from worker.planning.solve import solve_scenario as _solve

    return _solve(as_scenario(scenario), on_iteration=on_iteration, processes=processes)


__all__ = ["solve_scenario"]

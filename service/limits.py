"""Size limits checked before a job is queued (no casadi: an estimate from the scenario)."""

from __future__ import annotations

from worker.planning.scenario import Scenario


def estimate_variables(sc: Scenario) -> int:
    """Rough count of NLP decision variables: states at every knot, controls and contact
    forces and their auxiliaries per interval. Within a small factor of the
    engine's count; used only to refuse absurd problems early."""
    n = sc.horizon.N
    per_knot = 6 * len(sc.objects) + 4 * len(sc.manipulators)
    per_interval = 2 * len(sc.manipulators) + 4 * len(sc.contact_pairs())
    return (n + 1) * per_knot + n * per_interval

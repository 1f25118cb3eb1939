"""Size limits checked before a job is queued (no casadi: an estimate from the scenario)."""

from __future__ import annotations

from worker.planning.scenario import Scenario


def estimate_variables(sc: Scenario) -> int:
    """The engine's count of NLP variables on the finest grid (before contact screening):
    states x (6 per object, 4 per point finger, 8 per gripper) and, per contact point
    (``Scenario.contact_points``: a gripper's pair is two fingertips, a capsule's edge two end
    caps), the model's own. Time stepping: x_0, then x and 8 per contact point at each step.
    Penalty: per interval finger accelerations and 4 per contact point, with the midpoint
    states as variables too on a grid solved from the initial guess (not on a refined one).
    It had counted 4 per contact pair for both models and no grids: 2-3 times short under
    time stepping."""
    n = sc.horizon.N
    fingers = [m for m in sc.manipulators if m.type == "point_finger"]
    grippers = len(sc.manipulators) - len(fingers)
    nx = 6 * len(sc.objects) + 4 * len(fingers) + 8 * grippers
    nc = len(sc.contact_points())
    if sc.contact_model.type == "time_stepping":
        return nx + n * (nx + 8 * nc)
    nu = 2 * len(fingers) + 4 * nc
    lifted = not sc.solver.coarser_grids(n)  # solved from the initial guess
    return nx + n * ((2 if lifted else 1) * nx + nu)

"""A hand-made PlanResult: the disk of ``disk_two_fingers`` rolling up edge e1 while finger H0
pushes it and H1 receives it. Geometry is consistent (contact points on the rim, normals into
the disk) so that the scene and plots can be checked against known numbers."""

from __future__ import annotations

import math

import numpy as np

from worker.planning.library import load_scenario
from worker.planning.result import (
    BodyTrajectory,
    CheckItem,
    Checks,
    ContactTrajectory,
    PlanResult,
    SolveReport,
    SuggestedPath,
    Trajectory,
)

N = 20
T = 8.0
R = 0.1
SLOPE = math.atan2(0.35, 0.6)  # angle of e1


def disk_state(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Disk centre rolling up e1 from (0, y0) to x = 0.35 without slipping."""
    s = 0.35 / math.cos(SLOPE) * (t / T) ** 2 * (3 - 2 * t / T)  # arc length along e1
    n1 = np.array([-math.sin(SLOPE), math.cos(SLOPE)])  # e1's normal into the disk
    d1 = np.array([math.cos(SLOPE), math.sin(SLOPE)])
    x = R * n1[0] + s * d1[0]
    y = R * n1[1] + s * d1[1]
    theta = -s / R  # rolling to the right turns clockwise
    return x, y, theta


def make_result(n: int = N) -> PlanResult:
    sc = load_scenario("disk_two_fingers", {"horizon.N": n, "horizon.T": T})
    t = np.linspace(0.0, T, n + 1)
    x, y, th = disk_state(t)
    q_obj = np.column_stack([x, y, th])
    v_obj = np.gradient(q_obj, t, axis=0)
    # H0 touches the disk on its left, slightly above the centre; H1 comes from the right.
    ang0 = math.radians(160)
    h0 = np.column_stack([x + R * math.cos(ang0), y + R * math.sin(ang0)])
    h1x = np.linspace(0.55, 0.45, n + 1)
    h1 = np.column_stack([h1x, np.linspace(0.7, 0.35, n + 1)])
    tm = 0.5 * (t[:-1] + t[1:])
    xm, ym, _ = disk_state(tm)
    centres = np.column_stack([xm, ym])

    def finger_contact(name: str, tips: np.ndarray, fn: np.ndarray) -> ContactTrajectory:
        mids = 0.5 * (tips[:-1] + tips[1:])
        d = centres - mids
        nrm = d / np.linalg.norm(d, axis=1, keepdims=True)
        pts = centres - R * nrm
        gap = np.linalg.norm(d, axis=1) - R
        return ContactTrajectory(
            name=f"{name}-O",
            a=name,
            b="O",
            kind="finger",
            mu=2.0,
            normal=fn.tolist(),
            tangential=(0.3 * fn).tolist(),
            gap=gap.tolist(),
            sliding_velocity=[0.0] * n,
            point=pts.tolist(),
            normal_direction=nrm.tolist(),
        )

    ramp = np.sin(np.pi * tm / T)
    fn_h0 = 6.0 * ramp  # peak 6 N mid-way
    fn_h1 = np.where(tm > 0.6 * T, 2.0, 0.0)
    contacts = [finger_contact("H0", h0, fn_h0), finger_contact("H1", h1, fn_h1)]
    for edge, slope in (("e0", -SLOPE), ("e1", SLOPE)):
        nrm = np.tile([-math.sin(slope), math.cos(slope)], (n, 1))
        pts = centres - R * nrm
        fn = 9.81 * (np.ones(n) if edge == "e1" else np.exp(-tm))
        contacts.append(
            ContactTrajectory(
                name=f"O-{edge}",
                a="O",
                b=edge,
                kind="environment",
                mu=2.0,
                normal=fn.tolist(),
                tangential=(-0.5 * fn).tolist(),
                gap=[0.0] * n,
                sliding_velocity=[0.0] * n,
                point=pts.tolist(),
                normal_direction=nrm.tolist(),
            )
        )
    bodies = [
        BodyTrajectory(
            name="O",
            kind="disk",
            coordinates=["x", "y", "theta"],
            q=q_obj.tolist(),
            v=v_obj.tolist(),
        ),
        BodyTrajectory(
            name="H0",
            kind="point_finger",
            coordinates=["x", "y"],
            q=h0.tolist(),
            v=np.gradient(h0, t, axis=0).tolist(),
            u=np.zeros((n, 2)).tolist(),
        ),
        BodyTrajectory(
            name="H1",
            kind="point_finger",
            coordinates=["x", "y"],
            q=h1.tolist(),
            v=np.gradient(h1, t, axis=0).tolist(),
            u=np.zeros((n, 2)).tolist(),
        ),
    ]
    suggested = [
        SuggestedPath(
            object="O", component="x", values=(0.35 * (t / T) ** 2 * (3 - 2 * t / T)).tolist()
        )
    ]
    report = SolveReport(
        success=True,
        status="Solve_Succeeded",
        iterations=123,
        objective=0.4567,
        wall_time_s=3.21,
        time_in_function_evaluations_s=0.5,
        n_variables=1234,
        n_constraints=987,
        max_constraint_violation=1e-9,
    )
    checks = Checks(
        passed=False,
        items=[
            CheckItem(name="dynamics_residual", value=1e-8, tolerance=1e-6, passed=True),
            CheckItem(
                name="friction_cone",
                value=0.2,
                tolerance=1e-6,
                passed=False,
                detail="made up to show a failure",
            ),
        ],
    )
    return PlanResult(
        scenario=sc,
        report=report,
        trajectory=Trajectory(t=t.tolist(), bodies=bodies, contacts=contacts, suggested=suggested),
        checks=checks,
    )

"""fatrop on a time-stepping task, as an experiment (issue 7): the same NLP, stage-wise.

    python -m bench.fatrop_ts [TASK] [--stages K] [--max-iter M] [--first-by-ipopt]

fatrop's Riccati solver needs the form x_{k+1} = F(x_k, u_k) with path constraints and cost
terms of one stage each. The engine's layout (x_0, then (x_{k+1}, c_{k+1}) per step) has it
once the new velocities are taken as controls: u_k = (v_{k+1}, c_{k+1}), and
x_{k+1} = (q_k + h v_{k+1}, v_{k+1}) is eq. (8a) itself, linear, so the gap-closing rows
replace the ``kinematics`` group. Every other row of ``stage_rows`` (8b, 9a-9c, the relaxed
products, the hand's Δv, the mid-step gaps) and the cost terms are functions of
(x_k, u_k); the cost's x_{k+1} comes in as F(x_k, u_k) (``build_cost(..., X_next)``).
The σ stages of the engine's homotopy are solved in turn, each warm-started from the last,
by fatrop and by IPOPT on this same stage-wise NLP (``--first-by-ipopt``: the first σ stage
by IPOPT, the later ones by both from its solution), and the table shows iterations,
status, wall time and fatrop's search-direction time per stage. A contact_force_rate term
couples two steps' impulses and is not supported here.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import casadi as ca
import numpy as np

from bench.common import parse_overrides_or_exit
from worker.planning.library import load_scenario
from worker.planning.solve import Planner


def stagewise_nlp(planner: Planner) -> dict[str, Any]:
    """The planner's time-stepping NLP in fatrop's stage-wise form (see the module doc)."""
    tr = planner.tr
    s = tr.system
    if any(t.kind == "contact_force_rate" for t in tr.sc.cost):
        raise ValueError("contact_force_rate couples two steps: not stage-wise")
    nx, ncv, N, h = s.nx, tr.layout.ncv, tr.N, tr.h
    qi, vi = [], []
    for b in s.bodies:
        qi += range(b.q_offset, b.q_offset + b.nq)
        vi += range(b.q_offset + b.nq, b.q_offset + 2 * b.nq)
    qi, vi = np.array(qi), np.array(vi)
    sx = tr.x_scale
    nv = vi.size
    stage = tr.stage_function().expand()
    groups = tr.stage_groups()  # the first is (8a), which the gap-closing rows replace
    if groups[0][0] != "kinematics":
        raise RuntimeError("fatrop_ts out of date: the engine's stage groups changed")
    n_kin = groups[0][1].size
    xs = [ca.MX.sym(f"x{k}", nx) for k in range(N + 1)]
    us = [ca.MX.sym(f"u{k}", nv + ncv) for k in range(N)]
    P = ca.MX.sym("p", len(tr.param_names()))  # (σ, ε)

    def step(xk: ca.MX, uk: ca.MX) -> ca.MX:  # (8a): x_{k+1} = F(x_k, u_k), scaled
        x1 = [None] * nx
        for j, (iq, iv) in enumerate(zip(qi, vi, strict=True)):
            x1[iq] = (sx[iq] * xk[iq] + h * sx[iv] * uk[j]) / sx[iq]
            x1[iv] = uk[j]
        return ca.vertcat(*x1)

    sums = tr.normal_sums()
    lb_stage = np.concatenate([lb for _, lb, _ in groups])[n_kin:]
    ub_stage = np.concatenate([ub for _, _, ub in groups])[n_kin:]
    g, lbg, ubg, equality, x_next = [], [], [], [], []
    for k in range(N):
        x1 = step(xs[k], us[k])
        x_next.append(x1)
        c = us[k][nv:]
        g.append(xs[k + 1] - x1)  # gap-closing rows first (fatrop's structure detection)
        lbg.append(np.zeros(nx))
        ubg.append(np.zeros(nx))
        equality += [True] * nx
        g.append(stage(xs[k], x1, c, P)[n_kin:])
        lbg.append(lb_stage)
        ubg.append(ub_stage)
        equality += list(lb_stage == ub_stage)
        for _, sel, eps in sums:
            g.append(sum((c[tr.sl["lam_N"].start + i] for i in sel), ca.MX(0)))
            lbg.append(np.array([eps]))
            ubg.append(np.array([np.inf]))
            equality.append(False)
    X = ca.horzcat(*xs)
    C = ca.horzcat(*[u[nv:] for u in us])
    f = tr.build_cost(X, C, P, X_next=ca.horzcat(*x_next))
    w = ca.vertcat(*[z for k in range(N) for z in (xs[k], us[k])], xs[N])
    # bounds and guesses move between the engine's layout and this one
    Xlo, Clo = tr.layout.split(tr.lbx)
    Xhi, Chi = tr.layout.split(tr.ubx)

    def to_stagewise(Xm: np.ndarray, Cm: np.ndarray) -> np.ndarray:
        parts = []
        for k in range(N):
            parts += [Xm[:, k], Xm[vi, k + 1], Cm[:, k]]
        return np.concatenate([*parts, Xm[:, N]])

    def to_engine(z: np.ndarray) -> np.ndarray:
        Xm, Cm = np.zeros((nx, N + 1)), np.zeros((ncv, N))
        o = 0
        for k in range(N):
            Xm[:, k] = z[o : o + nx]
            Cm[:, k] = z[o + nx + nv : o + nx + nv + ncv]
            o += nx + nv + ncv
        Xm[:, N] = z[o : o + nx]
        return tr.layout.join(Xm, Cm)

    return {
        "nlp": {"x": w, "p": P, "f": f, "g": ca.vertcat(*g)},
        "lbg": np.concatenate(lbg),
        "ubg": np.concatenate(ubg),
        "lbx": to_stagewise(Xlo, Clo),
        "ubx": to_stagewise(Xhi, Chi),
        "equality": equality,
        "to_stagewise": lambda v: to_stagewise(*tr.layout.split(np.asarray(v, float))),
        "to_engine": to_engine,
    }


def solve_stages(
    planner: Planner,
    sw: dict[str, Any],
    plugin: str,
    max_iter: int,
    stages: int,
    start: np.ndarray | None = None,
    first: int = 0,
    extra: dict[str, Any] | None = None,
):
    """The engine's σ stages ``first`` .. ``first + stages - 1`` on the stage-wise NLP with
    ``plugin``, from ``start`` (stage-wise layout; default the engine's guess), each stage
    warm-started from the last (primal point)."""
    tr = planner.tr
    params = tr.stage_params()[first : first + stages]
    if plugin == "fatrop":
        opts = {
            "structure_detection": "auto",
            "equality": sw["equality"],
            "expand": True,
            "print_time": False,
            "fatrop": {
                "max_iter": max_iter,
                "tol": planner.scenario.solver.stage_tol,
                **(extra or {}),
            },
        }
    else:
        ipopt = {
            "max_iter": max_iter,
            "tol": planner.scenario.solver.stage_tol,
            "mu_strategy": "adaptive",
            "print_level": 0,
            **tr.ipopt_options(),  # the model's own (exact bounds)
            "sb": "yes",
            **planner.scenario.solver.ipopt,
            **(extra or {}),
        }
        opts = {"expand": True, "print_time": False, "ipopt": ipopt}
    t0 = time.perf_counter()
    solver = ca.nlpsol("stagewise", plugin, sw["nlp"], opts)
    setup = time.perf_counter() - t0
    z = sw["to_stagewise"](tr.initial_guess(params[0][1])) if start is None else start
    rows = []
    sd_before = 0.0
    for name, p in params:
        z = np.clip(z, sw["lbx"], sw["ubx"])
        t1 = time.perf_counter()
        sol = solver(x0=z, p=p, lbx=sw["lbx"], ubx=sw["ubx"], lbg=sw["lbg"], ubg=sw["ubg"])
        st = solver.stats()
        z = np.array(sol["x"]).ravel()
        gv = np.array(sol["g"]).ravel()
        viol = max(np.max(sw["lbg"] - gv, initial=0.0), np.max(gv - sw["ubg"], initial=0.0))
        sd_total = float(st.get("fatrop", {}).get("compute_sd_time", float("nan")))
        rows.append(
            {
                # fatrop's timers add up over the calls of one solver instance
                "search_dir_s": sd_total - sd_before,
                "stage": name,
                "iterations": int(st.get("iter_count", -1)),
                "status": str(st.get("return_status", "?")),
                "wall_s": time.perf_counter() - t1,
                "objective": float(sol["f"]),
                "violation": float(viol),
            }
        )
        sd_before = sd_total
        print(f"{plugin} {name}: {rows[-1]}", flush=True)
    return setup, rows, z


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.fatrop_ts", description=__doc__)
    ap.add_argument("task", nargs="?", default="disk_three_fingers_sliding")
    ap.add_argument("--stages", type=int, default=0, help="σ stages to solve (default all)")
    ap.add_argument("--max-iter", type=int, default=3000)
    ap.add_argument(
        "--first-by-ipopt",
        action="store_true",
        help="solve the first σ stage by IPOPT, the rest by fatrop and by IPOPT from there",
    )
    a = ap.parse_args(argv)
    parse_overrides_or_exit([a.task], [])  # an unknown task: its problem, status 2
    planner = Planner(load_scenario(a.task))
    if planner.scenario.contact_model.type != "time_stepping":
        raise SystemExit("a time-stepping task is needed")
    sw = stagewise_nlp(planner)
    n_stages = a.stages or len(planner.tr.stage_params())
    print(f"n = {sw['nlp']['x'].numel()}, m = {sw['nlp']['g'].numel()}")
    runs: list[tuple[str, float, list[dict[str, Any]]]] = []
    first = 0
    if a.first_by_ipopt:
        setup, rows, z = solve_stages(planner, sw, "ipopt", a.max_iter, 1)
        runs.append(("ipopt", setup, rows))
        first = 1
    else:
        z = None
    # the engine's warm stages: a small barrier, the start point kept near its bounds
    warm = {"mu_init": 1e-4, "bound_push": 1e-6, "bound_frac": 1e-6} if first else {}
    for plugin in ("fatrop", "ipopt"):
        extra = dict(warm, **({"mu_strategy": "monotone"} if plugin == "ipopt" and first else {}))
        setup, rows, _ = solve_stages(
            planner, sw, plugin, a.max_iter, n_stages - first, start=z, first=first, extra=extra
        )
        runs.append((plugin, setup, rows))
    print(
        "| solver | stage | iterations | status | wall [s] | search directions [s] "
        "| objective | max violation |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for plugin, setup, rows in runs:
        for r in rows:
            print(
                f"| {plugin} | {r['stage']} | {r['iterations']} | {r['status']} | "
                f"{r['wall_s']:.2f} | {r['search_dir_s']:.2f} | {r['objective']:.6g} | "
                f"{r['violation']:.1e} |"
            )
        print(f"| {plugin} | (setup) | | | {setup:.2f} | | | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

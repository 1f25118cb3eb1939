"""One benchmark solve in this (fresh) process; the parent reads ``--out`` and our stdout.

    python -m bench.child engine|baseline|equivalence|compile TASK --out FILE [--overrides JSON]
                          [--perturb EPS --seed S]

IPOPT prints its timing statistics to stdout (``IPOPT_EXTRA`` through the scenario's
``solver.ipopt`` options, so the engine and the baseline get the same options).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any

from bench.common import IPOPT_EXTRA, cpu_probe


def _scenario(task: str, overrides: dict[str, Any]):
    """The task with IPOPT's timing statistics switched on (``solver.ipopt``, the engine's
    extra IPOPT options: the engine and the baseline both pass them on)."""
    from worker.planning.library import load_scenario

    sc = load_scenario(task, overrides or None)
    ipopt = {**getattr(sc.solver, "ipopt", {}), **IPOPT_EXTRA}
    return sc.model_copy(update={"solver": sc.solver.model_copy(update={"ipopt": ipopt})})


def perturb_guesses(eps: float, seed: int) -> None:
    """Multiply every initial guess of this process (each grid's, both contact models) by
    1 + eps N(0, 1), elementwise, from a generator seeded with ``seed``. The homotopy paths
    are sensitive to round-off-sized changes, so runs from a few seeds show how typical one
    path's iterations and time are (``python -m bench.paper --perturb``)."""
    import numpy as np

    from worker.planning.penalty import PenaltyTranscription
    from worker.planning.timestepping import TimeSteppingTranscription

    rng = np.random.default_rng(seed)
    for cls in (PenaltyTranscription, TimeSteppingTranscription):
        original = cls.initial_guess

        def initial_guess(self, params, _original=original):
            v = _original(self, params)
            return v * (1.0 + eps * rng.standard_normal(v.size))

        cls.initial_guess = initial_guess


def run_planner(sc, baseline: bool = False) -> dict[str, Any]:
    """One solve by the engine's ``Planner`` (or the baseline's ``BaselinePlanner``)."""
    if baseline:
        from bench.baseline import BaselinePlanner as cls
    else:
        from worker.planning.solve import Planner as cls

    t0 = time.perf_counter()
    planner = cls(sc)
    t1 = time.perf_counter()
    result = planner.solve()
    t2 = time.perf_counter()
    r = result.report
    return {
        "success": r.success,
        "status": r.status,
        "checks_passed": result.checks.passed,
        "checks_failed": [
            f"{c.name} {c.value:.3g} > {c.tolerance:.3g}"
            for c in result.checks.items
            if not c.passed
        ],
        "stages": [
            {
                "name": s.name,
                "iterations": s.iterations,
                "status": s.status,
                "success": s.success,
                "wall_s": s.wall_time_s,
            }
            for s in r.stages
        ],
        "wall_s": r.wall_time_s,
        "build_s": r.build_time_s,
        "planner_init_s": t1 - t0,
        "solve_call_s": t2 - t1,
        # of every guess (solver.guesses), as IPOPT's timers parsed from stdout are
        "t_eval_s": sum(g.time_in_function_evaluations_s for g in r.guesses)
        or r.time_in_function_evaluations_s,
        "n": r.n_variables,
        "m": r.n_constraints,
        "nnz_jacobian": r.nnz_jacobian,
        "nnz_hessian": r.nnz_hessian,
        "max_violation": r.max_constraint_violation,
        "objective": r.objective,
        # solver.guesses > 1: every guess's outcome; the fields above are the chosen one's
        "guesses": [g.model_dump() for g in r.guesses],
        "chosen_guess": r.chosen_guess,
    }


def run_equivalence(sc) -> dict[str, Any]:
    from bench.baseline import BaselinePlanner, equivalence

    return {"success": True, "status": "evaluated", **equivalence(BaselinePlanner(sc))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.child")
    ap.add_argument("impl", choices=["engine", "baseline", "equivalence", "compile"])
    ap.add_argument("task")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--overrides", default="{}")
    ap.add_argument("--perturb", type=float, default=0.0, help="relative, on initial guesses")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    sc = _scenario(a.task, json.loads(a.overrides))
    if a.perturb:
        perturb_guesses(a.perturb, a.seed)
    from bench.baseline import BaselineUnavailable

    probe_before = cpu_probe()
    try:
        if a.impl == "equivalence":
            out = run_equivalence(sc)
        elif a.impl == "compile":  # every grid's stage functions into the compile cache
            from worker.planning.solve import precompile

            out = {"success": True, "status": "compiled", "grids": precompile(sc)}
        else:
            out = run_planner(sc, baseline=a.impl == "baseline")
    except BaselineUnavailable as exc:
        out = {"success": False, "status": "unavailable", "unavailable": str(exc)}
    probe_after = cpu_probe()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)  # the compilers it waited for
    out.update(
        probe_before_s=probe_before,  # the machine's speed around the solve (cpu_probe)
        probe_after_s=probe_after,
        impl=a.impl,
        task=a.task,
        N=sc.horizon.N,
        linear_solver=sc.solver.linear_solver,
        perturb=a.perturb,
        seed=a.seed,
        maxrss_mb=ru.ru_maxrss / 1024.0,
        # of the whole process and the compilers it ran (gcc, tcc): less load-sensitive
        cpu_s=ru.ru_utime + ru.ru_stime + kids.ru_utime + kids.ru_stime,
        compile_cache=os.environ.get("ECPLAN_COMPILE_CACHE", ""),
    )
    sys.stdout.flush()
    a.out.write_text(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

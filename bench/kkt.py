"""Fixed-work linear algebra: IPOPT's factorisations of one task's KKT matrix, by variant.

    python -m bench.kkt TASK [--call K] [--iterations 25] [--variant JSON ...]

Solves TASK once (``bench.replay.capture``) and takes its IPOPT call K (default: the last).
At that call's start (primal point, multipliers, stage parameters) it forms the SQP
subproblem

    min ½ dxᵀ H dx + ∇f(x)ᵀ dx   subject to   lbg <= g(x) + J dx <= ubg,  lbx <= x + dx <= ubx

(H the Lagrangian Hessian there, J the constraint Jacobian): its KKT matrices have the
task's pattern, with values of the kind the task's own iterations factorise. IPOPT solves
it for a fixed number of iterations in a fresh process per variant, with the scenario's IPOPT
options and MUMPS's statistics on (``mumps_print_level`` 2). The median factorisation, its
flops and delayed pivots and the median back-solve then compare linear-algebra levers (BLAS
kernels, MUMPS options, a reformulation) at fixed work, which whole solves cannot: every
lever moves the homotopy path, and the number of inertia corrections with it.

A variant is JSON with optional keys ``name``, ``ipopt`` (extra IPOPT options), ``env``
(environment of the child, e.g. ``{"ECPLAN_NATIVE_BLAS": "1", "OPENBLAS_CORETYPE":
"Haswell"}``) and ``eliminate`` (``"spring"``, penalty model only: f_N and its spring row (7)
eliminated, f_N following the lifted gap along the row's linearisation). Default variants:
the subproblem as it is, and, for the penalty model, with f_N eliminated.
"""

from __future__ import annotations

import argparse
import json
import pickle
import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from bench.common import ROOT, at_least, child_env, json_object, parse_overrides_or_exit
from bench.mumps import parse_mumps
from worker.planning.ipopt_options import option_problems
from worker.planning.library import load_scenario


@dataclass
class Subproblem:
    """The SQP subproblem in the step dx (numpy; H and J as sparse ``casadi.DM``)."""

    H: ca.DM
    J: ca.DM
    grad: np.ndarray
    g0: np.ndarray
    x0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    ipopt: dict[str, Any]  # the scenario's own extra IPOPT options

    @property
    def rows(self) -> int:
        """Rows of IPOPT's KKT matrix: variables and constraints."""
        return int(self.J.shape[1] + self.J.shape[0])

    def objective(self, dx: np.ndarray) -> float:
        d = ca.DM(dx)
        return float(0.5 * ca.bilin(self.H, d, d) + ca.dot(ca.DM(self.grad), d))

    def constraints(self, dx: np.ndarray) -> np.ndarray:
        return np.array(ca.mtimes(self.J, ca.DM(dx))).ravel() + self.g0


def subproblem(task: str, call_index: int = -1, overrides: dict[str, Any] | None = None):
    """TASK solved once; the SQP subproblem at the start of its IPOPT call ``call_index``,
    and that call's planner."""
    from bench.replay import _symmetric, capture
    from worker.planning.library import load_scenario
    from worker.planning.scenario import Scenario
    from worker.planning.solve import Planner

    calls, _ = capture(load_scenario(task, overrides))
    if not -len(calls) <= call_index < len(calls):
        raise SystemExit(f"--call {call_index}: {task} made IPOPT calls 0-{len(calls) - 1}")
    call = calls[call_index]
    planner = Planner(Scenario.model_validate_json(call.scenario), call.screened)
    fn = planner.solver(None, call.mode, call.final)
    a = call.args
    x, p = np.array(a["x0"], dtype=float).ravel(), a["p"]
    lam_g = np.array(a.get("lam_g0", np.zeros(planner.tr.lbg.size)), dtype=float).ravel()
    hess = fn.get_function("nlp_hess_l")(x, p, 1.0, lam_g)
    H = _symmetric(ca.DM(hess[0] if isinstance(hess, list | tuple) else hess))
    J = ca.DM(fn.get_function("nlp_jac_g")(x, p)[1])
    sub = Subproblem(
        H=H,
        J=J,
        grad=np.array(fn.get_function("nlp_grad_f")(x, p)[1], dtype=float).ravel(),
        g0=np.array(fn.get_function("nlp_g")(x, p), dtype=float).ravel(),
        x0=x,
        lbx=np.array(a["lbx"], dtype=float).ravel(),
        ubx=np.array(a["ubx"], dtype=float).ravel(),
        lbg=np.array(a["lbg"], dtype=float).ravel(),
        ubg=np.array(a["ubg"], dtype=float).ravel(),
        ipopt=dict(planner.scenario.solver.ipopt),
    )
    return sub, planner


def spring_elimination(sub: Subproblem, tr: Any) -> tuple[Subproblem, ca.DM, np.ndarray]:
    """The subproblem with every f_N and its spring row (7) eliminated (penalty model): along
    the row's linearisation f_N follows the lifted gap g_N, dx = T dx_red + t0 with t0 the
    step that satisfies the row at dx_red = 0. Returns the reduced subproblem, T and t0. The
    bounds of f_N (only FORCE_LIMIT above, never active at a plan) are dropped."""
    from worker.planning.penalty import PenaltyTranscription

    if not isinstance(tr, PenaltyTranscription):
        raise ValueError("eliminate 'spring': the penalty model's spring rows only")
    n, m = sub.J.shape[1], sub.J.shape[0]
    _, _, iU = tr.layout.split(np.arange(tr.layout.n, dtype=float))
    na, nc = tr.system.n_accel, tr.nc
    f_N = iU[na : na + nc, :].astype(int).ravel()
    g_N = iU[na + 2 * nc : na + 3 * nc, :].astype(int).ravel()
    spring = next(g for g in tr.groups if g.name == "spring").rows.reshape(tr.N, nc).T.ravel()
    keep = np.ones(n, bool)
    keep[f_N] = False
    reduced = -np.ones(n, int)
    reduced[keep] = np.arange(int(keep.sum()))
    rows = [int(j) for j in np.flatnonzero(keep)]
    cols = [int(reduced[j]) for j in rows]
    vals = [1.0] * len(rows)
    t0 = np.zeros(n)
    for r, f, g in zip(spring, f_N, g_N, strict=True):
        j_f, j_g = float(sub.J[int(r), int(f)]), float(sub.J[int(r), int(g)])
        rows.append(int(f))
        cols.append(int(reduced[g]))
        vals.append(-j_g / j_f)  # d f_N / d g_N along the row
        t0[f] = -sub.g0[r] / j_f  # the row's residual taken up by f_N
    T = ca.DM.triplet(rows, cols, ca.DM(vals), n, int(keep.sum()))
    kept_rows = [int(r) for r in np.flatnonzero(~np.isin(np.arange(m), spring))]
    Ht0 = np.array(ca.mtimes(sub.H, ca.DM(t0))).ravel()
    g_shift = sub.g0 + np.array(ca.mtimes(sub.J, ca.DM(t0))).ravel()
    red = Subproblem(
        H=ca.mtimes([T.T, sub.H, T]),
        J=ca.mtimes(sub.J[kept_rows, :], T),
        grad=np.array(ca.mtimes(T.T, ca.DM(sub.grad + Ht0))).ravel(),
        g0=g_shift[kept_rows],
        x0=sub.x0[keep],
        lbx=sub.lbx[keep],
        ubx=sub.ubx[keep],
        lbg=sub.lbg[kept_rows],
        ubg=sub.ubg[kept_rows],
        ipopt=sub.ipopt,
    )
    return red, T, t0


def run_ipopt(sub: Subproblem, iterations: int, extra: dict[str, Any]) -> None:
    """IPOPT on the subproblem for ``iterations`` iterations, MUMPS printing its statistics
    (in this process: MUMPS writes to its Fortran unit 6, so call it in a child). Freed
    memory stays in the process, as in the engine's solves (``allocator.retained_heap``)."""
    from worker.planning.allocator import retained_heap
    from worker.planning.blas import use_native_blas

    use_native_blas()  # ECPLAN_NATIVE_BLAS, before CasADi loads IPOPT
    n = sub.H.shape[0]
    dx = ca.MX.sym("dx", n)
    nlp = {
        "x": dx,
        "f": 0.5 * ca.bilin(sub.H, dx, dx) + ca.dot(ca.DM(sub.grad), dx),
        "g": ca.mtimes(sub.J, dx) + ca.DM(sub.g0),
    }
    opts = {f"ipopt.{k}": v for k, v in {**sub.ipopt, **extra}.items()}
    opts.update(
        {
            "ipopt.max_iter": iterations,
            "ipopt.tol": 1e-14,  # never converged early: the same number of iterations
            "ipopt.mumps_print_level": 2,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
        }
    )
    solver = ca.nlpsol("kkt", "ipopt", nlp, opts)
    with retained_heap():
        solver(
            x0=np.zeros(n),
            lbx=sub.lbx - sub.x0,
            ubx=sub.ubx - sub.x0,
            lbg=sub.lbg,
            ubg=sub.ubg,
        )


def measure(sub: Subproblem, variant: dict[str, Any], iterations: int) -> dict[str, Any]:
    """One variant in a fresh process: its MUMPS statistics, summarised."""
    with tempfile.TemporaryDirectory(prefix="ecplan-kkt-") as tmp:
        path = Path(tmp) / "sub.pkl"
        path.write_bytes(pickle.dumps(sub))
        argv = [sys.executable, "-m", "bench.kkt", "--child", str(path)]
        argv += ["--iterations", str(iterations), "--ipopt", json.dumps(variant.get("ipopt", {}))]
        proc = subprocess.run(
            argv,
            cwd=ROOT,
            env=child_env(variant.get("env")),
            capture_output=True,
            text=True,
            errors="replace",
        )
    if proc.returncode != 0:
        tail = "; ".join(ln for ln in (proc.stdout + proc.stderr).splitlines()[-3:])
        raise RuntimeError(f"variant {variant}: exit code {proc.returncode}: {tail}")
    found = parse_mumps(proc.stdout)
    fact = [t for a in found for t in a.factorisations_s]
    solves = [t for a in found for t in a.solves_s]
    flops = [x for a in found for x in a.flops]
    delayed = [d for a in found for d in a.delayed]
    if not fact:
        raise RuntimeError(f"variant {variant}: MUMPS printed no factorisation")
    return {
        "variant": variant.get("name") or json.dumps(variant),
        "rows": sub.rows,
        "factorisations": len(fact),
        "factorisation_ms": 1e3 * statistics.median(fact),
        "flops": statistics.median(flops) if flops else float("nan"),
        "delayed": (min(delayed), max(delayed)) if delayed else (0, 0),
        "solve_ms": 1e3 * statistics.median(solves) if solves else float("nan"),
    }


def table(rows: list[dict[str, Any]]) -> str:
    out = [
        "| variant | KKT rows | factorisations | median factorisation [ms] | flops | "
        "delayed pivots | median back-solve [ms] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = r["delayed"]
        out.append(
            f"| {r['variant']} | {r['rows']} | {r['factorisations']} | "
            f"{r['factorisation_ms']:.2f} | {r['flops']:.3g} | {lo}-{hi} | {r['solve_ms']:.2f} |"
        )
    return "\n".join(out)


VARIANT_KEYS = ("name", "ipopt", "env", "eliminate")


def variant_problems(v: dict[str, Any], contact_model: str) -> list[str]:
    """What is wrong with one ``--variant`` for a task of ``contact_model``: found before the
    solve, which takes a while (an unknown key had been ignored, a bad env value or an
    elimination on time stepping a traceback after it)."""
    where = f"variant {json.dumps(v)}"
    out = [
        f"{where}: unknown key {k!r} (keys: {', '.join(VARIANT_KEYS)})"
        for k in v
        if k not in VARIANT_KEYS
    ]
    if not isinstance(v.get("name", ""), str):
        out.append(f"{where}: 'name' must be a string")
    env = v.get("env", {})
    if not isinstance(env, dict) or not all(isinstance(x, str) for x in env.values()):
        out.append(f"{where}: 'env' must be a JSON object of strings")
    if v.get("eliminate") not in (None, "spring"):
        out.append(f"{where}: unknown elimination {v['eliminate']!r} (only 'spring')")
    elif v.get("eliminate") == "spring" and contact_model != "penalty":
        out.append(f"{where}: 'eliminate' needs the penalty model (this task: {contact_model})")
    if not isinstance(v.get("ipopt", {}), dict):
        out.append(f"{where}: 'ipopt' must be a JSON object")
    else:
        out += option_problems(f"{where}: ipopt", v.get("ipopt", {}))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.kkt", description=__doc__.split("\n")[0])
    ap.add_argument("task", nargs="?", help="a bundled scenario, e.g. disk_three_fingers")
    ap.add_argument("--call", type=int, default=-1, help="which IPOPT call (default: the last)")
    ap.add_argument("--iterations", type=at_least(1), default=25, help="IPOPT iterations a variant")
    ap.add_argument(
        "--variant", action="append", default=[], type=json_object, help="JSON, see above"
    )
    ap.add_argument("--set", dest="sets", action="append", default=[], help="key=value")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--ipopt", default="{}", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child is not None:  # one variant, in this fresh process
        run_ipopt(pickle.loads(a.child.read_bytes()), a.iterations, json.loads(a.ipopt))
        return 0
    if not a.task:
        ap.error("a task is needed")
    overrides = parse_overrides_or_exit([a.task], a.sets)
    variants = list(a.variant)
    model = load_scenario(a.task, overrides or None).contact_model.type
    for v in variants:  # before the solve, which takes a while
        if problems := variant_problems(v, model):
            ap.error("; ".join(problems))  # the child would fail after the solve
    sub, planner = subproblem(a.task, a.call, overrides or None)
    if not variants:
        variants = [{"name": "as it is"}]
        if planner.scenario.contact_model.type == "penalty":
            variants.append({"name": "f_N eliminated", "eliminate": "spring"})
    reduced: Subproblem | None = None
    rows = []
    for v in variants:
        if v.get("eliminate") == "spring" and reduced is None:
            reduced = spring_elimination(sub, planner.tr)[0]
        rows.append(measure(reduced if v.get("eliminate") else sub, v, a.iterations))
    print(
        f"{a.task}, IPOPT call {a.call} (N = {planner.tr.N}), {a.iterations} iterations a "
        f"variant, the scenario's IPOPT options {sub.ipopt}\n"
    )
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

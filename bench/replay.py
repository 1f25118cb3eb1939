"""Replay one homotopy stage's IPOPT call with other IPOPT options (stage-option screening).

    python -m bench.replay capture TASK CALLS.pkl [--seed S] [--set key=value ...]
    python -m bench.replay run CALLS.pkl INDEX [--variant JSON ...] [--param NAME=VALUE ...]
    python -m bench.replay curvature CALLS.pkl INDEX --stop K

``capture`` solves TASK once in this process and keeps every IPOPT call it makes (each grid's
stages in order): the planner's scenario and screened contacts, the stage kind (cold, warm,
refined), the call's arguments (start, bounds, parameters, multipliers) and its outcome.
``run`` rebuilds that planner and calls IPOPT again from the same arguments, once per
``--variant`` (extra IPOPT options, applied last for that stage kind; ``{}`` is the call as
captured), and prints a markdown table; ``--param`` replaces a stage parameter (σ, ε) of the
call, to screen a homotopy schedule stage by stage. The same functions and options take the same
iterations to the digit, so one stage can be screened alone in seconds instead of whole
solves (bench/HISTORY.md, twenty-seventh and twenty-eighth sessions). A stage is one path:
an option that shortens it must still be checked over whole solves from several guesses
(``python -m bench.paper --perturb``). ``curvature`` runs a call for K iterations and splits
IPOPT's Lagrangian Hessian at the point it stopped by constraint group (each group's rows
with their multipliers, the objective alone): the lowest and highest eigenvalue of each part
say which rows need IPOPT's inertia correction (bench/HISTORY.md, twenty-ninth session).
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from bench.common import at_least, json_object, parse_overrides_or_exit, unwritable
from worker.planning.ipopt_options import option_problems
from worker.planning.scenario import Scenario
from worker.planning.solve import Planner


@dataclass
class Call:
    """One IPOPT call of a solve, as ``Planner._run_stages`` made it."""

    scenario: str  # the planner's scenario (JSON)
    screened: list[str]
    mode: str  # cold, warm or refined
    final: bool
    N: int
    args: dict[str, np.ndarray]
    iterations: int
    status: str
    objective: float
    wall_s: float


class _RecordingSolver:
    """An nlpsol instance that records its calls; everything else is the instance's."""

    def __init__(self, fn: Any, planner: Planner, mode: str, final: bool, calls: list[Call]):
        self._fn = fn
        self._planner = planner
        self._mode = mode
        self._final = final
        self._calls = calls

    def __call__(self, **args: Any) -> dict[str, Any]:
        t0 = time.perf_counter()
        out = self._fn(**args)
        st = self._fn.stats()
        p = self._planner
        self._calls.append(
            Call(
                scenario=p.scenario.model_dump_json(),
                screened=sorted(p.screened),
                mode=self._mode,
                final=self._final,
                N=p.tr.N,
                args={k: np.array(v, dtype=float) for k, v in args.items()},
                iterations=int(st.get("iter_count", -1)),
                status=str(st.get("return_status", "unknown")),
                objective=float(out["f"]),
                wall_s=time.perf_counter() - t0,
            )
        )
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fn, name)


def recording_planner(calls: list[Call]) -> type[Planner]:
    """A Planner class whose IPOPT instances append their calls to ``calls`` (coarse and
    screened planners are made with ``type(self)``, so they record too)."""

    class RecordingPlanner(Planner):
        def solver(self, callback: Any, mode: str = "cold", final: bool = True) -> Any:
            fn = super().solver(callback, mode, final)
            return _RecordingSolver(fn, self, mode, final, calls)

    return RecordingPlanner


def capture(scenario: Scenario) -> tuple[list[Call], Any]:
    """Solve ``scenario`` once; its IPOPT calls and the result."""
    calls: list[Call] = []
    result = recording_planner(calls)(scenario).solve(None)
    return calls, result


def with_options(scenario: Scenario, mode: str, extra: dict[str, Any]) -> Scenario:
    """``scenario`` with ``extra`` IPOPT options applied last for a stage of kind ``mode``
    (after ``solver.ipopt`` and that kind's own, ``Solver.stage_ipopt``; a warm stage's also
    after ``solver.fine_warm_ipopt``, which a refined grid's warm stages take last)."""
    sv = scenario.solver
    key = sv.STAGE_IPOPT_FIELDS.get(mode, "ipopt")
    keys = [key, "fine_warm_ipopt"] if mode == "warm" else [key]  # the fine grid's come last
    update = {k: {**getattr(sv, k), **extra} for k in keys}
    return scenario.model_copy(update={"solver": sv.model_copy(update=update)})


def stage_args(call: Call, planner: Planner, params: dict[str, float]) -> dict[str, np.ndarray]:
    """``call``'s arguments with some of its stage parameters replaced, by name (the model's
    ``param_names``, e.g. sigma and cone_epsilon of the time-stepping model; its
    cone_epsilon reaches the NLP only with ``contact_model.cone_epsilon_start``)."""
    names = planner.tr.param_names()
    unknown = sorted(set(params) - set(names))
    if unknown:
        raise ValueError(f"unknown stage parameter(s) {unknown}: this model's are {list(names)}")
    args = dict(call.args)
    p = np.array(args["p"], dtype=float)
    for name, value in params.items():
        p[names.index(name)] = value
    args["p"] = p
    return args


def replay(
    call: Call, variants: list[dict[str, Any]], params: dict[str, float] | None = None
) -> list[dict[str, Any]]:
    """IPOPT once per variant from ``call``'s arguments (its stage parameters replaced by
    ``params``, ``stage_args``); one row per variant."""
    base = Scenario.model_validate_json(call.scenario)
    planner = Planner(base, call.screened)
    args = stage_args(call, planner, params or {})
    rows = []
    for extra in variants:
        planner.scenario = with_options(base, call.mode, extra)
        fn = planner.solver(None, call.mode, call.final)
        t0 = time.perf_counter()
        out = fn(**args)
        st = fn.stats()
        rows.append(
            {
                "variant": extra,
                "iterations": int(st.get("iter_count", -1)),
                "status": str(st.get("return_status", "unknown")),
                "objective": float(out["f"]),
                "wall_s": time.perf_counter() - t0,
            }
        )
    return rows


#: ``curvature`` computes dense eigenvalues up to this many variables, Lanczos estimates above
CURVATURE_MAX_N = 8000
#: Lanczos steps of ``curvature`` on grids above CURVATURE_MAX_N
LANCZOS_STEPS = 150


def _symmetric(t: ca.DM) -> ca.DM:
    """The full symmetric matrix of a Hessian CasADi may give as one triangle."""
    return t if t.sparsity().is_symmetric() else t + t.T - ca.diag(ca.diag(t))


def hessian_parts(
    call: Call, stop: int, sparse: bool = False
) -> tuple[dict[str, Any], dict[str, Any]]:
    """IPOPT from ``call``'s arguments for at most ``stop`` iterations; its stats and, at
    the point it stopped, the Lagrangian Hessian (symmetric; dense numpy arrays, or sparse
    ``casadi.DM`` with ``sparse``) split into the objective's part and each constraint
    group's (its rows' multipliers only); the parts sum to the whole (``"total"``)."""
    base = Scenario.model_validate_json(call.scenario)
    planner = Planner(base, call.screened)
    planner.scenario = with_options(base, call.mode, {"max_iter": stop})
    fn = planner.solver(None, call.mode, call.final)
    out = fn(**call.args)
    st = fn.stats()
    x, lam = np.array(out["x"]).ravel(), np.array(out["lam_g"]).ravel()
    hess = fn.get_function("nlp_hess_l")

    def part(lam_f: float, lam_g: np.ndarray) -> Any:
        res = hess(x, call.args["p"], lam_f, lam_g)
        t = _symmetric(ca.DM(res[0] if isinstance(res, list | tuple) else res))
        return t if sparse else np.array(t.full())

    parts = {"objective": part(1.0, np.zeros_like(lam))}
    for grp in planner.tr.groups:
        y = np.zeros_like(lam)
        y[grp.rows] = lam[grp.rows]
        parts[grp.name] = part(0.0, y)
    parts["total"] = part(1.0, lam)
    info = {
        "iterations": int(st.get("iter_count", -1)),
        "status": str(st.get("return_status", "unknown")),
        "max_multiplier": {
            g.name: float(np.abs(lam[g.rows]).max(initial=0.0)) for g in planner.tr.groups
        },
        "rows": {g.name: int(g.rows.size) for g in planner.tr.groups},
    }
    return info, parts


def lanczos_extremes(h: ca.DM, steps: int = LANCZOS_STEPS, seed: int = 0) -> tuple[float, float]:
    """Estimates of the lowest and highest eigenvalue of the symmetric sparse ``h``: the
    extreme Ritz values of ``steps`` Lanczos steps (full reorthogonalisation) from a seeded
    random start. They lie inside the spectrum and reach its ends first (exact once
    ``steps`` >= the size); enough to say which part needs an inertia correction of 1e9."""
    n = h.shape[0]
    rows, cols = (np.array(a, dtype=np.int64) for a in h.sparsity().get_triplet())
    vals = np.array(h.nonzeros(), dtype=float)

    def matvec(v: np.ndarray) -> np.ndarray:
        return np.bincount(rows, weights=vals * v[cols], minlength=n)

    m = min(steps, n)
    basis = np.zeros((m, n))
    q = np.random.default_rng(seed).standard_normal(n)
    q /= np.linalg.norm(q)
    alpha: list[float] = []
    beta: list[float] = []
    scale = 0.0  # the largest |α|, β so far: breakdown is relative to it
    for j in range(m):
        basis[j] = q
        w = matvec(q) - (beta[-1] * basis[j - 1] if beta else 0.0)
        alpha.append(float(w @ q))
        for _ in range(2):  # against every basis vector so far; twice is enough
            w -= basis[: j + 1].T @ (basis[: j + 1] @ w)
        b = float(np.linalg.norm(w))
        scale = max(scale, abs(alpha[-1]), beta[-1] if beta else 0.0)
        if j == m - 1 or b <= 1e-10 * scale:
            break  # an invariant subspace (or the last step): T's eigenvalues are h's
        beta.append(b)
        q = w / b
    k = len(alpha)
    t = np.diag(alpha) + np.diag(beta[: k - 1], 1) + np.diag(beta[: k - 1], -1)
    ev = np.linalg.eigvalsh(t)
    return float(ev[0]), float(ev[-1])


def curvature(call: Call, stop: int) -> str:
    """``hessian_parts`` as a markdown table: per part its rows, largest multiplier and
    lowest / highest eigenvalue (dense up to CURVATURE_MAX_N variables, Lanczos estimates
    of LANCZOS_STEPS steps above)."""
    dense = call.args["x0"].size <= CURVATURE_MAX_N
    info, parts = hessian_parts(call, stop, sparse=not dense)
    how = "eigenvalues" if dense else f"eigenvalues: Lanczos estimates ({LANCZOS_STEPS} steps)"
    out = [
        f"After {info['iterations']} iterations ({info['status']}; {how}):\n",
        "| part | rows | max multiplier | lowest eigenvalue | highest eigenvalue |",
        "|---|---|---|---|---|",
    ]
    for name, h in parts.items():
        if dense:
            w = np.linalg.eigvalsh(h)
            lo, hi = w[0], w[-1]
        else:
            lo, hi = lanczos_extremes(h)
        rows = info["rows"].get(name, "")
        ymax = info["max_multiplier"].get(name)
        y = f"{ymax:.3g}" if ymax is not None else ""
        out.append(f"| {name} | {rows} | {y} | {lo:.3g} | {hi:.3g} |")
    return "\n".join(out) + "\n"


def _table(
    call: Call, index: int, rows: list[dict[str, Any]], params: dict[str, float] | None = None
) -> str:
    changed = ", ".join(f"{k} = {v:g}" for k, v in (params or {}).items())
    head = (
        f"Call {index}: N = {call.N}, {call.mode} stage{' (final)' if call.final else ''}; "
        f"captured {call.iterations} iterations, {call.status}, objective {call.objective:.6g}"
        f"{f'; replayed with {changed}' if changed else ''}\n\n"
        "| IPOPT options added | iterations | status | objective | wall [s] |\n"
        "|---|---|---|---|---|\n"
    )
    body = "".join(
        f"| `{json.dumps(r['variant'])}` | {r['iterations']} | {r['status']} | "
        f"{r['objective']:.6g} | {r['wall_s']:.2f} |\n"
        for r in rows
    )
    return head + body


def _name_value(item: str) -> tuple[str, float]:
    """``--param``'s NAME=VALUE, VALUE a number (argparse reports anything else)."""
    name, sep, value = item.partition("=")
    try:
        if sep:
            return name, float(value)
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"{item!r}: expected NAME=VALUE with a number")


def main(argv: list[str] | None = None) -> int:
    from bench.child import perturb_guesses
    from worker.planning.library import load_scenario

    ap = argparse.ArgumentParser(prog="python -m bench.replay", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    cap = sub.add_parser("capture", help="solve a task once and keep its IPOPT calls")
    cap.add_argument("task")
    cap.add_argument("out", type=Path)
    cap.add_argument(
        "--seed", type=at_least(0), default=0, help="guesses perturbed by 1e-12 (0: none)"
    )
    cap.add_argument("--set", dest="sets", action="append", default=[], help="key=value")
    run = sub.add_parser("run", help="replay one captured call with option variants")
    run.add_argument("calls", type=Path)
    run.add_argument("index", type=int)
    run.add_argument(
        "--variant",
        action="append",
        default=[],
        type=json_object,
        help='extra IPOPT options as JSON, e.g. "{}"',
    )
    run.add_argument(
        "--param",
        dest="params",
        action="append",
        default=[],
        type=_name_value,
        help="a stage parameter replaced, NAME=VALUE (e.g. sigma=1e-5, cone_epsilon=1e-3)",
    )
    cur = sub.add_parser("curvature", help="a captured call's Hessian by constraint group")
    cur.add_argument("calls", type=Path)
    cur.add_argument("index", type=int)
    cur.add_argument(
        "--stop", type=at_least(1), default=50, help="IPOPT iterations before the split"
    )
    a = ap.parse_args(argv)
    if a.cmd == "capture":
        if a.seed:
            perturb_guesses(1e-12, a.seed)
        overrides = parse_overrides_or_exit([a.task], a.sets)
        if why := unwritable(a.out):  # before the solve, not after it
            ap.error(f"cannot write {a.out}: {why}")
        calls, result = capture(load_scenario(a.task, overrides or None))
        # plain dicts: loadable whether this module ran as __main__ or was imported
        a.out.write_bytes(pickle.dumps([asdict(c) for c in calls]))
        for i, c in enumerate(calls):
            print(
                f"{i}: N = {c.N} {c.mode}{' final' if c.final else ''}: {c.iterations} "
                f"iterations, {c.status}, objective {c.objective:.6g}, {c.wall_s:.1f} s"
            )
        print(f"solve: {result.report.status}, {result.report.iterations} iterations")
        return 0
    try:
        calls = [Call(**d) for d in pickle.loads(a.calls.read_bytes())]
    except OSError as exc:
        ap.error(f"{a.calls}: {exc.strerror}")
    except (pickle.UnpicklingError, EOFError, TypeError, AttributeError) as exc:
        ap.error(f"{a.calls}: not a file of `bench.replay capture` ({type(exc).__name__})")
    if not 0 <= a.index < len(calls):
        ap.error(f"index {a.index}: the capture holds calls 0-{len(calls) - 1}")
    if a.cmd == "curvature":
        print(curvature(calls[a.index], a.stop), end="")
        return 0
    variants = a.variant or [{}]
    if problems := [
        m for i, v in enumerate(variants) for m in option_problems(f"--variant {i + 1}", v)
    ]:
        ap.error("; ".join(problems))  # CasADi raises on an unknown name, mid-table
    params = dict(a.params)
    try:
        rows = replay(calls[a.index], variants, params)
    except ValueError as e:
        ap.error(str(e))
    print(_table(calls[a.index], a.index, rows, params), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

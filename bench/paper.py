"""The paper-task benchmark: engine vs baseline, per task, R fresh processes each.

    python -m bench.paper                       # every bundled paper task, R = 3
    python -m bench.paper --tasks disk_push_small --runs 1 --set horizon.N=10
    python -m bench.paper --linear-solvers auto # also every linear solver that loads
    python -m bench.paper --warm-cache          # timed runs load cached compiled functions

Prints markdown tables (and writes them with ``--markdown FILE``; raw numbers with
``--json FILE``). Targets (issue 7) are evaluated at the end; a missed target is reported,
never hidden, and the exit code stays 0 unless a run crashed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from bench.common import (
    ChildRun,
    at_least,
    child_env,
    cpu_probe,
    fmt_probes,
    header,
    machine,
    run_child,
    stop_on_sigterm,
    sum_timing,
    task_problems,
    unwritable,
)

PAPER_RE = re.compile(r"[Pp]aper task ([A-Z]\.\d+)")
LINEAR_SOLVERS = ("mumps", "ma27", "ma57", "ma86", "ma97", "pardiso", "spral")
TARGET_WALL_S, TARGET_SPEEDUP, TARGET_EVAL_SHARE = 30.0, 5.0, 0.15
UNEQUAL_PLANS_REL = 0.01  # objectives further apart than this: the ratio compares unequal plans
# SPRAL asks for these OpenMP settings (its IPOPT documentation)
SPRAL_ENV = {"OMP_CANCELLATION": "TRUE", "OMP_PROC_BIND": "TRUE"}


# --------------------------------------------------------------------------------- tasks
def paper_tasks() -> dict[str, str]:
    """Bundled scenarios that say 'Paper task X.Y' in their description: {name: label}."""
    from worker.planning.library import list_scenarios, scenario_dict

    found: dict[str, str] = {}
    for name in list_scenarios():
        m = PAPER_RE.search(scenario_dict(name).get("description", ""))
        if m:
            label = m.group(1) + ("-lift" if "lift" in name else "")
            found[name] = label
    labels = list(found.values())
    for name, label in found.items():  # two scenarios of one paper task: keep them apart
        if labels.count(label) > 1:
            found[name] = f"{label} ({name})"
    return dict(sorted(found.items(), key=lambda kv: kv[1]))


def probe_linear_solver(name: str, timeout_s: float = 60.0) -> bool:
    """Does IPOPT in this CasADi wheel load ``name``? In a child: a missing HSL library can
    crash the process rather than raise."""
    code = (
        "import casadi as ca, sys\n"
        "x = ca.SX.sym('x', 2)\n"
        "nlp = {'x': x, 'f': (x[0] - 1)**2 + (x[1] - 2)**2, 'g': x[0] + x[1]}\n"
        f"o = {{'ipopt': {{'linear_solver': '{name}', 'print_level': 0, 'sb': 'yes'}},"
        " 'print_time': False}\n"
        "S = ca.nlpsol('s', 'ipopt', nlp, o)\n"
        "S(x0=[0, 0], lbg=-10, ubg=1)\n"
        "sys.exit(0 if S.stats()['success'] else 1)\n"
    )
    env = child_env(SPRAL_ENV if name == "spral" else None)
    try:
        r = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired:
        return False
    return r.returncode == 0


# ---------------------------------------------------------------------------- summaries
@dataclass
class Summary:
    """The R runs of one (task, implementation, linear solver)."""

    task: str
    label: str
    impl: str
    linear_solver: str
    runs: list[dict[str, Any]] = field(default_factory=list)  # child results + timing
    errors: list[str] = field(default_factory=list)

    @property
    def ok_runs(self) -> list[dict[str, Any]]:
        return [r for r in self.runs if r.get("wall_s") is not None]

    @property
    def converged(self) -> int:
        """Runs that converged with every independent check passing (the target's
        "converges"; a run whose checks fail is no plan)."""
        return sum(
            bool(r.get("success")) and r.get("checks_passed", True) is not False
            for r in self.ok_runs
        )

    @property
    def wall(self) -> float | None:
        walls = [r["wall_s"] for r in self.ok_runs]
        return statistics.median(walls) if walls else None

    def median_run(self) -> dict[str, Any] | None:
        ok = sorted(self.ok_runs, key=lambda r: r["wall_s"])
        return ok[(len(ok) - 1) // 2] if ok else None


def _cell(text: str) -> str:
    """``text`` as one markdown table cell: a child's error may hold ``|`` or line breaks."""
    return " ".join(text.split()).replace("|", "\\|")


def _absorb(s: Summary, run: ChildRun) -> str:
    """Add a child's run to ``s``; a one-line description of it."""
    if run.ok and "unavailable" in run.result:
        run.ok, run.error = False, "n/a: " + run.result["unavailable"]
    if not run.ok:
        s.errors.append(run.error)
        return run.error
    rec = dict(run.result)
    rec["ipopt"] = sum_timing(run.timing)
    rec["ipopt_blocks"] = run.timing
    rec["process_s"] = run.elapsed_s
    rec["attempt"] = len(s.runs) + len(s.errors)  # engine and baseline attempt i ran back to back
    s.runs.append(rec)
    checks = ", checks FAILED" if rec.get("checks_passed") is False else ""
    return f"{rec['status']}{checks}, {_iters(rec)} it, {rec['wall_s']:.2f} s{_probes(rec)}"


def paired_speedups(eng: Summary, base: Summary) -> list[float]:
    """Baseline wall / engine wall of each engine and baseline run made back to back (attempt
    i of each, interleaved by ``run_benchmark``; with ``--perturb`` both from the same guess):
    a drift of the machine's speed between spells minutes apart (~25 % within an hour on the
    thirty-first session's machine) cancels within a pair, not in a ratio of medians."""
    ours = {r["attempt"]: r["wall_s"] for r in eng.ok_runs if "attempt" in r}
    return [
        r["wall_s"] / ours[r["attempt"]]
        for r in base.ok_runs
        if r.get("attempt") in ours and ours[r["attempt"]] > 0
    ]


def _paired_text(sp: list[float]) -> str:
    """``paired_speedups`` as a table cell: each pair, and their median if more than one."""
    if not sp:
        return "–"
    text = " / ".join(f"{x:.2f}" for x in sp) + "×"
    return text + (f" (median {statistics.median(sp):.2f}×)" if len(sp) > 1 else "")


def _probe_pair(rec: dict[str, Any]) -> str | None:
    """The CPU probe before and after a run (``bench.common.cpu_probe``), if recorded."""
    return fmt_probes(rec.get("probe_before_s"), rec.get("probe_after_s"))


def _probes(rec: dict[str, Any]) -> str:
    pair = _probe_pair(rec)
    return f" (CPU probe {pair} s)" if pair else ""


def _timed_out(s: Summary) -> float | None:
    """The timeout of a run that hit it, if every run of ``s`` did."""
    hits = [re.search(r"timed out after ([0-9.]+)", e) for e in s.errors]
    if s.runs or not hits or not all(hits):
        return None
    return min(float(h.group(1)) for h in hits if h)


def _fmt(x: float | None, nd: int = 1) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def _iters(r: dict[str, Any]) -> str:
    return " / ".join(str(st["iterations"]) for st in r["stages"])


def _stage_walls(r: dict[str, Any]) -> str:
    """Each homotopy stage's wall time in the run, in the order of ``_iters``."""
    return " / ".join(f"{st['wall_s']:.1f}" for st in r["stages"])


def _total_range(s: Summary) -> str:
    """' (total a–b)' when the runs took different numbers of iterations."""
    tot = [sum(st["iterations"] for st in r["stages"]) for r in s.ok_runs]
    return f" (total {min(tot)}–{max(tot)})" if tot and min(tot) != max(tot) else ""


def _conv(s: Summary) -> str:
    n = len(s.runs) + len(s.errors)
    word = "yes" if s.converged == n and n else ("no" if s.converged == 0 else "partly")
    extra = f", {len(s.errors)} crashed/timed out" if s.errors else ""
    return f"{word} ({s.converged}/{n}{extra})"


def linear_systems(ip: dict[str, float]) -> float:
    """All of IPOPT's time in solves with the KKT (augmented) system: the search directions
    (PDSystemSolverTotal, inertia corrections included) and the solves outside them (the
    restoration phase, least-squares multipliers). Older logs without the augmented-system
    timer fall back to the search directions."""
    return max(ip.get("aug_system", 0.0), ip["linear_system"])


def engine_table(sums: list[Summary]) -> str:
    cols = [
        "task",
        "scenario (N)",
        "converged",
        "IPOPT iterations per stage",
        "wall per stage [s]",
        "wall median [s] (min–max)",
        "process CPU [s]",
        "build [s]",
        "setup+decode [s]",
        "IPOPT total [s]",
        "f-evals [s] (% of IPOPT)",
        "linear systems [s] (outside search dir.)",
        "IPOPT rest [s]",
        "n",
        "m",
        "nnz J",
        "nnz H",
        "peak RSS [MB]",
        "CPU probe before / after [s]",
    ]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for s in sums:
        r = s.median_run()
        if r is None:
            lines.append(f"| {s.label} | {s.task} | {_conv(s)} |" + " – |" * (len(cols) - 3))
            continue
        walls = [x["wall_s"] for x in s.ok_runs]
        ip = r["ipopt"]
        tot = ip["ipopt_total"]
        ev = r["t_eval_s"]
        lin = linear_systems(ip)
        outside = max(lin - ip["linear_system"], 0.0)  # restoration phase, multiplier estimates
        rest = max(tot - ip["ipopt_fevals"] - lin, 0.0)
        setup = r["wall_s"] - r["build_s"] - tot
        share = f"{100 * ev / tot:.0f} %" if tot > 0 else "–"
        lines.append(
            f"| {s.label} | {s.task} ({r['N']}) | {_conv(s)} | {_iters(r)}{_total_range(s)} | "
            f"{_stage_walls(r)} | "
            f"{statistics.median(walls):.2f} ({min(walls):.2f}–{max(walls):.2f}) | "
            f"{_fmt(r.get('cpu_s'), 2)} | {r['build_s']:.2f} | {setup:.2f} | {tot:.2f} | "
            f"{ev:.2f} ({share}) | "
            f"{lin:.2f} ({outside:.2f}) | {rest:.2f} | {r['n']} | {r['m']} | "
            f"{r['nnz_jacobian']} | {r['nnz_hessian']} | {r['maxrss_mb']:.0f} | "
            f"{_probe_pair(r) or '–'} |"
        )
    return "\n".join(lines)


def guesses_table(sums: list[Summary]) -> str:
    """With ``solver.guesses`` > 1: each guess's outcome in the median run of each task (the
    engine table's wall covers every guess; its iterations are the chosen guess's)."""
    lines = [
        "| task | guess: objective (iterations, wall [s]) | chosen |",
        "|---|---|---|",
    ]
    for s in sums:
        r = s.median_run()
        if r is None or not r.get("guesses"):
            continue
        cells = []
        for g in r["guesses"]:
            if not g["success"]:
                flag = f", {g['status']}"
            else:
                flag = "" if g["checks_passed"] else ", checks fail"
            cells.append(
                f"{g['index']}: {g['objective']:.4g} ({g['iterations']}, "
                f"{g['wall_time_s']:.1f}{flag})"
            )
        lines.append(f"| {s.label} | {'; '.join(cells)} | {r['chosen_guess']} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def baseline_table(
    pairs: list[tuple[Summary, Summary, dict[str, Any] | None]], perturbed: bool = False
) -> str:
    """The baseline's row per task, beside the engine's median run, or with ``perturbed``
    (each pair from its own guess) beside the engine run of the baseline median's pair."""
    cols = [
        "task",
        "baseline converged",
        "iterations per stage (ours)",
        "objective (ours)",
        "baseline wall median [s]",
        "baseline process CPU [s]",
        "baseline build [s]",
        "baseline f-evals [s] (% of IPOPT)",
        "ours [s]",
        "ours / baseline",
        "speed-up",
        "speed-up run by run",
        "per iteration, ours vs baseline: IPOPT / f-evals [ms]",
        "same NLP at the guess (f, violation)",
        "peak RSS [MB]",
    ]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for eng, base, eq in pairs:
        rb = base.median_run()
        re_ = _paired_run(eng, rb) if perturbed else eng.median_run()
        if rb is None:
            limit = _timed_out(base)
            if limit is not None and eng.wall:
                # the limit bounds the whole child (imports, probes, build, solve), not its
                # wall: no ratio follows from it (a bound from it had been above the ratio
                # the same baseline's measured runs gave)
                lines.append(
                    f"| {eng.label} | not within {limit:g} s (its process) | – | – | – "
                    "| – | – | – | "
                    f"{eng.wall:.2f} | – | – | – | "
                    f"{_per_iter(eng.median_run())} vs – | {_eq_text(eq)} | – |"
                )
                continue
            err = _cell(base.errors[0]) if base.errors else "not run"
            lines.append(f"| {eng.label} | {err} |" + " – |" * (len(cols) - 2))
            continue
        tot = rb["ipopt"]["ipopt_total"]
        share = f"{100 * rb['t_eval_s'] / tot:.0f} %" if tot > 0 else "–"
        ratio = eng.wall / base.wall if (eng.wall and base.wall) else None
        ours_it = _iters(re_) if re_ else "–"
        lines.append(
            f"| {eng.label} | {_conv(base)} | {_iters(rb)} ({ours_it}) | {_objective(rb, re_)} | "
            f"{base.wall:.2f} | "
            f"{_fmt(rb.get('cpu_s'), 2)} | {rb['build_s']:.2f} | {rb['t_eval_s']:.2f} ({share}) | "
            f"{_fmt(eng.wall, 2)} | "
            f"{_fmt(ratio, 3)} | {_fmt(1 / ratio if ratio else None, 2)}× | "
            f"{_paired_text(paired_speedups(eng, base))} | "
            f"{_per_iter(re_)} vs {_per_iter(rb)} | {_eq_text(eq)} | "
            f"{rb['maxrss_mb']:.0f} |"
        )
    return "\n".join(lines)


def _paired_run(eng: Summary, rb: dict[str, Any] | None) -> dict[str, Any] | None:
    """The engine's run beside the baseline's median run ``rb`` in a ``--perturb`` table row:
    the one made back to back with it, from the same guess (the two medians could be of
    different seeds, and their iterations and objectives then compared different paths);
    the engine's median run if that one failed."""
    if rb is not None and "attempt" in rb:
        for r in eng.ok_runs:
            if r.get("attempt") == rb["attempt"]:
                return r
    return eng.median_run()


def _objective(rb: dict[str, Any], re_: dict[str, Any] | None) -> str:
    """Both plans' objectives: the two paths may end at different local solutions of the one
    NLP (one machine's round-off differs from another's), and a ratio of walls then compares
    unequal plans."""
    ours = f"{re_['objective']:.4g}" if re_ and "objective" in re_ else "–"
    return f"{rb['objective']:.4g} ({ours})" if "objective" in rb else f"– ({ours})"


def _per_iter(r: dict[str, Any] | None) -> str:
    if r is None:
        return "–"
    # every guess's iterations when solver.guesses > 1: the timers cover all of them (the
    # stages are the chosen guess's only: its iterations alone overstated the cost 2.6-fold)
    guesses = r.get("guesses") or []
    if len(guesses) > 1:
        its = sum(g["iterations"] for g in guesses)
    else:
        its = sum(st["iterations"] for st in r["stages"])
    if its == 0:
        return "–"
    return f"{1e3 * r['ipopt']['ipopt_total'] / its:.0f} / {1e3 * r['t_eval_s'] / its:.0f}"


def _eq_text(eq: dict[str, Any] | None) -> str:
    if not eq:
        return "not checked"
    df = abs(eq["guess_f_engine"] - eq["guess_f_baseline"]) / max(abs(eq["guess_f_engine"]), 1e-12)
    dv = abs(eq["guess_violation_engine"] - eq["guess_violation_baseline"])
    return f"rel. Δf {df:.0e}, Δviol {dv:.0e}, max Δg {eq['guess_g_max_abs_diff']:.0e}"


def solver_table(sums: list[Summary]) -> str:
    cols = [
        "task",
        "linear solver",
        "converged",
        "IPOPT iterations per stage",
        "wall median [s]",
        "IPOPT total [s]",
        "linear systems [s]",
        "f-evals [s]",
    ]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for s in sums:
        r = s.median_run()
        if r is None:
            err = _cell(s.errors[0]) if s.errors else "not run"
            lines.append(f"| {s.label} | {s.linear_solver} | {err} |" + " – |" * 5)
            continue
        status = r.get("status")
        if status == "Invalid_Option":  # the solver did not load: no run to time
            lines.append(f"| {s.label} | {s.linear_solver} | n/a (Invalid_Option) |" + " – |" * 5)
            continue
        ip = r["ipopt"]
        lines.append(
            f"| {s.label} | {s.linear_solver} | {_conv(s)} | {_iters(r)} | {s.wall:.2f} | "
            f"{ip['ipopt_total']:.2f} | {linear_systems(ip):.2f} | {r['t_eval_s']:.2f} |"
        )
    return "\n".join(lines)


def targets(pairs: list[tuple[Summary, Summary | None]]) -> str:
    out = []
    for eng, base in pairs:
        r = eng.median_run()
        n = len(eng.runs) + len(eng.errors)
        converges = eng.converged == n and n > 0
        checks: list[tuple[str, bool | None]] = [("converges", converges)]
        # the times of runs that did not converge (or timed out, left out of the medians)
        # measure no plan: undecided
        unplanned = "" if converges else ", of runs that did not all converge"
        if r is not None:
            tot = r["ipopt"]["ipopt_total"]
            wall_ok = eng.wall <= TARGET_WALL_S if converges else None
            checks.append((f"wall {eng.wall:.1f} s <= {TARGET_WALL_S:.0f} s{unplanned}", wall_ok))
            share = r["t_eval_s"] / tot if tot else 0.0
            share_ok = share <= TARGET_EVAL_SHARE if converges else None
            checks.append((f"f-evals {100 * share:.0f} % <= 15 %{unplanned}", share_ok))
        limit = _timed_out(base) if base is not None else None
        if base is not None and base.wall and eng.wall:
            sp = base.wall / eng.wall
            if not converges:
                checks.append((f"{sp:.2f}× the baseline >= 5×{unplanned}", None))
            elif base.converged < len(base.ok_runs):  # not like for like
                what = f"{sp:.2f}× the baseline, which did not converge, >= 5×"
                checks.append((what, None))
            else:
                what = f"{sp:.2f}× the baseline >= {TARGET_SPEEDUP:.0f}×"
                rb = base.median_run()
                fo, fb = (r or {}).get("objective"), (rb or {}).get("objective")
                if fo is not None and fb is not None and abs(fo - fb) > UNEQUAL_PLANS_REL * abs(fb):
                    what += f" (unequal plans: objective {fo:.4g}, the baseline's {fb:.4g})"
                if len(paired := paired_speedups(eng, base)) > 1:
                    what += f"; run by run {_paired_text(paired)}"
                checks.append((what, sp >= TARGET_SPEEDUP))
        elif limit is not None and eng.wall:
            what = f"the baseline did not finish within {limit:g} s (its whole process) >= 5×"
            checks.append((what, None))
        word = {True: "met", False: "MISSED", None: "undecided"}
        marks = "; ".join(f"{word[ok]}: {what}" for what, ok in checks)
        out.append(f"- {eng.label} ({eng.task}): {marks}")
    return "\n".join(out)


# ------------------------------------------------------------------------------- running
def run_benchmark(
    tasks: dict[str, str],
    runs: int,
    baseline_runs: int,
    linear_solvers: list[str],
    solver_runs: int,
    overrides: dict[str, Any],
    timeout_s: float,
    log: Callable[[str], None] = print,
    on_task: Callable[[dict[str, Any]], None] | None = None,
    perturb: float = 0.0,
    cache_dir: Path | None = None,
) -> dict[str, Any]:
    """Engine (R runs), baseline and linear solvers per task; ``on_task`` gets the results
    so far after each task (for partial output of long runs). With ``perturb`` > 0, run i
    (engine and baseline alike) starts from initial guesses multiplied by
    1 + perturb N(0, 1) with seed i + 1 (``bench.child.perturb_guesses``).

    ``cache_dir``: the engine's runs share this compile cache (``ECPLAN_COMPILE_CACHE``), and
    each task first gets one untimed engine run that fills it, so the timed runs load their
    compiled stage functions as a long-running worker does. Without it every run compiles
    (cold, the default). The baseline compiles nothing either way."""

    def seeded(i: int) -> list[str] | None:
        return ["--perturb", repr(perturb), "--seed", str(i + 1)] if perturb > 0 else None

    m = machine()
    cache_env = {"ECPLAN_COMPILE_CACHE": str(cache_dir)} if cache_dir is not None else None
    engines: list[Summary] = []
    bases: list[Summary] = []
    eqs: list[dict[str, Any] | None] = []
    solvers: list[Summary] = []

    def result() -> dict[str, Any]:
        return {
            "machine": m,
            "load_after": tuple(round(x, 2) for x in os.getloadavg()),
            "probe_after": cpu_probe(),
            "runs": runs,
            "baseline_runs": baseline_runs,
            "overrides": overrides,
            "perturb": perturb,
            "warm_cache": cache_dir is not None,
            "engine": engines,
            "baseline": bases,
            "equivalence": eqs,
            "solvers": solvers,
        }

    from worker.planning.library import load_scenario

    for task, label in tasks.items():
        own = load_scenario(task, overrides).solver.linear_solver  # the runs' own solver
        own_env = {**(SPRAL_ENV if own == "spral" else {}), **(cache_env or {})} or None
        eng = Summary(task, label, "engine", own)
        base = Summary(task, label, "baseline", own)
        eq = None
        n_base = baseline_runs
        if baseline_runs > 0:
            er = run_child("equivalence", task, overrides, timeout_s)
            if er.ok and "unavailable" in er.result:
                base.errors.append("n/a: " + er.result["unavailable"])
                n_base = 0
            eq = er.result if er.ok and n_base else None
            log(f"{label}: equivalence {'ok' if eq else (base.errors or [er.error])[-1]}")
        if cache_dir is not None and runs > 0:
            # every grid's stage functions (a solve leaves out those it cannot compile beside
            # its stages: A.2's coarse grid), then a solve for anything else it builds
            warm = run_child("compile", task, overrides, timeout_s, env=cache_env)
            log(f"{label}: every grid compiled into the cache: {warm.error or 'done'}")
            warm = run_child("engine", task, overrides, timeout_s, env=cache_env)
            log(f"{label}: untimed run to fill the compile cache: {warm.error or 'done'}")
        for i in range(max(runs, n_base)):  # interleaved: drifting load hits both
            if i < runs:
                run = run_child(
                    "engine", task, overrides, timeout_s, env=own_env, extra_args=seeded(i)
                )
                what = _absorb(eng, run)
                log(f"{label}: engine run {i + 1}/{runs}: {what}")
            if i < n_base:
                run = run_child("baseline", task, overrides, timeout_s, extra_args=seeded(i))
                what = _absorb(base, run)
                log(f"{label}: baseline run {i + 1}/{baseline_runs}: {what}")
        engines.append(eng)
        bases.append(base)
        eqs.append(eq)
        for ls in linear_solvers:
            s = Summary(task, label, "engine", ls)
            if ls == own and solver_runs <= runs:  # already measured above
                s.runs, s.errors = eng.runs[:solver_runs] or eng.runs, eng.errors
            else:
                env = {**(SPRAL_ENV if ls == "spral" else {}), **(cache_env or {})} or None
                ov = {**overrides, "solver.linear_solver": ls}
                for i in range(solver_runs):
                    run = run_child("engine", task, ov, timeout_s, env=env, extra_args=seeded(i))
                    what = _absorb(s, run)
                    log(f"{label}: {ls} run {i + 1}/{solver_runs}: {what}")
            solvers.append(s)
        if on_task is not None:
            on_task(result())
    return result()


def markdown(res: dict[str, Any]) -> str:
    m = res["machine"]
    ov = f"; overrides {json.dumps(res['overrides'])}" if res["overrides"] else ""
    if res.get("perturb"):
        ov += (
            f"; initial guesses multiplied by 1 + {res['perturb']:g} N(0, 1), seed = run number"
            " (iterations: the median run's per stage, then the total's range over the runs)"
        )
    if res.get("warm_cache"):
        ov += (
            "; compile cache warm (every grid's stage functions compiled first, as `ecplan "
            "compile` does, then one untimed engine run per task; the timed runs load them)"
        )
    parts = [
        header("Paper tasks", m, res["load_after"], res.get("probe_after")),
        f"R = {res['runs']} engine runs and {res['baseline_runs']} baseline runs per task, "
        f"each in a fresh process (OMP_NUM_THREADS=1){ov}.\n",
        engine_table(res["engine"]),
    ]
    guesses = guesses_table(res["engine"])
    if guesses:
        parts += ["\nGuesses (solver.guesses; the median run's):\n", guesses]
    if res["baseline_runs"]:
        parts += [
            "\nBaseline (casadi.Opti, MX per time step, no expand/map; same NLP, guess, "
            "options and stages):\n",
            baseline_table(
                list(zip(res["engine"], res["baseline"], res["equivalence"], strict=True)),
                perturbed=bool(res.get("perturb")),
            ),
        ]
    if res["solvers"]:
        parts += ["\nLinear solvers (engine):\n", solver_table(res["solvers"])]
    bases = res["baseline"] if res["baseline_runs"] else [None] * len(res["engine"])
    pairs = list(zip(res["engine"], bases, strict=True))
    parts += ["\nTargets:\n", targets(pairs)]
    return "\n".join(parts) + "\n"


def to_json(res: dict[str, Any]) -> dict[str, Any]:
    out = dict(res)
    for k in ("engine", "baseline", "solvers"):
        out[k] = [asdict(s) for s in res[k]]
    return out


def from_json(data: dict[str, Any]) -> dict[str, Any]:
    out = dict(data)
    out["machine"] = dict(data["machine"], load=tuple(data["machine"]["load"]))
    out["load_after"] = tuple(data["load_after"])
    for k in ("engine", "baseline", "solvers"):
        out[k] = [Summary(**s) for s in data[k]]
    return out


def write(res: dict[str, Any], md: Path | None, js: Path | None) -> None:
    if md:
        md.write_text(markdown(res))
    if js:
        js.write_text(json.dumps(to_json(res), indent=1, default=str))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.paper", description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", help="comma-separated scenario names (default: paper tasks)")
    ap.add_argument("--runs", "-R", type=at_least(1), default=3)
    ap.add_argument(
        "--baseline-runs", type=at_least(0), help="default: --runs; 0 skips the baseline"
    )
    ap.add_argument(
        "--linear-solvers",
        default="",
        help="'auto' (every one that loads), a comma list, or empty (MUMPS only, default)",
    )
    ap.add_argument("--solver-runs", type=at_least(1), default=1)
    ap.add_argument("--set", dest="sets", action="append", default=[], help="key=value")
    ap.add_argument(
        "--timeout", type=at_least(0, float, strict=True), default=1800.0, help="per run, seconds"
    )
    ap.add_argument(
        "--perturb",
        type=at_least(0, float),
        default=0.0,
        help="relative perturbation of the initial guesses, run i with seed i + 1 (e.g. 1e-12)",
    )
    ap.add_argument(
        "--warm-cache",
        action="store_true",
        help="engine runs share a compile cache that every grid's compile (`ecplan compile`) "
        "and one untimed run per task fill first (a worker whose cache was filled so); "
        "default: every run compiles",
    )
    ap.add_argument("--markdown", type=Path)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--render", type=Path, help="print the tables of an earlier --json file")
    a = ap.parse_args(argv)
    stop_on_sigterm()  # a child solve running is stopped with it
    if a.render:
        try:
            print(markdown(from_json(json.loads(a.render.read_text()))))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            why = exc.strerror if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"
            print(f"--render {a.render}: not a --json file of bench.paper ({why})", file=sys.stderr)
            return 2
        return 0
    if a.tasks is not None:
        names = [t.strip() for t in a.tasks.split(",") if t.strip()]
        known = paper_tasks()
        tasks = {n: known.get(n, n) for n in names}
    else:
        tasks = paper_tasks()
    if not tasks:
        why = (
            f"--tasks {a.tasks!r} names no task"
            if a.tasks is not None
            else "no paper tasks bundled"
        )
        print(why, file=sys.stderr)
        return 2
    for out in (a.markdown, a.json):  # before anything runs: not after half an hour
        if out is not None and (why := unwritable(out)):
            print(f"cannot write {out}: {why}", file=sys.stderr)
            return 2
    if problems := task_problems(list(tasks), a.sets):  # before any child runs: each
        print("\n".join(problems), file=sys.stderr)  # would only fail the same way
        return 2
    from worker.planning.library import parse_overrides

    if a.linear_solvers == "auto":
        lss = [ls for ls in LINEAR_SOLVERS if probe_linear_solver(ls)]
        print(f"linear solvers that load: {', '.join(lss)}", file=sys.stderr)
    else:
        lss = [x.strip() for x in a.linear_solvers.split(",") if x.strip()]
        if unknown := [x for x in lss if x not in LINEAR_SOLVERS]:  # before any child runs
            print(
                f"--linear-solvers: unknown {', '.join(map(repr, unknown))} "
                f"(known: {', '.join(LINEAR_SOLVERS)}, or 'auto')",
                file=sys.stderr,
            )
            return 2
    warm = tempfile.TemporaryDirectory(prefix="ecplan-cache-") if a.warm_cache else None
    with warm or contextlib.nullcontext():
        res = run_benchmark(
            tasks,
            a.runs,
            a.runs if a.baseline_runs is None else a.baseline_runs,
            lss,
            a.solver_runs,
            parse_overrides(a.sets),
            a.timeout,
            log=lambda s: print(s, file=sys.stderr, flush=True),
            on_task=lambda r: write(r, a.markdown, a.json),
            perturb=a.perturb,
            cache_dir=Path(warm.name) if warm else None,
        )
    print(markdown(res))
    write(res, a.markdown, a.json)
    # a run (engine, baseline, or a requested linear solver's) that crashed or timed out; a
    # solver or a baseline that is not available ("n/a") is a finding, not a failure
    crashed = any(
        not e.startswith("n/a")
        for s in [*res["engine"], *res["baseline"], *res["solvers"]]
        for e in s.errors
    )
    return 1 if crashed else 0


if __name__ == "__main__":
    sys.exit(main())

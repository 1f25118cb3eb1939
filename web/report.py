"""Markdown text of the report panel and the live panel (pure functions, tested directly)."""

from __future__ import annotations

from typing import Any

from worker.planning.result import PlanResult


def report_markdown(result: PlanResult) -> str:
    r = result.report
    ok = "converged" if r.success else "NOT converged"
    lines = [
        f"**{result.scenario.name}**: {ok} (`{r.status}`)",
        *(["", r.message] if not r.success else []),  # why, e.g. IPOPT's own reason
        "",
        "| | |",
        "|---|---|",
        f"| iterations | {r.iterations} |",
        f"| objective | {r.objective:.6g} |",
        f"| solve time | {r.wall_time_s:.2f} s |",
        f"| function evaluations | {r.time_in_function_evaluations_s:.2f} s |",
        f"| variables / constraints | {r.n_variables} / {r.n_constraints} |",
        f"| nnz Jacobian / Hessian | {r.nnz_jacobian} / {r.nnz_hessian} |",
        f"| max constraint violation | {r.max_constraint_violation:.2e} |",
        f"| knots | N = {len(result.trajectory.t) - 1}, T = {result.trajectory.t[-1]:g} s |",
    ]
    for s in r.stages:
        lines.append(
            f"| stage {s.index} {s.name} | {s.status}, {s.iterations} it, {s.wall_time_s:.1f} s |"
        )
    for g in r.guesses:
        mark = " (chosen)" if g.index == r.chosen_guess else ""
        lines.append(f"| guess {g.index}{mark} | {g.describe()} |")
    if r.screened_contacts:
        lines.append(f"| screened contacts | {', '.join(r.screened_contacts)} |")
    c = result.checks
    lines += [
        "",
        f"**Checks: {'all passed' if c.passed else 'FAILED'}**",
        "",
        "| check | value | tol | |",
        "|---|---|---|---|",
    ]
    for item in c.items:
        mark = "PASS" if item.passed else ("FAIL" + (f": {item.where}" if item.where else ""))
        lines.append(f"| {item.name} | {item.value:.3g} | {item.tolerance:.3g} | {mark} |")
    return "\n".join(lines)


def live_markdown(
    plan_id: str,
    state: str,
    progress: dict[str, Any] | None,
    snapshots: int,
    note: str = "",
) -> str:
    lines = [f"job `{plan_id}`: **{state}**"]
    if progress:
        stage = progress.get("stage_name") or progress.get("stage", 0)
        guess = f"guess {progress['guess']}, " if progress.get("guess") else ""
        lines += [
            "",
            f"{guess}iteration {progress.get('iteration', '?')}, stage {stage}",
            "",
            f"objective {_num(progress.get('objective'))}",
            "",
            f"inf_pr {_num(progress.get('inf_pr'))}, inf_du {_num(progress.get('inf_du'))}, "
            f"mu {_num(progress.get('mu'))}",
        ]
    lines += ["", f"snapshots received: {snapshots}"]
    if note:
        lines += ["", note]
    return "\n".join(lines)


def _num(v: Any) -> str:
    return f"{v:.3e}" if isinstance(v, int | float) else "-"

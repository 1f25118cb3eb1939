"""MUMPS's own statistics for one task, per homotopy stage: how many factorisations, what
they cost, and how their delayed pivots and flops grow within the stage.

    python -m bench.mumps TASK [--set KEY=JSON ...] [--timeout S]

One engine solve in a fresh ``bench.child`` process, with the scenario's IPOPT options plus
``mumps_print_level`` 2 (MUMPS's ICNTL(4): a statistics block for every analysis and
factorisation on stdout; ~10 MB for A.2). IPOPT runs MUMPS's analysis once per IPOPT call,
so the k-th analysis is the k-th stage. A stage whose factorisations grow from a few ms to
hundreds within it (A.2 before `mumps_scaling` 7: delayed pivots to 45 000 and more) shows a
scaling or pivoting problem, not a slow machine (bench/HISTORY.md, twenty-fifth session).
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.common import at_least, parse_overrides_or_exit, run_child

_NUMBER = r"([-+]?\d+(?:\.\d*)?(?:[DEde][-+]?\d+)?)"
_PATTERNS = {
    "analysis": re.compile(r"Elapsed time in analysis driver\s*=\s*" + _NUMBER),
    "flops": re.compile(r"Operations in node elimination\s*=\s*" + _NUMBER),
    "scaling": re.compile(r"ICNTL\s*\(8\) Scaling effectively used\s*=\s*" + _NUMBER),
    "delayed": re.compile(r"Number of delayed pivots\s*=\s*" + _NUMBER),
    "factorisation": re.compile(r"Elapsed time in factorization driver\s*=\s*" + _NUMBER),
    "solve": re.compile(r"Elapsed time in solve driver\s*=\s*" + _NUMBER),
}


def _float(text: str) -> float:
    return float(text.replace("D", "e").replace("d", "e"))


@dataclass
class Analysis:
    """The factorisations (and back-solves) after one MUMPS analysis: one IPOPT call."""

    factorisations_s: list[float] = field(default_factory=list)
    delayed: list[int] = field(default_factory=list)
    flops: list[float] = field(default_factory=list)
    scaling: set[int] = field(default_factory=set)
    solves_s: list[float] = field(default_factory=list)

    def row(self) -> dict[str, Any]:
        f = self.factorisations_s
        return {
            "factorisations": len(f),
            "factorisation_s": sum(f),
            "first_ms": 1e3 * f[0] if f else 0.0,
            "largest_ms": 1e3 * max(f, default=0.0),
            "delayed_first": self.delayed[0] if self.delayed else 0,
            "delayed_largest": max(self.delayed, default=0),
            "flops_first": self.flops[0] if self.flops else 0.0,
            "flops_largest": max(self.flops, default=0.0),
            "scaling": sorted(self.scaling),
            "solves": len(self.solves_s),
            "solve_s": sum(self.solves_s),
        }


def parse_mumps(text: str) -> list[Analysis]:
    """MUMPS's statistics (ICNTL(4) = 2) grouped by analysis. Within a factorisation's
    block the flops, scaling and delayed pivots come before its elapsed time, which closes
    it; values before the first analysis are dropped."""
    out: list[Analysis] = []
    pending: dict[str, float] = {}
    for line in text.splitlines():
        for key, pattern in _PATTERNS.items():
            m = pattern.search(line)
            if not m:
                continue
            value = _float(m.group(1))
            if key == "analysis":
                out.append(Analysis())
                pending.clear()
            elif not out:
                pass  # before the first analysis
            elif key == "factorisation":
                cur = out[-1]
                cur.factorisations_s.append(value)
                cur.delayed.append(int(pending.get("delayed", 0)))
                cur.flops.append(pending.get("flops", 0.0))
                if "scaling" in pending:
                    cur.scaling.add(int(pending["scaling"]))
                pending.clear()
            elif key == "solve":
                out[-1].solves_s.append(value)
            else:
                pending[key] = value
            break
    return out


def table(rows: list[dict[str, Any]], stages: list[dict[str, Any]]) -> str:
    """Markdown: a row per analysis, named after its stage where they pair up one to one."""
    named = len(stages) == len(rows)
    head = (
        "| stage | iterations | factorisations | factorisation [s] | one: first → largest [ms] "
        "| delayed pivots: first → largest | flops: first → largest | scaling (ICNTL(8)) "
        "| back-solves | back-solve [s] |"
    )
    lines = [head, "|" + "---|" * 10]
    for i, r in enumerate(rows):
        name = stages[i]["name"] if named else f"analysis {i + 1}"
        its = str(stages[i]["iterations"]) if named else "–"
        lines.append(
            f"| {name} | {its} | {r['factorisations']} | {r['factorisation_s']:.2f} "
            f"| {r['first_ms']:.1f} → {r['largest_ms']:.1f} "
            f"| {r['delayed_first']} → {r['delayed_largest']} "
            f"| {r['flops_first']:.2e} → {r['flops_largest']:.2e} "
            f"| {', '.join(str(s) for s in r['scaling']) or '–'} "
            f"| {r['solves']} | {r['solve_s']:.2f} |"
        )
    total = sum(r["factorisation_s"] for r in rows)
    lines.append("")
    lines.append(
        f"{sum(r['factorisations'] for r in rows)} factorisations in {total:.2f} s, "
        f"{sum(r['solves'] for r in rows)} back-solves in "
        f"{sum(r['solve_s'] for r in rows):.2f} s"
        + ("" if named else f" ({len(rows)} analyses for {len(stages)} stages: not paired)")
    )
    return "\n".join(lines)


def _overrides(task: str, sets: list[str]) -> dict[str, Any]:
    """``--set`` overrides, with ``mumps_print_level`` 2 added to the scenario's own
    ``solver.ipopt`` (an override of ``solver.ipopt`` replaces the dict)."""
    from worker.planning.library import load_scenario

    overrides = parse_overrides_or_exit([task], sets)
    sc = load_scenario(task, overrides or None)
    overrides["solver.ipopt"] = {**sc.solver.ipopt, "mumps_print_level": 2}
    return overrides


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.mumps", description=__doc__.split("\n")[0])
    ap.add_argument("task", help="a bundled scenario, e.g. capsule_gripper")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=JSON")
    ap.add_argument(
        "--timeout",
        type=at_least(0, float, strict=True),
        default=1800.0,
        help="seconds for the solve",
    )
    args = ap.parse_args(argv)
    overrides = _overrides(args.task, args.sets)
    with tempfile.TemporaryDirectory(prefix="ecplan-mumps-") as tmp:
        log = Path(tmp) / "child.log"
        run = run_child("engine", args.task, overrides, args.timeout, log_to=log)
        text = log.read_text(errors="replace") if log.exists() else ""
    if not run.ok:
        print(f"{args.task}: the solve did not finish: {run.error}", file=sys.stderr)
        return 1
    res = run.result
    rows = [a.row() for a in parse_mumps(text)]
    print(
        f"{args.task}: {res['status']}, {sum(s['iterations'] for s in res['stages'])} "
        f"iterations, {res['wall_s']:.2f} s (with MUMPS printing), "
        f"MUMPS options {overrides['solver.ipopt']}\n"
    )
    print(table(rows, res["stages"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

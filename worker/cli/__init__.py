"""The ``ecplan`` command line. Planning commands live here; the service and viewer commands
are registered by ``worker.cli.service_cmds`` and ``worker.cli.viewer_cmds``."""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, NoReturn

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from worker.cli.output import echo, mute_closed_pipes

if TYPE_CHECKING:
    from worker.planning.result import PlanResult
    from worker.planning.scenario import Scenario

# One numeric thread per process, before casadi/numpy load: concurrency here means processes,
# and a solve is then reproducible bit for bit (IPOPT's path through a nonconvex problem
# depends on the order of floating-point sums, which threaded BLAS changes).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="ecplan: contact-rich plans.",
    rich_markup_mode="markdown",  # a docstring's paragraphs are reflowed, not broken at its lines
)


class _Console(Console):
    def on_broken_pipe(self) -> None:
        """The reader went away (``| head``): print nothing more and go on, so that what the
        command does (``plan`` writes its result) and its exit code do not depend on the
        pipe. (rich's own answer is exit 1.)"""
        self.quiet = True
        mute_closed_pipes()


console = _Console(stderr=True)

EXIT_OK, EXIT_INVALID, EXIT_NOT_CONVERGED = 0, 2, 3
EXIT_INTERRUPTED = 130  # Ctrl-C, as a shell reports a process that SIGINT ended


@app.command()
def scenarios() -> None:
    """List the bundled scenarios."""
    from worker.planning.library import list_scenarios, load_scenario

    for name in list_scenarios():
        desc = load_scenario(name).description
        short = desc if len(desc) <= 90 else desc[:87].rsplit(" ", 1)[0] + " ..."
        echo(f"{name:28s} {short}")


@app.command()
def show(name: str) -> None:
    """Print a bundled scenario as JSON."""
    from worker.planning.library import scenario_dict

    try:
        echo(json.dumps(scenario_dict(name), indent=2))
    except KeyError as exc:
        console.print(f"[red]{exc.args[0]}[/red]")
        raise typer.Exit(EXIT_INVALID) from None


@app.command()
def schema() -> None:
    """Print the scenario JSON Schema."""
    from worker.planning.scenario import scenario_json_schema

    echo(json.dumps(scenario_json_schema(), indent=2))


def _print_report(result) -> None:  # noqa: ANN001 - PlanResult, imported lazily
    r = result.report
    t = Table(title=f"solve report: {result.scenario.name}", show_header=False)
    # the plan's verdict first: the row had read "success True" above failed checks, and
    # report.success is IPOPT's convergence alone
    for k, v in [
        ("plan", result.problem() or "valid: IPOPT converged and every check passed"),
        ("IPOPT converged", r.success),
        ("status", r.status),
        ("message", r.message),
        ("iterations", r.iterations),
        ("objective", f"{r.objective:.6g}"),
        ("wall time [s]", f"{r.wall_time_s:.2f}"),
        ("function evaluations [s]", f"{r.time_in_function_evaluations_s:.2f}"),
        ("variables n", r.n_variables),
        ("constraints m", r.n_constraints),
        ("max constraint violation", f"{r.max_constraint_violation:.2e}"),
    ]:
        t.add_row(escape(k), escape(str(v)))  # text, not markup: "[s]" was dropped as a tag
    for s in r.stages:
        t.add_row(
            escape(f"stage {s.index} {s.name}"),
            escape(f"{s.status}, {s.iterations} it, {s.wall_time_s:.1f} s"),
        )
    for g in r.guesses:  # solver.guesses > 1
        chosen = " (chosen)" if g.index == r.chosen_guess else ""
        t.add_row(f"guess {g.index}{chosen}", escape(g.describe()))
    if r.screened_contacts:  # solver.screen_distance
        t.add_row("screened contacts", escape(", ".join(r.screened_contacts)))
    console.print(t)
    worst = sorted(r.constraint_groups, key=lambda g: -g.max_violation)[:5]
    if worst and worst[0].max_violation > 0:
        g = Table(title="largest violations by constraint group")
        g.add_column("group")
        g.add_column("size", justify="right")
        g.add_column("max violation", justify="right")
        for grp in worst:
            g.add_row(escape(grp.name), str(grp.size), f"{grp.max_violation:.2e}")
        console.print(g)
    _print_checks(result.checks)


def _print_checks(checks) -> None:  # noqa: ANN001
    t = Table(title="independent checks (numpy)")
    for col in ("check", "value", "tolerance", "passed"):
        t.add_column(col)
    for c in checks.items:
        mark = "[green]yes[/green]" if c.passed else "[red]NO[/red]"
        t.add_row(escape(c.name), f"{c.value:.3e}", f"{c.tolerance:.1e}", mark)
    console.print(t)
    for c in checks.items:  # where each failed check found its value, and what it measures
        if not c.passed:
            where = f" at {c.where}" if c.where else ""
            console.print(f"[red]{escape(c.name)}[/red]{escape(where)}: {escape(c.detail)}")
    console.print("checks passed" if checks.passed else "[red]checks FAILED[/red]")


def scenario_errors_exit(exc: Exception) -> NoReturn:
    """Print a ScenarioError's problems, one a line, and exit with EXIT_INVALID."""
    console.print("[red]invalid scenario[/red]")
    for e in exc.errors:  # type: ignore[attr-defined]
        console.print(f"  {escape(e['message'])}")
    raise typer.Exit(EXIT_INVALID) from None


def load_or_exit(scenario: str, set_: list[str] | None):  # noqa: ANN202 - a Scenario, imported lazily
    """The scenario with the ``--set key=value`` overrides (values as JSON where they parse);
    exits with EXIT_INVALID and the problems if it is invalid or unknown, or its objects'
    rest heights are (``guess.settle``: for ``compile`` and ``serve --precompile`` too,
    before anything starts)."""
    from worker.planning.guess import settle
    from worker.planning.library import load_scenario, split_overrides
    from worker.planning.scenario import ScenarioError

    overrides, bad = split_overrides(set_ or [])  # every problem at once, these first
    try:
        sc = load_scenario(scenario, overrides)
        if sc.contact_model.type == "penalty":
            settle(sc)  # what the start heights tell (the engine settles again): up front
    except ScenarioError as exc:
        scenario_errors_exit(ScenarioError([*bad, *exc.errors]))
    except KeyError as exc:
        for e in bad:
            console.print(f"[red]{escape(e['message'])}[/red]")
        console.print(f"[red]{exc.args[0]}[/red]")
        raise typer.Exit(EXIT_INVALID) from None
    if bad:
        scenario_errors_exit(ScenarioError(bad))
    return sc


def writable_or_exit(out: Path) -> Path:
    """``out`` once its directory exists and it can be written there; else exits with
    EXIT_INVALID saying why, before a solve whose result could not be kept."""
    from worker.files import ensure_dir

    try:
        ensure_dir(out.parent)
    except OSError as exc:
        problem = exc.strerror
        console.print(f"[red]cannot write the result to {out}: {problem}[/red]")
        raise typer.Exit(EXIT_INVALID) from None
    if out.is_dir():
        problem = "it is a directory"
    elif out.exists() and not out.is_file():
        problem = "it is not a regular file"
    elif out.exists() and not os.access(out, os.W_OK):
        problem = "it is not writable"
    elif (problem := _cannot_create_in(out.parent)) is None:
        return out
    console.print(f"[red]cannot write the result to {out}: {problem}[/red]")
    raise typer.Exit(EXIT_INVALID)


def _cannot_create_in(directory: Path) -> str | None:
    """Why no file can be made in ``directory``, found by making one (os.access says yes to
    root everywhere, also in /proc or on a read-only mount); None if one can."""
    import tempfile

    try:
        fd, name = tempfile.mkstemp(dir=directory, prefix=".ecplan-", suffix=".tmp")
    except OSError as exc:
        return f"{directory} is not writable ({exc.strerror})"
    os.close(fd)
    os.unlink(name)
    return None


def write_atomically(out: Path, text: str) -> None:
    """``out`` holds ``text`` (UTF-8) or, if writing fails, what it held before
    (``worker.files.replace_file``)."""
    from worker.files import replace_file

    replace_file(out, text.encode("utf-8"))


@app.command()
def plan(
    scenario: Annotated[
        str,
        typer.Argument(
            help="Bundled scenario name, or path to a scenario JSON file or to a result file "
            "(its scenario is planned again)."
        ),
    ],
    output: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "-o",
            help="Result JSON (default: results/NAME.json, NAME the scenario's name; not the "
            "input result file itself).",
        ),
    ] = None,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="No progress line and no report.")
    ] = False,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Override, e.g. --set horizon.N=40")
    ] = None,
    processes: Annotated[
        int,
        typer.Option(
            "--processes",
            "-j",
            min=0,
            help="With solver.guesses > 1: guesses solved at a time, each in a process of its "
            "own (0: one per core).",
        ),
    ] = 0,
) -> None:
    """Solve a scenario, print the report and checks, write the result JSON."""
    sc = load_or_exit(scenario, set_)
    default = Path("results") / f"{sc.name}.json"
    if output is None:
        with contextlib.suppress(OSError):  # either missing: nothing to overwrite
            if default.samefile(scenario):  # a plan's result planned again, e.g. with --set
                console.print(
                    f"[red]{escape(scenario)} is the default output (results/NAME.json) itself: "
                    "give --output to plan it again (it would have been overwritten)[/red]"
                )
                raise typer.Exit(EXIT_INVALID)
    out = writable_or_exit(output or default)

    from worker.planning.scenario import ScenarioError

    try:
        result = _solve_for_plan(sc, quiet, processes)
    except ScenarioError as exc:  # what only the engine can tell, e.g. an unbalanced rest_on
        scenario_errors_exit(exc)
    except KeyboardInterrupt:  # Ctrl-C: the solve stops at its next iteration (or never began)
        kept = "kept as it was" if out.exists() else "not written"
        console.print(f"[red]interrupted: the solve stopped; {out} {kept}[/red]")
        raise typer.Exit(EXIT_INTERRUPTED) from None
    try:  # before the report: its reader may be gone (`| head`), the solve is done
        write_atomically(out, result.model_dump_json())
    except OSError as exc:
        console.print(f"[red]cannot write the result to {out}: {exc.strerror or exc}[/red]")
        raise typer.Exit(EXIT_INVALID) from None
    if not quiet:
        _print_report(result)
    console.print(f"result written to {out}")
    ok = result.report.success and result.checks.passed
    raise typer.Exit(EXIT_OK if ok else EXIT_NOT_CONVERGED)


def _solve_for_plan(sc: Scenario, quiet: bool, processes: int) -> PlanResult:
    """``plan``'s solve, with a live line of progress unless ``quiet``."""
    from worker.planning import solve_scenario
    from worker.planning.solve import usable_cores

    status = console.status("building NLP ...", spinner="dots")

    def progress(info, _snapshot=None) -> None:  # noqa: ANN001
        guess = f"guess {info.guess}  " if sc.solver.guesses > 1 else ""
        status.update(
            f"{guess}stage {info.stage} {info.stage_name}  it {info.iteration:5d}  "
            f"obj {info.objective: .4e}  inf_pr {info.inf_pr:.2e}  inf_du {info.inf_du:.2e}"
        )

    processes = processes or usable_cores()
    if quiet:
        return solve_scenario(sc, processes=processes)
    with status:
        return solve_scenario(sc, on_iteration=progress, processes=processes)


@app.command()
def compile(  # noqa: A001 - the command's name
    scenario: Annotated[str, typer.Argument(help="Bundled scenario name or path to a JSON file.")],
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Override, e.g. --set horizon.N=40")
    ] = None,
) -> None:
    """Compile a scenario's stage functions into the compile cache.

    Every grid a solve of the scenario takes goes into the compile cache
    ($ECPLAN_COMPILE_CACHE, else ~/.cache/ecplan/compiled), so that later solves in any
    process load them: e.g. before starting workers. A solve compiles only what fits beside
    its stages (A.2's coarse grid never gets compiled there)."""
    compile_into_cache([load_or_exit(scenario, set_)])


def require_compile_cache() -> Path:
    """The compile cache's directory; exits with EXIT_INVALID where it is off (nothing that
    is compiled would be kept)."""
    from worker.planning.derivatives import compile_cache

    cache = compile_cache()
    if cache is None:
        console.print("[red]the compile cache is off (ECPLAN_COMPILE_CACHE): nothing to keep[/red]")
        raise typer.Exit(EXIT_INVALID)
    try:
        cache.mkdir(parents=True, exist_ok=True)
        usable = os.access(cache, os.W_OK | os.X_OK)
        why = "not writable"
    except OSError as exc:
        usable = False
        why = "not a directory" if cache.exists() else f"unusable ({exc.strerror})"
    if not usable:  # every library would be compiled and then thrown away
        console.print(f"[red]the compile cache {cache} (ECPLAN_COMPILE_CACHE) is {why}[/red]")
        raise typer.Exit(EXIT_INVALID)
    return cache


def compile_into_cache(scenarios: list[Scenario]) -> None:
    """``solve.precompile`` of each scenario, its grids and the cache's count echoed; exits
    with EXIT_INVALID where the compile cache is off (``require_compile_cache``)."""
    from worker.planning.solve import precompile

    cache = require_compile_cache()

    def kept() -> set[str]:
        return {f.name for f in cache.glob("*.so")} if cache.is_dir() else set()

    before = seen = kept()
    for sc in scenarios:
        for grid in precompile(sc):
            screened = f", {len(grid['screened'])} contacts screened" if grid["screened"] else ""
            echo(f"{sc.name}: N = {grid['N']}{screened}: {grid['seconds']:.1f} s")
        if not kept() - seen:  # "0 new" alone had read as a failure
            echo(
                f"{sc.name}: nothing new to keep (cached already, or grids small enough to be "
                "built quickly at each solve, which the cache does not keep)"
            )
        seen = kept()
    after = kept()
    # by name: the cache's pruning of the least recently used must not read as "-5 new"
    echo(f"{cache}: {len(after)} compiled libraries ({len(after - before)} new)")


@app.command()
def check(result_file: Path) -> None:
    """Re-run the independent checks on a saved result."""
    from worker.cli.viewer_cmds import load_result
    from worker.planning.checks import check_result

    result = load_result(result_file)
    checks = check_result(result.scenario, result.trajectory)
    _print_checks(checks)
    raise typer.Exit(EXIT_OK if checks.passed else EXIT_NOT_CONVERGED)


for _mod in ("worker.cli.service_cmds", "worker.cli.viewer_cmds", "worker.cli.bench_cmds"):
    try:
        importlib.import_module(_mod).register(app)
    except ModuleNotFoundError as exc:  # a part not built yet
        if exc.name != _mod:
            raise


def main() -> None:
    sys.exit(app())

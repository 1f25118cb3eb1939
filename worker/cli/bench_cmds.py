"""``ecplan bench``: the benchmarks of ``bench/`` (issue 7), from a source checkout.

``bench`` is not part of the installed package; this command finds it next to the
``worker`` package (an editable install or a checkout) or in the current directory.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from typing import Annotated

import typer

KINDS = {k: f"bench.{k}" for k in ("paper", "throughput", "replay", "kkt", "mumps")}


def _bench_root() -> Path | None:
    import worker

    for root in (Path(worker.__file__).resolve().parents[1], Path.cwd()):
        if (root / "bench" / "paper.py").is_file():
            return root
    return None


def register(app: typer.Typer) -> None:
    @app.command(
        # --help goes to the benchmark named (its own options), or, with none named, here
        context_settings={
            "allow_extra_args": True,
            "ignore_unknown_options": True,
            "help_option_names": [],
        },
        help="Benchmarks: `ecplan bench paper [--runs R --tasks ...]` (paper tasks, engine "
        "vs baseline, linear solvers) or `ecplan bench throughput [-K 8]` (the service, 1 vs "
        "2 workers) or `ecplan bench replay capture|run|curvature ...` (one homotopy stage's "
        "IPOPT call again, with other options, or its Hessian by constraint group) or "
        "`ecplan bench kkt|mumps TASK` (fixed-work factorisations, MUMPS's statistics). Options "
        "after the kind go to `python -m bench.<kind> --help`.",
    )
    def bench(
        ctx: typer.Context,
        kind: Annotated[str | None, typer.Argument(help=" | ".join(KINDS))] = None,
    ) -> None:
        if kind in (None, "--help", "-h") and (kind or not ctx.args or "--help" in ctx.args):
            # a bare `ecplan bench` is a question, not the whole paper benchmark (every paper
            # task, R = 3 and the baseline: the better part of an hour on 2 cores)
            typer.echo(ctx.get_help())
            raise typer.Exit(0)
        kind = kind or "paper"
        if kind not in KINDS:
            typer.echo(f"unknown benchmark '{kind}': one of {', '.join(KINDS)}", err=True)
            raise typer.Exit(2)
        root = _bench_root()
        if root is None:
            typer.echo(
                "the benchmarks live in bench/ of an ecplan source checkout, which this "
                "installation does not include: run `ecplan bench` (or `python -m bench.paper`) "
                "from the repository root",
                err=True,
            )
            raise typer.Exit(2)
        if str(root) not in sys.path:
            sys.path.insert(0, str(root))
        module = importlib.import_module(KINDS[kind])
        raise typer.Exit(module.main(list(ctx.args)))

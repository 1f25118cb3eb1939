"""Viewer commands of the ``ecplan`` CLI: ``viewer``, ``view`` and ``figure``.

Registered by ``worker.cli`` through :func:`register`. Nothing here imports casadi."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from worker.cli.output import echo


def load_result(path: Path):  # noqa: ANN202 - PlanResult, imported lazily
    """The plan result in ``path``; exits 2 saying what is wrong (each field by its path)
    where the file cannot be read or is not a result (``view``, ``figure``, ``check``)."""
    from pydantic import ValidationError

    from worker.planning.result import PlanResult
    from worker.planning.scenario import format_errors

    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        typer.echo(f"cannot read {path}: {exc.strerror or exc}", err=True)
        raise typer.Exit(2) from None
    except UnicodeDecodeError as exc:
        typer.echo(f"{path} is not an ecplan result: not UTF-8 text ({exc.reason})", err=True)
        raise typer.Exit(2) from None
    try:
        return PlanResult.model_validate_json(text)
    except ValidationError as exc:
        if _is_scenario(text):  # its every field had been listed as a result's problem
            typer.echo(
                f"{path} is a scenario, not a result: plan it (ecplan plan {path}), then use "
                "the result file",
                err=True,
            )
            raise typer.Exit(2) from None
        problems = [e["message"] for e in format_errors(exc, PlanResult)]
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        typer.echo(
            f"{path} is not an ecplan result:\n  " + "\n  ".join(problems[:20]) + more, err=True
        )
        raise typer.Exit(2) from None


def _is_scenario(text: str) -> bool:
    """Whether ``text`` is a valid scenario's JSON."""
    from pydantic import ValidationError

    from worker.planning.scenario import Scenario

    try:
        Scenario.model_validate_json(text)
    except (ValidationError, ValueError):
        return False
    return True


def port_free_or_exit(host: str, port: int) -> None:
    """Exit 2 where ``host:port`` is taken: viser would move to the next free port, and the
    URL printed would be another server's."""
    from worker.cli.service_cmds import port_problem

    if why := port_problem(host, port):
        hint = "choose another (--port)" if "in use" in why else "check --host"
        typer.echo(f"{why}: {hint}", err=True)
        raise typer.Exit(2)


def viewer(
    api: Annotated[str, typer.Option("--api", help="Base URL of the planning API.")] = (
        "http://127.0.0.1:8000"
    ),
    host: Annotated[str, typer.Option("--host")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", "-p", min=1, max=65535)] = 8080,
    job: Annotated[str | None, typer.Option("--job", help="Open this job id in new tabs.")] = None,
    api_key: Annotated[
        str | None, typer.Option("--api-key", envvar="ECPLAN_API_KEY", help="Bearer key.")
    ] = None,
) -> None:
    """Serve the viewer page for the API's jobs (live streaming and playback)."""
    from urllib.parse import urlsplit

    from web.app import ViewerApp
    from web.client import ApiClient

    try:
        parts = urlsplit(api)
        ok = parts.scheme in ("http", "https") and bool(parts.hostname)
        parts.port  # noqa: B018 - raises ValueError on a port that is no number or > 65535
    except ValueError:
        ok = False
    if not ok:
        typer.echo(f"--api {api!r} is not an http(s) URL, e.g. http://127.0.0.1:8000", err=True)
        raise typer.Exit(2)
    port_free_or_exit(host, port)
    app = ViewerApp(host=host, port=port, api=ApiClient(api, api_key=api_key), plan_id=job)
    echo(f"viewer: {app.url}  (API {api})")
    app.serve_forever()


def view(
    result_file: Annotated[Path, typer.Argument(help="A result JSON written by `ecplan plan`.")],
    host: Annotated[str, typer.Option("--host")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", "-p", min=1, max=65535)] = 8080,
    export: Annotated[
        Path | None,
        typer.Option("--export", help="Write a self-contained .html or .viser and exit."),
    ] = None,
) -> None:
    """Show a saved result in the browser (or export it with --export)."""
    result = load_result(result_file)
    if export is not None:
        from web.export import export_plan

        try:
            out = export_plan(result, export)
        except ValueError as exc:
            typer.echo(str(exc), err=True)
            raise typer.Exit(2) from None
        except OSError as exc:  # /proc, a read-only mount, a path through a file
            typer.echo(f"cannot write {export}: {exc.strerror or exc}", err=True)
            raise typer.Exit(2) from None
        echo(f"exported {out}")
        return
    from web.app import ViewerApp

    port_free_or_exit(host, port)
    app = ViewerApp(host=host, port=port, result=result)
    echo(f"viewer: {app.url}")
    app.serve_forever()


def figure(
    result_file: Annotated[Path, typer.Argument(help="A result JSON written by `ecplan plan`.")],
    output: Annotated[Path, typer.Option("--output", "-o")] = Path("figure.png"),
    # the bounds as web.figure checks them (not imported here: matplotlib is slow to load)
    frames: Annotated[int, typer.Option("--frames", help="Filmstrip snapshots, 1-24.")] = 5,
    dpi: Annotated[int, typer.Option("--dpi", help="Dots per inch, 20-600.")] = 120,
) -> None:
    """Paper-style static figure: force and coordinate panels plus a filmstrip."""
    result = load_result(result_file)
    from web.figure import render_figure

    try:
        out = render_figure(result, output, frames=frames, dpi=dpi)
    except ValueError as exc:  # the output's format or place, frames, dpi: before drawing
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from None
    except OSError as exc:  # /proc, a read-only mount, a path through a file
        typer.echo(f"cannot write {output}: {exc.strerror or exc}", err=True)
        raise typer.Exit(2) from None
    echo(f"figure written to {out}")


def register(app: typer.Typer) -> None:
    app.command("viewer")(viewer)
    app.command("view")(view)
    app.command("figure")(figure)

"""The CLI's output on stdout, which a reader may close early (``ecplan scenarios | head -1``)."""

from __future__ import annotations

import contextlib
import os
import sys

import typer


def mute_closed_pipes() -> None:
    """stdout and stderr to /dev/null, so that Python's flush at exit does not fail again on
    the closed pipe (and turn the exit code into 1)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            os.dup2(devnull, stream.fileno())


def echo(text: str) -> None:
    """Print a line of the command's output on stdout. When the reader has gone away the rest
    goes nowhere and the command goes on and ends as it would have: its exit code does not
    depend on the pipe (click's answer to a closed pipe is exit 1)."""
    try:
        typer.echo(text)
        sys.stdout.flush()
    except BrokenPipeError:
        mute_closed_pipes()

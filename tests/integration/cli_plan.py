"""Plan a bundled scenario through the real CLI (a fresh process), as a user would."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from worker.planning.result import PlanResult


def plan_via_cli(
    name: str, out_dir: Path, timeout: float, env: dict[str, str] | None = None
) -> tuple[int, PlanResult]:
    """`ecplan plan NAME --output ... --quiet` (``env``: variables added to this process's
    environment): the exit code and the written result."""
    out = out_dir / f"{name}.json"
    p = subprocess.run(
        [sys.executable, "-m", "worker.cli", "plan", name, "--output", str(out), "--quiet"],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )
    return p.returncode, PlanResult.model_validate_json(out.read_text())

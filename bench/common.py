"""Shared pieces: the machine, child processes, IPOPT's timing statistics."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
# IPOPT's own timers: printed at print_level >= 3 (J_SUMMARY) after each solve.
IPOPT_EXTRA = {"print_timing_statistics": "yes", "print_level": 3}


def cpu_model() -> str:
    """The CPU's model name, with its family and model numbers where /proc/cpuinfo has them
    ("AMD EPYC (family 25, model 1)"): machines of one kind here carry one name over several
    generations, whose speeds differ two to three times."""
    try:
        info: dict[str, str] = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
            if not key.strip():
                break  # the first processor's block
        if "model name" in info:
            name = info["model name"]
            if "cpu family" in info and "model" in info:
                name += f" (family {info['cpu family']}, model {info['model']})"
            return name
    except OSError:
        pass
    return platform.processor() or "unknown"


def compilers() -> str:
    """The C compilers the engine's ``compiled`` derivatives use (the optimising one, and the
    quick one whose builds run the stages while the first still works: without it those
    stages run in CasADi's VM: A.2's function evaluations took 8.0 s, 22 % of IPOPT's time,
    against 3.8 s, 12 %, with tcc on the same machine)."""
    from worker.planning.derivatives import c_compiler, quick_compiler

    cc, quick = c_compiler(), quick_compiler()
    return (
        f"C compiler {Path(cc).name if cc else 'none (CasADi VM)'}, quick compiler "
        f"{Path(quick).name if quick else 'none (interim stages in CasADi VM)'}"
    )


def at_least(lo: float, kind: type = int, strict: bool = False) -> Callable[[str], Any]:
    """An argparse ``type``: a number of ``kind`` >= ``lo`` (> ``lo`` if ``strict``), so that
    a count of 0 or a negative time is refused by the option's name, not run."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number: {text}")
        if value < lo or (strict and value == lo):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {lo:g}: {text}")
        return value

    return parse


def json_object(text: str) -> dict[str, Any]:
    """An argparse ``type``: a JSON object (a ``--variant``)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc.msg} at {exc.pos}): {text}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object: {text}")
    return value


def count_list(text: str) -> list[int]:
    """An argparse ``type``: a comma list of counts >= 1 (e.g. worker counts ``1,2``)."""
    out = [at_least(1)(x.strip()) for x in text.split(",") if x.strip()]
    if not out:
        raise argparse.ArgumentTypeError("needs at least one count")
    return out


def task_problems(tasks: list[str], sets: list[str]) -> list[str]:
    """What is wrong with the tasks (bundled scenarios or scenario files) and the ``--set``
    items, one line each, prefixed by the task; checked before any solve, which would only
    fail the same way after a while."""
    from worker.planning.library import scenario_problems

    return [f"{task}: {line}" for task in tasks for line in scenario_problems(task, sets)]


def parse_overrides_or_exit(tasks: list[str], sets: list[str]) -> dict[str, Any]:
    """The ``--set`` overrides, after :func:`task_problems` found nothing wrong with them
    and the tasks; else the problems on stderr and exit status 2."""
    from worker.planning.library import parse_overrides

    if problems := task_problems(tasks, sets):
        print("\n".join(problems), file=sys.stderr)
        raise SystemExit(2)
    return parse_overrides(sets)


PROBE_ADDITIONS = 3_000_000


def cpu_probe() -> float:
    """Seconds for a fixed pure-Python loop (PROBE_ADDITIONS additions; ~0.1 s on a fast
    core): how fast this process's core runs just now. The machines here drift (the same
    loop took 1.8-4.4 s at ten times the length within minutes on a session's machine), so
    the tables carry it beside the walls they explain."""
    t0 = time.perf_counter()
    s = 0
    for i in range(PROBE_ADDITIONS):
        s += i
    return time.perf_counter() - t0


def fmt_probes(*seconds: float | None) -> str | None:
    """CPU probe readings as "0.123 / 0.456" (None if any is missing)."""
    if not seconds or any(s is None for s in seconds):
        return None
    return " / ".join(f"{s:.3f}" for s in seconds)


def machine() -> dict[str, Any]:
    import casadi

    return {
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
        "nproc": os.cpu_count(),
        "cpu": cpu_model(),
        "python": platform.python_version(),
        "casadi": casadi.__version__,
        "blas": child_blas(),
        "compilers": compilers(),
        "load": tuple(round(x, 2) for x in os.getloadavg()),
        "probe_s": cpu_probe(),
    }


def child_blas() -> str:
    """The BLAS a solve in a child process runs MUMPS on (worker.planning.blas)."""
    code = "from worker.planning.blas import use_native_blas; print(use_native_blas())"
    try:
        out = subprocess.run(
            [sys.executable, "-c", code],
            env=child_env(),
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
        )
        return out.stdout.strip().splitlines()[-1]
    except (OSError, subprocess.SubprocessError, IndexError):
        return "unknown"


def header(
    title: str,
    m: dict[str, Any],
    load_after: tuple[float, ...] | None = None,
    probe_after: float | None = None,
) -> str:
    load = "/".join(f"{x:.2f}" for x in m["load"])
    out = (
        f"### {title}\n\n{m['date']}; {m['nproc']} cores, {m['cpu']}; Python {m['python']}, "
        f"CasADi {m['casadi']}, MUMPS on {m.get('blas', '?')}"
        + (f"; {m['compilers']}" if m.get("compilers") else "")
        + f"; load average (1/5/15 min) before: {load}"
    )
    if load_after is not None:
        out += ", after: " + "/".join(f"{x:.2f}" for x in load_after)
    if m.get("probe_s") is not None:
        out += f"; CPU probe (`cpu_probe`) before: {m['probe_s']:.3f} s"
        if probe_after is not None:
            out += f", after: {probe_after:.3f} s"
    return out + "\n"


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    # no compile cache: every solve compiles its stage functions afresh, as a fresh worker's
    # first job does, so that runs are alike (and comparable with earlier sessions')
    env = dict(os.environ, **THREAD_ENV, ECPLAN_COMPILE_CACHE="off")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra or {})
    return env


# ------------------------------------------------------------------ IPOPT timing statistics
_LINE = re.compile(r"^\s*([A-Za-z0-9 ]+?)\.*:\s+([\d.]+) \(sys:\s+([\d.]+) wall:\s+([\d.]+)\)")
TIMERS = {
    "OverallAlgorithm": "ipopt_total",
    "Function Evaluations": "ipopt_fevals",
    "PDSystemSolverTotal": "linear_system",
    # every solve with the augmented system: the search directions above plus the restoration
    # phase's and the least-squares multiplier estimates (outside PDSystemSolverTotal)
    "StdAugSystemSolverMultiSolve": "aug_system",
}
# Not parsed: IPOPT's LinearSystemFactorization / SymbolicFactorization / BackSolve timers.
# Through IPOPT's MUMPS interface the numeric factorisation is in none of them (on
# disk_push_small: 0.000 s factorisation, 0.003 s symbolic, 0.028 s back-solves of a 0.156 s
# MultiSolve), so they would misreport where the linear-system time goes.


def parse_ipopt_timing(text: str) -> list[dict[str, float]]:
    """One dict per 'Timing Statistics:' block (one per IPOPT solve), wall seconds."""
    blocks: list[dict[str, float]] = []
    cur: dict[str, float] | None = None
    for line in text.splitlines():
        if line.startswith("Timing Statistics"):
            cur = {}
            blocks.append(cur)
            continue
        if cur is None:
            continue
        m = _LINE.match(line)
        if m and m.group(1).strip() in TIMERS:
            cur.setdefault(TIMERS[m.group(1).strip()], float(m.group(4)))
        elif line.startswith("EXIT:"):
            cur = None
    return blocks


def sum_timing(blocks: list[dict[str, float]]) -> dict[str, float]:
    out = dict.fromkeys(TIMERS.values(), 0.0)
    for b in blocks:
        for k, v in b.items():
            out[k] += v
    return out


# ------------------------------------------------------------------------ child processes
@dataclass
class ChildRun:
    ok: bool  # the child exited normally and wrote its result
    result: dict[str, Any] = field(default_factory=dict)
    timing: list[dict[str, float]] = field(default_factory=list)  # per IPOPT solve
    returncode: int | None = None
    error: str = ""
    elapsed_s: float = 0.0  # of the whole child process, imports included


def stop_on_sigterm() -> None:
    """SIGTERM (``timeout``, a cancelled CI job) as SystemExit in the main thread: the
    ``finally`` blocks stop what the tool started (a child solve, a service stack), which
    had been left running, orphaned, with their temporary directories."""
    import signal

    def _exit(signum: int, _frame: Any) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _exit)


def session_members(sid: int) -> list[int]:
    """The live processes of session ``sid`` (from /proc; Linux): zombies, dead and waiting
    for their parent, are left out."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # gone meanwhile
        if len(fields) > 3 and int(fields[3]) == sid and fields[0] not in ("Z", "X"):
            out.append(int(stat.parent.name))
    return out


def kill_session(proc: subprocess.Popen) -> None:
    """SIGKILL a child started with ``start_new_session`` and every process of its session
    (its compilers, in process groups of their own), and reap the child."""
    with contextlib.suppress(ProcessLookupError):
        proc.kill()
    for pid in session_members(proc.pid):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    proc.wait()


def run_child(
    impl: str,
    task: str,
    overrides: dict[str, Any] | None = None,
    timeout_s: float = 1800.0,
    env: dict[str, str] | None = None,
    extra_args: list[str] | None = None,
    log_to: Path | None = None,
) -> ChildRun:
    """One solve in a fresh ``python -m bench.child`` process (its output kept in
    ``log_to``, if given)."""
    if task.endswith(".json") and Path(task).is_file():
        task = str(Path(task).resolve())  # the child runs in the checkout's root
    with tempfile.TemporaryDirectory(prefix="ecplan-bench-") as tmp:
        out = Path(tmp) / "result.json"
        log = log_to if log_to is not None else Path(tmp) / "ipopt.log"
        argv = [sys.executable, "-m", "bench.child", impl, task, "--out", str(out)]
        if overrides:
            argv += ["--overrides", json.dumps(overrides)]
        argv += extra_args or []
        t0 = time.perf_counter()
        # the child's scratch (its compilers' directories) inside ``tmp``, removed with it
        child = child_env({**(env or {}), "TMPDIR": tmp})
        with open(log, "wb") as fh:
            # a session of its own: its C compilers, each in a process group of its own,
            # stay in it, and are stopped with it (they had run on, orphaned)
            proc = subprocess.Popen(
                argv,
                cwd=ROOT,
                env=child,
                stdout=fh,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
            try:
                rc = proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                kill_session(proc)
                rc = None
            except BaseException:  # stopped meanwhile (SIGTERM, Ctrl-C): the child too
                kill_session(proc)
                raise
        elapsed = time.perf_counter() - t0
        text = log.read_text(errors="replace")
        run = ChildRun(ok=False, returncode=rc, elapsed_s=elapsed, timing=parse_ipopt_timing(text))
        if rc is None:
            run.error = f"timed out after {timeout_s:g} s"
        elif out.exists():
            run.result = json.loads(out.read_text())
            run.ok = rc == 0
            if rc != 0:
                run.error = f"exit code {rc}"
        else:
            tail = [ln for ln in text.splitlines() if ln.strip()][-3:]
            run.error = f"exit code {rc}: " + " | ".join(tail)[-300:]
        return run


def unwritable(path: Path) -> str | None:
    """Why ``path`` cannot be written (its directory missing or read-only, a directory
    itself), or None."""
    if path.is_dir():
        return "a directory"
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        return f"no directory {parent}"
    if not os.access(parent, os.W_OK):
        return f"{parent} is not writable"
    return None

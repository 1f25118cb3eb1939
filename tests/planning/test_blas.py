"""MUMPS's BLAS (worker.planning.blas): each case in a fresh interpreter, the choice is
process-wide and made before CasADi loads its IPOPT plugin."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SOLVE = """
import json, sys
{before}
from worker.planning.library import load_scenario
from worker.planning.solve import Planner
pl = Planner(load_scenario("disk_push_small"))
r = pl.solve()
maps = open("/proc/self/maps").read()
print(json.dumps({{
    "blas": pl.blas,
    "success": r.report.success,
    "checks": r.checks.passed,
    "wheel_openblas_mapped": "casadi/libcasadi-tp-openblas" in maps,
    "scipy_openblas32_mapped": "scipy_openblas32/lib/libscipy_openblas.so" in maps,
}}))
"""


def _run(before: str = "", **env: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", SOLVE.format(before=before)],
        cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1", **env},
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_mumps_runs_on_scipy_openblas_and_the_wheels_openblas_is_never_loaded():
    r = _run(ECPLAN_NATIVE_BLAS="1")
    assert r["blas"].startswith("scipy-openblas32 ")
    assert r["success"] and r["checks"]
    assert r["scipy_openblas32_mapped"] and not r["wheel_openblas_mapped"]


def test_the_wheels_openblas_by_default():
    r = _run(ECPLAN_NATIVE_BLAS="")  # unset or anything but 1/yes/true
    assert r["blas"] == "casadi"
    assert r["success"] and r["checks"]
    assert r["wheel_openblas_mapped"] and not r["scipy_openblas32_mapped"]


def test_too_late_once_ipopt_is_loaded():
    # an IPOPT instance built before the first Planner loads the wheel's OpenBLAS
    before = (
        "import casadi as ca; x = ca.SX.sym('x');"
        " ca.nlpsol('s', 'ipopt', {'x': x, 'f': x**2}, {'print_time': False})"
    )
    r = _run(before, ECPLAN_NATIVE_BLAS="1")
    assert r["blas"] == "casadi (its OpenBLAS was loaded first)"
    assert r["success"] and r["checks"] and r["wheel_openblas_mapped"]

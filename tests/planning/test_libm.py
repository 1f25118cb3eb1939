"""The engine's numerics do not depend on the CPU numpy finds (worker/planning/libm.py).

numpy picks vectorised loops for exp, log, power, ... by the CPU at import, and its OpenBLAS
picks kernels (SkylakeX, Haswell, ...) by the CPU too; both round differently from CPU to
CPU, and the homotopy paths follow the last bit. Here every scenario's initial guesses, warm
starts and grid resamples, and two whole small solves, are computed twice in fresh
processes: once as numpy finds this CPU, once with every dispatched numpy loop of this CPU
disabled (``NPY_DISABLE_CPU_FEATURES``: numpy's baseline code) and numpy's OpenBLAS on its
generic SSE kernels (``OPENBLAS_CORETYPE=Prescott``), and must agree to the bit. The paper
tasks are solved whole both ways in tests/integration/test_paper_*.py.
"""

import hashlib
import json
import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from worker.planning import libm
from worker.planning.library import list_scenarios


def test_exp_log_power_are_the_c_librarys():
    rng = np.random.default_rng(7)
    x = rng.uniform(-30.0, 30.0, 5000)
    xp = np.abs(x) + 1e-6
    y = rng.uniform(-4.0, 4.0, 5000)
    assert libm.exp(x).tolist() == [math.exp(v) for v in x]
    assert libm.log(xp).tolist() == [math.log(v) for v in xp]
    assert libm.power(xp, y).tolist() == [math.pow(a, b) for a, b in zip(xp, y, strict=True)]
    assert libm.power(x, 3).tolist() == [math.pow(v, 3) for v in x]


def test_shapes_scalars_and_numpys_values_where_math_raises():
    assert isinstance(libm.exp(1.0), float) and libm.exp(1.0) == math.e
    assert libm.power(np.ones((2, 1)), np.ones(3)).shape == (2, 3)  # broadcasting
    assert libm.exp(np.zeros((0, 3))).shape == (0, 3)
    with np.errstate(all="ignore"):
        assert libm.exp(1e4) == math.inf
        assert libm.power(10.0, 400.0) == math.inf
        assert libm.log(0.0) == -math.inf
        assert math.isnan(libm.log(-1.0))


# In a fresh process: a digest of every array the engine hands IPOPT before its first
# iteration (initial guesses on each grid, the warm start into the second homotopy stage,
# the resample of the coarse grid's decoded guess onto the fine grid and its warm start).
_DIGEST = r"""
import hashlib, json, sys
import numpy as np
from worker.planning.library import load_scenario
from worker.planning.solve import Planner

out = {}
for name in json.loads(sys.argv[1]):
    fine = Planner(load_scenario(name))
    h = hashlib.sha256()
    planners = [fine]
    while planners[-1].coarse_planner() is not None:
        planners.append(planners[-1].coarse_planner())
    for p in planners:
        stages = p.tr.stage_params()
        v = p.initial_guess(stages[0][1])
        h.update(v.tobytes())
        if len(stages) > 1:
            h.update(p.tr.transfer(v, stages[0][1], stages[1][1]).tobytes())
    if len(planners) > 1:
        coarse = planners[1]
        final = coarse.tr.stage_params()[-1][1]
        traj = coarse.tr.decode(coarse.initial_guess(final), final)
        v = fine.tr.resample(traj, final)
        h.update(v.tobytes())
        h.update(fine.tr.transfer(v, final, fine.tr.stage_params()[-1][1]).tobytes())
    out[name] = h.hexdigest()
print(json.dumps(out))
"""

_SOLVE = r"""
import json, sys
from worker.planning.library import load_scenario
from worker.planning.solve import Planner

out = {}
for name in json.loads(sys.argv[1]):
    r = Planner(load_scenario(name)).solve()
    out[name] = [[s.name, s.iterations] for s in r.report.stages] + [r.report.objective.hex()]
print(json.dumps(out))
"""


def _run(script: str, names: list[str], generic: dict[str, str] | None = None) -> dict:
    """``script`` in a fresh process, as numpy finds this CPU or with ``generic``'s
    variables (numpy's baseline loops and OpenBLAS's generic kernels)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "ECPLAN_COMPILE_CACHE": "off"}
    for key in ("NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE"):
        env.pop(key, None)
    env.update(generic or {})
    proc = subprocess.run(
        [sys.executable, "-c", script, json.dumps(names)],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _numpy_exp_digest(disable: str) -> str:
    script = (
        "import hashlib, numpy as np; x = np.linspace(-20, 20, 100001); "
        "print(hashlib.sha256(np.exp(x).tobytes()).hexdigest())"
    )
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": disable}
    return subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True
    ).stdout.strip()


def test_numpys_own_loops_are_what_is_disabled(generic_cpu_env):
    """Where this CPU has dispatched loops, disabling them really changes numpy's exp (the
    comparison below is not between two identical numpys). Recorded, not assumed: on a CPU
    without AVX-512 numpy's exp is the C library's either way."""
    disable = generic_cpu_env["NPY_DISABLE_CPU_FEATURES"]
    base = _numpy_exp_digest("")
    if "X86_V4" in disable.split():
        assert _numpy_exp_digest(disable) != base
    x = np.linspace(-20, 20, 100001)
    assert hashlib.sha256(libm.exp(x).tobytes()).hexdigest() == _numpy_exp_digest(disable)


def test_numpys_openblas_takes_its_generic_kernels_when_asked():
    """The generic runs' BLAS really is another kernel set than the one found (OpenBLAS
    names the Prescott kernels Katmai)."""
    script = "import numpy as np; np.ones((4, 4)) @ np.ones((4, 4))"

    def core(coretype: str) -> str:
        env = {**os.environ, "OPENBLAS_VERBOSE": "2", "OPENBLAS_CORETYPE": coretype}
        err = subprocess.run(
            [sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True
        ).stderr
        return re.search(r"Core: (\w+)", err).group(1)

    assert core("Prescott") in ("Prescott", "Katmai")


@pytest.mark.timeout(1800)
def test_every_scenarios_starting_points_are_the_same_with_generic_numpy(generic_cpu_env):
    names = list_scenarios()
    found = _run(_DIGEST, names)
    assert set(found) == set(names)
    assert found == _run(_DIGEST, names, generic_cpu_env)


@pytest.mark.timeout(1800)
def test_small_solves_take_the_same_path_with_generic_numpy(generic_cpu_env):
    names = ["disk_push_small", "capsule_slide_small"]
    found = _run(_SOLVE, names)
    assert found == _run(_SOLVE, names, generic_cpu_env)

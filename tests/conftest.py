"""Shared by every test: the engine's compile cache is this session's own, so that runs are
independent of each other and of the user's ~/.cache (worker processes inherit it); the
environment of a process whose numpy computes as on a generic CPU."""

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _own_compile_cache(tmp_path_factory: pytest.TempPathFactory):
    before = os.environ.get("ECPLAN_COMPILE_CACHE")
    os.environ["ECPLAN_COMPILE_CACHE"] = str(tmp_path_factory.mktemp("compile-cache"))
    yield
    if before is None:
        os.environ.pop("ECPLAN_COMPILE_CACHE", None)
    else:
        os.environ["ECPLAN_COMPILE_CACHE"] = before


@pytest.fixture(scope="session")
def generic_cpu_env() -> dict[str, str]:
    """Variables for a fresh process in which numpy runs its baseline loops (every loop it
    dispatches on this CPU disabled) and its OpenBLAS the generic Prescott kernels: what
    numpy chooses by the CPU, undone (worker/planning/libm.py)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    found = " ".join(f for f in __cpu_dispatch__ if __cpu_features__.get(f))
    return {"NPY_DISABLE_CPU_FEATURES": found, "OPENBLAS_CORETYPE": "Prescott"}

"""Shared by every test: the engine's compile cache is this session's own, so that runs are
independent of each other and of the user's ~/.cache (worker processes inherit it)."""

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

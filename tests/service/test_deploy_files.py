"""docker-compose.yml and Dockerfile: the structure the issue asks for, and a real Compose
implementation's ``config`` accepting the file.

There is no Docker engine on these machines, and the docker client has no compose plugin.
``docker compose config`` needs neither an engine nor a network; nor does ``docker-compose
config`` of the Python Compose (Debian's package ``docker-compose``, 1.29, which reads the
Compose specification, so it validates the same file). The test uses whichever is installed:
outside CI it is skipped when neither is, in CI it fails (CI installs the package)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]


def test_compose_stack():
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = doc["services"]
    assert set(services) == {"redis", "api", "worker", "viewer"}
    redis = services["redis"]
    assert "--appendonly" in redis["command"] and "yes" in redis["command"]
    assert "healthcheck" in redis and "redis-data" in doc["volumes"]
    for name in ("api", "worker"):
        assert services[name]["depends_on"]["redis"]["condition"] == "service_healthy"
        env = services[name]["environment"]
        assert env["ECPLAN_REDIS_URL"] == "redis://redis:6379/0"
    assert services["viewer"]["depends_on"]["api"]["condition"] == "service_healthy"
    worker = services["worker"]
    # scalable with --scale worker=N: no fixed name, no host ports
    assert "container_name" not in worker and "ports" not in worker
    assert worker["environment"]["OPENBLAS_NUM_THREADS"] == "1"
    # the workers share their compiled stage functions through a volume
    cache = worker["environment"]["ECPLAN_COMPILE_CACHE"]
    assert f"compile-cache:{cache}" in worker["volumes"] and "compile-cache" in doc["volumes"]
    assert worker["command"][:2] == ["ecplan", "worker"]
    # A.2's coarse grid is compiled into that cache before the first job
    assert worker["command"][worker["command"].index("--precompile") + 1] == "capsule_gripper"
    assert services["api"]["build"] == "."


def test_dockerfile_installs_the_package_for_all_roles():
    text = (ROOT / "Dockerfile").read_text()
    assert "pip install ." in text
    for part in ("service", "worker", "web"):
        assert f"COPY {part} ./{part}" in text
    assert "OMP_NUM_THREADS=1" in text


def compose_cli() -> list[str] | None:
    """``docker compose`` (the v2 plugin) if it works, else ``docker-compose``, else None."""
    docker = shutil.which("docker")
    if docker:
        probe = subprocess.run(
            [docker, "compose", "version"], capture_output=True, text=True, timeout=30
        )
        if probe.returncode == 0:
            return [docker, "compose"]
    v1 = shutil.which("docker-compose")
    return [v1] if v1 else None


@pytest.fixture(scope="module")
def compose() -> list[str]:
    cli = compose_cli()
    if cli is None:
        msg = "no Compose implementation: neither `docker compose` nor `docker-compose`"
        if os.environ.get("CI"):
            pytest.fail(f"{msg} (CI installs Debian's docker-compose package)")
        pytest.skip(msg)
    return cli


def run_config(cli: list[str], path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    # Only PATH and HOME: the ${VAR:-default} interpolations must work with nothing set.
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": str(path.parent)}
    return subprocess.run(
        [*cli, "--project-directory", str(ROOT), "-f", str(path), "config", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=path.parent,
    )


def test_compose_config_accepts_the_file(compose):
    out = run_config(compose, ROOT / "docker-compose.yml")
    assert out.returncode == 0, out.stderr
    assert "WARN" not in out.stderr.upper(), out.stderr  # e.g. an unset variable
    resolved = yaml.safe_load(out.stdout)
    services = resolved["services"]
    assert set(services) == {"redis", "api", "worker", "viewer"}
    # Anchors, merge keys and interpolation resolved as intended.
    assert services["worker"]["environment"]["ECPLAN_REDIS_URL"] == "redis://redis:6379/0"
    assert services["worker"]["environment"]["OMP_NUM_THREADS"] == "1"
    assert services["api"]["environment"]["ECPLAN_TIME_LIMIT_MAX_S"] == "3600"
    assert services["viewer"]["depends_on"]["api"]["condition"] == "service_healthy"
    # results live in Redis (its append-only file on redis-data): no volume unused
    assert set(resolved["volumes"]) == {"redis-data", "compile-cache"}
    names = run_config(compose, ROOT / "docker-compose.yml", "--services")
    assert set(names.stdout.split()) == {"redis", "api", "worker", "viewer"}


def test_compose_config_rejects_a_broken_file(compose, tmp_path):
    """The check is real: the same file with a dependency on a missing service, or an unknown
    option, is refused."""
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    doc["services"]["viewer"]["depends_on"]["nope"] = {"condition": "service_healthy"}
    broken = tmp_path / "docker-compose.yml"
    broken.write_text(yaml.safe_dump(doc))
    out = run_config(compose, broken, "-q")
    assert out.returncode != 0 and "nope" in out.stderr, out.stderr
    del doc["services"]["viewer"]["depends_on"]["nope"]
    doc["services"]["worker"]["replicas_typo"] = 2
    broken.write_text(yaml.safe_dump(doc))
    out = run_config(compose, broken, "-q")
    assert out.returncode != 0 and "replicas_typo" in out.stderr, out.stderr

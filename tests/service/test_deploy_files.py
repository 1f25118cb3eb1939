"""docker-compose.yml and Dockerfile: the structure the issue asks for.

Docker is not installed on CI machines, so ``docker compose config`` cannot run here; this
checks the same things by reading the file."""

from __future__ import annotations

from pathlib import Path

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
    assert worker["command"][:2] == ["ecplan", "worker"]
    assert services["api"]["build"] == "."


def test_dockerfile_installs_the_package_for_all_roles():
    text = (ROOT / "Dockerfile").read_text()
    assert "pip install ." in text
    for part in ("service", "worker", "web"):
        assert f"COPY {part} ./{part}" in text
    assert "OMP_NUM_THREADS=1" in text

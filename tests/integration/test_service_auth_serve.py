"""API keys on a real uvicorn process, and `ecplan serve` as a whole local stack."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import httpx
import pytest

from worker import jobs
from worker.cli.service_cmds import free_port

SMALL = {"scenario": "disk_push_small", "overrides": {"horizon.N": 10}}


def test_api_keys_on_real_server(stack, until):
    port = free_port()
    stack.start_api(port, ECPLAN_API_KEYS="alpha,beta")
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as c:
        assert c.post("/v1/plans", json=SMALL).status_code == 401
        assert c.get("/v1/plans", headers={"Authorization": "Bearer nope"}).status_code == 401
        a = {"Authorization": "Bearer alpha"}
        b = {"Authorization": "Bearer beta"}
        job_id = c.post("/v1/plans", json=SMALL, headers=a).json()["id"]
        assert c.get(f"/v1/plans/{job_id}", headers=b).status_code == 404
        assert c.get(f"/v1/plans/{job_id}/result", headers=b).status_code == 404
        deadline = time.monotonic() + 60
        while c.get(f"/v1/plans/{job_id}", headers=a).json()["state"] != "succeeded":
            assert time.monotonic() < deadline
            time.sleep(0.2)
        assert c.get(f"/v1/plans/{job_id}/result", headers=a).status_code == 200


def _stdout_until(proc: subprocess.Popen, prefix: str, timeout: float) -> list[str]:
    """``proc``'s stdout lines up to the first that starts with ``prefix`` (or its end)."""
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith(prefix):
            break
    return lines


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize(
    "how",
    [
        "ctrl_c",  # SIGINT to the whole process group, as a terminal's Ctrl-C
        "ctrl_c_ignored",  # the same, serve started with SIGINT ignored (a background job)
        "sigterm",  # SIGTERM to serve alone (kill, docker stop, systemd)
    ],
)
def test_ecplan_serve_runs_the_stack_and_stops_on_ctrl_c(tmp_path, how):
    api_port, viewer_port = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ECPLAN_")}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from worker.cli import app; sys.exit(app())",
            "serve",
            "--port",
            str(api_port),
            "--viewer-port",
            str(viewer_port),
            "--data-dir",
            str(tmp_path),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=_ignore_sigint if how == "ctrl_c_ignored" else None,
    )
    try:
        lines = _stdout_until(proc, "viewer", 120)
        assert any(f"http://localhost:{api_port}" in ln for ln in lines), lines
        assert any(f"http://localhost:{viewer_port}" in ln for ln in lines), lines
        ready = httpx.get(f"http://127.0.0.1:{api_port}/readyz", timeout=10)
        assert ready.status_code == 200 and ready.json()["workers"], ready.text
        assert httpx.get(f"http://127.0.0.1:{viewer_port}/", timeout=10).status_code == 200
        job = httpx.post(f"http://127.0.0.1:{api_port}/v1/plans", json=SMALL).json()
        deadline = time.monotonic() + 60
        while (
            httpx.get(f"http://127.0.0.1:{api_port}/v1/plans/{job['id']}").json()["state"]
            not in jobs.TERMINAL
        ):
            assert time.monotonic() < deadline
            time.sleep(0.2)
        assert (tmp_path / "redis" / "appendonlydir").exists()  # private redis, persistent
    finally:
        if how == "sigterm":
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGINT)
        rc = proc.wait(30)
    err = proc.stderr.read()
    assert rc in (0, 130, -2), err
    assert "stopping ..." in err and "a process exited" not in err, err
    for port in (api_port, viewer_port):
        with socket.socket() as s:
            assert s.connect_ex(("127.0.0.1", port)) != 0, f"port {port} still served"


def _serve(tmp_path, *args: str, **env_extra: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ECPLAN_")}
    return subprocess.Popen(
        [sys.executable, "-c", "import sys; from worker.cli import app; sys.exit(app())"]
        + ["serve", "--data-dir", str(tmp_path / "data"), "--no-viewer", *args],
        env={**env, **env_extra},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def test_ecplan_serve_precompiles_before_its_workers_start(tmp_path, gcc_worthy_scenario):
    api_port = free_port()
    cache = tmp_path / "cache"
    proc = _serve(
        tmp_path,
        "--port",
        str(api_port),
        "--precompile",
        str(gcc_worthy_scenario),
        ECPLAN_COMPILE_CACHE=str(cache),
    )
    try:
        text = "".join(_stdout_until(proc, "API", 300))
        assert "capsule_slide_small: N = 120:" in text, text
        assert "3 compiled libraries (3 new)" in text, text
        assert text.index("compiled libraries") < text.index("API"), text
        assert len(list(cache.glob("*.so"))) == 3
        ready = httpx.get(f"http://127.0.0.1:{api_port}/readyz", timeout=10)
        assert ready.status_code == 200 and ready.json()["workers"], ready.text
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
    assert rc in (0, 130, -2), proc.stderr.read()


def test_ecplan_serve_with_an_unknown_scenario_to_precompile_starts_nothing(tmp_path):
    proc = _serve(tmp_path, "--port", str(free_port()), "--precompile", "no_such_scenario")
    rc = proc.wait(60)
    err = proc.stderr.read() + proc.stdout.read()
    assert rc == 2, err
    assert "no_such_scenario" in err
    assert not (tmp_path / "data").exists()  # no Redis, no API, no worker was started


@pytest.mark.parametrize("which", ["--port", "--viewer-port"])
def test_ecplan_serve_on_a_port_in_use_starts_nothing(tmp_path, which):
    """Another server on the port: before, serve probed that server's /readyz, printed its
    URL as the stack's, and viser moved the viewer to the next port unannounced."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        other = str(free_port())
        ports = ["--port", str(port), "--viewer-port", other]
        if which == "--viewer-port":
            ports = ["--port", other, "--viewer-port", str(port)]
        proc = _serve(tmp_path, *ports, "--viewer")
        rc = proc.wait(60)
    err = proc.stderr.read() + proc.stdout.read()
    assert rc == 2, err
    assert f"port {port} on 127.0.0.1 for the " in err and f"choose another ({which})" in err
    assert not (tmp_path / "data").exists()

"""The ecplan CLI: exit codes 0 / 2 / 3, result file, schema."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ECPLAN = [sys.executable, "-m", "worker.cli"]


def default_sigint() -> None:
    """In a child: SIGINT as at a terminal. A shell's background job (CI may run as one)
    starts with SIGINT ignored, and its children inherit that."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run(*args, cwd=None):
    return subprocess.run([*ECPLAN, *args], capture_output=True, text=True, cwd=cwd, timeout=600)


def test_plan_small_exits_0_and_writes_result(tmp_path):
    out = tmp_path / "r.json"
    p = run("plan", "disk_push_small", "--output", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    data = json.loads(out.read_text())
    assert data["report"]["success"] and data["checks"]["passed"]
    c = run("check", str(out))
    assert c.returncode == 0 and "checks passed" in c.stderr


def test_plan_prints_its_report_with_units(tmp_path):
    p = run("plan", "disk_push_small", "-o", str(tmp_path / "r.json"))
    assert p.returncode == 0, p.stderr
    assert "wall time [s]" in p.stderr and "function evaluations [s]" in p.stderr  # not tags
    assert "valid: IPOPT converged and every check passed" in p.stderr


def test_the_report_s_first_row_is_the_plan_s_verdict_not_ipopt_s(tmp_path, capsys):
    """A plan whose checks fail had been headed "success True" (IPOPT's convergence)."""
    from worker.cli import _print_report
    from worker.planning.result import PlanResult

    out = tmp_path / "r.json"
    assert run("plan", "disk_push_small", "-o", str(out), "-q").returncode == 0
    res = PlanResult.model_validate_json(out.read_text())
    res.checks.passed = res.checks.items[1].passed = False  # as a failed check leaves them
    _print_report(res)
    rows = [line.split("│") for line in capsys.readouterr().err.splitlines()]
    rows = [r for r in rows if len(r) == 4]  # the report's: │ key │ value │
    keys = [r[1].strip() for r in rows if r[1].strip()]  # a wrapped value's rows: no key
    assert keys[:2] == ["plan", "IPOPT converged"], keys  # the key column is padded
    end = next(i for i, r in enumerate(rows) if r[1].strip() == "IPOPT converged")
    verdict = " ".join(r[2].strip() for r in rows[:end])  # the plan row and its wrapped rows
    assert "IPOPT converged, but independent checks failed: " in verdict, verdict


def test_plan_not_converged_exits_3_and_still_writes(tmp_path):
    out = tmp_path / "r.json"
    p = run("plan", "disk_push_small", "-o", str(out), "-q", "--set", "solver.max_iter=2")
    assert p.returncode == 3
    assert json.loads(out.read_text())["report"]["success"] is False


def test_plan_invalid_scenario_exits_2_and_names_the_path(tmp_path):
    bad = json.loads(run("show", "disk_push_small").stdout)
    bad["horizon"]["N"] = 1
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(bad))
    p = run("plan", str(f), "-o", str(tmp_path / "r.json"))
    assert p.returncode == 2
    assert "horizon.N must be in [2, 2000]" in p.stderr
    assert not (tmp_path / "r.json").exists()


def test_plan_with_a_set_item_that_is_not_key_value_exits_2_and_quotes_it(tmp_path):
    p = run("plan", "disk_push_small", "-o", str(tmp_path / "r.json"), "--set", "horizon.N")
    assert p.returncode == 2
    assert "--set 'horizon.N': expected key=value" in p.stdout + p.stderr
    assert not (tmp_path / "r.json").exists()


def test_plan_refuses_an_output_it_could_not_write_before_solving(tmp_path):
    (tmp_path / "file").write_text("")
    p = run("plan", "disk_capsule_gripper_is_not_solved", "-o", str(tmp_path))
    assert p.returncode == 2  # an unknown scenario comes first
    for out, why in [
        (tmp_path, "it is a directory"),
        (tmp_path / "file" / "r.json", f"{tmp_path / 'file'} is not a directory"),
    ]:
        p = run("plan", "capsule_gripper", "-o", str(out))  # minutes, were it solved
        assert p.returncode == 2
        assert f"cannot write the result to {out}: {why}" in " ".join(p.stderr.split())
        assert "building NLP" not in p.stderr


def test_ctrl_c_stops_the_solve_exits_130_and_keeps_the_result_file(tmp_path):
    """SIGINT had reached IPOPT's call, where CasADi made it a failed stage: the homotopy
    went on from that point and wrote a plan of another path, exit 0."""
    import signal
    import time

    out = tmp_path / "r.json"
    out.write_text("an earlier result")
    # A.1: ~5-12 s of solving after ~1-2 s of start; interrupted 3 s in, while it solves
    p = subprocess.Popen(
        [*ECPLAN, "plan", "disk_two_fingers", "-q", "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_sigint,  # as at a terminal (a background job inherits it ignored)
    )
    time.sleep(3.0)
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert time.monotonic() - t0 < 5.0  # at the next iteration, not the end of the stage
    assert f"interrupted: the solve stopped; {out} kept as it was" in " ".join(err.split())
    assert "Traceback" not in err
    assert out.read_text() == "an earlier result"


def test_plan_refuses_outputs_root_could_not_write_either(tmp_path):
    """os.access says yes to root everywhere: the output's directory is tried for real."""
    for out, why in [
        ("/proc/ecplan-r.json", "/proc is not writable"),
        ("/dev/null", "it is not a regular file"),
    ]:
        p = run("plan", "capsule_gripper", "-o", out)  # minutes, were it solved
        assert p.returncode == 2
        assert f"cannot write the result to {out}: {why}" in " ".join(p.stderr.split())


def test_check_of_a_file_that_is_not_a_result_exits_2_and_says_what_is_missing(tmp_path):
    scenario = tmp_path / "scenario.json"
    scenario.write_text(run("show", "disk_push_small").stdout)  # a scenario, not a result
    p = run("check", str(scenario))
    said = " ".join(p.stderr.split())  # as the console wrapped it
    assert p.returncode == 2 and "is a scenario, not a result: plan it" in said, said
    other = tmp_path / "other.json"
    other.write_text('{"schema_version": 1, "trajectory": {}}')
    p = run("check", str(other))
    said = " ".join(p.stderr.split())
    assert p.returncode == 2 and "is not an ecplan result" in said
    assert "report Field required" in said and "Traceback" not in said
    p = run("check", str(tmp_path / "missing.json"))
    assert p.returncode == 2 and "cannot read" in p.stderr


def test_scenarios_show_schema():
    names = run("scenarios").stdout
    assert "disk_two_fingers" in names and "disk_push_small" in names
    schema = json.loads(run("schema").stdout)
    assert "horizon" in schema["properties"] and "$defs" in schema
    assert run("show", "nope").returncode == 2


def test_default_output_is_results_dir(tmp_path):
    p = run("plan", "disk_push_small", "-q", cwd=tmp_path)
    assert p.returncode == 0
    assert Path(tmp_path / "results" / "disk_push_small.json").exists()


def test_plan_with_a_clearance_set_on_one_finger(tmp_path):
    """--set indexes lists: the finger keeps 7 cm from the floor (it dips to ~6.6 cm
    without); 9 cm is more than it starts with, so the scenario is rejected."""
    out = tmp_path / "r.json"
    key = "manipulators.0.environment_clearance"
    p = run("plan", "disk_push_small", "-o", str(out), "-q", "--set", f"{key}=0.07")
    assert p.returncode == 0, p.stderr
    items = {c["name"]: c for c in json.loads(out.read_text())["checks"]["items"]}
    assert items["hand_clearance"]["passed"] and items["hand_path_crosses_environment"]["passed"]
    p = run("plan", "disk_push_small", "-o", str(tmp_path / "bad.json"), "--set", f"{key}=0.09")
    assert p.returncode == 2
    assert "manipulators[0].environment_clearance 0.09 m: H0 starts 0.0800 m" in p.stderr


def test_plan_with_two_guesses_prints_both(tmp_path):
    out = tmp_path / "r.json"
    args = ["plan", "disk_push_small", "-o", str(out), "--set", "solver.guesses=2"]
    env = {**os.environ, "COLUMNS": "200"}  # the report table unwrapped
    p = subprocess.run([*ECPLAN, *args], capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr
    report = json.loads(out.read_text())["report"]
    chosen = report["chosen_guess"]
    text = p.stdout + p.stderr
    assert f"guess {chosen} (chosen)" in text and f"guess {1 - chosen}" in text
    objective = report["guesses"][chosen]["objective"]
    assert f"objective {objective:.6g}" in text


def test_compile_fills_the_cache_and_needs_one(tmp_path):
    env = {**os.environ, "ECPLAN_COMPILE_CACHE": str(tmp_path / "cache")}
    p = subprocess.run(
        [
            *ECPLAN,
            "compile",
            "capsule_slide_small",
            "--set",
            "solver.refine_from_N=20",
            "--set",
            "horizon.N=120",  # worth gcc (N = 40 is not: tcc's build, never kept)
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    assert "N = 20:" in p.stdout and "N = 120:" in p.stdout
    assert "3 compiled libraries (3 new)" in p.stdout  # the fine grid's three functions
    assert len(list((tmp_path / "cache").glob("*.so"))) == 3
    assert "nothing new to keep" not in p.stdout
    # a small grid keeps nothing: said so ("0 new" alone had read as a failure)
    p = subprocess.run(
        [*ECPLAN, "compile", "disk_push_small"], capture_output=True, text=True, env=env
    )
    assert p.returncode == 0 and "disk_push_small: nothing new to keep" in p.stdout, p.stdout
    env["ECPLAN_COMPILE_CACHE"] = "off"
    p = subprocess.run(
        [*ECPLAN, "compile", "disk_push_small"], capture_output=True, text=True, env=env
    )
    assert p.returncode == 2 and "compile cache is off" in p.stderr


def test_worker_precompiles_its_scenarios_before_it_starts(tmp_path, monkeypatch):
    """``ecplan worker --precompile``: the scenarios' grids are in the compile cache before
    the Celery worker is exec'd (the exec itself is recorded, not made); an unknown
    scenario stops the command before anything is compiled or started."""
    from typer.testing import CliRunner

    from worker.cli import app
    from worker.planning import derivatives
    from worker.planning.library import scenario_dict

    cache = tmp_path / "cache"
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(cache))
    # both grids of this small scenario worth gcc, nothing compiled in this process yet
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 0)
    monkeypatch.setattr(derivatives, "_compiled", {})
    scenario = tmp_path / "slide.json"
    data = scenario_dict("capsule_slide_small")
    data["solver"] = {**data.get("solver", {}), "refine_from_N": 20}
    scenario.write_text(json.dumps(data))
    execs: list[list[str]] = []

    def execv(path: str, argv: list[str]) -> None:
        execs.append([path, *argv])
        assert any(cache.glob("*.so"))  # compiled before the worker starts

    monkeypatch.setattr(os, "execv", execv)
    r = CliRunner().invoke(app, ["worker", "--precompile", str(scenario), "-c", "2"])
    assert r.exit_code == 0, r.output
    assert "N = 20:" in r.output and "N = 40:" in r.output
    assert len(list(cache.glob("*.so"))) == 6  # each grid's Jacobian, Hessian and rows
    assert "6 compiled libraries (6 new)" in r.output
    assert len(execs) == 1 and execs[0][2:6] == ["-m", "celery", "-A", "worker.celery_app"]
    assert execs[0][execs[0].index("--concurrency") + 1] == "2"
    before = sorted(cache.glob("*.so"))
    r = CliRunner().invoke(app, ["worker", "--precompile", str(scenario), "--precompile", "nope"])
    assert r.exit_code == 2 and len(execs) == 1
    assert sorted(cache.glob("*.so")) == before


def test_ports_out_of_range_are_refused_before_anything_starts(tmp_path):
    from typer.testing import CliRunner

    from worker.cli import app

    cases = [
        ["serve", "--port", "70000", "--data-dir", str(tmp_path / "d")],
        ["serve", "--viewer-port", "0", "--data-dir", str(tmp_path / "d")],
        ["api", "--port", "0"],
        ["viewer", "--port", "65536"],
        ["view", str(tmp_path / "r.json"), "--port", "-1"],
    ]
    for args in cases:
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 2, (args, r.output)
        assert "Invalid value for '--" in " ".join(r.output.split()), r.output
    assert not (tmp_path / "d").exists()


def test_invalid_configuration_is_refused_naming_each_variable(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from worker.cli import app

    for k in [k for k in os.environ if k.startswith("ECPLAN_")]:
        monkeypatch.delenv(k)
    cases = [
        ({"ECPLAN_HEARTBEAT_S": "abc"}, "ECPLAN_HEARTBEAT_S: Input should be a valid number"),
        (
            {"ECPLAN_HEARTBEAT_S": "40"},
            "ECPLAN_HEARTBEAT_S 40 must be below ECPLAN_STALE_AFTER_S 30",
        ),
        (
            {"ECPLAN_REDIS_URL": "localhost:6379"},
            "ECPLAN_REDIS_URL 'localhost:6379' must start with",
        ),
        # a broker URL kombu has no transport for had started, every submission a 503
        ({"ECPLAN_BROKER_URL": "notaurl"}, "ECPLAN_BROKER_URL 'notaurl' must start with"),
        (
            {"ECPLAN_BROKER_URL": "unix:///tmp/r.sock"},
            "(kombu names a Redis socket redis+socket:///path)",
        ),
        ({"ECPLAN_MAX_BODY_BYTES": "1"}, "ECPLAN_MAX_BODY_BYTES: Input should be greater than or"),
        (
            {"ECPLAN_REAPER_INTERVAL_S": "30"},
            "ECPLAN_REAPER_INTERVAL_S 30 must be below ECPLAN_STALE_AFTER_S 30",
        ),
        # above the listing's largest limit it had been taken, and meant nothing
        ({"ECPLAN_PAGE_SIZE_MAX": "5000"}, "ECPLAN_PAGE_SIZE_MAX: Input should be less than or"),
        # "${K1},${K2}" with both unset had turned authentication off, silently
        ({"ECPLAN_API_KEYS": " , "}, "ECPLAN_API_KEYS: Value error, holds separators and blanks"),
        (
            {"ECPLAN_VISIBILITY_TIMEOUT_S": "10"},
            "ECPLAN_VISIBILITY_TIMEOUT_S 10 must be above the largest hard limit, 3630 s",
        ),
        (
            {"ECPLAN_TIME_LIMIT_DEFAULT_S": "5000"},
            "ECPLAN_TIME_LIMIT_DEFAULT_S 5000 must not exceed ECPLAN_TIME_LIMIT_MAX_S 3600",
        ),
    ]
    for env, why in cases:
        for cmd in (["api"], ["worker"], ["serve", "--data-dir", str(tmp_path / "d")]):
            if ("MAX_BODY" in why or "API_KEYS" in why or "PAGE_SIZE" in why) and cmd == ["worker"]:
                continue  # an API setting: the worker does not read it
            r = CliRunner().invoke(app, cmd, env=env)
            assert r.exit_code == 2 and why in r.output, (cmd, env, r.output)
    assert not (tmp_path / "d").exists()


def test_compile_refuses_a_cache_it_could_not_keep_anything_in(tmp_path):
    (tmp_path / "file").write_text("")
    for cache, why in [("file", "is not a directory"), ("file/sub", "is unusable (Not a")]:
        env = {**os.environ, "ECPLAN_COMPILE_CACHE": str(tmp_path / cache)}
        p = subprocess.run(
            [*ECPLAN, "compile", "disk_two_fingers"],
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
        )
        assert p.returncode == 2, p.stderr
        assert f"the compile cache {tmp_path / cache} (ECPLAN_COMPILE_CACHE) {why}" in " ".join(
            p.stderr.split()
        )


def test_a_result_file_takes_the_umask_or_the_old_files_mode(tmp_path):
    """mkstemp's 0600 had made every result unreadable to the rest of a shared directory."""
    out = tmp_path / "r.json"
    code = (
        "import os, sys; os.umask(0o022); from worker.cli import write_atomically; "
        "from pathlib import Path; write_atomically(Path(sys.argv[1]), '{}')"
    )
    subprocess.run([sys.executable, "-c", code, str(out)], check=True, timeout=60)
    assert out.stat().st_mode & 0o777 == 0o644
    out.chmod(0o640)
    subprocess.run([sys.executable, "-c", code, str(out)], check=True, timeout=60)
    assert out.stat().st_mode & 0o777 == 0o640 and out.read_text() == "{}"


def test_compile_counts_the_libraries_it_added_when_the_cache_prunes(tmp_path, monkeypatch):
    """The count was the change in files: a cache at its limit read "(-5 new)"."""
    from typer.testing import CliRunner

    from worker.cli import app
    from worker.planning import derivatives

    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(cache))
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setattr(derivatives, "CACHE_MAX_FILES", 3)
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 0)  # worth gcc, however small
    for i in range(5):  # old libraries, pruned first
        (cache / f"old{i}.so").write_bytes(b"")
        os.utime(cache / f"old{i}.so", (1, 1))
    r = CliRunner().invoke(app, ["compile", "capsule_slide_small"])
    assert r.exit_code == 0, r.output
    assert f"{cache}: 3 compiled libraries (3 new)" in r.output.replace("\n", "")


def test_plan_writes_its_result_when_the_reader_of_its_report_goes_away(tmp_path):
    """`ecplan plan ... | head -3`: the report's printing had failed on the closed pipe
    before the result was written, and the exit code was 1 (rich's answer to it)."""
    out = tmp_path / "r.json"
    p = subprocess.Popen(
        [*ECPLAN, "plan", "disk_push_small", "-o", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    assert p.stderr is not None
    p.stderr.readline()  # the report has begun, or the progress line
    p.stderr.close()
    assert p.wait(timeout=300) == 0
    assert json.loads(out.read_text())["report"]["success"]


@pytest.mark.parametrize("argv", [["scenarios"], ["schema"], ["show", "disk_push_small"]])
def test_listing_commands_end_as_usual_when_their_reader_goes_away(argv):
    """`ecplan scenarios | head -1` had exited 1 (click's answer to the closed pipe). The
    reader here is gone before the first line, so every write meets the closed pipe."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        p = subprocess.run(
            [*ECPLAN, *argv],
            stdout=write_end,
            capture_output=False,
            stderr=subprocess.PIPE,
            timeout=120,
        )
    finally:
        os.close(write_end)
    assert (p.returncode, p.stderr) == (0, b"")


def test_a_listening_address_is_judged_for_what_is_wrong_with_it():
    """Every bind failure, also of an IPv6 host (an IPv4 socket) or of a host that does not
    resolve, had been reported as "port ... is in use"."""
    import socket

    from worker.cli.service_cmds import free_port, port_problem

    assert port_problem("127.0.0.1", free_port()) is None
    if socket.has_ipv6:
        with socket.socket(socket.AF_INET6) as s:
            try:
                s.bind(("::1", 0))
                port = s.getsockname()[1]
            except OSError:
                port = None
        if port is not None:
            assert port_problem("::1", port) is None
    assert "does not resolve" in port_problem("nosuch.invalid", 8000)
    assert port_problem("10.99.99.99", 8000) == "10.99.99.99 is not an address of this machine"
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        assert port_problem("127.0.0.1", port) == f"port {port} on 127.0.0.1 is in use"


def test_serve_and_api_refuse_an_unusable_data_dir_or_busy_port_with_status_2(tmp_path):
    import socket

    from typer.testing import CliRunner

    from worker.cli import app

    (tmp_path / "afile").write_text("")
    r = CliRunner().invoke(app, ["serve", "--data-dir", str(tmp_path / "afile")])
    assert r.exit_code == 2 and "is not a directory" in r.output, r.output  # a traceback
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        r = CliRunner().invoke(app, ["api", "--port", str(port)])  # uvicorn's exit 3
        assert r.exit_code == 2 and f"port {port} on 127.0.0.1 is in use" in r.output


def test_compile_refuses_a_scenario_whose_rest_height_puts_a_finger_in_the_object(tmp_path):
    """The start rule at the rest height (guess.settle) had been a traceback, exit 1."""
    from typer.testing import CliRunner

    from worker.cli import app

    args = ["compile", "disk_push_small", "--set", "objects.0.pose.y=0.3"]
    args += ["--set", "manipulators.0.position=[0,0.08]"]
    env = {"ECPLAN_COMPILE_CACHE": str(tmp_path / "cache")}
    r = CliRunner().invoke(app, args, env=env)
    assert r.exit_code == 2, r.output
    assert "H0 16.5 mm inside object 'O' at the start (at its rest height)" in " ".join(
        r.output.split()
    )


def test_a_malformed_set_item_does_not_hide_the_scenarios_other_problems(tmp_path):
    """`--set foo` (no =) had been the only problem reported, objects[0].name's unsaid."""
    p = subprocess.run(
        [
            *ECPLAN,
            "plan",
            "disk_push_small",
            "-o",
            str(tmp_path / "r.json"),
            "--set",
            "objects.0.name=1",
            "--set",
            "foo",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2
    assert "--set 'foo': expected key=value" in p.stderr
    assert "objects[0].name Input should be a valid string" in p.stderr


def test_a_result_is_not_planned_again_over_itself_by_default(tmp_path):
    """`ecplan plan results/disk_push_small.json --set ...` had written its plan over the
    result it was planning from (the default output is results/NAME.json)."""
    assert (
        run("plan", "disk_push_small", "-q", "--set", "horizon.N=10", cwd=tmp_path).returncode == 0
    )
    first = tmp_path / "results" / "disk_push_small.json"
    before = first.read_bytes()
    p = run("plan", "results/disk_push_small.json", "-q", "--set", "horizon.N=12", cwd=tmp_path)
    assert p.returncode == 2 and "give --output" in p.stderr, p.stderr
    assert first.read_bytes() == before
    again = run("plan", "results/disk_push_small.json", "-q", "-o", "r2.json", cwd=tmp_path)
    assert again.returncode == 0 and (tmp_path / "r2.json").exists()


def test_a_result_file_is_planned_again_from_its_scenario(tmp_path):
    """`ecplan plan r1.json` of a downloaded result had answered "invalid scenario" with
    every field of the result listed."""
    from worker.planning.library import load_scenario

    first = tmp_path / "r1.json"
    args = ["plan", "disk_push_small", "-o", str(first), "--set", "horizon.N=10", "-q"]
    assert subprocess.run([*ECPLAN, *args], capture_output=True, timeout=300).returncode == 0
    again = load_scenario(str(first), {"objects.0.mass": 0.3})
    assert again.horizon.N == 10 and again.objects[0].mass == 0.3

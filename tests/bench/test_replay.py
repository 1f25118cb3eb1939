"""bench.replay: captured IPOPT calls replay to the same iterations; variants reach IPOPT."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from bench.replay import (
    capture,
    curvature,
    hessian_parts,
    lanczos_extremes,
    main,
    replay,
    stage_args,
    with_options,
)
from worker.planning.library import load_scenario
from worker.planning.scenario import Scenario
from worker.planning.solve import Planner

# a refined grid: cold and warm stages on N = 20, then the refined stage on N = 40
OVERRIDES = {"horizon": {"N": 40}, "solver": {"refine_from_N": 20}}


@pytest.fixture(scope="module")
def captured():
    return capture(load_scenario("disk_push_small", OVERRIDES))


def test_capture_keeps_every_stage_of_every_grid(captured):
    calls, result = captured
    stages = result.report.stages
    assert result.report.success
    assert len(calls) == len(stages)
    assert [c.iterations for c in calls] == [st.iterations for st in stages]
    assert calls[0].mode == "cold" and calls[0].N == 20
    assert any(c.mode == "refined" and c.N == 40 for c in calls)
    assert calls[-1].final and calls[-1].N == 40


def test_a_replay_without_options_is_the_captured_call(captured):
    calls, _ = captured
    for call in (calls[0], calls[-1]):
        (row,) = replay(call, [{}])
        assert row["iterations"] == call.iterations
        assert row["objective"] == pytest.approx(call.objective, rel=1e-12)


def test_variant_options_reach_ipopt_for_that_stage_kind(captured):
    calls, _ = captured
    call = calls[0]
    (row,) = replay(call, [{"max_iter": 2}])
    assert call.iterations > 2
    assert row["iterations"] == 2 and row["status"] == "Maximum_Iterations_Exceeded"
    sc = load_scenario("disk_push_small")
    assert with_options(sc, "cold", {"mu_init": 0.5}).solver.cold_ipopt["mu_init"] == 0.5
    assert with_options(sc, "warm", {"mu_init": 0.5}).solver.warm_ipopt["mu_init"] == 0.5
    fine = load_scenario("capsule_gripper")  # its fine grid's warm stages set mu_init
    assert fine.solver.fine_warm_ipopt["mu_init"] != 0.5
    assert with_options(fine, "warm", {"mu_init": 0.5}).solver.stage_ipopt("warm", fine=True) == {
        "mu_init": 0.5
    }
    assert with_options(sc, "refined", {"mu_init": 0.5}).solver.ipopt["mu_init"] == 0.5


def test_stage_parameters_can_be_replaced_by_name(captured):
    """--param: a call replayed with one of its stage parameters changed solves another NLP;
    the captured values by name are the captured call; an unknown name is refused."""
    calls, _ = captured
    call = calls[-1]
    planner = Planner(Scenario.model_validate_json(call.scenario), call.screened)
    names = planner.tr.param_names()
    same = dict(zip(names, call.args["p"].tolist(), strict=True))
    assert np.array_equal(stage_args(call, planner, same)["p"], call.args["p"])
    (row,) = replay(call, [{}], same)
    assert row["iterations"] == call.iterations
    changed = {names[0]: 2.0 * float(call.args["p"][0])}
    moved = stage_args(call, planner, changed)["p"]
    assert moved[0] == changed[names[0]] and np.array_equal(moved[1:], call.args["p"][1:])
    (other,) = replay(call, [{}], changed)
    assert other["objective"] != pytest.approx(call.objective, rel=1e-9)
    with pytest.raises(ValueError, match="unknown stage parameter"):
        stage_args(call, planner, {"no_such_parameter": 1.0})


def test_cli_capture_then_run_prints_a_table(tmp_path, capsys):
    out = tmp_path / "calls.pkl"
    assert main(["capture", "disk_push_small", str(out), "--set", "horizon.N=20"]) == 0
    calls = pickle.loads(out.read_bytes())  # plain dicts
    assert main(["run", str(out), "0", "--variant", "{}", "--variant", '{"max_iter": 1}']) == 0
    text = capsys.readouterr().out
    assert f"captured {calls[0]['iterations']} iterations" in text
    assert f"| `{{}}` | {calls[0]['iterations']} |" in text
    assert '| `{"max_iter": 1}` | 1 | Maximum_Iterations_Exceeded |' in text
    with pytest.raises(SystemExit):
        main(["run", str(out), str(len(calls))])  # no such call: a clear usage error
    assert main(["run", str(out), "0", "--param", "c1=150"]) == 0
    assert "replayed with c1 = 150" in capsys.readouterr().out
    for bad in ("c1", "c1=x", "nope=1"):  # no value, not a number, not this model's
        with pytest.raises(SystemExit):
            main(["run", str(out), "0", "--param", bad])
    # a misspelt IPOPT option: a usage error naming it, not CasADi's traceback mid-table
    with pytest.raises(SystemExit):
        main(["run", str(out), "0", "--variant", "{}", "--variant", '{"mu_stratgy": "adaptive"}'])
    assert "--variant 2.mu_stratgy is not an IPOPT option" in capsys.readouterr().err


def test_the_hessian_splits_by_constraint_group(captured):
    """curvature: IPOPT's Lagrangian Hessian at the point a call stopped, split into the
    objective's part and each group's; the parts sum to the whole, each is symmetric."""
    calls, _ = captured
    call = calls[1]  # a warm stage: multipliers from the stage before
    info, parts = hessian_parts(call, 3)
    assert info["iterations"] == 3
    planner = Planner(Scenario.model_validate_json(call.scenario), call.screened)
    names = [g.name for g in planner.tr.groups]
    assert len(names) >= 2 and list(parts) == ["objective", *names, "total"]
    total = parts.pop("total")
    np.testing.assert_allclose(sum(parts.values()), total, rtol=1e-9, atol=1e-9)
    assert all(np.array_equal(h, h.T) for h in parts.values())
    assert any(np.abs(h).max() > 0 for name, h in parts.items() if name != "objective")
    text = curvature(call, 3)
    assert text.startswith("After 3 iterations") and "| total |" in text


def test_lanczos_estimates_the_extreme_eigenvalues(captured, monkeypatch):
    """curvature on grids too large for dense eigenvalues: Lanczos on the sparse parts is
    exact once its steps cover the size, and lies inside the spectrum with fewer steps."""
    import bench.replay as rp

    calls, _ = captured
    call = calls[1]
    info, dense = hessian_parts(call, 3)
    _, sparse = hessian_parts(call, 3, sparse=True)
    for name, h in dense.items():
        np.testing.assert_array_equal(np.array(sparse[name].full()), h)
        w = np.linalg.eigvalsh(h)
        radius = max(abs(w[0]), abs(w[-1]), 1e-300)
        lo, hi = lanczos_extremes(sparse[name], steps=h.shape[0])
        assert abs(lo - w[0]) <= 1e-8 * radius and abs(hi - w[-1]) <= 1e-8 * radius, name
        lo, hi = lanczos_extremes(sparse[name], steps=10)
        assert w[0] - 1e-9 * radius <= lo <= hi <= w[-1] + 1e-9 * radius, name
    assert any(np.abs(h).max() > 0 for h in dense.values())
    monkeypatch.setattr(rp, "CURVATURE_MAX_N", 0)
    text = curvature(call, 3)
    assert "Lanczos estimates" in text and "| total |" in text

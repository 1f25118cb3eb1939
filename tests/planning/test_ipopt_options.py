"""IPOPT's options: the bundled table is the installed IPOPT's, scenarios are checked against
it with JSON paths, and a stage IPOPT cannot run at all is reported with IPOPT's reason."""

from __future__ import annotations

import math

import pytest

from worker.planning import ipopt_options
from worker.planning.library import load_scenario, scenario_dict
from worker.planning.result import PlanResult
from worker.planning.scenario import ScenarioError, parse_scenario

NO_LIBRARY = "/nonexistent/ecplan-test/libhsl.so"  # a library that cannot load anywhere


def test_bundled_table_is_the_installed_ipopts():
    """``python -m worker.planning.ipopt_options`` would write the same table: CasADi's IPOPT
    documents these options with these types, ranges and values."""
    assert ipopt_options.document() == ipopt_options.table()
    t = ipopt_options.table()
    assert t["max_iter"]["type"] == "integer" and t["tol"]["type"] == "real"
    assert t["s_max"]["type"] == "real"  # a whole default (100), still a real option
    assert t["mu_strategy"]["values"] == ["monotone", "adaptive"]
    assert t["hsllib"]["values"] is None  # any file name
    assert (t["bound_frac"]["upper"], t["bound_frac"]["upper_strict"]) == (0.5, False)
    # the long names that the text documentation runs into their default
    assert "adaptive_mu_restore_previous_iterate" in t


@pytest.mark.parametrize(
    ("scenario", "overrides"),
    [
        ("disk_push_small", {"solver.refine_from_N": 10}),  # penalty model, a refined grid
        ("capsule_slide_small", {"solver.refine_from_N": 10}),  # time-stepping model
    ],
)
def test_every_option_ecplan_sets_is_one_ipopt_documents(scenario, overrides):
    from worker.planning.solve import Planner

    planner = Planner(load_scenario(scenario, {"horizon.N": 20, **overrides}))
    for mode in ("cold", "warm", "refined"):
        for final in (False, True):
            opts = planner.ipopt_options(mode, final)
            assert ipopt_options.option_problems("x", opts) == [], (mode, final)


def _errors(**solver: object) -> list[dict[str, str]]:
    data = scenario_dict("disk_push_small")
    data["solver"].update(solver)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data)
    return exc.value.errors


def test_scenario_names_each_bad_option_by_its_json_path():
    errors = _errors(
        ipopt={"mu_stratgy": "adaptive", "tol": -1.0, "max_iter": 2.5, "mumps_pivtol": "1e-4"},
        warm_ipopt={"mu_strategy": "fast"},
        cold_ipopt={"bound_frac": 0.7},
        fine_warm_ipopt={"not_an_option_at_all": 1},
    )
    by_path = {e["path"]: e["message"] for e in errors}
    assert set(by_path) == {
        "solver.ipopt.mu_stratgy",
        "solver.ipopt.tol",
        "solver.ipopt.max_iter",
        "solver.ipopt.mumps_pivtol",
        "solver.warm_ipopt.mu_strategy",
        "solver.cold_ipopt.bound_frac",
        "solver.fine_warm_ipopt.not_an_option_at_all",
    }
    assert "did you mean 'mu_strategy'?" in by_path["solver.ipopt.mu_stratgy"]
    assert "0 < tol" in by_path["solver.ipopt.tol"]
    assert "must be an integer" in by_path["solver.ipopt.max_iter"]
    assert "finite number" in by_path["solver.ipopt.mumps_pivtol"]
    assert "monotone, adaptive" in by_path["solver.warm_ipopt.mu_strategy"]
    assert "bound_frac <= 0.5" in by_path["solver.cold_ipopt.bound_frac"]
    assert "did you mean" not in by_path["solver.fine_warm_ipopt.not_an_option_at_all"]


def test_many_unknown_options_cost_little_and_say_little():
    """Suggestions are for the first MAX_SUGGESTIONS unknown names of a field; a field with
    more options than IPOPT has is one message (a request of 20 000 was 12 s of the API)."""
    from worker.planning.ipopt_options import MAX_SUGGESTIONS, option_problems, table

    typos = {"mu_stratgy" if i == 0 else f"max_iterr{i}": 1 for i in range(MAX_SUGGESTIONS + 5)}
    problems = option_problems("solver.ipopt", typos)
    assert len(problems) == len(typos)
    hinted = [p for p in problems if "did you mean" in p]
    assert len(hinted) == MAX_SUGGESTIONS and "did you mean 'mu_strategy'?" in hinted[0]
    too_many = {f"x{i}": 1 for i in range(len(table()) + 1)}
    assert option_problems("solver.ipopt", too_many) == [
        f"solver.ipopt holds {len(too_many)} options, more than IPOPT has ({len(table())})"
    ]


def test_scenario_accepts_what_ipopt_accepts():
    data = scenario_dict("disk_push_small")
    data["solver"]["ipopt"] = {
        "mu_strategy": "ADAPTIVE",  # IPOPT compares string values without case
        "max_iter": 200.0,  # a whole number for an integer option
        "bound_frac": 0.5,  # at an inclusive bound
        "hsllib": NO_LIBRARY,  # any string; whether it loads is the worker's to find out
        "obj_scaling_factor": -1.0,  # unbounded
    }
    assert parse_scenario(data).solver.ipopt["max_iter"] == 200.0


def test_ipopt_error_gives_ipopts_reason():
    from worker.planning.solve import ipopt_error

    why = ipopt_error({"linear_solver": "ma27", "hsllib": NO_LIBRARY})
    assert NO_LIBRARY in why and "cannot open" in why


def test_a_linear_solver_that_does_not_load_stops_at_the_first_stage_with_the_reason():
    """Before: every stage ran (and failed) with a garbage iteration count and the report
    said only "IPOPT stopped with Invalid_Option"; a coarse grid's failure went on to the
    fine grid."""
    from worker.planning import solve_scenario

    sc = load_scenario(
        "disk_push_small",
        {
            "horizon.N": 20,
            "solver.refine_from_N": 10,
            "solver.linear_solver": "ma57",
            "solver.ipopt": {"hsllib": NO_LIBRARY},
        },
    )
    result = solve_scenario(sc)
    r = result.report
    assert not r.success and r.status == "Invalid_Option"
    assert [(s.name, s.iterations) for s in r.stages] == [("soft_0", 0)]  # the coarse grid's
    assert r.iterations == 0
    assert "stage 'soft_0'" in r.message and NO_LIBRARY in r.message
    # IPOPT never evaluated the objective: NaN, which the result's JSON keeps as "NaN" and
    # reads back (pydantic's default null could not be read back into the float)
    assert math.isnan(r.objective)
    text = result.model_dump_json()
    assert '"objective":"NaN"' in text
    assert math.isnan(PlanResult.model_validate_json(text).report.stages[0].objective)


def test_every_tabled_name_is_one_casadis_ipopt_accepts(tmp_path, monkeypatch):
    """The other direction of the first test: no name in the table (the undocumented ones
    included) is one that CasADi would refuse ("No such IPOPT option")."""
    import casadi as ca

    monkeypatch.chdir(tmp_path)  # in case an option names a file
    x = ca.SX.sym("x")
    refused = []
    for name, spec in ipopt_options.table().items():
        if spec["type"] == "string":
            value: object = (spec["values"] or [""])[0]
        else:
            lo = spec["lower"] if spec["lower"] is not None else 0.0
            value = int(lo) + 1 if spec["type"] == "integer" else lo + 1.0
        try:
            ca.nlpsol("s", "ipopt", {"x": x, "f": x**2}, {"ipopt": {name: value, "sb": "yes"}})
        except RuntimeError as exc:
            if "No such IPOPT option" in str(exc):
                refused.append(name)
    assert refused == []
    with pytest.raises(RuntimeError, match="No such IPOPT option"):  # the check is real
        ca.nlpsol("s", "ipopt", {"x": x, "f": x**2}, {"ipopt": {"debug_print_level": 1}})

"""solver.hessian_regularization "carry": IPOPT's NLP gets a free auxiliary variable."""

import casadi as ca
import numpy as np
import pytest

from worker.planning.library import load_scenario
from worker.planning.solve import Planner, with_free_variable


def test_the_free_variable_extends_the_derivatives_by_an_empty_row_and_column():
    pl = Planner(load_scenario("disk_push_small", {"solver": {"derivatives": "stages"}}))
    fns = pl.derivative_functions()
    fns["grad_f"] = ca.Function(
        "grad_f", [pl.nlp["x"], pl.nlp["p"]], [pl.nlp["f"], ca.gradient(pl.nlp["f"], pl.nlp["x"])]
    )
    nlp, ext = with_free_variable(pl.nlp, fns)
    assert nlp["x"].shape[0] == pl.n + 1 and nlp["g"] is pl.nlp["g"]
    rng = np.random.default_rng(2)
    p = pl.tr.stage_params()[0][1]
    x = pl.tr.initial_guess(p) + 0.1 * rng.standard_normal(pl.n)
    xz = np.append(x, 3.7)  # the variable's value is irrelevant to everything
    lam_g = rng.standard_normal(pl.m)
    g0, J0 = fns["jac_g"](x, p)
    g1, J1 = ext["jac_g"](xz, p)
    assert np.array_equal(np.array(g0), np.array(g1))
    assert J1.shape == (pl.m, pl.n + 1) and J1.nnz() == J0.nnz()
    assert np.array_equal(np.array(ca.densify(J1))[:, : pl.n], np.array(ca.densify(J0)))
    H0, H1 = fns["hess_lag"](x, p, 0.5, lam_g), ext["hess_lag"](xz, p, 0.5, lam_g)
    assert H1.shape == (pl.n + 1, pl.n + 1) and H1.nnz() == H0.nnz()
    assert np.array_equal(np.array(ca.densify(H1))[: pl.n, : pl.n], np.array(ca.densify(H0)))
    f0, d0 = fns["grad_f"](x, p)
    f1, d1 = ext["grad_f"](xz, p)
    assert float(f0) == float(f1) and float(d1[-1]) == 0.0
    assert np.array_equal(np.array(d1)[: pl.n], np.array(d0))


@pytest.mark.parametrize("derivatives", ["nlp", "stages"])
def test_carry_never_factorises_unregularised_again(derivatives):
    """IPOPT's per-iteration δ_w of the final stage: with "zero_first" some iterations after
    a regularised one take δ_w = 0 (the Hessian was fine there); with "carry" none does
    (IPOPT marked the Hessian degenerate). Both plans solve the same NLP, not always at the
    same local solution: the two paths differ, and on an Intel Xeon they end 0.25 % apart
    (on an AMD EPYC they agreed to 1e-6), so the objectives are compared to 1 %."""
    runs = {}
    for reg in ("zero_first", "carry"):
        sc = load_scenario(
            "disk_push_small",
            {"solver": {"hessian_regularization": reg, "derivatives": derivatives}},
        )
        pl = Planner(sc)
        result = pl.solve()
        assert result.report.success and result.checks.passed
        assert len(result.trajectory.t) == sc.horizon.N + 1
        delta_w = np.array(pl._solver.stats()["iterations"]["regularization_size"])
        runs[reg] = (result, delta_w)
    zero = runs["zero_first"][1]
    first = int(np.flatnonzero(zero > 0)[0])
    assert np.any(zero[first:] == 0)
    carry = runs["carry"][1]
    assert carry[0] == 0 and np.all(carry[1:] > 0)
    a, b = runs["zero_first"][0].report, runs["carry"][0].report
    assert a.max_constraint_violation <= 1e-6 and b.max_constraint_violation <= 1e-6
    assert abs(a.objective - b.objective) <= 1e-2 * abs(a.objective)


@pytest.mark.parametrize("reg", ["carry", "carry_warm"])
def test_the_baseline_gets_the_free_variable_too(reg):
    from bench.baseline import BaselinePlanner

    sc = load_scenario("disk_push_small", {"solver": {"hessian_regularization": reg}})
    bp = BaselinePlanner(sc)
    fns = bp.derivative_functions()
    assert fns["nlp"]["x"].shape[0] == bp.n + 1
    r = bp.solve()
    assert r.report.success and r.checks.passed
    delta_w = np.array(bp._solver.stats()["iterations"]["regularization_size"])
    assert np.all(delta_w[1:] > 0)


def test_carry_warm_is_zero_first_in_the_cold_stage_and_carry_after_it():
    """With "carry_warm" the cold first stage runs as with "zero_first" (its free variable fixed,
    so IPOPT leaves it out: the same iterations and objective, bit for bit), the warm stages
    after it as with "carry" (no unregularised factorisation after the first iteration)."""
    results, delta_w = {}, {}
    for reg in ("zero_first", "carry_warm"):
        pl = Planner(load_scenario("disk_push_small", {"solver": {"hessian_regularization": reg}}))
        assert pl.n_aux == (reg != "zero_first")
        results[reg] = pl.solve()
        assert results[reg].report.success and results[reg].checks.passed
        delta_w[reg] = np.array(pl._solver.stats()["iterations"]["regularization_size"])
    zero, warm = results["zero_first"].report.stages, results["carry_warm"].report.stages
    assert len(zero) == len(warm) >= 2
    assert (warm[0].iterations, warm[0].objective) == (zero[0].iterations, zero[0].objective)
    assert np.any(delta_w["zero_first"][1:] == 0)
    assert np.all(delta_w["carry_warm"][1:] > 0)

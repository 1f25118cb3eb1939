"""bench.kkt: the SQP subproblem of a captured IPOPT call, f_N's elimination, MUMPS's timings."""

from __future__ import annotations

import numpy as np
import pytest

from bench import kkt


@pytest.fixture(scope="module")
def small():
    return kkt.subproblem("disk_push_small")


def test_the_subproblem_has_the_nlps_variables_rows_and_start(small):
    sub, planner = small
    n, m = planner.tr.layout.n, planner.tr.lbg.size
    assert sub.J.shape == (m, sub.H.shape[0]) and sub.H.shape[0] >= n
    assert sub.H.sparsity().is_symmetric()
    assert np.all(sub.lbx <= sub.x0 + 1e-12) and np.all(sub.x0 <= sub.ubx + 1e-12)
    assert sub.rows == sub.H.shape[0] + m


def test_eliminating_f_n_keeps_the_subproblem(small):
    """For any reduced step, the full step T dx + t0 satisfies every spring row's
    linearisation, and the objective and every other row are the reduced subproblem's."""
    sub, planner = small
    red, T, t0 = kkt.spring_elimination(sub, planner.tr)
    tr = planner.tr
    spring = next(g for g in tr.groups if g.name == "spring").rows
    assert red.H.shape[0] == sub.H.shape[0] - tr.nc * tr.N
    assert red.J.shape[0] == sub.J.shape[0] - tr.nc * tr.N
    rng = np.random.default_rng(3)
    for _ in range(3):
        d = rng.standard_normal(red.H.shape[0]) * 1e-2
        full = np.array(T @ d).ravel() + t0
        g_full = sub.constraints(full)
        assert np.max(np.abs(g_full[spring])) < 1e-12
        kept = np.setdiff1d(np.arange(g_full.size), spring)
        np.testing.assert_allclose(red.constraints(d), g_full[kept], rtol=1e-12, atol=1e-12)
        assert red.objective(d) == pytest.approx(sub.objective(full), rel=1e-10, abs=1e-12)


def test_the_time_stepping_model_has_no_spring_to_eliminate():
    sub, planner = kkt.subproblem("capsule_slide_small")
    with pytest.raises(ValueError, match="penalty model"):
        kkt.spring_elimination(sub, planner.tr)


def test_one_task_end_to_end(capsys):
    """Two variants in child processes: both factorised, the eliminated KKT matrix smaller."""
    assert kkt.main(["disk_push_small", "--iterations", "8"]) == 0
    out = capsys.readouterr().out
    rows = [
        ln.split("|")[1:-1]
        for ln in out.splitlines()
        if ln.startswith("| ") and not ln.startswith("| variant")
    ]
    (name0, kkt0, fact0, *_), (name1, kkt1, fact1, *_) = rows
    assert name0.strip() == "as it is" and name1.strip() == "f_N eliminated"
    assert int(kkt1) < int(kkt0) and int(fact0) > 0 and int(fact1) > 0


@pytest.mark.parametrize(
    "variant, why",
    [
        ('{"ipopt": {"mu_stratgy": "adaptive"}}', "ipopt.mu_stratgy is not an IPOPT option"),
        ('{"ipopt": {"tol": -1}}', "ipopt.tol must satisfy 0 < tol"),
        ('{"ipopt": 3}', "'ipopt' must be a JSON object"),
        # an unknown key had been ignored, a bad env value a traceback after the solve
        ('{"ipopts": {"tol": 1e-6}}', "unknown key 'ipopts' (keys: name, ipopt, env, eliminate)"),
        ('{"env": {"OPENBLAS_CORETYPE": 1}}', "'env' must be a JSON object of strings"),
        ('{"name": 3}', "'name' must be a string"),
        ('{"eliminate": "gap"}', "unknown elimination 'gap' (only 'spring')"),
    ],
)
def test_a_variant_with_bad_ipopt_options_is_refused_before_the_solve(variant, why, capsys):
    """The child process had failed on it after the task's solve, with a traceback."""
    with pytest.raises(SystemExit):
        kkt.main(["disk_push_small", "--variant", variant])
    err = capsys.readouterr().err
    assert why in err


def test_an_elimination_on_time_stepping_is_refused_before_the_solve(capsys):
    """It had been a ValueError traceback once the task had solved."""
    with pytest.raises(SystemExit) as exc:
        kkt.main(["capsule_slide_small", "--variant", '{"eliminate": "spring"}'])
    assert exc.value.code == 2
    assert "'eliminate' needs the penalty model (this task: time_stepping)" in (
        capsys.readouterr().err
    )

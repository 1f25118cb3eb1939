"""Stage-wise derivatives (derivatives.py) against CasADi's whole-NLP derivatives."""

import fcntl
import os
import subprocess
import tempfile
import threading
import time

import casadi as ca
import numpy as np
import pytest

from worker.planning import derivatives, solve
from worker.planning.derivatives import c_compiler, stage_derivatives
from worker.planning.library import load_scenario
from worker.planning.solve import Planner

CASES = [
    ("disk_push_small", None),  # penalty model, lifted midpoints
    ("disk_two_fingers", {"horizon": {"N": 12}, "solver": {"refine_from_N": 6}}),  # unlifted
    ("capsule_gripper", {"horizon": {"N": 8}, "solver": {"refine_from_N": None}}),  # 15 contacts
    ("disk_three_fingers_sliding", {"horizon": {"N": 8}}),  # normal-impulse sums
]


@pytest.mark.parametrize(("name", "overrides"), CASES)
def test_stage_derivatives_match_casadi(name, overrides):
    pl = Planner(load_scenario(name, overrides))
    ours = stage_derivatives(pl.tr.stage_map, pl.nlp)
    pl._derivatives = {}  # CasADi generates its own in the first instance
    pl.solver(None, "cold", False)
    ref = pl._derivatives
    rng = np.random.default_rng(3)
    p = pl.tr.stage_params()[0][1]
    x = pl.tr.initial_guess(p) + 0.3 * rng.standard_normal(pl.n)
    lam_g, lam_f = rng.standard_normal(pl.m), 0.7
    g1, J1 = ref["jac_g"](x, p)
    g2, J2 = ours["jac_g"](x, p)
    H1 = ref["hess_lag"](x, p, lam_f, lam_g)
    H2 = ours["hess_lag"](x, p, lam_f, lam_g)
    assert J1.sparsity() == J2.sparsity() and H1.sparsity() == H2.sparsity()
    assert float(ca.mmax(ca.fabs(g1 - g2))) == 0.0
    assert float(ca.mmax(ca.fabs(J1 - J2))) <= 1e-12 * float(ca.mmax(ca.fabs(J1)))
    assert float(ca.mmax(ca.fabs(H1 - H2))) <= 1e-12 * float(ca.mmax(ca.fabs(H1)))
    assert float(ca.mmax(ca.fabs(H1))) > 0  # the point sees curvature: a real comparison


def test_stage_derivatives_solve_a_small_task():
    sc = load_scenario("disk_push_small", {"solver": {"derivatives": "stages"}})
    pl = Planner(sc)
    r = pl.solve()
    assert r.report.success and r.checks.passed
    # ours are MX functions over the mapped stage derivatives; CasADi's ("nlp") are SX
    assert pl._derivatives["hess_lag"].class_name() == "MXFunction"
    whole = Planner(load_scenario("disk_push_small", {"solver": {"derivatives": "nlp"}}))
    whole.solver(None, "cold", False)
    assert whole._derivatives["hess_lag"].class_name() == "SXFunction"


def _functions_made_by(monkeypatch, builder: str) -> list[ca.Function]:
    """The functions ``derivatives.<builder>`` ("compiled", "quickly_compiled") returns from
    now on, appended as they are made."""
    made: list[ca.Function] = []
    real = getattr(derivatives, builder)

    def spy(*funs: ca.Function) -> list[ca.Function]:
        made.extend(real(*funs))
        return made[-len(funs) :]

    monkeypatch.setattr(derivatives, builder, spy)
    return made


@pytest.mark.parametrize(("name", "overrides"), CASES)
def test_compiled_stage_derivatives_are_bit_identical(name, overrides, monkeypatch):
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 0)  # these small maps too
    pl = Planner(load_scenario(name, overrides))
    vm = stage_derivatives(pl.tr.stage_map, pl.nlp)
    assert c_compiler() is not None  # the test machine has one (CI installs gcc)
    made = _functions_made_by(monkeypatch, "compiled")
    cc = stage_derivatives(pl.tr.stage_map, pl.nlp, compile_stages=True)
    # the stage functions inside really are compiled code: Jacobian, Hessian, rows
    assert [f.class_name() for f in made] == ["External"] * 3
    rng = np.random.default_rng(5)
    p = pl.tr.stage_params()[-1][1]
    x = pl.tr.initial_guess(p) + 0.3 * rng.standard_normal(pl.n)
    lam_g, lam_f = rng.standard_normal(pl.m), 1.3
    g1, J1 = vm["jac_g"](x, p)
    g2, J2 = cc["jac_g"](x, p)
    H1, H2 = vm["hess_lag"](x, p, lam_f, lam_g), cc["hess_lag"](x, p, lam_f, lam_g)
    fg = ca.Function("fg", [pl.nlp["x"], pl.nlp["p"]], [pl.nlp["f"], pl.nlp["g"]]).expand()
    f_nlp, g_nlp = fg(x, p)
    # the NLP nlpsol gets with compiled stages: its rows from the compiled map
    nlp = cc["nlp"]
    f_cc, g_cc = ca.Function("fg_cc", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])(x, p)
    v, pp = ca.MX.sym("v", pl.n), ca.MX.sym("p", pl.nlp["p"].shape[0])
    grad_ref = ca.Function("gr", [v, pp], [ca.gradient(fg(v, pp)[0], v)]).expand()(x, p)
    f_gr, grad_cc = cc["grad_f"](x, p)
    for a, b in ((g1, g2), (J1, J2), (H1, H2), (g_nlp, g2), (g_nlp, g_cc), (f_nlp, f_cc)):
        assert a.sparsity() == b.sparsity()
        assert np.array_equal(np.array(a.nonzeros()), np.array(b.nonzeros()))  # to the bit
    assert float(f_gr) == float(f_nlp)
    assert np.allclose(np.array(grad_cc), np.array(grad_ref), rtol=1e-14, atol=0)
    assert float(ca.mmax(ca.fabs(grad_cc))) > 0
    assert float(ca.mmax(ca.fabs(H1))) > 0


@pytest.mark.parametrize(("name", "overrides"), CASES)
def test_quickly_compiled_interim_functions_are_bit_identical(name, overrides, monkeypatch):
    """A deferred compile's interim stage functions come from the quick compiler (tcc): real
    compiled code, not kept in the process's or the disk's cache of optimised builds, and
    the NLP's rows, Jacobian and Hessian to the bit those of CasADi's VM."""
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 0)
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setattr(derivatives, "_quick", {})
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", "off")
    assert derivatives.quick_compiler() is not None  # the test machine has tcc (CI installs it)
    pl = Planner(load_scenario(name, overrides))
    vm = stage_derivatives(pl.tr.stage_map, pl.nlp)
    made = _functions_made_by(monkeypatch, "quickly_compiled")
    qc = stage_derivatives(pl.tr.stage_map, pl.nlp, compile_stages=True, defer_compile=True)
    assert qc["deferred"] > 0
    assert [f.class_name() for f in made] == ["External"] * 3
    assert derivatives._compiled == {} and len(derivatives._quick) == 3
    rng = np.random.default_rng(11)
    p = pl.tr.stage_params()[0][1]
    for _ in range(3):
        x = pl.tr.initial_guess(p) + 0.5 * rng.standard_normal(pl.n)
        lam_g = rng.standard_normal(pl.m)
        outs = [
            (vm["jac_g"](x, p), qc["jac_g"](x, p)),
            ([vm["hess_lag"](x, p, 0.7, lam_g)], [qc["hess_lag"](x, p, 0.7, lam_g)]),
        ]
        nlp = qc["nlp"]
        g_q = ca.Function("g_q", [nlp["x"], nlp["p"]], [nlp["g"]])(x, p)
        outs.append(([vm["jac_g"](x, p)[0]], [g_q]))
        for ref, got in outs:
            for a, b in zip(ref, got, strict=True):
                assert a.sparsity() == b.sparsity()
                assert np.array(a.nonzeros()).tobytes() == np.array(b.nonzeros()).tobytes()


def test_stage_functions_compute_each_common_subexpression_once(monkeypatch):
    """The stage functions gcc, tcc and the VM get have their common subexpressions merged
    (``casadi.cse``): fewer operations than the functions as differentiated, and to the bit
    the same values (so the same paths)."""
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 0)
    given: list[ca.Function] = []
    monkeypatch.setattr(derivatives, "compiled", lambda *f: given.extend(f) or f)  # no build
    pl = Planner(load_scenario(*CASES[2]))  # capsule_gripper: 15 contacts
    stage_derivatives(pl.tr.stage_map, pl.nlp, compile_stages=True)
    ss = derivatives._StageSymbols.of(pl.tr.stage_map)
    jac = ca.jacobian(ss.gk, ss.w)
    hess = ca.hessian(ca.dot(ss.lam, ss.gk), ss.w)[0]
    as_differentiated = [
        ca.Function("stage_jac", ss.ins, [ss.gk, ca.vertcat(*jac.nonzeros())]),
        ca.Function("stage_hess", [*ss.ins, ss.lam], [ca.vertcat(*hess.nonzeros())]),
        ca.Function("stage_g", ss.ins, [ss.gk]),
    ]
    assert [f.name() for f in given] == [f.name() for f in as_differentiated]
    ratio = [
        m.n_instructions() / f.n_instructions()
        for m, f in zip(given, as_differentiated, strict=True)
    ]
    assert ratio[0] < 0.9 and ratio[1] < 0.8 and ratio[2] <= 1  # measured: 0.74, 0.72
    vm = stage_derivatives(pl.tr.stage_map, pl.nlp)["hess_lag"]
    vm_hess = [f for f in vm.find_functions() if f.name() == "stage_hess"]
    assert [f.n_instructions() for f in vm_hess] == [given[1].n_instructions()]
    rng = np.random.default_rng(2)
    for merged, ref in zip(given, as_differentiated, strict=True):
        for _ in range(3):
            args = [0.1 * rng.standard_normal(ref.sparsity_in(i).shape) for i in range(ref.n_in())]
            for a, b in zip(merged.call(args), ref.call(args), strict=True):
                assert np.array(a).tobytes() == np.array(b).tobytes()
                assert np.any(np.array(a) != 0)


def test_no_quick_compiler_leaves_the_interim_functions_in_the_vm(monkeypatch, caplog):
    x = ca.SX.sym("x", 2)
    f = ca.Function("quick_probe", [x], [ca.sin(x[0]) * x[1]])
    monkeypatch.setattr(derivatives, "_quick", {})
    monkeypatch.setenv("ECPLAN_QUICK_CC", "off")
    assert derivatives.quick_compiler() is None
    assert derivatives.quickly_compiled(f)[0] is f
    monkeypatch.setenv("ECPLAN_QUICK_CC", "false")  # /bin/false: a compiler that fails
    assert derivatives.quickly_compiled(f)[0] is f
    assert "quick compile of quick_probe failed" in caplog.text
    monkeypatch.delenv("ECPLAN_QUICK_CC")
    with monkeypatch.context() as m:  # nowhere to write the C: the VM, no exception

        def no_directory(*args, **kwargs):
            raise OSError(28, "No space left on device")

        m.setattr(tempfile, "mkdtemp", no_directory)
        assert derivatives.quickly_compiled(f)[0] is f
    assert "interim functions stay in CasADi's VM" in caplog.text
    q = derivatives.quickly_compiled(f)[0]
    assert q.class_name() == "External"
    assert derivatives.quickly_compiled(f)[0] is q  # built once per process
    assert float(q([0.4, -2.0])) == float(f([0.4, -2.0]))


def test_compiled_functions_outlive_their_files_and_agree_with_the_vm(tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    tempfile.tempdir = None  # re-read TMPDIR
    try:
        x = ca.SX.sym("x", 3)
        fs = [
            ca.Function("f_exp", [x], [ca.exp(x[0]) * x[1] - ca.sqrt(x[2])]),
            ca.Function("f_pow", [x], [x[0] ** 3 + ca.atan2(x[1], x[2])]),
        ]
        out = derivatives.compiled(*fs)
        done: list[ca.Function] = []
        f_sin = ca.Function("f_sin", [x], [ca.sin(x[0] * x[1]) / (1 + x[2] ** 2)])
        worker = threading.Thread(target=lambda: done.extend(derivatives.compiled(fs[0], f_sin)))
        worker.start()
        worker.join()
    finally:
        tempfile.tempdir = None
    assert list(tmp_path.iterdir()) == []  # nothing left behind
    assert all(c.class_name() != "SXFunction" for c in out)
    assert done[0] is out[0]  # the same source, compiled once per process
    assert done[1].class_name() != "SXFunction"  # compiled in the thread, one at a time
    v = [0.3, -1.7, 2.5]
    for f, c in zip([*fs, f_sin], [*out, done[1]], strict=True):
        assert float(f(v)) == float(c(v))


def test_only_maps_worth_a_compiler_are_compiled(monkeypatch):
    calls: list[int] = []
    real = derivatives.compiled
    monkeypatch.setattr(derivatives, "compiled", lambda *f: calls.append(len(f)) or real(*f))
    small = Planner(load_scenario("disk_push_small"))  # N = 20: ~46 000 operations
    stage_derivatives(small.tr.stage_map, small.nlp, compile_stages=True)
    assert calls == []
    big = Planner(load_scenario("disk_two_fingers", {"solver": {"refine_from_N": None}}))
    stage_derivatives(big.tr.stage_map, big.nlp, compile_stages=True)  # N = 180: ~860 000
    assert calls == [3]


def test_compiled_falls_back_to_casadi_without_a_compiler(monkeypatch, caplog):
    monkeypatch.setenv("CC", "no-such-compiler-ecplan")
    f = ca.Function("twice_sin", [x := ca.SX.sym("x")], [2 * ca.sin(x)])
    assert derivatives.compiled(f)[0] is f
    assert "no C compiler" in caplog.text


def test_compiled_keeps_a_function_whose_compilation_fails(monkeypatch, caplog):
    monkeypatch.setattr(derivatives, "COMPILE_FLAGS", ("-fPIC", "-shared", "-no-such-flag"))
    f = ca.Function("thrice_cos", [x := ca.SX.sym("x")], [3 * ca.cos(x)])
    assert derivatives.compiled(f)[0] is f
    assert "compiling thrice_cos failed" in caplog.text


def test_compiled_derivatives_solve_a_small_task(monkeypatch):
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 0)
    pl = Planner(load_scenario("disk_push_small", {"solver": {"derivatives": "compiled"}}))
    r = pl.solve()
    ref = Planner(load_scenario("disk_push_small", {"solver": {"derivatives": "stages"}})).solve()
    assert r.report.success and r.checks.passed
    # the same path as "stages": every iterate is the same, so the plan is bit-identical
    assert [s.iterations for s in r.report.stages] == [s.iterations for s in ref.report.stages]
    assert r.report.objective == ref.report.objective
    assert r.trajectory.model_dump() == ref.trajectory.model_dump()
    # IPOPT's rows came from the compiled map, its NLP unexpanded (an MX graph of few nodes)
    assert "nlp" in pl._derivatives and "grad_f" in pl._derivatives
    assert pl._solver.get_function("nlp_g").class_name() == "MXFunction"
    monkeypatch.undo()  # the real threshold: this small map is not worth gcc, but tcc's build
    monkeypatch.setattr(derivatives, "_compiled", {})
    small = Planner(load_scenario("disk_push_small"))
    assert "nlp" in small.derivative_functions()  # rows from the quick compiler's build
    assert derivatives._compiled == {}
    quick = small.solve()
    assert [s.iterations for s in quick.report.stages] == [s.iterations for s in ref.report.stages]
    assert quick.trajectory.model_dump() == ref.trajectory.model_dump()
    monkeypatch.setenv("ECPLAN_QUICK_CC", "off")  # without tcc: the VM, NLP expanded
    assert "nlp" not in Planner(load_scenario("disk_push_small")).derivative_functions()


def _compiled_after_each_instance(monkeypatch, by_grid: bool = False) -> list:
    """How many stage functions this process has compiled, after each IPOPT instance a
    Planner builds (appended as they are built); ``by_grid``: as (the grid's N, that count)."""
    seen: list = []
    real = Planner.solver

    def spy(self, *args, **kwargs):
        out = real(self, *args, **kwargs)
        count = len(derivatives._compiled)
        seen.append((self.tr.N, count) if by_grid else count)
        return out

    monkeypatch.setattr(Planner, "solver", spy)
    return seen


def test_a_cold_start_runs_its_first_stage_on_interim_code_while_the_compiler_works(
    monkeypatch, tmp_path
):
    """The first grid's stage functions compile beside its first stage, which runs the quick
    compiler's build of them (tcc); the later stages' instances get the optimised ones.
    Bit-identical values: the same path and plan as compiling first (no work ahead) and as
    the VM throughout."""
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 0)
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(tmp_path))
    monkeypatch.setattr(derivatives, "_compiled", {})  # nothing compiled in this process yet
    monkeypatch.setattr(derivatives, "_quick", {})
    sc = load_scenario("disk_push_small", {"solver": {"derivatives": "compiled"}})
    assert len(sc.contact_model.homotopy) >= 1  # several stages: a first one and later ones
    seen = _compiled_after_each_instance(monkeypatch)
    pl = Planner(sc)
    r = pl.solve()
    assert r.report.success and r.checks.passed
    assert seen[0] == 0 and seen[1:] and all(k == 3 for k in seen[1:]), seen
    assert pl._solver.get_function("nlp_g").class_name() == "MXFunction"  # the compiled layout
    assert len(derivatives._quick) == 3  # the first stage ran tcc's build meanwhile
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", "off")
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "0")  # compiled before the first stage
    seen.clear()
    first = Planner(sc).solve()
    assert seen[0] == 3
    vm = Planner(load_scenario("disk_push_small", {"solver": {"derivatives": "stages"}})).solve()
    for ref in (first, vm):
        assert [s.iterations for s in r.report.stages] == [s.iterations for s in ref.report.stages]
        assert r.report.objective == ref.report.objective
        assert r.trajectory.model_dump() == ref.trajectory.model_dump()


@pytest.mark.parametrize("large", [True, False])
def test_a_coarse_grid_with_large_stage_functions_leaves_the_other_core_to_the_finer_grid(
    monkeypatch, tmp_path, large
):
    """With a finer grid to prepare beside it, a coarse grid whose stage functions are large
    (``COMPILE_FIRST_MAX``: here every size counts as large) does not compile its own (that
    would come first on the other core and delay the finer grid's): all its stages run
    tcc's interim build, the finer grid's instances get compiled ones. Small ones it
    compiles beside its first stage, as a cold start does. The plan is bit-identical either
    way, and to compiling everything before it is used (no work ahead)."""
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 0)
    if large:
        monkeypatch.setattr(solve, "COMPILE_FIRST_MAX", 0)
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(tmp_path))
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setattr(derivatives, "_quick", {})
    sc = load_scenario(
        "disk_push_small",
        {"horizon": {"N": 20}, "solver": {"derivatives": "compiled", "refine_from_N": 10}},
    )
    built = _compiled_after_each_instance(monkeypatch, by_grid=True)  # (N, compiled so far)
    r = Planner(sc).solve()
    assert r.report.success and r.checks.passed
    coarse = [k for n, k in built if n == 10]
    assert len(coarse) >= 2 and coarse[0] == 0, built  # the first stage on interim code
    assert len(derivatives._quick) == 3  # the coarse grid's interim build (tcc)
    if large:  # every coarse instance on interim code; the fine grid's three compiled, only those
        assert all(k == 0 for k in coarse[:2]) and len(derivatives._compiled) == 3, built
        assert all(k == 3 for n, k in built if n == 20), built
    else:  # the coarse grid's three compiled first, for its later stages; then the fine's
        assert coarse[1] == 3 and len(derivatives._compiled) == 6, built
        assert all(k == 6 for n, k in built if n == 20), built
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", "off")
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "0")
    ref = Planner(sc).solve()
    assert [s.iterations for s in r.report.stages] == [s.iterations for s in ref.report.stages]
    assert r.report.objective == ref.report.objective
    assert r.trajectory.model_dump() == ref.trajectory.model_dump()


def test_a_fine_grid_nobody_prepared_also_starts_on_interim_code(monkeypatch, tmp_path):
    """A refined grid's planner whose derivatives no work ahead prepared (e.g. a screened one
    built after the coarse solve): its first stage runs interim code beside the compiler too."""
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 0)
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(tmp_path))
    monkeypatch.setattr(derivatives, "_compiled", {})
    sc = load_scenario("disk_push_small", {"solver": {"derivatives": "compiled"}})
    pl = Planner(sc)
    stages = pl.tr.stage_params()[-2:]
    seen = _compiled_after_each_instance(monkeypatch)
    v = pl.initial_guess(stages[0][1])
    totals = {"iterations": 0, "t_eval": 0.0, "t_ipopt": 0.0}
    args = (stages, ["refined", "warm"], v, [], totals, time.perf_counter(), 0.0)
    r = pl._run_stages(None, 0, 0, *args)
    assert r.report.success and seen == [0, 3], seen
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setenv("ECPLAN_WORK_AHEAD", "0")
    ref = Planner(sc)
    seen.clear()
    r2 = ref._run_stages(None, 0, 0, *args)
    assert seen[0] == 3  # compiled before its first stage
    assert [s.iterations for s in r.report.stages] == [s.iterations for s in r2.report.stages]
    assert r.report.objective == r2.report.objective


def test_a_stop_in_the_interim_stage_leaves_no_work_ahead_waiting(monkeypatch, tmp_path):
    """A stop during the first stage, while the compiler works: the solve reports at once,
    and the work ahead (the compile, then the wait for the compiled instances) ends, so the
    next solve in the process builds and solves normally."""
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 0)
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(tmp_path))
    monkeypatch.setattr(derivatives, "_compiled", {})
    sc = load_scenario("disk_push_small", {"solver": {"derivatives": "compiled"}})
    stopped = Planner(sc).solve(on_iteration=lambda info, snap: info.iteration >= 2)
    assert stopped.report.status == "User_Requested_Stop"
    assert len(stopped.report.stages) == 1
    again = Planner(sc).solve()  # waits for the stopped solve's work ahead, then solves
    assert again.report.success and again.checks.passed
    assert not [t for t in threading.enumerate() if t.name == "ecplan-work-ahead"]


def _full(triu: ca.DM) -> np.ndarray:
    H = np.array(ca.densify(triu))
    return H + np.triu(H, 1).T


def test_absolute_cone_curvature_is_the_exact_hessian_plus_a_psd_cone_term():
    """solver.cone_curvature 'absolute': the stage Hessian differs from the exact one only in
    the (λ_T+, λ_T−) blocks of the cone rows, by a positive semidefinite matrix; it is the
    exact one where every cone row's curvature term is already >= 0 (here: λ_g = 0)."""
    sc = load_scenario(
        "disk_three_fingers_sliding",
        {"horizon": {"N": 8}, "contact_model": {"friction_cone": "metric"}},
    )
    pl = Planner(sc)
    exact = stage_derivatives(pl.tr.stage_map, pl.nlp)["hess_lag"]
    absolute = stage_derivatives(pl.tr.stage_map, pl.nlp, absolute_curvature=True)["hess_lag"]
    rng = np.random.default_rng(5)
    p = pl.tr.stage_params()[0][1]
    v = pl.tr.initial_guess(p)
    nx, nw, sl = pl.tr.layout.nx, pl.tr.layout.nw, pl.tr.sl
    cols = v.copy()
    for key in ("lam_Tp", "lam_Tm"):  # net friction impulses inside the smoothing (|f| < ε)
        for k in range(pl.tr.N):
            i = nx + k * nw + nx + np.arange(sl[key].start, sl[key].stop)
            cols[i] = 1e-5 * rng.random(i.size)
    lam_g = rng.standard_normal(pl.m)
    D = _full(absolute(cols, p, 0.7, lam_g)) - _full(exact(cols, p, 0.7, lam_g))
    assert np.abs(D).max() > 1.0  # the 6/ε curvature of some rows had the wrong sign
    assert np.linalg.eigvalsh(D).min() >= -1e-9 * np.abs(D).max()
    friction = np.zeros(pl.n, dtype=bool)
    for key in ("lam_Tp", "lam_Tm"):
        for k in range(pl.tr.N):
            friction[nx + k * nw + nx + np.arange(sl[key].start, sl[key].stop)] = True
    assert np.all(D[~friction, :] == 0) and np.all(D[:, ~friction] == 0)
    zero = np.zeros(pl.m)
    same = _full(absolute(cols, p, 0.7, zero)) - _full(exact(cols, p, 0.7, zero))
    assert np.all(same == 0)


def test_absolute_cone_curvature_solves_a_sliding_capsule():
    sc = load_scenario(
        "capsule_slide_small",
        {"solver": {"derivatives": "stages", "cone_curvature": "absolute"}},
    )
    r = Planner(sc).solve()
    assert r.report.success and r.checks.passed


def test_fine_cone_curvature_changes_the_refined_grids_hessian_only(monkeypatch):
    """``solver.fine_cone_curvature`` "absolute": the fine grid's stage derivatives are built
    with the absolute cone curvature, the coarse grid's (solved first) with the exact one;
    the plan converges with every check passing, and the baseline takes the same Hessians."""
    from bench.baseline import BaselinePlanner

    seen: dict[int, bool] = {}
    original = solve.stage_derivatives

    def recording(stage_map, nlp, **kw):
        seen[stage_map.args[0].shape[1]] = kw["absolute_curvature"]  # a column per stage
        return original(stage_map, nlp, **kw)

    monkeypatch.setattr(solve, "stage_derivatives", recording)
    sc = load_scenario(
        "capsule_slide_small",
        {
            "solver": {
                "derivatives": "stages",
                "refine_from_N": 20,
                # as A.2: sigma = 1e-6 to 1e-8 on the fine grid (its last stage alone, from
                # the resampled plan, ends at IPOPT's acceptable level here: the absolute
                # curvature is not Newton's, so it is no help close to a solution)
                "refine_stages": 3,
                "fine_cone_curvature": "absolute",
            }
        },
    )
    r = Planner(sc).solve()
    assert len(seen) == 2 and seen[max(seen)] and not seen[min(seen)]  # fine, coarse
    assert r.report.success and r.checks.passed
    assert any(not st.name.startswith("coarse_N20/") for st in r.report.stages)  # fine ran
    # the baseline takes the same Hessians: its own with the correction on the fine grid
    bp = BaselinePlanner(sc)
    assert "hess_lag" in bp.derivative_functions()
    coarse = sc.model_copy(
        update={
            "horizon": sc.horizon.model_copy(update={"N": 20}),
            "solver": sc.solver.model_copy(update={"refine_from_N": None}),
        }
    )
    assert "hess_lag" not in BaselinePlanner(coarse).derivative_functions()


def test_compiled_code_is_kept_for_later_processes(tmp_path, monkeypatch, caplog):
    cache = tmp_path / "cache"
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(cache))
    monkeypatch.setattr(derivatives, "_compiled", {})  # as in a fresh process
    x = ca.SX.sym("x", 2)
    f = ca.Function("f_cached", [x], [ca.exp(x[0]) / (1 + x[1] ** 2)])
    first = derivatives.compiled(f)[0]
    assert first.class_name() == "External"
    libs = list(cache.glob("*.so"))
    assert len(libs) == 1 and not list(cache.glob(".*.tmp"))
    # a later process, even one without a compiler, loads the library
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setenv("CC", "no-such-compiler-ecplan")
    again = derivatives.compiled(f)[0]
    assert again.class_name() == "External" and again is not first
    assert float(again([0.4, -2.0])) == float(f([0.4, -2.0]))
    # a damaged library is compiled again and replaced (damaged by a rename onto it: written
    # in place, a library this process has mapped would crash it, which is why the cache
    # itself only ever renames; this one was loaded from the compiler's file, now gone)
    monkeypatch.delenv("CC")
    g = ca.Function("g_cached", [x], [ca.log(1 + x[0] ** 2) * x[1]])
    derivatives.compiled(g)
    (lib,) = set(cache.glob("*.so")) - set(libs)
    junk = tmp_path / "junk"
    junk.write_bytes(b"not a library")
    os.replace(junk, lib)
    monkeypatch.setattr(derivatives, "_compiled", {})
    fixed = derivatives.compiled(g)[0]
    assert "unusable" in caplog.text and fixed.class_name() == "External"
    assert float(fixed([0.4, -2.0])) == float(g([0.4, -2.0]))
    assert lib.stat().st_size > 100


def test_the_compile_cache_keeps_the_most_recently_used(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(cache))
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setattr(derivatives, "CACHE_MAX_FILES", 2)
    x = ca.SX.sym("x")
    funs = [ca.Function(f"f_{i}", [x], [ca.sin(x) * (i + 2)]) for i in range(3)]
    for fun in funs:  # one after the other: the first is the least recently used
        derivatives.compiled(fun)
    assert len(list(cache.glob("*.so"))) == 2
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setenv("CC", "no-such-compiler-ecplan")
    got = [derivatives.compiled(fun)[0].class_name() for fun in funs]
    assert got == ["SXFunction", "External", "External"]


def test_a_copy_into_the_cache_that_fails_leaves_no_partial_file(tmp_path, monkeypatch):
    """On a full disk the partial .tmp copies stayed, holding the space for good."""
    import shutil

    cache = tmp_path / "cache"
    lib = tmp_path / "lib.so"
    lib.write_bytes(b"x" * 1000)

    def half_copy(src, dst):
        with open(dst, "wb") as f:
            f.write(b"x" * 500)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(shutil, "copyfile", half_copy)
    derivatives._to_cache(cache, "abc", str(lib))  # warns, does not raise
    assert list(cache.iterdir()) == []


def test_no_compile_cache_when_it_is_off(tmp_path, monkeypatch):
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", "off")
    assert derivatives.compile_cache() is None
    monkeypatch.delenv("ECPLAN_COMPILE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert derivatives.compile_cache() == tmp_path / "ecplan" / "compiled"
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", "off")
    monkeypatch.setattr(derivatives, "_compiled", {})
    x = ca.SX.sym("x")
    assert derivatives.compiled(ca.Function("f_nocache", [x], [ca.cos(x)]))[0].class_name() == (
        "External"
    )
    assert not (tmp_path / "ecplan").exists()


def test_a_function_being_compiled_elsewhere_is_waited_for_and_loaded(tmp_path, monkeypatch):
    """While another process holds a cache entry's lock (here: this test, through a lock file
    of its own, which conflicts like another process's), ``compiled`` waits, and then loads
    what the other one put into the cache instead of compiling it (no compiler here)."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(cache))
    monkeypatch.setattr(derivatives, "_compiled", {})
    x = ca.SX.sym("x", 2)
    f = ca.Function("f_locked", [x], [ca.tanh(x[0]) + x[1] ** 3])
    _, key = derivatives.cache_key(f)
    cache.mkdir()
    fd = os.open(cache / f".{key}.lock", os.O_CREAT | os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)  # "another process" is compiling f
    monkeypatch.setenv("CC", "no-such-compiler-ecplan")
    got: list[ca.Function] = []
    waiting = threading.Thread(target=lambda: got.extend(derivatives.compiled(f)))
    waiting.start()
    waiting.join(timeout=1.0)
    assert waiting.is_alive() and not got  # it waits for the lock
    # the other process finishes: its library lands in the cache, then the lock is released
    monkeypatch.delenv("CC")
    other = tmp_path / "other"
    other.mkdir()
    src = other / "f.c"
    gen = ca.CodeGenerator("f.c", {"with_header": False})
    gen.add(f)
    src.write_text(gen.dump())
    lib = other / "f.so"
    compiler = c_compiler()
    assert compiler is not None
    cmd = [compiler, *derivatives.COMPILE_FLAGS, str(src), "-o", str(lib), "-lm"]
    subprocess.run(cmd, check=True)
    os.replace(lib, cache / f"{key}.so")
    os.close(fd)
    waiting.join(timeout=30)
    assert not waiting.is_alive()
    assert got[0].class_name() == "External"  # loaded: without a compiler it would be SX
    assert float(got[0]([0.3, 0.5])) == float(f([0.3, 0.5]))


def test_precompile_adds_the_grids_a_solve_leaves_out_to_the_cache(tmp_path, monkeypatch):
    """A coarse grid whose compile would not fit beside its stages keeps tcc's build (as
    A.2's: COMPILE_FIRST_MAX, lowered here so that a small scenario has one), so a solve
    leaves only the fine grid's libraries in the cache; ``precompile`` adds the coarse
    grid's, which a later process then loads, and a solve after it compiles nothing new."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(cache))
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 1)  # gcc for every grid
    monkeypatch.setattr(solve, "COMPILE_FIRST_MAX", 1)
    assert solve.work_ahead_enabled()  # the test machine has two cores
    sc = load_scenario("capsule_slide_small", {"solver": {"refine_from_N": 20}})
    assert Planner(sc).solve().report.success
    after_solve = {p.name for p in cache.glob("*.so")}
    assert len(after_solve) == 3  # the fine grid's Jacobian, Hessian and rows
    grids = solve.precompile(sc)
    assert [g["N"] for g in grids] == [20, sc.horizon.N]  # the coarsest first
    after = {p.name for p in cache.glob("*.so")}
    assert after_solve < after and len(after) == 6
    monkeypatch.setattr(derivatives, "_compiled", {})  # as in a fresh process
    coarse = Planner(sc).coarse_planner()
    assert coarse is not None and coarse.defer_compile() == 0  # all there: nothing deferred
    assert Planner(sc).solve().report.success
    assert {p.name for p in cache.glob("*.so")} == after


def test_precompile_takes_a_penalty_scenarios_grids_too(tmp_path, monkeypatch):
    """``ecplan compile disk_two_fingers`` raised AttributeError: precompile asked the penalty
    transcription for the guess's gaps, which only contact screening (time-stepping) uses."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("ECPLAN_COMPILE_CACHE", str(cache))
    monkeypatch.setattr(derivatives, "_compiled", {})
    monkeypatch.setattr(derivatives, "COMPILE_MIN_WORK", 1)  # gcc for every grid
    sc = load_scenario("disk_push_small", {"solver.refine_from_N": [10]})
    grids = solve.precompile(sc)
    assert [(g["N"], sorted(g["screened"])) for g in grids] == [(10, []), (20, [])]
    assert len(list(cache.glob("*.so"))) == 6


def test_stale_compile_scratch_directories_are_swept(tmp_path, monkeypatch):
    """A pool process killed while it compiled left its scratch directory for good."""
    import tempfile
    import time

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    old, young, other = tmp_path / "ecplan-cc-old", tmp_path / "ecplan-qcc-young", tmp_path / "x"
    for d in (old, young, other):
        d.mkdir()
        (d / "f.c").write_text("")
    now = time.time()
    os.utime(old, (now - 7 * 3600, now - 7 * 3600))
    os.utime(other, (now - 7 * 3600, now - 7 * 3600))
    assert derivatives.sweep_scratch(now=now) == 1
    assert not old.exists() and young.exists() and other.exists()

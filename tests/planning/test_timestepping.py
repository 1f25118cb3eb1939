"""Time-stepping model (paper eqs. 8-9): the (9c) square root with the H metric, the σ
schedule, the NLP structure, a solved sliding capsule against its closed-form stopping
distance, and the independent checks catching broken physics."""

import copy

import casadi as ca
import numpy as np
import pytest

from worker.planning import solve_scenario
from worker.planning.checks import check_result
from worker.planning.library import load_scenario, scenario_dict
from worker.planning.scenario import (
    ENGINE_COST_TERMS,
    Relaxation,
    ScenarioError,
    merge_overrides,
    parse_scenario,
)
from worker.planning.system import System
from worker.planning.timestepping import (
    CV,
    TimeSteppingTranscription,
    smooth_magnitude,
    smooth_magnitude_np,
)

EPS = 1e-4


def _metric(t: np.ndarray) -> np.ndarray:
    """H of footnote 4 for the planar basis t_1 = t, t_2 = -t: H_lm = t_l . t_m."""
    basis = np.array([t, -t])
    return basis @ basis.T


def test_eq9c_uses_the_h_metric_not_e_transpose():
    t = np.array([0.6, 0.8])
    H = _metric(t)
    np.testing.assert_allclose(H, [[1, -1], [-1, 1]])
    rng = np.random.default_rng(3)
    for _ in range(50):
        lam = rng.uniform(0, 2, 2)
        assert np.sqrt(lam @ H @ lam) == pytest.approx(abs(lam[0] - lam[1]), abs=1e-12)
    # a sticking contact with both directions loaded: the H form sees the net impulse only
    lam = np.array([1.0, 0.8])
    assert np.sqrt(lam @ H @ lam) == pytest.approx(0.2)
    assert lam.sum() == pytest.approx(1.8)  # E^T λ_T, what footnote 4 rules out


def test_smooth_magnitude_is_exact_beyond_eps_and_differentiable_at_zero():
    f = ca.SX.sym("f")
    m = smooth_magnitude(f, EPS)
    fun = ca.Function("m", [f], [m, ca.gradient(m, f), ca.hessian(m, f)[0]])
    for x in (EPS, 2 * EPS, 0.3, -0.3, -EPS):
        assert float(fun(x)[0]) == pytest.approx(abs(x), rel=1e-14)
    val, grad, hess = (float(v) for v in fun(0.0))
    assert val == 0.0 and grad == 0.0 and np.isfinite(hess)
    xs = np.linspace(-2 * EPS, 2 * EPS, 4001)
    vals = np.array([float(fun(x)[0]) for x in xs])
    assert np.all(vals <= np.abs(xs) + 1e-18)  # never looser than the exact cone
    assert np.max(np.abs(xs) - vals) <= 0.106 * EPS  # falls short by at most 27/256 ε
    np.testing.assert_allclose(vals, smooth_magnitude_np(xs, EPS), atol=1e-18)
    # C2 at the joins ±ε: the second derivative is continuous
    for x in (EPS, -EPS):
        h_in, h_out = float(fun(x * (1 - 1e-9))[2]), float(fun(x * (1 + 1e-9))[2])
        assert abs(h_in - h_out) < 1e-3 / EPS


def test_relaxation_schedule():
    assert Relaxation().sigmas() == pytest.approx([1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8])
    assert Relaxation(sigma_start=1, sigma_end=1e-3, factor=0.5).sigmas()[-1] == 1e-3
    assert Relaxation(schedule=[1e-1, 1e-4, 1e-9]).sigmas() == [1e-1, 1e-4, 1e-9]
    with pytest.raises(ValueError):
        Relaxation(schedule=[1e-4, 1e-2])


def test_capsule_gripper_stage_sizes():
    """Per stage: q, v in R^{4+3}; λ_N, γ one per contact point (two per capsule-edge pair:
    the end caps; one for the step's corner P4 against the capsule's side), λ_T two per
    contact point (d = 2)."""
    sc = load_scenario("capsule_gripper", {"horizon.N": 4})
    tr = TimeSteppingTranscription(System.of(sc))
    tr.build()
    assert tr.system.nx == 2 * (4 + 3)
    names = [c.name for c in tr.system.contacts]
    assert names[:2] == ["G.0-O", "G.1-O"]
    assert "O.0-P2P3" in names and "O.1-P3P4" in names
    assert "O-P4" in names
    assert tr.nc == 2 + 2 * 6 + 1
    assert tr.layout.nw == 14 + CV * tr.nc
    assert tr.n == 14 + 4 * tr.layout.nw
    groups = {g.name: g.rows.size for g in tr.groups}
    assert groups["kinematics"] == 4 * 7 and groups["dynamics"] == 4 * 3
    assert groups["complementarity_tangential"] == 4 * 2 * tr.nc
    assert groups["hand_acceleration"] == 4 * 4


def test_untyped_json_still_parses_and_unknown_types_name_their_path():
    d = scenario_dict("capsule_slide_small")
    d["contact_model"]["type"] = "magic"
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d)
    assert any(e["path"] == "contact_model.type" for e in exc.value.errors)
    d = scenario_dict("disk_two_fingers")
    for part in (*d["objects"], *d["manipulators"], d["contact_model"]):
        part.pop("type")
    sc = parse_scenario(d)
    assert sc.objects[0].type == "disk" and sc.contact_model.type == "penalty"
    d = scenario_dict("capsule_slide_small")
    d["contact_model"] = {"type": "penalty", "f_N0": 0.1, "f_hat": 2, "g_hat": -0.01}
    d["contact_model"].update(c1=1, c2=0, c3=0)
    with pytest.raises(ScenarioError, match="penalty model supports disk objects only"):
        parse_scenario(d)


@pytest.fixture(scope="module")
def slide():
    return solve_scenario(load_scenario("capsule_slide_small"))


def test_sliding_capsule_stops_at_the_friction_limited_distance(slide):
    """v0 = 0.5 m/s, μ = 0.3: continuous stopping distance v0² / (2 μ g); backward Euler
    (8a)-(8b) removes μ g h per step and so stops v0 h / 2 + O(h²) short of it."""
    assert slide.report.success and slide.checks.passed
    sc = slide.scenario
    v0, mu, g, h = 0.5, 0.3, 9.81, sc.horizon.h
    q = np.asarray(slide.body("O").q)
    v = [v0]
    while v[-1] > 0:
        v.append(max(v[-1] - mu * g * h, 0.0))
    discrete = h * sum(v[1:])
    continuous = v0**2 / (2 * mu * g)
    assert q[-1, 0] - q[0, 0] == pytest.approx(discrete, abs=1e-6)
    assert q[-1, 0] - q[0, 0] == pytest.approx(continuous, abs=v0 * h)
    np.testing.assert_allclose(q[:, 1], 0.03, atol=1e-7)  # stays on the floor, flat
    np.testing.assert_allclose(q[:, 2], np.pi / 2, atol=1e-6)
    # while sliding the friction impulse is on the cone, opposing the motion (along -x)
    total_n = sum(np.asarray(c.normal) for c in slide.trajectory.contacts)
    total_t = sum(np.asarray(c.tangential) for c in slide.trajectory.contacts)
    sliding = np.asarray(slide.body("O").v)[1:, 0] > 1e-3
    # (at σ = 1e-8 the slowest step, γ ~ 0.003 L/h, can sit σ / γ below the cone)
    np.testing.assert_allclose(total_t[sliding], mu * total_n[sliding], rtol=1e-4)
    np.testing.assert_allclose(total_n, 0.3 * g * h, rtol=1e-6)


def test_the_default_cone_is_polyhedral_and_slides_with_contacts_that_carry_nothing():
    """Without friction_cone a time-stepping scenario takes (9c)'s polyhedral form (the
    bundled capsule scenarios set 'metric'). With the default contacts (the floor's far
    ends too, carrying nothing) the slide stops at backward Euler's distance, every check
    passing (the metric form took ~3 times the iterations here)."""
    d = scenario_dict("capsule_slide_small")
    del d["contact_model"]["friction_cone"]
    d["contacts"].pop("pairs")
    sc = parse_scenario(d)
    assert sc.contact_model.friction_cone == "polyhedral"
    assert {"O-floor.a", "O-floor.b"} <= set(sc.contact_names())
    assert load_scenario("capsule_slide_small").contact_model.friction_cone == "metric"
    assert load_scenario("capsule_gripper").contact_model.friction_cone == "metric"
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed, res.report.status
    v0, mu, g, h = 0.5, 0.3, 9.81, sc.horizon.h
    v = [v0]
    while v[-1] > 0:
        v.append(max(v[-1] - mu * g * h, 0.0))
    q = np.asarray(res.body("O").q)
    assert q[-1, 0] - q[0, 0] == pytest.approx(h * sum(v[1:]), abs=1e-6)
    np.testing.assert_allclose(q[:, 1], 0.03, atol=1e-7)


def test_sliding_report_lists_sigma_stages_and_residual(slide):
    r = slide.report
    sig = [s.params["sigma"] for s in r.stages]
    assert sig == sorted(sig, reverse=True) and sig[-1] <= 1e-8
    assert all(s.status == "Solve_Succeeded" for s in r.stages)
    assert r.complementarity_residual is not None and r.complementarity_residual <= 1e-6
    assert all(c.quantity == "impulse" for c in slide.trajectory.contacts)


def _failed(result, traj) -> set[str]:
    return {i.name for i in check_result(result.scenario, traj).items if not i.passed}


def test_checks_catch_broken_time_stepping_physics(slide):
    traj = slide.trajectory
    # a normal impulse at a gap: (9a) and (8b) fail
    bad = copy.deepcopy(traj)
    bad.bodies[0].q[-1][1] += 0.005
    bad.bodies[0].v[-1][1] += 0.005 / slide.scenario.horizon.h
    assert {"complementarity_normal_eq9a"} <= _failed(slide, bad)
    # friction beyond the cone
    bad = copy.deepcopy(traj)
    bad.contacts[0].tangential_pm[3][0] *= 1.5
    assert {"friction_cone_eq9c", "dynamics_residual_eq8b"} <= _failed(slide, bad)
    # friction impulse along the motion while sliding: (9b) fails
    bad = copy.deepcopy(traj)
    lp, lm = bad.contacts[0].tangential_pm[2]
    bad.contacts[0].tangential_pm[2] = [lm, lp]
    assert "complementarity_tangential_eq9b" in _failed(slide, bad)
    # sinking into the floor
    bad = copy.deepcopy(traj)
    for k in range(1, len(bad.bodies[0].q)):
        bad.bodies[0].q[k][1] -= 0.001
    assert "penetration" in _failed(slide, bad)


def test_checks_catch_a_body_passing_through_between_knots(slide):
    """Half a turn per step: the capsule lies flat at both knots (it is symmetric) and stands
    upright half-way, its axis through the floor (under (8a) q moves linearly in a step)."""
    bad = copy.deepcopy(slide.trajectory)
    for k in range(20, len(bad.bodies[0].q)):
        bad.bodies[0].q[k][2] += np.pi
    items = {i.name: i for i in check_result(slide.scenario, bad).items}
    assert items["penetration"].passed  # the knots are fine
    swept = items["penetration_between_knots"]
    assert not swept.passed
    # the signed distance of crossing bodies saturates at −r (axis through the segment)
    assert swept.value == pytest.approx(slide.scenario.objects[0].radius, abs=1e-12)
    assert "O-floor at" in swept.where and "(step 19," in swept.where
    assert {i.name: i for i in slide.checks.items}["penetration_between_knots"].passed


def test_midstep_gap_rows_are_the_gaps_at_the_interpolated_poses():
    """contact_model.midstep_penetration adds g_N((q_k + q_{k+1}) / 2) / L per contact and
    step (group gap_midstep, bounded below by −tolerance / L), checked against the numpy
    reference geometry at a random point."""
    from worker.planning import reference as ref

    sc = load_scenario(
        "capsule_gripper", {"horizon.N": 3, "contact_model.midstep_penetration": 0.002}
    )
    tr = TimeSteppingTranscription(System.of(sc))
    nlp = tr.build()
    grp = next(g for g in tr.groups if g.name == "gap_midstep")
    assert grp.rows.size == 3 * tr.nc
    np.testing.assert_allclose(grp.lb, -0.002 / tr.system.scaling.length)
    rng = np.random.default_rng(3)
    v = tr.initial_guess(tr.stage_params()[0][1]) + 0.05 * rng.standard_normal(tr.n)
    p = tr.stage_params()[0][1]
    g = np.asarray(ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])(v, p)).ravel()
    X, _ = tr.layout.split(v)
    X = np.asarray(X) * tr.x_scale[:, None]
    obj, grip = tr.system.body("O"), tr.system.body("G")
    qo = X[obj.q_offset : obj.q_offset + 3].T
    qg = X[grip.q_offset : grip.q_offset + 4].T
    mo, mg = 0.5 * (qo[:-1] + qo[1:]), 0.5 * (qg[:-1] + qg[1:])
    o = sc.objects[0]
    L = tr.system.scaling.length
    rows = g[grp.rows].reshape(3, tr.nc)
    for i, cb in enumerate(tr.system.contacts):
        if cb.kind == "finger":
            tip = ref.gripper_fingertip(mg, cb.tip)
            want = ref.capsule_point(mo[:, :2], mo[:, 2], o.half_length, o.radius, tip)[0]
        elif cb.vertex is not None:
            p = np.broadcast_to(np.asarray(cb.vertex), mo[:, :2].shape)
            want = ref.capsule_point(mo[:, :2], mo[:, 2], o.half_length, o.radius, p)[0]
        else:
            want = ref.capsule_cap_segment(  # the model's edge ends are rounded
                mo[:, :2],
                mo[:, 2],
                o.half_length,
                o.radius,
                cb.cap,
                *cb.edge,
                ref.SEGMENT_SMOOTHING,
            )[0]
        np.testing.assert_allclose(rows[:, i], want / L, atol=1e-6, err_msg=cb.name)


def test_penalty_schedule_and_validation():
    assert Relaxation(kind="penalty").rhos() == pytest.approx([1.0, 10.0, 100.0, 1000.0])
    assert Relaxation(kind="penalty", rho_start=5, rho_end=5).rhos() == [5]
    with pytest.raises(ValueError, match="rho_end"):
        Relaxation(rho_start=10, rho_end=1)


def test_polish_fixes_the_smaller_factor_of_every_pair(slide):
    """The polishing stage's bounds: per complementary pair the smaller factor's upper
    bound is 0, except where the equalities already imply the product is 0."""
    sc = slide.scenario
    tr = TimeSteppingTranscription(System.of(sc))
    tr.build()
    rng = np.random.default_rng(1)
    v = np.clip(rng.uniform(0, 2, tr.n), tr.lbx, tr.ubx)
    lb, ub = tr.stage_bounds("polish", np.array([1.0]), v)
    assert np.array_equal(lb, tr.lbx)
    _, C = tr.layout.split(v)
    _, U = tr.layout.split(ub)
    sl = tr.sl
    fixed = {k: U[sl[k]] == 0 for k in sl}
    apart = C[sl["lam_N"]] <= C[sl["s_N"]]
    np.testing.assert_array_equal(fixed["lam_N"], apart)
    np.testing.assert_array_equal(fixed["s_N"], ~apart)
    # apart: friction impulses fixed, γ and s_F left to (9b)-(9c)
    assert np.all(fixed["lam_Tp"][apart] & fixed["lam_Tm"][apart])
    assert not np.any(fixed["gamma"][apart] | fixed["s_F"][apart])
    # in contact, exactly one of γ (sticking) and s_F (sliding) is fixed
    np.testing.assert_array_equal(fixed["gamma"] ^ fixed["s_F"], ~apart)
    # sticking: the slip slacks are left to (9b) and their bounds; never both fixed
    stick = fixed["gamma"]
    assert not np.any((fixed["s_Tp"] | fixed["s_Tm"])[stick])
    assert not np.any(fixed["s_Tp"] & fixed["s_Tm"])
    # sliding: each direction fixes exactly one factor
    slide_ = fixed["s_F"]
    np.testing.assert_array_equal((fixed["lam_Tp"] ^ fixed["s_Tp"])[slide_], True)
    assert tr.stage_bounds("sigma=1e-02", np.array([1e-2]), v)[1] is tr.ubx
    assert tr.reported_params("polish", np.array([1.0])) == {"sigma": 0.0}


def test_polish_always_ends_with_exact_complementarity():
    res = solve_scenario(
        load_scenario("capsule_slide_small", {"solver.relaxation.polish": "always"})
    )
    last = res.report.stages[-1]
    assert last.name == "polish" and last.success and last.params == {"sigma": 0.0}
    assert res.report.success and res.checks.passed
    assert res.report.complementarity_residual <= 1e-12


def test_the_polish_starts_with_the_products_multipliers_at_zero():
    """Only the polish, and only the relaxed products' rows: those rows are inactive there
    (every product is 0 by the bounds), the other rows keep their multipliers."""
    from worker.planning.timestepping import POLISH

    tr = TimeSteppingTranscription(System.of(load_scenario("capsule_slide_small")))
    tr.build()
    m = tr.lbg.size
    lam = np.random.default_rng(0).uniform(1.0, 2.0, m)
    products = np.concatenate([g.rows for g in tr.groups if g.name.startswith("complementarity")])
    assert products.size == 4 * tr.nc * tr.N  # normal, two tangential, cone per contact
    out = tr.stage_multipliers(POLISH, lam)
    assert np.all(out[products] == 0.0)
    others = np.setdiff1d(np.arange(m), products)
    assert np.array_equal(out[others], lam[others]) and np.all(lam > 0)  # lam untouched
    assert tr.stage_multipliers("sigma=1e-08", lam) is lam


def test_a_failed_sigma_stage_is_approached_through_a_midpoint_before_any_polish(slide):
    """polish = on_failure: not run while every σ converges. σ = 1e-20 straight after 1e-8
    does not solve in 60 iterations; from σ = 1e-14, the geometric midpoint, it does (it had
    handed over to the polish; test_stage_max_iter_caps_the_warm_up_stages_only still
    does)."""
    assert [s.name for s in slide.report.stages][-1] == "sigma=1e-08"
    sched = [1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-20]
    sc = load_scenario(
        "capsule_slide_small",
        {
            "solver.relaxation": {"schedule": sched},
            "solver.max_iter": 60,
        },
    )
    res = solve_scenario(sc)
    names = [(s.name, s.success) for s in res.report.stages]
    assert all(ok for _, ok in names[:7]), names
    assert names[7:] == [("sigma=1e-20", False), ("sigma=1.00e-14", True), ("sigma=1e-20", True)]
    assert res.report.success and res.checks.passed
    assert res.report.complementarity_residual <= 1e-12


def test_friction_common_part_stays_bounded(slide):
    """With the H metric only λ_T+ − λ_T− enters (8b) and (9c): where a contact sticks both
    could grow together up to the impulse limit (100 m g h). The regularisation gives that
    direction curvature; the common part stays a small fraction of m g h."""
    assert "friction_split_regularisation" in slide.report.cost_terms
    impulse = 0.3 * 9.81 * slide.scenario.horizon.h
    for c in slide.trajectory.contacts:
        pm = np.asarray(c.tangential_pm)
        assert np.min(pm, axis=1).max() <= 0.05 * impulse


def test_resample_onto_a_finer_grid_keeps_kinematics_and_mean_forces(slide):
    """Grid refinement for the time-stepping model: (8a) holds exactly at the resampled
    point; the fine steps' impulses are fitted to the fine velocity changes (8b) from the
    coarse steps' impulses, so their total stays close to the coarse total."""
    fine_sc = load_scenario("capsule_slide_small", {"horizon.N": 80})
    tr = TimeSteppingTranscription(System.of(fine_sc))
    tr.build()
    v = tr.resample(slide.trajectory, tr.stage_params()[-1][1])
    g = np.array(ca.Function("g", [tr.V, tr.P], [tr.g])(v, [1e-8])).ravel()
    rows = next(grp.rows for grp in tr.groups if grp.name == "kinematics")
    assert np.abs(g[rows]).max() <= 1e-9  # scaled by L: rounding only
    _, C = tr.layout.split(v)
    coarse_total = sum(np.sum(c.normal) for c in slide.trajectory.contacts)
    fine_total = np.sum(C[tr.sl["lam_N"]]) * tr.impulse
    assert fine_total == pytest.approx(coarse_total, rel=2e-2)
    C_lam = C[: 3 * tr.nc]
    assert C_lam.min() >= 0.0  # impulses stay non-negative
    res = solve_scenario(
        load_scenario("capsule_slide_small", {"horizon.N": 80, "solver.refine_from_N": 40})
    )
    assert res.report.success and res.checks.passed
    assert res.report.stages[0].name.startswith("coarse_N40/")


def test_resampled_plan_fixes_its_clear_pairs_only_when_asked(slide):
    """relaxation.fix_resampled_ratio: the fine grid's first stage starts with the resampled
    plan's clear pairs fixed, by that ratio; unset, every pair stays relaxed, and a guess is
    never fixed."""
    over = {"horizon.N": 80, "solver.refine_from_N": 40}
    sc = load_scenario("capsule_slide_small", {**over, "solver.relaxation.fix_resampled_ratio": 3})
    tr = TimeSteppingTranscription(System.of(sc))
    tr.build()
    v = tr.resample(slide.trajectory, tr.stage_params()[-1][1])
    lo = np.array([1e-8])
    lb, ub = tr.stage_bounds("sigma=1e-08", lo, v, solved=False, resampled=True)
    assert np.array_equal(lb, tr.lbx) and np.array_equal(ub, tr.polish_bounds(v, 3.0)[1])
    assert np.sum(ub < tr.ubx) > 0
    assert tr.stage_bounds("sigma=1e-08", lo, v, solved=False)[1] is tr.ubx  # a guess
    plain = TimeSteppingTranscription(System.of(load_scenario("capsule_slide_small", over)))
    plain.build()
    assert plain.stage_bounds("sigma=1e-08", lo, v, False, True)[1] is plain.ubx


def test_a_failed_fixed_fine_stage_runs_again_relaxed(monkeypatch):
    """If the fine grid's first stage fails with the resampled modes fixed, it runs once
    more from the same resampled start with every pair relaxed, and the homotopy goes on
    from there. Forced here: every contact variable fixed at 0 (no impulse can hold the
    capsule up, so that stage is infeasible)."""
    sc = load_scenario(
        "capsule_slide_small",
        {"horizon.N": 80, "solver.refine_from_N": 40, "solver.relaxation.fix_resampled_ratio": 3},
    )
    starts: list[np.ndarray] = []
    orig = TimeSteppingTranscription.stage_bounds

    def stage_bounds(self, name, params, v, solved=True, resampled=False):
        lb, ub = orig(self, name, params, v, solved, resampled)
        if self.N == 80:
            starts.append(np.array(v, copy=True))
        if resampled:
            _, C = self.layout.split(ub)
            C[:] = 0.0
            ub = np.maximum(self.layout.join(self.layout.split(ub)[0], C), lb)
        return lb, ub

    monkeypatch.setattr(TimeSteppingTranscription, "stage_bounds", stage_bounds)
    res = solve_scenario(sc)
    fine = [s for s in res.report.stages if not s.name.startswith("coarse")]
    assert not fine[0].success
    assert fine[1].name == f"{fine[0].name}/relaxed" and fine[1].params == fine[0].params
    # the fixed stage's start and the relaxed one's (a rescue stage may follow, by the path)
    assert len(starts) >= 2 and np.array_equal(starts[0], starts[1])
    assert res.report.success and res.checks.passed


def test_refinement_through_a_list_of_grids():
    """refine_from_N = [20, 40] on N = 80: every stage on 20, the last refine_stages on 40,
    then on 80; grids must increase."""
    sc = load_scenario("capsule_slide_small", {"horizon.N": 80, "solver.refine_from_N": [20, 40]})
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed
    names = [s.name for s in res.report.stages]
    assert names[0].startswith("coarse_N40/coarse_N20/"), names
    assert any(n.startswith("coarse_N40/") and "N20" not in n for n in names), names
    assert not names[-1].startswith("coarse"), names
    with pytest.raises(ScenarioError) as exc:
        load_scenario("capsule_slide_small", {"solver.refine_from_N": [40, 20]})
    assert any("strictly increasing" in e["message"] for e in exc.value.errors)


def test_penalty_relaxation_solves_the_slide_exactly():
    """The penalty homotopy (rho * sum of products in the cost, no product constraints)
    reaches the same friction-limited stop as the Scholtes relaxation."""
    sc = load_scenario(
        "capsule_slide_small",
        {"solver.relaxation": {"kind": "penalty", "rho_start": 1.0, "rho_end": 100.0}},
    )
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed, res.report.status
    assert [s.params for s in res.report.stages] == [{"rho": 1.0}, {"rho": 10.0}, {"rho": 100.0}]
    assert not any(g.name.startswith("complementarity") for g in res.report.constraint_groups)
    assert res.report.complementarity_residual <= 1e-6
    assert "complementarity_penalty" in res.report.cost_terms
    # every term the engine adds itself is one a scenario's cost may not be named after
    assert set(res.report.cost_terms) - {c.name for c in sc.cost} <= set(ENGINE_COST_TERMS)
    q = np.asarray(res.body("O").q)
    v0, mu, g, h = 0.5, 0.3, 9.81, sc.horizon.h
    v = [v0]
    while v[-1] > 0:
        v.append(max(v[-1] - mu * g * h, 0.0))
    assert q[-1, 0] - q[0, 0] == pytest.approx(h * sum(v[1:]), abs=1e-5)


def test_stage_max_iter_caps_the_warm_up_stages_only():
    """A σ stage that runs into solver.stage_max_iter has failed and hands over to the
    polish from the latest stage that succeeded (on this scenario σ = 1e-2 and 1e-3 take
    about 10 iterations each, σ = 1e-4 about 17)."""
    res = solve_scenario(load_scenario("capsule_slide_small", {"solver.stage_max_iter": 12}))
    names = [(s.name, s.iterations, s.status) for s in res.report.stages]
    assert [n[2] for n in names[:2]] == ["Solve_Succeeded"] * 2, names
    assert names[2] == ("sigma=1e-04", 12, "Maximum_Iterations_Exceeded"), names
    assert names[3][0] == "polish" and len(names) == 4, names
    assert names[3][1] > 12  # the final stage is not capped
    # polishing from σ = 1e-3 does not converge here: reported as such, not as success
    assert res.report.success == (names[3][2] == "Solve_Succeeded")


def test_a_fixed_mode_fine_stage_stopped_by_stage_max_iter_is_not_run_again_relaxed():
    """The fine grid's first stage, its modes fixed from the resampled plan, stopped by the
    user's stage_max_iter: no `/relaxed` rerun (it would spend more of what the user capped),
    the relaxation goes on with the next σ."""
    over = {
        "solver.refine_from_N": 20,
        "solver.refine_stages": 2,
        "solver.relaxation.fix_resampled_ratio": 2,
        "solver.stage_max_iter": 3,
        "solver.relaxation.polish": "never",
    }
    res = solve_scenario(load_scenario("capsule_slide_small", over))
    names = [(s.name, s.status) for s in res.report.stages]
    assert not any(n.endswith("/relaxed") for n, _ in names), names
    assert names[-2:] == [
        ("sigma=1e-07", "Maximum_Iterations_Exceeded"),
        ("sigma=1e-08", "Solve_Succeeded"),  # the final stage: not capped
    ], names


def test_friction_work_is_the_energy_that_sliding_friction_takes():
    """The friction_work term, Σ μ λ_N γ, on the free slide (no hands: the motion is fixed by
    the physics): in physical units it is the work of the friction impulses, μ m g times the
    discrete stopping distance, which equals the kinetic energy lost up to O(h)."""
    sc = load_scenario(
        "capsule_slide_small",
        {"cost": [{"kind": "friction_work", "name": "friction_work", "weight": 2.0}]},
    )
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed
    work = sum(c.mu * np.dot(c.normal, c.gamma) for c in res.trajectory.contacts)  # N s m/s
    q = np.asarray(res.body("O").q)
    m, mu, g, v0 = sc.objects[0].mass, 0.3, 9.81, 0.5
    assert work == pytest.approx(mu * m * g * (q[-1, 0] - q[0, 0]), rel=1e-4)
    assert work == pytest.approx(0.5 * m * v0**2, rel=0.15)  # backward Euler: O(h) short
    # the reported term is the same sum in scaled units (impulses m g h, γ L / h), times w h
    scaling = System.of(sc).scaling
    h = sc.horizon.h
    scaled = work / (scaling.force * h * scaling.length / h)
    assert res.report.cost_terms["friction_work"] == pytest.approx(2.0 * h * scaled, rel=1e-6)


def test_friction_work_needs_the_time_stepping_model():
    d = scenario_dict("disk_push_small")
    d["cost"] = [*d["cost"], {"kind": "friction_work", "name": "slip", "weight": 1.0}]
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d)
    assert any(
        e["path"].startswith(f"cost[{len(d['cost']) - 1}]") and "time_stepping" in e["message"]
        for e in exc.value.errors
    ), exc.value.errors


RESTING = {
    "objects.0.velocity": {"vx": 0.0, "vy": 0.0, "omega": 0.0},
    "task.terminal": {"x": 0.0, "y": 0.03, "theta": 1.570796326795, "zero_velocity": True},
}


def test_gaps_the_terminal_conditions_fix_at_zero_keep_no_bound():
    """A terminal pose on the floor with zero velocity fixes g_N at x_N and, by (8a), at
    x_{N-1}: s_N = 0 there is a constant, and its bound s_N >= 0 (which would leave the
    interior point method no interior) is left out; nowhere else."""
    sc = load_scenario("capsule_slide_small", {**RESTING, "horizon.N": 6})
    tr = TimeSteppingTranscription(System.of(sc))
    tr.build()
    assert sorted(tr.pinned_gaps(*(tr.layout.split(b)[0] for b in (tr.lbx, tr.ubx)))) == [
        (0, 5),
        (0, 6),
        (1, 5),
        (1, 6),
    ]
    _, Clo = tr.layout.split(tr.lbx)
    sN = Clo[tr.sl["s_N"]]
    assert np.all(np.isneginf(sN[:, 4:])) and np.all(sN[:, :4] == 0.0)
    assert np.all(np.delete(Clo, np.arange(tr.sl["s_N"].start, tr.sl["s_N"].stop), 0) == 0)
    # lifted 1 cm: the gap is fixed but not at the bound; without zero velocity only x_N
    for over, pinned in (
        ({"task.terminal.y": 0.04}, []),
        ({"task.terminal.zero_velocity": False}, [(0, 6), (1, 6)]),
    ):
        sc = load_scenario("capsule_slide_small", {**RESTING, "horizon.N": 6, **over})
        tr = TimeSteppingTranscription(System.of(sc))
        tr.build()
        lo, hi = (tr.layout.split(b)[0] for b in (tr.lbx, tr.ubx))
        assert sorted(tr.pinned_gaps(lo, hi)) == pinned


def test_a_capsule_resting_at_its_terminal_pose_solves_every_sigma_stage():
    """With the bound at the fixed gaps IPOPT failed the second σ stage (Error in step
    computation: the barrier drove the bound's multiplier without limit)."""
    result = solve_scenario(load_scenario("capsule_slide_small", RESTING))
    stages = result.report.stages
    assert [s.name for s in stages] == [f"sigma=1e-0{k}" for k in range(2, 9)]
    assert all(s.status == "Solve_Succeeded" for s in stages)
    assert result.checks.passed


def test_linear_cone_rows_are_linear_and_admit_the_same_net_impulses():
    """contact_model.friction_cone 'linear': s_F = μ λ_N − (λ_T+ + λ_T−) (footnote 4's
    common form), no curvature in the Lagrangian's Hessian; for the net impulse the cone is
    the same: one direction each reaches |λ_T+ − λ_T−| = μ λ_N."""

    def cone_rows(form: str):
        sc = load_scenario(
            "capsule_slide_small", {"horizon.N": 3, "contact_model.friction_cone": form}
        )
        tr = TimeSteppingTranscription(System.of(sc))
        tr.build()
        xk, xk1 = ca.SX.sym("x", tr.system.nx), ca.SX.sym("y", tr.system.nx)
        c, p = ca.SX.sym("c", CV * tr.nc), ca.SX.sym("p", 2)
        off = sum(tr._stage_sizes[:4])  # kinematics, dynamics, gap, slip
        cone = tr.stage_function()(xk, xk1, c, p)[off : off + tr.nc]
        hess = ca.hessian(ca.sum1(cone), c)[0]
        return tr, c, ca.Function("cone", [c], [cone]), ca.Function("cone_hessian", [c], [hess])

    tr, c, row, hess = cone_rows("linear")
    _, _, _, hess_metric = cone_rows("metric")
    sl, at = tr.sl, np.full(CV * tr.nc, 0.3)
    at[sl["lam_Tm"]] = 0.3 + 0.5 * tr.cm.cone_epsilon  # a net impulse below ε
    assert not np.any(np.array(hess(at)))
    assert np.any(np.array(hess_metric(at)))  # the smoothed square root curves
    mu = tr.system.contacts[0].mu
    vals = np.zeros(CV * tr.nc)
    vals[sl["lam_N"]], vals[sl["lam_Tp"]], vals[sl["lam_Tm"]] = 1.0, mu, 0.0
    assert float(row(vals)[0]) == pytest.approx(0.0, abs=1e-12)  # on the cone, s_F = 0
    vals[sl["lam_Tm"]] = 0.1  # both directions loaded: the linear form charges both
    assert float(row(vals)[0]) == pytest.approx(0.1, rel=1e-9)


def test_polyhedral_cone_rows_keep_the_metric_solutions_with_linear_rows():
    """friction_cone 'polyhedral': |λ_T+ − λ_T−| <= μ λ_N − s_F <= λ_T+ + λ_T− (three rows
    >= 0 per contact, no curvature). Sliding (one direction unloaded) makes it the metric
    equality; sticking with both loaded charges only the net impulse, as (9c) does."""
    sc = load_scenario(
        "capsule_slide_small", {"horizon.N": 3, "contact_model.friction_cone": "polyhedral"}
    )
    tr = TimeSteppingTranscription(System.of(sc))
    tr.build()
    groups = {g.name: g for g in tr.groups}
    assert groups["cone"].rows.size == 3 * 3 * tr.nc
    assert np.all(groups["cone"].lb == 0) and np.all(np.isposinf(groups["cone"].ub))
    xk, xk1 = ca.SX.sym("x", tr.system.nx), ca.SX.sym("y", tr.system.nx)
    c, p = ca.SX.sym("c", CV * tr.nc), ca.SX.sym("p", 2)
    off = sum(tr._stage_sizes[:4])
    cone = tr.stage_function()(xk, xk1, c, p)[off : off + 3 * tr.nc]
    rows = ca.Function("cone", [c], [cone[:3]])
    assert ca.hessian(ca.sum1(cone), c)[0].nnz() == 0
    sl, mu = tr.sl, tr.system.contacts[0].mu

    def at(lam_n, lam_p, lam_m, s_f):
        v = np.zeros(CV * tr.nc)
        v[sl["lam_N"]], v[sl["lam_Tp"]], v[sl["lam_Tm"]], v[sl["s_F"]] = lam_n, lam_p, lam_m, s_f
        return np.array(rows(v)).ravel()

    # sliding on the cone: feasible only with s_F = 0 and |f| = μ λ_N
    np.testing.assert_allclose(at(1.0, mu, 0.0, 0.0), [0.0, 2 * mu, 0.0], atol=1e-12)
    assert at(1.0, mu, 0.0, 0.01).min() < 0  # s_F > 0 with |f| = μ λ_N: infeasible
    assert at(1.0, 1.1 * mu, 0.0, 0.0).min() < 0  # beyond the cone
    # sticking with both directions loaded: net 0.1 inside the cone, slack up to μ − 0.1
    assert at(1.0, 0.2, 0.1, mu - 0.1).min() >= -1e-12
    assert at(1.0, 0.2, 0.1, mu - 0.1 + 1e-3).min() < 0


@pytest.mark.parametrize("form, detail", [("linear", "linear"), ("polyhedral", "exact")])
def test_sliding_capsule_with_a_linear_cone_form_stops_where_the_metric_one_does(
    slide, form, detail
):
    result = solve_scenario(
        load_scenario("capsule_slide_small", {"contact_model.friction_cone": form})
    )
    assert result.report.success and result.checks.passed
    q, q_metric = np.asarray(result.body("O").q), np.asarray(slide.body("O").q)
    np.testing.assert_allclose(q, q_metric, atol=1e-6)
    cone = {i.name: i for i in result.checks.items}["complementarity_cone_eq9c"]
    assert detail in cone.detail


def test_cone_smoothing_homotopy_follows_sigma_down_to_cone_epsilon():
    """contact_model.cone_epsilon_start: (9c)'s ε is a stage parameter, the start at the
    first σ, proportional to σ after it, cone_epsilon from where that is reached (and in
    the polish); the cone rows of the NLP use it; the report lists it per stage."""
    sc = load_scenario(
        "capsule_slide_small",
        {"contact_model.cone_epsilon_start": 0.1, "solver.relaxation.polish": "always"},
    )
    tr = TimeSteppingTranscription(System.of(sc))
    nlp = tr.build()
    stages = tr.stage_params()
    sig = [p[0] for name, p in stages if name != "polish"]
    eps = [p[1] for _, p in stages]
    want = [min(0.1, max(1e-4, 0.1 * s / sig[0])) for s in sig] + [1e-4]
    np.testing.assert_allclose(eps, want, rtol=1e-12)
    assert eps[0] == 0.1 and eps[-2] == eps[-1] == sc.contact_model.cone_epsilon
    # the cone rows at a net friction impulse below both smoothings differ by (9c)'s ψ_ε
    v = tr.initial_guess(stages[0][1])
    _, C = tr.layout.split(v)
    sl = tr.sl
    C[sl["lam_Tp"]], C[sl["lam_Tm"]] = 0.30005, 0.3  # |f| = 5e-5 scaled
    v = tr.layout.join(tr.layout.split(v)[0], C)
    g = ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])
    cone = next(grp for grp in tr.groups if grp.name == "cone").rows
    g_start = np.asarray(g(v, stages[0][1])).ravel()[cone]
    g_end = np.asarray(g(v, stages[-1][1])).ravel()[cone]
    f = 5e-5 * tr.c_scale[sl["lam_Tp"].start] / tr.impulse  # back in the rows' units
    dpsi = smooth_magnitude_np(f, 1e-4) - smooth_magnitude_np(f, 0.1)
    np.testing.assert_allclose(g_end - g_start, dpsi, rtol=1e-6, atol=1e-15)
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed
    assert [s.params.get("cone_epsilon") for s in res.report.stages][0] == 0.1


def test_cone_smoothing_can_fall_slower_than_sigma():
    """contact_model.cone_epsilon_exponent: ε ∝ σ^exponent after the first stage (0.5: a
    factor sqrt(10) a stage where σ falls by 10), from the start down to cone_epsilon, and
    cone_epsilon at the last σ whatever the exponent."""
    for exponent in (0.5, 0.3):
        sc = load_scenario(
            "capsule_slide_small",
            {
                "contact_model.cone_epsilon_start": 0.01,
                "contact_model.cone_epsilon_exponent": exponent,
            },
        )
        tr = TimeSteppingTranscription(System.of(sc))
        tr.build()
        stages = tr.stage_params()
        sig = [p[0] for _, p in stages]
        eps = [p[1] for _, p in stages]
        want = [min(0.01, max(1e-4, 0.01 * (s / sig[0]) ** exponent)) for s in sig]
        np.testing.assert_allclose(eps[:-1], want[:-1], rtol=1e-12)
        assert eps[-1] == sc.contact_model.cone_epsilon == 1e-4
    assert want[-2] > 3e-4 and want[-1] > 1.5e-4  # 0.3 alone would not reach it
    with pytest.raises(ScenarioError):
        load_scenario("capsule_slide_small", {"contact_model.cone_epsilon_exponent": 0})


def test_cone_smoothing_homotopy_validation():
    base = scenario_dict("capsule_slide_small")
    for over, msg in (
        ({"contact_model.cone_epsilon_start": 1e-5}, "is below cone_epsilon"),
        (
            {"contact_model.cone_epsilon_start": 0.1, "contact_model.friction_cone": "linear"},
            "cone_epsilon_start needs contact_model.friction_cone 'metric'",
        ),
        (
            {"contact_model.cone_epsilon_start": 0.1, "solver.relaxation.kind": "penalty"},
            "cone_epsilon_start needs solver.relaxation.kind 'scholtes'",
        ),
        ({"contact_model.cone_epsilon_start": 0.5}, "contact_model.cone_epsilon_start"),
    ):
        with pytest.raises(ScenarioError) as exc:
            parse_scenario(merge_overrides(base, over))
        assert msg in str(exc.value), (over, str(exc.value))


def test_a_heavy_object_beside_the_task_object_rests_on_its_edge():
    """The impulse limit is in units of the task object's m g h: a 60 kg disk beside the
    0.3 kg capsule could not be carried by the floor (impulse_limit 100 is 30 kg) and the
    trivially feasible scene ended Maximum_Iterations_Exceeded."""
    data = scenario_dict("capsule_slide_small")
    data["objects"].append(
        {"type": "disk", "name": "D", "radius": 0.03, "mass": 60.0, "pose": {"x": -0.3, "y": 0.03}}
    )
    data["contacts"]["pairs"].append({"a": "D", "b": "floor"})
    sc = parse_scenario(merge_overrides(data, {"horizon.N": 20, "horizon.T": 0.3}))
    assert sc.weight_ratio() == pytest.approx(200.0)
    r = solve_scenario(sc)
    assert r.report.success and r.checks.passed, r.problem()
    d = np.asarray(r.body("D").q)
    assert np.abs(d - d[0]).max() < 1e-3  # it stays where it rests


def _ramp_slide(radius: float) -> dict:
    """A disk at rest on a 30-degree ramp, mu = 0.1 < tan 30: it slides down from the start
    (N = 20, T = 0.4 s, no hands)."""
    import math

    a = math.radians(30.0)
    down = (math.cos(a), -math.sin(a))
    normal = (math.sin(a), math.cos(a))
    top = (-0.5 * down[0], -0.5 * down[1])
    end = (1.5 * down[0], 1.5 * down[1])
    x, y = radius * normal[0] + 0.1 * down[0], radius * normal[1] + 0.1 * down[1]
    return {
        "name": f"ramp_slide_{radius:g}",
        "environment": {"segments": [{"name": "ramp", "a": list(top), "b": list(end)}]},
        "objects": [{"name": "O", "radius": radius, "mass": 0.2, "pose": {"x": x, "y": y}}],
        "contacts": {"default_mu": 0.1},
        "contact_model": {"type": "time_stepping"},
        "horizon": {"T": 0.4, "N": 20},
        "task": {"object": "O", "terminal": {"zero_velocity": False}},
        "solver": {"tol": 1e-8, "max_iter": 500},
    }


@pytest.mark.parametrize("radius, restarted", [(0.2, False), (0.5, True)])
def test_a_relaxation_stage_that_fails_runs_again_with_a_smaller_barrier(radius, restarted):
    """Sliding down a ramp under the metric cone, a 0.2 m disk ended
    Infeasible_Problem_Detected at sigma = 1e-4 (the warm stages' barrier starts at sigma's
    size), a 0.5 m one also from the smaller barrier there (the earlier stages' point): the
    stage runs again from PATIENT_MU_INIT, then the whole relaxation if need be. The plan is
    the physics': a = g (sin - mu cos). (The default polyhedral cone needs no rerun here.)"""
    import math

    from worker.planning import solve_scenario

    data = _ramp_slide(radius)
    data["contact_model"]["friction_cone"] = "metric"
    # from the disk held at its start (the default guess before a free object's rollout,
    # from which the 0.5 m disk needs no restart of the relaxation)
    pose = data["objects"][0]["pose"]
    held = [{"t": t, "q": [pose["x"], pose["y"], 0.0]} for t in (0.0, 0.4)]
    data["guess"] = {"waypoints": {"O": held}}
    r = solve_scenario(data)
    names = [s.name for s in r.report.stages]
    assert r.report.success and r.checks.passed, (names, r.report.message)
    assert any(n.endswith("/patient") for n in names)
    assert ("sigma=1e-03/patient" in names) == restarted
    a = math.radians(30.0)
    v = np.asarray(r.body("O").v)
    speed = np.hypot(v[:, 0], v[:, 1])
    accel = np.diff(speed) / np.diff(r.trajectory.t)
    assert accel[2:] == pytest.approx(9.81 * (math.sin(a) - 0.1 * math.cos(a)), rel=1e-3)


@pytest.mark.parametrize("cone", ["metric", "linear", "polyhedral"])
def test_a_frictionless_pair_keeps_no_friction_variables_and_solves_every_stage(cone):
    """μ = 0: (9c) holds λ_T at 0 and s_F at its bound, with no interior; λ_T± are fixed at
    0 by bounds and s_F keeps no bound (the polyhedral form's rows become s_F = 0 and two
    free rows). A 0.2 m disk slides down a frictionless 30° ramp as backward Euler has it,
    every σ stage converging first time (metric: ~1100 iterations through reruns and the
    polish before; polyhedral: 436)."""
    import math

    data = _ramp_slide(0.2)
    data["contacts"]["default_mu"] = 0.0
    data["contact_model"]["friction_cone"] = cone
    sc = parse_scenario(data)
    tr = TimeSteppingTranscription(System.of(sc))
    tr.build()
    _, Clo = tr.layout.split(tr.lbx)
    _, Chi = tr.layout.split(tr.ubx)
    assert np.all(Chi[tr.sl["lam_Tp"]] == 0) and np.all(Chi[tr.sl["lam_Tm"]] == 0)
    assert np.all(np.isneginf(Clo[tr.sl["s_F"]]))
    # γ enters no other row: fixed at 0, s_T± = ±ġ_T unbounded
    assert np.all(Chi[tr.sl["gamma"]] == 0)
    assert np.all(np.isneginf(Clo[tr.sl["s_Tp"]])) and np.all(np.isneginf(Clo[tr.sl["s_Tm"]]))
    r = solve_scenario(sc)
    names = [s.name for s in r.report.stages]
    assert r.report.success and r.checks.passed, (names, r.report.message)
    assert names == [f"sigma=1e-0{k}" for k in range(2, 9)]
    # the result's γ is the sliding speed |ġ_T| (the least (9b) admits; it had been left
    # anywhere above it, 0.25 m/s for a capsule at rest)
    c = r.trajectory.contacts[0]
    assert max(c.sliding_velocity) > 0.5  # it slides
    assert c.gamma == pytest.approx(np.abs(c.sliding_velocity), abs=1e-12)
    q = np.asarray(r.body("O").q)
    h, a = sc.horizon.h, math.radians(30.0)
    travelled = sum(h * k * h * 9.81 * math.sin(a) for k in range(1, sc.horizon.N + 1))
    assert np.linalg.norm(q[-1, :2] - q[0, :2]) == pytest.approx(travelled, rel=1e-6)
    # with friction the bounds are the usual ones
    tr = TimeSteppingTranscription(System.of(parse_scenario(_ramp_slide(0.2))))
    tr.build()
    assert np.all(tr.layout.split(tr.lbx)[1][tr.sl["s_F"]] == 0)
    assert np.all(tr.layout.split(tr.ubx)[1][tr.sl["lam_Tp"]] > 0)


def test_a_frictionless_finger_pushes_a_disk_over_a_frictionless_floor_and_brakes_it():
    """Every pair μ = 0, a disk pushed 5 cm and stopped: the finger goes round to brake it.
    A frictionless finger pair had its friction variables fixed as an edge's are, and this
    ended Infeasible_Problem_Detected at the first stage (μ = 1e-9 solved); it keeps the
    general rows, the floor's are fixed."""
    data = {
        "name": "frictionless_push",
        "environment": {"segments": [{"name": "floor", "a": [-0.4, 0.0], "b": [0.4, 0.0]}]},
        "objects": [{"name": "O", "radius": 0.05, "mass": 0.2, "pose": {"x": 0.0, "y": 0.05}}],
        "manipulators": [
            {
                "name": "H0",
                "position": [-0.1, 0.05],
                "workspace": {"x": [-0.3, 0.3], "y": [0.0, 0.3]},
                "max_velocity": 1.0,
                "max_acceleration": 5.0,
            }
        ],
        "contacts": {"default_mu": 0.0},
        "contact_model": {"type": "time_stepping"},
        "horizon": {"T": 2.0, "N": 40},
        "task": {"object": "O", "terminal": {"x": 0.05, "zero_velocity": True}},
        "cost": [
            {"kind": "contact_force", "name": "cf", "weight": 0.01},
            {"kind": "acceleration", "name": "acc", "weight": 0.001},
        ],
        "solver": {"tol": 1e-6, "max_iter": 1000},
    }
    sc = parse_scenario(data)
    tr = TimeSteppingTranscription(System.of(sc))
    assert tr.frictionless[:, 0].tolist() == [False, True]  # H0-O general, O-floor fixed
    r = solve_scenario(sc)
    assert r.report.success and r.checks.passed, r.problem()
    finger = next(c for c in r.trajectory.contacts if c.kind == "finger")
    assert max(finger.normal) > 0 and max(np.abs(finger.tangential)) < 1e-6  # no friction
    # γ of a frictionless pair is reported as |ġ_T|, the least (9b) admits (review: the free
    # variable had been reported, 0.19 m/s above it; 1.6 m/s in the metric form)
    assert np.allclose(finger.gamma, np.abs(finger.sliding_velocity))
    q = np.asarray(r.body("O").q)
    assert q[-1, 0] == pytest.approx(0.05, abs=1e-3) and abs(q[-1, 2]) < 1e-6  # not turned


def test_a_failed_first_warm_stage_is_not_run_again_from_the_same_point():
    """An upright capsule launched sideways (its sigma = 1e-3 stage fails, also patiently):
    the restart from the first stage's point repeated the patient run just failed, to the
    same iterations and objective."""
    d = copy.deepcopy(scenario_dict("capsule_slide_small"))
    d.update(
        horizon={"T": 0.5, "N": 40}, task={"object": "O", "terminal": {"zero_velocity": False}}
    )
    d["objects"][0].update(pose={"x": 0, "y": 0.09, "theta": 0.0}, velocity={"vx": 0.1})
    r = solve_scenario(parse_scenario(d))
    # a stage name may recur (σ again after a midpoint), but from another point: not the
    # same run, with the same iterations and objective
    runs = [(s.name, s.iterations, s.objective) for s in r.report.stages]
    assert len(runs) == len(set(runs)), runs


def test_a_capsule_shorter_than_its_blend_is_refused():
    """Below 2 mm the two ends' side-to-cap blends (1 mm each) overlap: gaps off by 0.3 mm."""
    with pytest.raises(ScenarioError) as exc:
        load_scenario("capsule_slide_small", {"objects.0.half_length": 5e-4})
    assert exc.value.errors[0]["path"] == "objects[0].half_length"


def _ledge(x0: float, v0: float, edge_end: float) -> dict:
    """capsule_slide_small with the floor ending at x = edge_end (its corner a contact):
    the capsule slides over the edge, tips about the corner and falls; no terminal rest."""
    return {
        "environment.segments": [{"name": "floor", "a": [-0.5, 0.0], "b": [edge_end, 0.0]}],
        "contacts.pairs": [{"a": "O", "b": "floor"}, {"a": "O", "b": "floor.b"}],
        "objects.0.pose.x": x0,
        "objects.0.velocity.vx": v0,
        "task.terminal.zero_velocity": False,
    }


def test_a_capsule_tipping_off_a_ledge_converges_through_the_stage_reruns():
    """A failed cold first stage (IPOPT's adaptive barrier had climbed to μ ~ 2e4, the stage
    spent its iterations in restoration) runs once more with the barrier capped, and a
    failed warm stage is approached again through σ's geometric midpoint: both had ended in
    a polish from the failed point, Infeasible_Problem_Detected."""
    from worker.planning import solve_scenario

    live: set[str] = set()

    def progress(info, _snapshot) -> bool:  # noqa: ANN001
        live.add(info.stage_name)
        return False

    res = solve_scenario(
        load_scenario("capsule_slide_small", _ledge(-0.05, 1.0, 0.05)), on_iteration=progress
    )
    assert res.report.success and res.checks.passed, res.report.status
    names = [s.name for s in res.report.stages]
    assert names[1].endswith("/capped"), names  # the first stage's rerun
    assert names[1] in live  # the live progress names the rerun as the report does
    # a first stage stopped by the user's own budget is not run again (it would spend more)
    capped = solve_scenario(
        load_scenario(
            "capsule_slide_small", {**_ledge(-0.05, 1.0, 0.05), "solver.stage_max_iter": 30}
        )
    )
    assert not any(s.name.endswith("/capped") for s in capped.report.stages)
    q = np.asarray(res.trajectory.bodies[0].q)
    assert q[-1, 1] < -0.1  # it fell off the ledge


def test_a_capsule_on_a_post_rests_on_its_side_with_the_default_contacts():
    """A post narrower than the capsule's axis: its end caps never come near it, only the
    flat side does. The default contacts pair the capsule with the edges' end points, so it
    lands on the post; with the edge alone listed it falls through, and the independent
    checks (exact capsule-segment distances) refuse that plan."""
    over = {
        "environment.segments": [{"name": "post", "a": [-0.01, 0.0], "b": [0.01, 0.0]}],
        "contacts.pairs": None,  # the default contacts
        "objects.0.pose.y": 0.05,
        "objects.0.velocity.vx": 0.0,
        "task.terminal.zero_velocity": False,
    }
    sc = load_scenario("capsule_slide_small", over)
    assert sc.contact_names() == ["O.0-post", "O.1-post", "O-post.a", "O-post.b"]
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed, res.report.status
    q = np.asarray(res.trajectory.bodies[0].q)
    assert q[-1, 1] == pytest.approx(0.03, abs=1e-4)  # on the post at its radius
    edge_only = solve_scenario(
        load_scenario("capsule_slide_small", {**over, "contacts.pairs": [{"a": "O", "b": "post"}]})
    )
    assert not edge_only.checks.passed
    failed = {c.name for c in edge_only.checks.items if not c.passed}
    assert "penetration" in failed
    assert np.asarray(edge_only.trajectory.bodies[0].q)[-1, 1] < 0  # through the post


def test_a_frictionless_capsule_slides_off_the_floor_s_end_over_its_corner():
    """With the default contacts the floor's end point carries the capsule's flat side as its
    centre passes the end (the edge's end-cap contacts alone would let it sink through the
    corner): it slides on at its radius while its centre is over the floor, then tips and
    falls, every check passing."""
    over = {
        "contacts.pairs": None,  # the default contacts, the floor's end points among them
        "contacts.default_mu": 0.0,
        "objects.0.pose.x": 0.3,
        "task.terminal.zero_velocity": False,
        "horizon.T": 0.7,
        "horizon.N": 70,
    }
    sc = load_scenario("capsule_slide_small", over)
    assert "O-floor.b" in sc.contact_names()
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed, res.report.status
    q = np.asarray(res.trajectory.bodies[0].q)
    over_floor = q[:, 0] < 0.5 - 1e-3
    assert over_floor[:30].all()  # v0 = 0.5 m/s: 0.2 m to the end in 0.4 s
    assert np.abs(q[over_floor, 1] - 0.03).max() < 1e-4  # on its side, no friction
    assert (
        np.abs(q[over_floor, 0] - (0.3 + 0.5 * np.asarray(res.trajectory.t)[over_floor])).max()
        < 1e-3
    )
    assert q[-1, 1] < -0.1  # fell off the end
    assert abs(q[-1, 2] - q[0, 2]) > 0.3  # tipped about the corner on its way


def test_a_failed_warm_relaxation_stage_is_approached_again_through_a_midpoint_sigma():
    """σ = 1e-4 ran out of iterations (no patient rerun for an iteration limit) and the
    polish from its point ended infeasible; from σ = 1e-3 through 3e-4 it solves."""
    from worker.planning import solve_scenario

    res = solve_scenario(load_scenario("capsule_slide_small", _ledge(0.0, 0.5, 0.05)))
    assert res.report.success and res.checks.passed, res.report.status
    names = [s.name for s in res.report.stages]
    assert "sigma=3.16e-04" in names, names


def test_relaxation_settings_that_would_do_nothing_are_refused():
    """polish and fix_from under kind 'penalty', fix_from below the last σ and
    fix_resampled_ratio without a coarser grid had been accepted and ignored."""
    from worker.planning.scenario import ScenarioError

    def problems(over: dict) -> list[str]:
        with pytest.raises(ScenarioError) as exc:
            load_scenario("capsule_slide_small", over)
        return [e["message"] for e in exc.value.errors]

    pen = {"solver.relaxation.kind": "penalty"}
    assert problems({**pen, "solver.relaxation.polish": "always"}) == [
        "solver.relaxation.polish applies to kind 'scholtes' only (kind 'penalty' has no σ "
        "stages and no complementarity rows to fix or polish)"
    ]
    assert problems({"solver.relaxation.fix_from": 1e-9}) == [
        "solver.relaxation.fix_from 1e-09 is below the last σ, 1e-08: no stage reaches it"
    ]
    assert problems({"solver.relaxation.fix_resampled_ratio": 3})[0].startswith(
        "solver.relaxation.fix_resampled_ratio needs a coarser grid"
    )
    load_scenario("capsule_slide_small", {"solver.relaxation.fix_from": 1e-8})


def test_a_failed_plan_says_when_an_impulse_sits_at_its_bound():
    """A disk thrown at the floor at 22 m/s needs 9.84 N s to stop in one step, above the
    bound of 100 m g h = 9.81 N s: the solve failed with nothing naming the bound."""
    from worker.planning import solve_scenario

    throw = {
        "name": "throw",
        "environment": {"segments": [{"name": "floor", "a": [-0.5, 0], "b": [0.5, 0]}]},
        "objects": [
            {
                "type": "disk",
                "name": "O",
                "radius": 0.05,
                "mass": 0.5,
                "pose": {"x": 0, "y": 1.0, "theta": 0},
                "velocity": {"vx": 0, "vy": -22, "omega": 0},
            }
        ],
        "manipulators": [],
        "contacts": {"default_mu": 0.5},
        "contact_model": {"type": "time_stepping"},
        "horizon": {"T": 0.3, "N": 15},
        "task": {"object": "O", "terminal": {"zero_velocity": False}},
        "cost": [],
    }
    res = solve_scenario(throw)
    assert not res.report.success
    assert "contact O-floor's normal impulse is at its bound at interval 2" in res.report.message
    assert "may need more (contact_model.impulse_limit)" in res.report.message


def test_rest_for_pins_the_gaps_back_through_the_resting_knots():
    """With the terminal pose given, (8a) fixes the pose at every knot of the rest before T
    (q_{k-1} = q_k − h v_k, v_k = 0): their floor gaps are constants 0 and keep no bound."""
    pose = {"task.terminal.x": 0.04, "task.terminal.y": 0.03, "task.terminal.theta": 1.570796326795}
    for rest_for, knots in ((0.0, [40, 39]), (0.05, list(range(40, 33, -1)))):
        sc = load_scenario("capsule_slide_small", {**pose, "task.terminal.rest_for": rest_for})
        tr = TimeSteppingTranscription(System.of(sc))
        tr.build()
        Xlo, Xhi = tr.layout.split(tr.lbx)[0], tr.layout.split(tr.ubx)[0]
        pinned = tr.pinned_gaps(Xlo, Xhi)
        assert sorted({k for _, k in pinned}, reverse=True) == knots
        assert {i for i, _ in pinned} == {0, 1}  # both end caps on the floor


def test_a_capsule_falling_off_a_ledge_for_long_is_not_stopped_by_the_sanity_box():
    """T = 0.5 s: the capsule falls for ~0.4 s past the ledge, below the sanity box's old
    floor 5 sizes (0.45 m) under the lowest edge, where every such plan had ended
    infeasible; the box now reaches past the free fall over T for an object the task does
    not bring to rest, and such an object's guess is the model rolled out (not its start
    pose held), which falls with the plan."""
    over = {
        **_ledge(-0.1, 1.0, 0.0),
        "horizon.T": 0.5,
        "horizon.N": 50,
        "contact_model.friction_cone": "polyhedral",
    }
    sc = load_scenario("capsule_slide_small", over)
    tr = TimeSteppingTranscription(System.of(sc))
    tr.build()
    guess = tr.object_guess()[1]  # y of the capsule at the knots (the first body's)
    res = solve_scenario(sc)
    assert res.report.success and res.checks.passed, res.report.message
    q = np.asarray(res.trajectory.bodies[0].q)
    assert q[-1, 1] < -0.45
    assert abs(guess[-1] - q[-1, 1]) < 0.05  # the rollout fell as the plan does

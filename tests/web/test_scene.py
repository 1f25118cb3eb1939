"""Unit tests of the pure scene builder, the plot data, the report text and the SSE parser."""

from __future__ import annotations

import math

import numpy as np
import pytest
from viewer_fixtures import R, make_result

from web.client import parse_sse, trajectory_of
from web.plots import paper_panels, with_time_marker
from web.report import live_markdown, report_markdown
from web.scene import SceneModel, rot_z


@pytest.fixture(scope="module")
def result():
    return make_result()


@pytest.fixture(scope="module")
def model(result):
    return SceneModel.from_result(result)


def test_static_nodes_cover_edges_object_fingers_paths(model):
    nodes = {n.name: n for n in model.static_nodes()}
    assert set(nodes) == {
        "/edges/e0",
        "/edges/e1",
        "/labels/e0",
        "/labels/e1",
        "/objects/O",
        "/objects/O/body",
        "/objects/O/mark",
        "/paths/O",
        "/ghost_paths/O",
        "/ghost/O",
        "/fingers/H0",
        "/fingers/H1",
    }
    assert nodes["/labels/e1"].geometry["text"] == "e1"
    np.testing.assert_allclose(
        nodes["/edges/e1"].geometry["points"][0, :, :2], [[0, 0], [0.6, 0.35]]
    )
    assert nodes["/objects/O/body"].geometry["radius"] == pytest.approx(R)
    # The rotation mark is a spoke along the body's x axis, inside the disk.
    spoke = nodes["/objects/O/mark"].geometry["points"][0]
    assert spoke[0, 0] == 0 and 0.5 * R < spoke[1, 0] <= R
    # Path: one segment per interval, starting at the initial centre.
    path = nodes["/paths/O"].geometry["points"]
    q = np.asarray(model.trajectory.bodies[0].q)
    assert path.shape == (len(q) - 1, 2, 3)
    np.testing.assert_allclose(path[0, 0, :2], q[0, :2], atol=1e-6)
    np.testing.assert_allclose(path[-1, 1, :2], q[-1, :2], atol=1e-6)


def test_labels_sit_outside_the_groove(model):
    # The disk sits above both edges; labels are placed on the far side (below them).
    labels = {n.name: n.geometry["position"] for n in model.static_nodes() if n.kind == "label"}
    assert labels["/labels/e0"][1] < 0.35 / 2 and labels["/labels/e1"][1] < 0.35 / 2


@pytest.mark.parametrize("k", [0, 7, 20])
def test_object_and_fingers_at_knots(model, result, k):
    t = result.trajectory.t[k]
    nodes = model.frame_at(t).nodes()
    x, y, th = result.body("O").q[k]
    obj = nodes["/objects/O"]
    np.testing.assert_allclose(obj.position[:2], (x, y), atol=1e-12)
    np.testing.assert_allclose(obj.wxyz, rot_z(th), atol=1e-12)
    np.testing.assert_allclose(
        nodes["/fingers/H0"].position[:2], result.body("H0").q[k], atol=1e-12
    )
    np.testing.assert_allclose(
        nodes["/fingers/H1"].position[:2], result.body("H1").q[k], atol=1e-12
    )


def test_pose_interpolates_between_knots(model, result):
    t = result.trajectory.t
    tm = 0.25 * t[3] + 0.75 * t[4]
    q3, q4 = np.asarray(result.body("O").q[3]), np.asarray(result.body("O").q[4])
    expect = 0.25 * q3 + 0.75 * q4
    obj = model.frame_at(tm).nodes()["/objects/O"]
    np.testing.assert_allclose(obj.position[:2], expect[:2], atol=1e-12)
    # wxyz of a z-rotation by the interpolated theta (the disk rolls clockwise: theta < 0).
    assert expect[2] < 0
    assert math.atan2(obj.wxyz[3], obj.wxyz[0]) * 2 == pytest.approx(expect[2])


def test_times_outside_the_horizon_are_clamped(model, result):
    end = model.frame_at(1e9).nodes()["/objects/O"].position[:2]
    np.testing.assert_allclose(end, result.body("O").q[-1][:2])
    assert model.interval_at(result.trajectory.t[-1]) == len(result.trajectory.t) - 2
    assert model.interval_at(-5.0) == 0


def test_force_arrows_end_at_contact_point_along_normal(model, result):
    k = 10
    t = 0.5 * (result.trajectory.t[k] + result.trajectory.t[k + 1])
    nodes = model.frame_at(t).nodes()
    c = result.contact("H0-O")
    arrow = nodes["/forces/H0-O/normal"]
    assert arrow.visible
    tail, head = arrow.points[0, 0, :2], arrow.points[0, 1, :2]
    np.testing.assert_allclose(head, c.point[k], atol=1e-6)
    d = head - tail
    assert np.linalg.norm(d) == pytest.approx(c.normal[k] * model.force_scale["finger"], rel=1e-5)
    np.testing.assert_allclose(d / np.linalg.norm(d), c.normal_direction[k], atol=1e-5)
    # Tangential arrow along perp(n) scaled by f_T (positive here).
    tang = nodes["/forces/H0-O/tangential"].points[0]
    dt = tang[1, :2] - tang[0, :2]
    n = np.asarray(c.normal_direction[k])
    assert np.dot(dt, [-n[1], n[0]]) > 0 and abs(np.dot(dt, n)) < 1e-6


def test_zero_force_arrows_are_hidden_and_scales_per_kind(model):
    # H1 only pushes after 0.6 T.
    assert not model.frame_at(1.0).nodes()["/forces/H1-O/normal"].visible
    assert model.frame_at(7.5).nodes()["/forces/H1-O/normal"].visible
    # The largest force of each kind is drawn a quarter of the scene's extent long.
    assert model.peak_force["finger"] == pytest.approx(6.0, rel=0.01)
    assert model.force_scale["finger"] * model.peak_force["finger"] == pytest.approx(
        0.25 * model.extent
    )
    assert model.force_scale["environment"] < model.force_scale["finger"]


def test_contact_geometry_is_reconstructed_when_missing(result):
    r = result.model_copy(deep=True)
    for c in r.trajectory.contacts:
        c.point, c.normal_direction = [], []
    m = SceneModel.from_result(r)
    k = 5
    t = 0.5 * (r.trajectory.t[k] + r.trajectory.t[k + 1])
    arrows = {(a.contact, a.component): a for a in m.frame_at(t).arrows}
    orig = result.contact("H0-O")
    # Finger: normal from the fingertip towards the centre, point on the rim.
    np.testing.assert_allclose(
        arrows["H0-O", "normal"].vector / orig.normal[k], orig.normal_direction[k], atol=0.02
    )
    # Edge: the edge's normal towards the object.
    e1 = arrows["O-e1", "normal"].vector / result.contact("O-e1").normal[k]
    np.testing.assert_allclose(e1, result.contact("O-e1").normal_direction[k], atol=1e-9)


def test_ghost_follows_the_suggested_x(model, result):
    nodes = model.frame_at(result.trajectory.t[12]).nodes()
    sug = result.trajectory.suggested[0].values[12]
    assert nodes["/ghost/O"].position[0] == pytest.approx(sug)
    assert nodes["/ghost/O"].position[1] == pytest.approx(result.body("O").q[12][1])


def test_camera_looks_down_z_at_the_scene(model):
    cam = model.camera()
    x0, x1, y0, y1 = model.bounds
    assert cam["position"][2] > model.extent
    assert cam["position"][:2] == cam["look_at"][:2]
    assert x0 < cam["look_at"][0] < x1 and y0 < cam["look_at"][1] < y1
    assert cam["up"] == (0.0, 1.0, 0.0)


def test_paper_panels(result):
    fingers, env, coord = paper_panels(result.trajectory)
    assert list(fingers.series) == ["H0-O", "H1-O"]
    assert list(env.series) == ["O-e0", "O-e1"]
    assert list(coord.series) == ["O.x", "O.x suggested"]
    assert fingers.x.size == len(result.trajectory.t) - 1
    assert coord.x.size == len(result.trajectory.t)
    np.testing.assert_allclose(fingers.series["H0-O"], result.contact("H0-O").normal)


def test_time_marker_is_a_vertical_line_at_t(result):
    panel = paper_panels(result.trajectory)[0]
    data = with_time_marker(panel, 3.3)
    x, h0, h1, marker = data
    assert x.size == panel.x.size + 3 and np.all(np.diff(x) >= 0)
    i = int(np.argmax(marker))
    assert x[i] == pytest.approx(3.3) and marker[i] == pytest.approx(max(6 * 1.0, 2.0), rel=0.02)
    assert np.count_nonzero(marker != marker.min()) == 1
    assert h0[i] == pytest.approx(np.interp(3.3, panel.x, panel.series["H0-O"]))


@pytest.mark.parametrize(
    "values, lo, hi",
    [
        ([-0.2, -0.18, -0.15], -0.2, -0.15),  # had been stretched up to 0
        ([0.2, 0.25], 0.2, 0.25),
        ([0.3, 0.3], 0.285, 0.315),  # constant: about itself (had been 0.3 to 1.3)
    ],
)
def test_a_coordinate_panels_marker_spans_the_data_whatever_its_sign(values, lo, hi):
    """The marker's ends set uPlot's auto range: for a negative coordinate it rose to 0,
    and the data filled a quarter of the chart."""
    from web.plots import Panel

    v = np.array(values)
    panel = Panel("coordinate", "O.x", np.linspace(0, 1, v.size), {"O.x": v})
    marker = with_time_marker(panel, 0.5)[-1]
    assert marker.min() == pytest.approx(lo) and marker.max() == pytest.approx(hi)


def test_report_markdown_lists_checks(result):
    md = report_markdown(result)
    assert "disk_two_fingers" in md and "converged" in md and "123" in md
    assert "| dynamics_residual |" in md and "PASS" in md and "FAIL" in md
    assert "Checks: FAILED" in md
    live = live_markdown("abc", "running", {"iteration": 7, "inf_pr": 1e-3}, snapshots=2)
    assert "iteration 7" in live and "snapshots received: 2" in live and "1.000e-03" in live


def test_report_markdown_lists_the_guesses_and_marks_the_chosen_one(result):
    from worker.planning.result import GuessOutcome

    outcomes = [
        GuessOutcome(
            index=k,
            success=True,
            status="Solve_Succeeded",
            checks_passed=k != 2,
            objective=obj,
            max_constraint_violation=1e-8,
            iterations=100 + k,
            wall_time_s=1.0,
        )
        for k, obj in enumerate([0.42, 0.18, 0.1])
    ]
    report = result.report.model_copy(update={"guesses": outcomes, "chosen_guess": 1})
    md = report_markdown(result.model_copy(update={"report": report}))
    assert "| guess 1 (chosen) | Solve_Succeeded, checks pass, objective 0.18, 101 it" in md
    assert "| guess 2 | Solve_Succeeded, checks fail, objective 0.1" in md
    assert "guess 0 (chosen)" not in md and "| guess" not in report_markdown(result)
    live = live_markdown("abc", "running", {"iteration": 7, "guess": 2}, snapshots=0)
    assert "guess 2, iteration 7" in live


def test_parse_sse_events_ids_comments_multiline():
    text = (
        ": ping\n\n"
        'event: state\nid: 1\ndata: {"state": "running"}\n\n'
        'event: iteration\nid: 2\ndata: {"iteration": 3,\n'
        'data: "objective": 1.5}\n\n'
        "data: plain text\n\n"
    )
    evs = list(parse_sse(iter(text.splitlines(keepends=True))))
    assert [e.event for e in evs] == ["state", "iteration", "message"]
    assert evs[0].data == {"state": "running"} and evs[0].id == "1"
    assert evs[1].data == {"iteration": 3, "objective": 1.5} and evs[1].id == "2"
    assert evs[2].data == "plain text"


def test_trajectory_of_bare_or_wrapped(result):
    raw = result.trajectory.model_dump(mode="json")
    assert trajectory_of(raw).t == result.trajectory.t
    assert trajectory_of({"iteration": 10, "trajectory": raw}).t == result.trajectory.t
    assert trajectory_of({"nonsense": 1}) is None


def test_viewer_does_not_import_casadi():
    import subprocess
    import sys

    code = (
        "import sys, web.app, web.client, web.export, web.figure, worker.cli.viewer_cmds; "
        "print('casadi' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ----------------------------------------------------------------------------- capsule, gripper


def _capsule_gripper_model(n: int = 4):
    from worker.planning.library import load_scenario
    from worker.planning.result import BodyTrajectory, Trajectory

    sc = load_scenario("capsule_gripper", {"horizon.N": n})
    t = np.linspace(0.0, sc.horizon.T, n + 1)
    theta = np.linspace(math.pi / 2, -math.pi / 2, n + 1)
    q_obj = np.column_stack([np.zeros(n + 1), np.full(n + 1, 0.03), theta])
    psi = np.linspace(0.0, 0.5, n + 1)
    q_g = np.column_stack(
        [np.zeros(n + 1), np.linspace(0.2, 0.1, n + 1), psi, np.full(n + 1, 0.05)]
    )
    bodies = [
        BodyTrajectory(
            name="O",
            kind="capsule",
            coordinates=["x", "y", "theta"],
            q=q_obj.tolist(),
            v=np.zeros_like(q_obj).tolist(),
        ),
        BodyTrajectory(
            name="G",
            kind="parallel_gripper",
            coordinates=["x", "y", "psi", "w"],
            q=q_g.tolist(),
            v=np.zeros_like(q_g).tolist(),
        ),
    ]
    traj = Trajectory(t=t.tolist(), bodies=bodies, contacts=[], suggested=[])
    return SceneModel(sc, traj), q_g


def test_capsule_is_drawn_as_its_outline_in_the_body_frame():
    model, _ = _capsule_gripper_model()
    nodes = {n.name: n for n in model.static_nodes()}
    body = nodes["/objects/O/body"]
    assert body.kind == "mark" and body.geometry["shape"] == "capsule"
    pts = body.geometry["points"][:, 0, :2]
    # the outline lies at distance r from the axis segment x = 0, |y| <= l (body frame)
    y_clamped = np.clip(pts[:, 1], -0.06, 0.06)
    dist = np.hypot(pts[:, 0], pts[:, 1] - y_clamped)
    np.testing.assert_allclose(dist, 0.03, atol=1e-6)
    assert pts[:, 1].max() == pytest.approx(0.09, abs=1e-6)
    # closed: the last segment ends where the first starts
    seg = body.geometry["points"]
    np.testing.assert_allclose(seg[-1, 1], seg[0, 0], atol=1e-7)
    # its rotation mark in the outline's colour: the disks' light one was white on white
    assert nodes["/objects/O/mark"].color == body.color


def test_gripper_fingertips_and_jaws_follow_x_y_psi_w():
    model, q_g = _capsule_gripper_model()
    assert model.finger_names == ["G.0", "G.1"]
    nodes = {n.name: n for n in model.static_nodes()}
    assert {"/fingers/G.0", "/fingers/G.1", "/fingers/G.0/jaw", "/fingers/G.1/jaw"} <= set(nodes)
    jaw = nodes["/fingers/G.0/jaw"].geometry["points"][0]
    np.testing.assert_allclose(jaw[1] - jaw[0], [0, 0.08, 0], atol=1e-7)
    k = 2
    frame = model.frame_at(model.t[k]).nodes()
    x, y, psi, w = q_g[k]
    e = np.array([math.cos(psi), math.sin(psi)])
    for j, tip in enumerate(("G.0", "G.1")):
        st = frame[f"/fingers/{tip}"]
        np.testing.assert_allclose(st.position[:2], np.array([x, y]) + (2 * j - 1) * w * e)
        np.testing.assert_allclose(st.wxyz, rot_z(psi), atol=1e-12)


def test_report_markdown_names_the_screened_contacts(result):
    report = result.report.model_copy(update={"screened_contacts": ["O.0-P0P1", "O.1-P0P1"]})
    md = report_markdown(result.model_copy(update={"report": report}))
    assert "| screened contacts | O.0-P0P1, O.1-P0P1 |" in md
    assert "screened contacts" not in report_markdown(result)


def test_live_markdown_shows_the_jobs_note_or_error():
    note = "time limit of 5 s reached during guess 1 of 3: the plan is guess 0's, the best"
    live = live_markdown("abc", "succeeded", None, snapshots=0, note=note)
    assert live.startswith("job `abc`: **succeeded**") and live.endswith(note)
    assert "time limit" not in live_markdown("abc", "succeeded", None, snapshots=0)


def test_report_markdown_says_why_a_solve_did_not_converge(result):
    why = "IPOPT stopped with Invalid_Option in stage 'soft_0': libhsl.so: cannot open"
    failed = result.report.model_copy(
        update={"success": False, "status": "Invalid_Option", "message": why}
    )
    md = report_markdown(result.model_copy(update={"report": failed}))
    assert "NOT converged" in md and why in md
    ok = result.report.model_copy(update={"success": True, "message": "converged"})
    assert "\nconverged\n" not in report_markdown(result.model_copy(update={"report": ok}))


def test_panels_of_impulses_say_so_for_fingers_too(result):
    """Time-stepping contacts carry impulses: the finger panel had said forces [N]."""
    fingers, env, _ = paper_panels(result.trajectory)
    assert (fingers.title, fingers.y_label) == ("Finger normal forces [N]", "N")
    traj = result.trajectory.model_copy(deep=True)
    for c in traj.contacts:
        c.quantity = "impulse"
    fingers, env, _ = paper_panels(traj)
    assert (fingers.title, fingers.y_label) == ("Finger normal impulses [N s]", "N s")
    assert (env.title, env.y_label) == ("Environment normal impulses [N s]", "N s")


def test_the_figure_draws_a_capsule_as_its_stadium():
    """ecplan figure had drawn every object as a disk of its size."""
    from matplotlib.patches import Circle, Polygon

    from web.figure import _body
    from worker.planning.library import load_scenario

    capsule = load_scenario("capsule_gripper").objects[0]  # l = 0.06, r = 0.03
    patch = _body(capsule, 0.2, 0.1, math.pi / 2)  # lying along x
    assert isinstance(patch, Polygon)
    pts = patch.get_xy() - [0.2, 0.1]
    x_clamped = np.clip(pts[:, 0], -0.06, 0.06)  # the axis, turned from +y to -x
    np.testing.assert_allclose(np.hypot(pts[:, 0] - x_clamped, pts[:, 1]), 0.03, atol=1e-9)
    assert np.ptp(pts[:, 0]) == pytest.approx(0.18) and np.ptp(pts[:, 1]) == pytest.approx(0.06)
    disk = load_scenario("disk_push_small").objects[0]
    assert isinstance(_body(disk, 0.0, 0.05, 0.0), Circle)


def test_the_live_chart_counts_ipopt_iterations_over_stages_not_events():
    """Iteration events are throttled and IPOPT counts from 0 in each stage: the x of the
    infeasibility chart had been the number of events (180 where IPOPT had run 489)."""
    from web.app import InfeasibilityCurve

    curve = InfeasibilityCurve()
    events = [(0, 0, 0), (0, 0, 5), (0, 0, 9), (0, 1, 0), (0, 1, 3), (1, 0, 2), (1, 0, 7)]
    for g, st, it in events:
        curve.take("iteration", {"guess": g, "stage": st, "iteration": it, "inf_pr": 10.0**-it})
    assert [p[0] for p in curve.points] == [0, 5, 9, 9, 12, 14, 19]
    x, log_pr, _ = curve.data()
    assert list(x) == [0, 5, 9, 9, 12, 14, 19] and log_pr[2] == -9


def test_the_live_chart_starts_over_with_another_delivery():
    """A job whose worker died runs again from IPOPT's first iteration: the curve had been
    drawn on from the earlier delivery's, back over it to x = 0."""
    from web.app import InfeasibilityCurve

    curve = InfeasibilityCurve()
    curve.take("state", {"state": "running"})
    for it in (0, 4, 8):
        curve.take("iteration", {"stage": 0, "iteration": it})
    curve.take("state", {"state": "running", "deliveries": 2})
    assert curve.points == []
    for it in (0, 3):
        curve.take("iteration", {"stage": 0, "iteration": it})
    assert [p[0] for p in curve.points] == [0, 3]


def test_chart_series_are_told_apart_beyond_the_palette():
    """A.2's environment chart has 13 contacts: the colours repeated after 7, and the "now"
    marker was nearly the palette's orange."""
    from web.app import _series
    from web.plots import Panel

    names = [f"O.{i}-e{i}" for i in range(13)]
    panel = Panel("environment", "env", np.linspace(0, 1, 3), {n: np.zeros(3) for n in names})
    series = _series(panel)
    looks = [(s["stroke"], tuple(s.get("dash") or ())) for s in series[1:-1]]
    assert len(set(looks)) == len(names)
    assert series[-1]["stroke"] not in {s for s, _ in looks}


def test_time_stepping_arrows_are_the_impulses_sample_contact_gives():
    """At a knot t_k the viewer drew the next step's impulse, at q_{k+1}: arrows up to
    8.5 cm from the bodies in B.2. It draws the step ending at t_k, as sample_contact."""
    from worker.planning import solve_scenario
    from worker.planning.library import load_scenario

    r = solve_scenario(load_scenario("capsule_slide_small", {"horizon.N": 12}))
    m = SceneModel.from_result(r)
    t = r.trajectory.t
    for k in range(1, len(t) - 1):
        for half in (0.0, 0.5):  # at the knot, and inside the step ending at the next one
            tk = t[k] if half == 0.0 else 0.5 * (t[k] + t[k + 1])
            arrows = {(a.contact, a.component): a for a in m.frame_at(tk).arrows}
            for c in r.trajectory.contacts:
                drawn = arrows[c.name, "normal"]
                assert drawn.magnitude == pytest.approx(abs(r.sample_contact(c.name, tk)))
                entry = k - 1 if half == 0.0 else k
                np.testing.assert_allclose(drawn.point, c.point[entry])


def test_the_figure_and_the_browser_style_each_series_alike(result):
    """The static figure's force panel took matplotlib's colour cycle: a finger's line had
    another finger's dot colour, and environment series past ten repeated colour and style.
    Both now take series_styles."""
    from web.plots import PALETTE, series_styles
    from web.scene import FINGER_COLORS

    panels = {p.key: p for p in paper_panels(result.trajectory)}
    fingers = series_styles(panels["fingers"])
    for (color, _), rgb in zip(fingers, FINGER_COLORS, strict=False):
        assert color == "#{:02x}{:02x}{:02x}".format(*rgb)
    many = type(panels["fingers"])(
        "environment", "x", np.zeros(1), {f"s{i}": np.zeros(1) for i in range(13)}
    )
    styles = series_styles(many)
    assert len(set(styles)) == 13 and styles[10] == (PALETTE[0], (8, 4))


def test_several_objects_are_told_apart_in_the_scene(result):
    """Two disks had been drawn in one colour and without names (the plots named both)."""
    from web.scene import OBJECT_COLOR

    one = {n.name: n for n in SceneModel.from_result(result).static_nodes()}
    assert one["/objects/O/body"].color == OBJECT_COLOR and "/objects/O/label" not in one
    r = result.model_copy(deep=True)
    twin = r.trajectory.bodies[0].model_copy(deep=True, update={"name": "O2"})
    r.trajectory.bodies.append(twin)
    second = r.scenario.objects[0].model_copy(deep=True, update={"name": "O2"})
    r.scenario.objects.append(second)
    m = SceneModel(r.scenario, r.trajectory)
    nodes = {n.name: n for n in m.static_nodes()}
    assert nodes["/objects/O/body"].color != nodes["/objects/O2/body"].color
    assert nodes["/objects/O2/label"].geometry["text"] == "O2"

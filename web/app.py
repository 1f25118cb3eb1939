"""The viser application: one :class:`Session` per browser tab (its own scene, GUI, job and
playback state), fed by a saved result or by the planning API over HTTP/SSE."""

from __future__ import annotations

import logging
import threading
import time
import warnings
from typing import Any

import numpy as np
import viser
import viser.uplot as uplot

from web.client import FINAL_STATES, ApiClient, ApiError, overrides_text, trajectory_of
from web.draw import SceneDrawer, prepare_server, set_camera
from web.plots import Panel, paper_panels, series_styles, with_time_marker
from web.report import live_markdown, report_markdown
from web.scene import SceneModel
from worker.planning.result import PlanResult, Trajectory
from worker.planning.scenario import Scenario

log = logging.getLogger(__name__)

SPEEDS = ("0.25", "0.5", "1", "2", "4")
FPS = 20.0
# The dropdown's first entry: a job can be chosen only by changing the value, so the value
# rests here (not on a job) unless that job is the one shown.
CHOOSE_JOB, NO_JOBS = "(choose a job)", "(no jobs)"
# viser warns once per connection when a message is queued after the connection closed. A
# tab can close at any instant while a session's threads (playback, live snapshots, the
# connect handler drawing a plan) write to its scene: viser closes the connection before it
# calls ``on_client_disconnect``, so no check of ours can close that window. The session
# stops writing once ``Session.close`` has run; the frames dropped before are expected.
CLOSED_TAB_WARNING = r"Queued a \w+ on a closed connection"
MARKER_COLOR = "#000000"  # the "now" line: apart from every series colour


def _series(panel: Panel) -> tuple[uplot.Series, ...]:
    out = [uplot.Series(label="t [s]")]
    for name, (color, dash) in zip(panel.series, series_styles(panel), strict=True):
        out.append(
            uplot.Series(label=name, stroke=color, width=2, **({"dash": dash} if dash else {}))
        )
    out.append(
        uplot.Series(label="now", stroke=MARKER_COLOR, width=1, dash=(3, 3), points={"show": False})
    )
    return tuple(out)


def _layout(panel: Panel) -> tuple[str, tuple[str, ...]]:
    """What a chart is made of, besides its data: its title and its series."""
    return panel.title, tuple(panel.series)


class InfeasibilityCurve:
    """The live chart's points, (IPOPT iterations so far, inf_pr, inf_du), from a job's events."""

    def __init__(self) -> None:
        self.restart()

    def restart(self) -> None:
        self.points: list[tuple[int, float, float]] = []
        self._stage_key: tuple[Any, Any] | None = None  # (guess, stage) of the last iteration
        self._stage_offset = self._stage_last = 0  # iterations of the stages before it, its own

    def take(self, event: str, data: dict[str, Any]) -> None:
        if event == "state" and data.get("state") == "running" and self.points:
            # another delivery (its worker died): IPOPT starts over, and so does the curve,
            # which had been drawn back over the earlier one to x = 0
            self.restart()
        elif event == "iteration":
            self.points.append(
                (
                    self.ipopt_count(data),
                    max(float(data.get("inf_pr", 1.0)), 1e-20),
                    max(float(data.get("inf_du", 1.0)), 1e-20),
                )
            )

    def ipopt_count(self, data: dict[str, Any]) -> int:
        """IPOPT iterations so far over the job's stages and guesses: IPOPT counts from 0 in
        each stage, and the events are throttled (not one per iteration)."""
        key = (data.get("guess", 0), data.get("stage", 0))
        it = int(data.get("iteration", 0) or 0)
        if key != self._stage_key:
            self._stage_offset += self._stage_last
            self._stage_key, self._stage_last = key, 0
        self._stage_last = max(self._stage_last, it)
        return self._stage_offset + it

    def data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, log10 inf_pr, log10 inf_du (a linear axis: see the chart's comment)."""
        arr = np.asarray(self.points, dtype=np.float64)
        return arr[:, 0], np.log10(arr[:, 1]), np.log10(arr[:, 2])


class Session:
    """The state of one browser tab."""

    def __init__(self, app: ViewerApp, client: viser.ClientHandle):
        self.app = app
        self.client = client
        self.gui = client.gui
        self.scene = client.scene
        self.lock = threading.RLock()
        self.closed = threading.Event()
        self.live_stop = threading.Event()
        self.model: SceneModel | None = None
        self.result: PlanResult | None = None
        self.drawer: SceneDrawer | None = None
        self.panels: list[Panel] = []
        self.plot_handles: list[Any] = []
        self.plan_id: str | None = None
        self.snapshots = 0
        self.first_snapshot_at: float | None = None  # wall time of the first live snapshot
        self.live_scenario: Scenario | None = None  # what live snapshots are drawn with
        self.curve = InfeasibilityCurve()
        self._job_options: list[str] = []  # the dropdown's jobs, "id | scenario | state"
        self.playing = False
        self._camera_done = False
        self._last_plot = 0.0
        self._build_gui()
        client.camera.on_update(lambda _: self._aim_camera())
        self._player = threading.Thread(target=self._play_loop, daemon=True)
        self._player.start()

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        g = self.gui
        g.configure_theme(control_width="large", show_logo=False)
        self.title = g.add_markdown("### ecplan viewer")
        if self.app.api is not None:
            with g.add_folder("Jobs"):
                self.job_dropdown = g.add_dropdown("Recent", (NO_JOBS,))
                self.refresh_button = g.add_button("Refresh list")
                self.job_text = g.add_text("Job id", "")
                self.show_button = g.add_button("Show job")
            self.refresh_button.on_click(lambda _: self.refresh_jobs())
            self.show_button.on_click(lambda _: self._show_selected(self.job_text.value))
            self.job_dropdown.on_update(lambda _: self._show_selected(self.job_dropdown.value))
            with g.add_folder("Live"):
                # the button above the progress text: below it, it jumped a line up and down
                # as the text's lines wrapped, every iteration (a click could miss it)
                self.cancel_button = g.add_button("Cancel job", disabled=True)
                self.cancel_md = g.add_markdown("")
                self.live_md = g.add_markdown("no job selected")
                # log10 on a linear axis: uPlot's log axis labels its ticks with at most
                # three decimals, so that every tick below 1e-3 read "0"
                self.iter_plot = g.add_uplot(
                    data=(np.zeros(1), np.zeros(1), np.zeros(1)),
                    series=(
                        uplot.Series(label="IPOPT iterations so far"),
                        uplot.Series(label="log10 inf_pr", stroke="#d9534f", width=2),
                        uplot.Series(label="log10 inf_du", stroke="#2e86de", width=2),
                    ),
                    scales={"x": uplot.Scale(time=False), "y": uplot.Scale(auto=True)},
                    title="Infeasibility (log10)",
                    aspect=2.0,
                )
            self.cancel_button.on_click(lambda _: self.cancel_shown())
        with g.add_folder("Playback"):
            self.play_button = g.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.slider = g.add_slider("Time [s]", min=0.0, max=1.0, step=0.01, initial_value=0.0)
            self.speed = g.add_dropdown("Speed", SPEEDS, initial_value="1")
            self.loop = g.add_checkbox("Loop", True)
            self.forces_box = g.add_checkbox("Force arrows", True)
            self.ghost_box = g.add_checkbox("Suggested (ghost)", True)
        self.play_button.on_click(lambda _: self.toggle_play())
        self.slider.on_update(lambda _: self._slid())
        self.forces_box.on_update(lambda _: self._set_forces(self.forces_box.value))
        self.ghost_box.on_update(lambda _: self._set_ghost(self.ghost_box.value))
        self.plots_folder = g.add_folder("Plots")
        with self.plots_folder:
            self.plots_md = g.add_markdown("no plan loaded")
        with g.add_folder("Report"):
            self.report_md = g.add_markdown("no plan loaded")
        with g.add_folder("Export", expand_by_default=False):
            self.export_html_button = g.add_button("Download HTML")
            self.export_viser_button = g.add_button("Download .viser")
        self.export_html_button.on_click(lambda _: self._export("html"))
        self.export_viser_button.on_click(lambda _: self._export("viser"))

    def _slid(self) -> None:
        """The time box takes any number typed into it: held to [t_0, t_N], so that it
        shows the time drawn (at 5 s of a 2 s plan it had read 5, the scene at 2)."""
        t = float(self.slider.value)
        held = min(max(t, float(self.slider.min)), float(self.slider.max))
        if held != t:
            self.slider.value = held  # comes back here, in range
            return
        self.render(t)

    # ------------------------------------------------------------------ drawing
    def _aim_camera(self) -> None:
        """Look down the +z axis at the plan, once per tab. A client's camera can be set only
        after the browser reported it (before that the setters have nothing to work from)."""
        if self.model is None or self._camera_done:
            return
        try:
            set_camera(self.client.camera, self.model)
            # and viser's "Reset View" target, which the client also falls back to: at its
            # default (the origin, 2 m away) the view had jumped off a plan elsewhere
            set_camera(self.app.server.initial_camera, self.model)
            self._camera_done = True
        except (AssertionError, ValueError):
            log.debug("camera not synced yet", exc_info=True)

    def _set_model(self, model: SceneModel) -> None:
        with self.lock:
            old, self.model = self.drawer, model
            self.drawer = SceneDrawer(self.scene, model)
            self.drawer.show_forces = bool(self.forces_box.value)
            with self.app.server.atomic():  # the old scene goes as the new one comes: no
                if old is not None:  # frame without fingers between live snapshots
                    old.remove()
                self.drawer.build()
                self.drawer.set_ghost_visible(bool(self.ghost_box.value))
            if not self._camera_done:
                self._aim_camera()
            t0, t1 = float(model.t[0]), float(model.t[-1])
            self.slider.min, self.slider.max = t0, t1
            self.slider.step = max(round((t1 - t0) / 400, 4), 1e-4)
            t = float(np.clip(self.slider.value, t0, t1))
            self.render(t, force_plots=True)

    def render(self, t: float, force_plots: bool = False) -> None:
        with self.lock:
            if self.model is None or self.drawer is None:
                return
            frame = self.model.frame_at(t)
            with self.app.server.atomic():
                self.drawer.apply(frame)
            now = time.monotonic()
            if force_plots or not self.playing or now - self._last_plot > 0.1:
                self._last_plot = now
                for panel, h in zip(self.panels, self.plot_handles, strict=False):
                    h.data = with_time_marker(panel, t)

    def _set_forces(self, on: bool) -> None:
        if self.drawer is not None:
            self.drawer.show_forces = on
            self.render(float(self.slider.value))

    def _set_ghost(self, on: bool) -> None:
        if self.drawer is not None:
            self.drawer.set_ghost_visible(on)

    def _set_plots(self, traj: Trajectory, t: float) -> None:
        with self.lock:
            panels = [p for p in paper_panels(traj) if not p.empty]
            if panels and [_layout(p) for p in panels] == [_layout(p) for p in self.panels]:
                # the same charts (a live snapshot after another): new data in place, not
                # every chart removed and made again (they flickered, squeezed to a column)
                self.panels = panels
                for h, panel in zip(self.plot_handles, panels, strict=True):
                    h.data = with_time_marker(panel, t)
                return
            for h in self.plot_handles:
                h.remove()
            self.plot_handles = []
            self.panels = panels
            with self.plots_folder:
                for panel in self.panels:
                    self.plot_handles.append(
                        self.gui.add_uplot(
                            data=with_time_marker(panel, t),
                            series=_series(panel),
                            title=panel.title,
                            aspect=1.8,
                            scales={"x": uplot.Scale(time=False)},
                        )
                    )
            self.plots_md.content = " | ".join(p.title for p in self.panels) or "no plots"

    def show_result(self, result: PlanResult) -> None:
        with self.lock:
            self.result = result
            self.title.content = f"### ecplan viewer: {result.scenario.name}"
            self.report_md.content = report_markdown(result)
            model = SceneModel.from_result(result)
            self._set_plots(result.trajectory, float(self.slider.value))
            self._set_model(model)

    def show_snapshot(self, scenario: Scenario, traj: Trajectory) -> None:
        try:
            model = SceneModel(scenario, traj)
        except (ValueError, KeyError, IndexError):
            log.warning("cannot draw snapshot", exc_info=True)
            return
        with self.lock:
            self._set_plots(traj, float(self.slider.value))
            self._set_model(model)

    # ------------------------------------------------------------------ playback
    def toggle_play(self) -> None:
        self.playing = not self.playing
        at_end = self.model is not None and self.slider.value >= self.model.t[-1] - 1e-9
        if self.playing and at_end and self.model is not None:
            self.slider.value = float(self.model.t[0])
        if not self.playing:  # plots are throttled while playing: bring them up to date
            self.render(float(self.slider.value), force_plots=True)
        self.play_button.label = "Pause" if self.playing else "Play"
        self.play_button.icon = viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY

    def _play_loop(self) -> None:
        last = time.monotonic()
        while not self.closed.wait(1.0 / FPS):
            now = time.monotonic()
            dt, last = now - last, now
            if not self.playing or self.model is None:
                continue
            t0, t1 = float(self.model.t[0]), float(self.model.t[-1])
            t = float(self.slider.value) + dt * float(self.speed.value)
            if t > t1:
                if self.loop.value:
                    t = t0 + (t - t1) % max(t1 - t0, 1e-9)
                else:
                    t = t1
                    self.toggle_play()
            try:
                self.slider.value = t  # fires on_update -> render
            except Exception:  # noqa: BLE001 - the client went away
                return

    # ------------------------------------------------------------------ export
    def _export(self, kind: str) -> None:
        if self.result is None:
            self.client.add_notification(
                "Export", "No finished plan to export.", auto_close_seconds=4
            )
            return
        from web.export import record_plan

        result = self.result
        name = result.scenario.name

        def work() -> None:
            data = record_plan(result, as_html=kind == "html")
            payload = data.encode() if isinstance(data, str) else data
            self.client.send_file_download(f"{name}.{kind}", payload)

        threading.Thread(target=work, daemon=True).start()

    # ------------------------------------------------------------------ API mode
    def refresh_jobs(self) -> None:
        api = self.app.api
        if api is None:
            return
        try:
            plans = api.list_plans()
        except ApiError as exc:
            self.live_md.content = f"cannot list jobs: {exc}"
            return
        options = []
        for p in plans:
            pid = str(p.get("id") or p.get("plan_id") or p.get("job_id") or "")
            if not pid:
                continue
            sc = p.get("scenario_name") or p.get("scenario")
            sc = (
                sc
                if isinstance(sc, str)
                else (sc or {}).get("name", "")
                if isinstance(sc, dict)
                else ""
            )
            variant = overrides_text(p.get("overrides"), p.get("overrides_elided"))
            sc = f"{sc} ({variant})" if variant else sc
            options.append(f"{pid} | {sc} | {p.get('state', '?')}")
        with self.lock:
            self._job_options = options
            self._set_dropdown(tuple([CHOOSE_JOB, *options]) if options else (NO_JOBS,))

    _suppress_dropdown = False

    def _set_dropdown(self, options: tuple[str, ...] | None = None) -> None:
        """Set the job dropdown's options (if given) and point its value at the job shown, or
        at the placeholder, without triggering :meth:`_show_selected`."""
        shown = [o for o in self._job_options if o.split("|")[0].strip() == self.plan_id]
        self._suppress_dropdown = True
        try:
            if options is not None:
                self.job_dropdown.options = options
            opts = self.job_dropdown.options
            self.job_dropdown.value = shown[0] if shown and shown[0] in opts else opts[0]
        finally:
            self._suppress_dropdown = False

    def _show_selected(self, value: str) -> None:
        if self._suppress_dropdown:
            return
        pid = value.split("|")[0].strip()
        if pid and not pid.startswith("(") and pid != self.plan_id:
            self.watch(pid)

    def _clear_plan(self, title: str) -> None:
        """Forget the plan shown (scene, plots, report, result, infeasibility curve), before
        another job's: a cancelled job, or a failed one whose solve never ended, has no result
        to replace it, and the last job's plan and report had stayed under the new job's
        name."""
        with self.lock:
            if self.drawer is not None:
                self.drawer.remove()
            self.drawer, self.model, self.result = None, None, None
            for h in self.plot_handles:
                h.remove()
            self.plot_handles, self.panels = [], []
            self.plots_md.content = "no plan loaded"
            self.report_md.content = "no plan loaded"
            self.title.content = f"### ecplan viewer: {title}"
            self.iter_plot.data = (np.zeros(1), np.zeros(1), np.zeros(1))
            self.playing = False
            self.play_button.label, self.play_button.icon = "Play", viser.Icon.PLAYER_PLAY
            self._camera_done = False  # aimed again at the next job's plane

    def watch(self, plan_id: str) -> None:
        """Show a job: follow its events while it runs, then play back its result."""
        with self.lock:  # the job followed before stops drawing before this one is shown
            self.live_stop.set()
            self.live_stop = threading.Event()
        self._clear_plan(f"job {plan_id}")
        self.plan_id = plan_id
        self.snapshots = 0
        self.first_snapshot_at = None
        self.live_scenario = None
        self.curve = InfeasibilityCurve()
        self.cancel_md.content = ""
        self.cancel_button.disabled = True  # until the job's state is known
        stop = self.live_stop
        with self.lock:
            self._set_dropdown()  # the dropdown names the job shown (or none of them)
        threading.Thread(target=self._follow, args=(plan_id, stop), daemon=True).start()

    def cancel_shown(self) -> None:
        """Cancel the job shown (``DELETE /v1/plans/{id}``); its events then end it."""
        api, plan_id = self.app.api, self.plan_id
        if api is None or plan_id is None:
            return
        try:
            state = api.cancel_plan(plan_id).get("state", "?")
        except ApiError as exc:
            self.cancel_md.content = f"cannot cancel job `{plan_id}`: {exc}"
            return
        what = "cancelled" if state == "cancelled" else "cancel requested, stopping"
        self.cancel_md.content = f"job `{plan_id}`: {what}"

    def _follow(self, plan_id: str, stop: threading.Event) -> None:
        curve = self.curve  # this job's (watch made it): a job shown later has its own
        api = self.app.api
        assert api is not None
        try:
            plan = api.get_plan(plan_id)
        except ApiError as exc:
            self.live_md.content = f"job `{plan_id}`: {exc}"
            return
        state = str(plan.get("state", "?"))
        progress = plan.get("progress") if isinstance(plan.get("progress"), dict) else None
        scenario = api.scenario_of(plan)
        self.live_scenario = scenario
        self.live_md.content = live_markdown(plan_id, state, progress, self.snapshots)
        self.cancel_button.disabled = state in FINAL_STATES
        last_draw = 0.0
        try:
            for ev in api.events(plan_id, stop=stop):
                if stop.is_set() or self.closed.is_set():
                    return
                data = ev.data if isinstance(ev.data, dict) else {}
                curve.take(ev.event, data)
                if ev.event == "state":
                    state = str(data.get("state", state))
                elif ev.event == "iteration":
                    progress = data
                elif ev.event == "iterate":
                    traj = trajectory_of(ev.data)
                    if traj is not None:
                        self.snapshots += 1
                        if self.first_snapshot_at is None:
                            self.first_snapshot_at = time.time()
                        if scenario is not None and time.monotonic() - last_draw > 0.2:
                            last_draw = time.monotonic()
                            self.show_snapshot(scenario, traj)
                elif ev.event == "final":
                    state = str(data.get("state", "finished"))
                self._update_live(plan_id, state, progress)
        except ApiError as exc:
            self.live_md.content = f"job `{plan_id}`: {exc}"
            return
        note = ""
        try:
            plan = api.get_plan(plan_id)
            state = str(plan.get("state", state))
            note = str(plan.get("error") or plan.get("note") or "")  # why it failed, or a caveat
        except ApiError:
            pass
        # the tab may show another job by now (its result took a while): this one draws
        # nothing more; the earlier job's result had replaced the job shown
        with self.lock:
            if stop.is_set():
                return
            self._update_live(plan_id, state, progress, force=True, note=note)
        if state in FINAL_STATES and state != "cancelled":
            # a failed job keeps its report and, when the solve ran, its result (the time
            # limit, IPOPT's Invalid_Option): shown for diagnosis as not_converged's is
            try:
                result = api.get_result(plan_id)
            except (ApiError, ValueError) as exc:
                with self.lock:
                    if not stop.is_set() and state != "failed":
                        self.live_md.content += f"\n\nresult unavailable: {exc}"
                return
            with self.lock:
                if not stop.is_set():
                    self.show_result(result)

    def _update_live(
        self,
        plan_id: str,
        state: str,
        progress: dict[str, Any] | None,
        force: bool = False,
        note: str = "",
    ) -> None:
        now = time.monotonic()
        if not force and now - getattr(self, "_last_live", 0.0) < 0.2:
            return
        self._last_live = now
        self.live_md.content = live_markdown(plan_id, state, progress, self.snapshots, note)
        self.cancel_button.disabled = state in FINAL_STATES  # queued or running: cancellable
        if state in FINAL_STATES and self.cancel_md.content:
            self.cancel_md.content = f"job `{plan_id}`: {state}"  # no longer "stopping"
        if self.curve.points:
            self.iter_plot.data = self.curve.data()

    def close(self) -> None:
        self.closed.set()
        self.live_stop.set()


class ViewerApp:
    """``ViewerApp(result=...)`` shows one saved plan; ``ViewerApp(api=...)`` lists and streams
    the API's jobs. Each browser tab gets its own :class:`Session`."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        api: ApiClient | None = None,
        result: PlanResult | None = None,
        plan_id: str | None = None,
        verbose: bool = False,
    ):
        self.api = api
        self.result = result
        self.plan_id = plan_id
        self.sessions: dict[int, Session] = {}
        warnings.filterwarnings("ignore", message=CLOSED_TAB_WARNING, category=UserWarning)
        self.server = viser.ViserServer(host=host, port=port, label="ecplan", verbose=verbose)
        # y up, looking down +z, before any tab connects: a tab's camera then starts square
        # to the plane whatever it reports first (in API mode it had started viser's default,
        # and in one tab of four the aimed camera ended edge-on to the plane)
        prepare_server(self.server, SceneModel.from_result(result) if result is not None else None)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def url(self) -> str:
        host = self.server.get_host()
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host
        host = f"[{host}]" if ":" in host else host  # an IPv6 address in a URL
        return f"http://{host}:{self.server.get_port()}/"

    def _connect(self, client: viser.ClientHandle) -> None:
        s = Session(self, client)
        self.sessions[client.client_id] = s
        if self.result is not None:
            s.show_result(self.result)
        elif self.api is not None:
            s.refresh_jobs()
            if self.plan_id:
                s.watch(self.plan_id)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        s = self.sessions.pop(client.client_id, None)
        if s is not None:
            s.close()

    def stop(self) -> None:
        for s in list(self.sessions.values()):
            s.close()
        self.server.stop()

    def serve_forever(self) -> None:
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

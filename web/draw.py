"""Apply a :class:`web.scene.SceneModel` to a viser scene (``server.scene`` or ``client.scene``)."""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np
import viser

from web.scene import (
    NORMAL_COLOR,
    TANGENTIAL_COLOR,
    Frame,
    SceneModel,
    StaticNode,
)


def _disk(scene: viser.SceneApi, name: str, node: StaticNode, opacity: float | None = None) -> Any:
    g = node.geometry
    # add_cylinder's axis is +z: a disk lying in the plane.
    return scene.add_cylinder(
        name,
        radius=float(g["radius"]),
        height=float(g["height"]),
        color=node.color,
        radial_segments=48,
        opacity=opacity,
        position=(0.0, 0.0, 0.0),
    )


class SceneDrawer:
    """Creates the static nodes once, then moves the dynamic ones for each :class:`Frame`."""

    def __init__(self, scene: viser.SceneApi, model: SceneModel, prefix: str = "/plan"):
        self.scene = scene
        self.model = model
        self.prefix = prefix
        self.handles: dict[str, Any] = {}
        self.show_forces = True
        self.show_ghost = True

    def _n(self, name: str) -> str:
        return f"{self.prefix}{name}"

    def build(self) -> None:
        s = self.scene
        x0, x1, y0, y1 = self.model.bounds
        cx, cy = self.model.center
        size = 2 * math.ceil(max(x1 - x0, y1 - y0) * 0.75 * 10) / 10 + 0.2
        self.handles["/grid"] = s.add_grid(
            self._n("/grid"),
            width=size,
            height=size,
            plane="xy",
            cell_size=0.05,
            section_size=0.25,
            cell_color=(225, 225, 225),
            section_color=(190, 190, 190),
            position=(round(cx, 1), round(cy, 1), -0.02),
            shadow_opacity=0.0,
        )
        for node in self.model.static_nodes():
            name = self._n(node.name)
            g = node.geometry
            if node.kind in ("edge",):
                h = s.add_line_segments(
                    name, g["points"], colors=node.color, thickness=4.0, thickness_units="screen"
                )
            elif node.kind in ("path", "ghost_path"):
                h = s.add_line_segments(
                    name,
                    g["points"],
                    colors=node.color,
                    thickness=2.0 if node.kind == "path" else 3.0,
                    thickness_units="screen",
                )
            elif node.kind == "label":
                h = s.add_label(
                    name,
                    g["text"],
                    position=g["position"],
                    anchor="center-center",
                    font_screen_scale=1.2,
                )
            elif node.kind == "frame":
                h = s.add_frame(name, show_axes=False)
            elif node.kind == "object":
                h = _disk(s, name, node)
            elif node.kind == "ghost":
                h = _disk(s, name, node, opacity=0.35)
            elif node.kind == "mark":
                h = s.add_line_segments(
                    name, g["points"], colors=node.color, thickness=4.0, thickness_units="screen"
                )
            elif node.kind == "finger":
                h = s.add_icosphere(name, radius=float(g["radius"]), color=node.color)
                self.handles[node.name] = h  # before its child label (removal order)
                self.handles[node.name + "/label"] = s.add_label(
                    name + "/label", g["text"], position=(0.02, 0.02, 0.0), anchor="bottom-left"
                )
            else:  # pragma: no cover - a new kind without a drawer
                raise ValueError(f"no drawer for node kind {node.kind!r}")
            self.handles[node.name] = h
        for c, _, _ in self.model._contacts:
            for comp, color in (("normal", NORMAL_COLOR), ("tangential", TANGENTIAL_COLOR)):
                key = f"/forces/{c.name}/{comp}"
                self.handles[key] = s.add_arrows(
                    self._n(key),
                    points=np.zeros((1, 2, 3), dtype=np.float32),
                    colors=color,
                    shaft_radius=0.004 * self.model.extent,
                    head_radius=0.010 * self.model.extent,
                    head_length=0.02 * self.model.extent,
                    visible=False,
                )

    def apply(self, frame: Frame) -> None:
        for key, st in frame.nodes().items():
            h = self.handles.get(key)
            if h is None:
                continue
            if st.points is not None:
                visible = st.visible and self.show_forces
                if visible:
                    h.points = st.points
                h.visible = visible
            else:
                h.position = st.position
                h.wxyz = st.wxyz
                if key.startswith("/ghost/"):
                    h.visible = self.show_ghost

    def set_ghost_visible(self, visible: bool) -> None:
        self.show_ghost = visible
        for key, h in self.handles.items():
            if key.startswith(("/ghost/", "/ghost_paths/")):
                h.visible = visible

    def remove(self) -> None:
        for h in reversed(list(self.handles.values())):  # children before their parents
            with contextlib.suppress(Exception):  # already gone with its parent
                h.remove()
        self.handles.clear()


def prepare_server(server: Any, model: SceneModel | None) -> None:
    """The server-wide view, before anything is drawn: the plane is vertical (gravity along
    -y), so with +y as the scene's up direction a camera on +z looking at the plane is an
    ordinary, non-degenerate orbit view; new tabs and "Reset View" look at ``model``.

    Set once per server, never again per drawing: the browser puts its camera back on
    the initial camera whenever the scene's up direction is sent, and that went to the
    origin when it came before the plan's initial camera (the two travel in separate
    queues), seconds after the tab's camera had been aimed at a plan elsewhere."""
    server.scene.set_up_direction("+y")
    set_camera(server.initial_camera, model)


def set_camera(camera: Any, model: SceneModel | None) -> None:
    """Point a camera (client camera or ``server.initial_camera``) down the +z axis at the
    model's plane (None: at the origin, 2 m away), y up: the up direction first, so that
    the position and the point looked at are taken in that frame."""
    cam = model.camera() if model is not None else DEFAULT_CAMERA
    if hasattr(camera, "up_direction"):
        camera.up_direction = cam["up"]
    else:
        camera.up = cam["up"]
    camera.position = cam["position"]
    camera.look_at = cam["look_at"]


DEFAULT_CAMERA = {"position": (0.0, 0.0, 2.0), "look_at": (0.0, 0.0, 0.0), "up": (0.0, 1.0, 0.0)}

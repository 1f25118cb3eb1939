"""Self-contained recordings of a plan: a ``.viser`` file or a standalone HTML page (viser's
scene serializer) that plays offline with play/pause and a scrub bar."""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import rich
import viser

from web.draw import SceneDrawer, prepare_server
from web.scene import SceneModel
from worker.files import ensure_dir, replace_file
from worker.planning.result import PlanResult


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _quiet_viser() -> Iterator[None]:
    """viser prints its server's address panel and "Server stopped" through rich's global
    console whatever ``verbose`` says: silenced while the private server lives."""
    console = rich.get_console()
    was = console.quiet
    console.quiet = True
    try:
        yield
    finally:
        console.quiet = was


def record_plan(
    result: PlanResult, as_html: bool = True, fps: float = 20.0, speed: float = 1.0
) -> str | bytes:
    """Record the plan's playback, ``fps`` frames per second of plan time / ``speed``.

    Uses a private, loopback-only viser server (nobody connects to it): the serializer
    records the messages sent to its scene."""
    model = SceneModel.from_result(result)
    with _quiet_viser():
        return _record(model, as_html, fps, speed)


def _record(model: SceneModel, as_html: bool, fps: float, speed: float) -> str | bytes:
    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        prepare_server(server, model)
        drawer = SceneDrawer(server.scene, model)
        drawer.build()
        drawer.apply(model.frame_at(float(model.t[0])))
        rec = server.get_scene_serializer()
        n = max(int(np.ceil(model.duration * fps / speed)), 1)
        times = np.linspace(float(model.t[0]), float(model.t[-1]), n + 1)
        dt = model.duration / n / speed
        for t in times:
            drawer.apply(model.frame_at(float(t)))
            rec.insert_sleep(dt)
        return rec.as_html() if as_html else rec.serialize()
    finally:
        server.stop()


def export_plan(result: PlanResult, path: Path, fps: float = 20.0, speed: float = 1.0) -> Path:
    """Write ``path`` (``.html`` or ``.viser``)."""
    path = Path(path)
    kind = path.suffix.lower()
    if path.is_dir() or kind not in (".html", ".htm", ".viser"):
        what = "a directory" if path.is_dir() else repr(path.suffix or path.name)
        raise ValueError(f"{path}: export to a .html or .viser file, not {what}")
    ensure_dir(path.parent)  # before recording: the place first
    data = record_plan(result, as_html=kind != ".viser", fps=fps, speed=speed)
    replace_file(path, data.encode("utf-8") if isinstance(data, str) else data)
    return path

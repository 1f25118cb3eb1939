"""The paper-style static figure (matplotlib, Agg): a filmstrip of the scene at a few instants
above the three panels of Figs. 4/6/8 (finger normal forces, environment normal forces,
actual versus suggested object coordinate)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from web.plots import paper_panels, series_styles
from web.scene import (
    EDGE_COLOR,
    FINGER_COLORS,
    GHOST_COLOR,
    NORMAL_COLOR,
    PATH_COLOR,
    TANGENTIAL_COLOR,
    SceneModel,
    capsule_points,
)
from worker.files import ensure_dir
from worker.planning.result import PlanResult


def _c(rgb: tuple[int, int, int]) -> tuple[float, float, float]:
    return (rgb[0] / 255, rgb[1] / 255, rgb[2] / 255)


def scene_limits(model: SceneModel, times: np.ndarray) -> tuple[float, float, float, float]:
    """Bounds of the scene and of the force arrows drawn at ``times``, with the height at
    least a third of the width (a long floor would make flat, unreadable panels)."""
    x0, x1, y0, y1 = model.bounds
    for t in times:
        for a in model.frame_at(float(t)).arrows:
            if a.visible:
                x0, x1 = min(x0, a.tail[0]), max(x1, a.tail[0])
                y0, y1 = min(y0, a.tail[1]), max(y1, a.tail[1])
    h = max(y1 - y0, (x1 - x0) / 3)
    cy = 0.5 * (y0 + y1)
    return x0, x1, cy - h / 2, cy + h / 2


def _body(obj: Any, x: float, y: float, th: float, **style: Any) -> Any:
    """An object's shape at pose (x, y, θ), a matplotlib patch: a disk's circle, a capsule's
    stadium (it had been drawn as a disk of its size)."""
    from matplotlib.patches import Circle, Polygon

    if obj.type != "capsule":
        return Circle((x, y), obj.radius, lw=0, **style)
    c, s = np.cos(th), np.sin(th)
    pts = capsule_points(obj) @ np.array([[c, s], [-s, c]]) + [x, y]  # body frame +y axis
    return Polygon(pts, closed=True, lw=0, **style)


def draw_scene(  # noqa: ANN001 - matplotlib Axes
    ax, model: SceneModel, t: float, limits: tuple[float, float, float, float] | None = None
) -> None:
    """The planar scene at time t on a matplotlib axes."""
    from matplotlib.patches import FancyArrowPatch

    frame = model.frame_at(t)
    for e in model.scenario.edges():
        ax.plot([e.a[0], e.b[0]], [e.a[1], e.b[1]], color=_c(EDGE_COLOR), lw=2)
        ax.annotate(
            e.name,
            (0.5 * (e.a[0] + e.b[0]), 0.5 * (e.a[1] + e.b[1])),
            fontsize=7,
            xytext=(0, -9),
            textcoords="offset points",
            ha="center",
        )
    for name in model.object_names:
        obj = model._objects[name]
        r = obj.radius  # the rotation mark within the body (a capsule's size is its length)
        ghost = model.ghost_path(name)
        if ghost is not None:
            ax.plot(ghost[:, 0], ghost[:, 1], color=_c(GHOST_COLOR), lw=1, ls="--")
            ax.add_patch(_body(obj, *frame.ghost_poses[name], color=_c(GHOST_COLOR), alpha=0.3))
        ax.plot(
            model.coordinate(name, "x"), model.coordinate(name, "y"), color=_c(PATH_COLOR), lw=0.8
        )
        x, y, th = frame.object_poses[name]
        ax.add_patch(_body(obj, x, y, th, color=_c(model.object_color(name)), alpha=0.85))
        if len(model.object_names) > 1:
            ax.annotate(name, (x, y), fontsize=7, ha="center", va="center", color="white")
        ax.plot(
            [x, x + 0.95 * r * np.cos(th)], [y, y + 0.95 * r * np.sin(th)], color="white", lw=1.5
        )
    for i, (name, (x, y)) in enumerate(frame.fingers.items()):
        ax.plot(x, y, "o", ms=5, color=_c(FINGER_COLORS[i % len(FINGER_COLORS)]))
        ax.annotate(name, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    for a in frame.arrows:
        if not a.visible:
            continue
        tail = a.tail
        color = NORMAL_COLOR if a.component == "normal" else TANGENTIAL_COLOR
        ax.add_patch(
            FancyArrowPatch(
                tuple(tail),
                tuple(a.point),
                arrowstyle="->",
                mutation_scale=8,
                color=_c(color),
                lw=1.2,
            )
        )
    x0, x1, y0, y1 = limits or model.bounds
    pad = 0.05 * model.extent
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"t = {t:.2f} s", fontsize=8)


MAX_FRAMES = 24  # the strip is 3 in a frame wide
MIN_DPI, MAX_DPI = 20, 600


def figure_path(output: Path | str) -> Path:
    """Where the figure goes: ``output``, with ``.png`` added if it has no suffix; a
    ValueError for a format matplotlib cannot write or a directory."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(output)
    if out.is_dir():
        raise ValueError(f"{out} is a directory: name the figure's file, e.g. {out / 'figure.png'}")
    if not out.suffix:
        out = out.with_name(out.name + ".png")
    formats = FigureCanvasAgg(Figure()).get_supported_filetypes()
    if out.suffix[1:].lower() not in formats:
        raise ValueError(
            f"{out}: matplotlib cannot write {out.suffix!r} figures; one of "
            + ", ".join(f".{f}" for f in sorted(formats))
        )
    return out


def render_figure(result: PlanResult, output: Path, frames: int = 5, dpi: int = 120) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    output = figure_path(output)
    if not 1 <= frames <= MAX_FRAMES:
        raise ValueError(f"frames must be in [1, {MAX_FRAMES}], not {frames}")
    if not MIN_DPI <= dpi <= MAX_DPI:
        raise ValueError(f"dpi must be in [{MIN_DPI}, {MAX_DPI}], not {dpi}")
    ensure_dir(output.parent)  # before drawing
    model = SceneModel.from_result(result)
    panels = paper_panels(result.trajectory)
    fig = plt.figure(figsize=(max(3.0 * frames, 12.0), 8.0), constrained_layout=True)
    grid = fig.add_gridspec(2, 1, height_ratios=[1.0, 1.1])
    strip = grid[0].subgridspec(1, frames)
    times = np.linspace(float(model.t[0]), float(model.t[-1]), frames)
    limits = scene_limits(model, times)
    for i, t in enumerate(times):
        draw_scene(fig.add_subplot(strip[0, i]), model, float(t), limits)
    knots = np.asarray(result.trajectory.t, dtype=float)
    row = grid[1].subgridspec(1, len(panels))
    for j, panel in enumerate(panels):
        ax = fig.add_subplot(row[0, j])
        for (name, y), (color, dash) in zip(
            panel.series.items(), series_styles(panel), strict=True
        ):
            style = {"color": color, "linestyle": (0, dash) if dash else "-"}  # the browser's
            if panel.key != "coordinate" and len(y) == len(knots) - 1:
                # a value per interval: a step over the whole of each, [t_k, t_{k+1})
                ax.plot(knots, np.append(y, y[-1]), label=name, drawstyle="steps-post", **style)
            else:
                ax.plot(panel.x, y, label=name, **style)
        ax.set_title(panel.title, fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(panel.y_label)
        ax.grid(alpha=0.3)
        if panel.series:
            ax.legend(fontsize=7)
        else:  # a scene without fingers (a capsule sliding alone): said, not blank axes
            ax.text(0.5, 0.5, "none in this plan", ha="center", va="center", transform=ax.transAxes)
    r = result.report
    fig.suptitle(
        f"{result.scenario.name}: {'converged' if r.success else 'not converged'}, "
        f"{r.iterations} iterations, {r.wall_time_s:.1f} s, checks "
        f"{'passed' if result.checks.passed else 'FAILED'}",
        fontsize=10,
    )
    fig.savefig(output, dpi=dpi)
    plt.close(fig)
    return output

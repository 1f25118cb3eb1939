"""Data of the paper-style plots (Figs. 4, 6, 8), shared by the browser and the static figure.

Three panels:

1. normal forces of the fingers (per interval, at the interval midpoints);
2. normal forces (or impulses) of the environment edges;
3. actual versus suggested object coordinate (per knot).

:func:`with_time_marker` adds a vertical line at the playback time to a panel's data in a
form uPlot draws without per-frame configuration changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from web.scene import FINGER_COLORS
from worker.planning.result import Trajectory

PALETTE = [  # ten colours apart; series beyond them repeat a colour with another dash
    "#d9534f",
    "#2e86de",
    "#27ae60",
    "#8e44ad",
    "#e67e22",
    "#16a085",
    "#7f8c8d",
    "#c2185b",
    "#8d6e63",
    "#1a237e",
]
DASHES = [None, (8, 4), (2, 3), (10, 3, 2, 3)]
SUGGESTED_STYLE = ("#888888", (6, 4))  # a panel's dashed series: the suggested path


@dataclass
class Panel:
    key: str
    title: str
    x: np.ndarray
    series: dict[str, np.ndarray] = field(default_factory=dict)
    y_label: str = ""
    dashed: set[str] = field(default_factory=set)

    @property
    def empty(self) -> bool:
        return not self.series


def _midpoints(t: np.ndarray, n: int) -> np.ndarray:
    return (0.5 * (t[:-1] + t[1:]))[:n]


def force_panels(traj: Trajectory) -> tuple[Panel, Panel]:
    t = np.asarray(traj.t, dtype=float)
    fingers = Panel("fingers", "Finger normal forces [N]", _midpoints(t, len(t) - 1), y_label="N")
    env = Panel("environment", "Environment normal forces [N]", _midpoints(t, len(t) - 1))
    impulses = {"fingers": False, "environment": False}  # time-stepping: impulses, N s
    for c in traj.contacts:
        vals = np.asarray(c.normal, dtype=float)
        if vals.size != len(t) - 1:
            continue
        panel = fingers if c.kind == "finger" else env
        panel.series[c.name] = vals
        impulses[panel.key] |= c.quantity == "impulse"
    for panel, what in ((fingers, "Finger"), (env, "Environment")):
        if impulses[panel.key]:
            panel.title, panel.y_label = f"{what} normal impulses [N s]", "N s"
        else:
            panel.y_label = "N"
    return fingers, env


def coordinate_panel(traj: Trajectory, obj: str | None = None) -> Panel:
    """Actual versus suggested coordinates of ``obj`` (default: the first suggested object,
    else the first non-finger body). Without a suggestion, the actual x."""
    t = np.asarray(traj.t, dtype=float)
    bodies = {b.name: b for b in traj.bodies}
    if obj is None:
        obj = traj.suggested[0].object if traj.suggested else None
    if obj is None:
        obj = next((b.name for b in traj.bodies if b.kind != "point_finger"), None)
    panel = Panel("coordinate", "Object coordinate: actual vs suggested", t)
    if obj is None or obj not in bodies:
        return panel
    body = bodies[obj]
    q = np.asarray(body.q, dtype=float)
    comps = [s.component for s in traj.suggested if s.object == obj] or ["x"]
    units = {"x": "m", "y": "m", "theta": "rad"}
    for comp in comps:
        if comp in body.coordinates:
            panel.series[f"{obj}.{comp}"] = q[:, body.coordinates.index(comp)]
    for s in traj.suggested:
        if s.object == obj and len(s.values) == t.size:
            name = f"{obj}.{s.component} suggested"
            panel.series[name] = np.asarray(s.values, dtype=float)
            panel.dashed.add(name)
    panel.y_label = ", ".join(sorted({units[c] for c in comps}))
    panel.title = f"{obj}: actual vs suggested {'/'.join(comps)} [{panel.y_label}]"
    return panel


def paper_panels(traj: Trajectory) -> list[Panel]:
    fingers, env = force_panels(traj)
    return [fingers, env, coordinate_panel(traj)]


def with_time_marker(panel: Panel, t: float) -> tuple[np.ndarray, ...]:
    """uPlot data ``(x, *series, marker)`` with three samples inserted at x = t: every series
    interpolated there, and a marker series that runs along the panel's baseline and rises to
    its top at t (a vertical line; uPlot cannot take NaN gaps from viser's float arrays)."""
    x = panel.x
    ys = list(panel.series.values())
    if x.size == 0:
        return (np.zeros(1), *[np.zeros(1) for _ in ys], np.zeros(1))
    t = float(np.clip(t, x[0], x[-1]))
    allv = np.concatenate(ys) if ys else np.zeros(1)
    lo, hi = float(min(allv.min(), 0.0)), float(max(allv.max(), 0.0))
    if panel.key == "coordinate":  # a position: its own range, whatever its sign
        lo, hi = float(allv.min()), float(allv.max())
        if hi <= lo:  # constant: a band about it of its own size
            half = 0.05 * abs(lo) or 0.5
            lo, hi = lo - half, lo + half
    if hi <= lo:
        hi = lo + 1.0
    i = int(np.searchsorted(x, t, side="right"))
    xs = np.concatenate([x[:i], [t, t, t], x[i:]])
    out = [xs]
    for y in ys:
        yt = float(np.interp(t, x, y))
        out.append(np.concatenate([y[:i], [yt, yt, yt], y[i:]]))
    marker = np.full(xs.size, lo)
    marker[i + 1] = hi
    out.append(marker)
    return tuple(np.asarray(a, dtype=np.float64) for a in out)


def series_styles(panel: Panel) -> list[tuple[str, tuple[int, ...] | None]]:
    """Each series' colour ("#rrggbb") and dash pattern (on/off lengths; None: solid), the
    browser's and the static figure's alike: a finger's colour is its dot's in the scene,
    the panel's suggested path grey and dashed, every other series one of ``PALETTE``, with
    another dash once the colours repeat."""
    out: list[tuple[str, tuple[int, ...] | None]] = []
    for i, name in enumerate(panel.series):
        color, dash = PALETTE[i % len(PALETTE)], DASHES[(i // len(PALETTE)) % len(DASHES)]
        if panel.key == "fingers" and i < len(FINGER_COLORS):
            color = "#{:02x}{:02x}{:02x}".format(*FINGER_COLORS[i])
        if name in panel.dashed:
            color, dash = SUGGESTED_STYLE
        out.append((color, dash))
    return out

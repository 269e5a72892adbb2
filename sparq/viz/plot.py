"""Top-down matplotlib views of scenes, plans and perception failures."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PolyCollection

from sparq.planning.reward import CLASS_TITLES
from sparq.scene.geometry import lane_polygon
from sparq.scene.model import (
    HEADING, LANE_BOUNDARY, LENGTH, LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW, ROAD_EDGE, WIDTH, X, Y,
    Scene,
)

AGENT_COLORS = {0: "#3b6fb6", 1: "#d1495b", 2: "#8e5ea2", 3: "#7f7f7f"}  # vehicle, ped, cyclist, static
EGO_COLOR = "#2ca02c"
CLASS_COLORS = ("#2ca02c", "#ff7f0e", "#d62728")  # Safe, Risky, Critical
LIGHT_COLORS = {LIGHT_GREEN: "#2ca02c", LIGHT_YELLOW: "#f2c500", LIGHT_RED: "#d62728"}


def save_figure(fig: plt.Figure, path: Path, dpi: int = 90, **savefig_kwargs) -> Path:
    """Write ``fig`` to ``path`` (its folder created) atomically -- a temporary file in the same
    folder, then a rename, so a reader never sees half a PNG -- and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=dpi, **savefig_kwargs)
    plt.close(fig)
    tmp.replace(path)
    return path


def box_corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray,
                width: np.ndarray) -> np.ndarray:
    """``[..., 4, 2]`` corners of oriented boxes (front-left, front-right, rear-right, rear-left)."""
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = np.asarray(length) / 2, np.asarray(width) / 2
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
    lx = local[:, 0] * hl[..., None]
    ly = local[:, 1] * hw[..., None]
    cx = np.asarray(x)[..., None] + lx * c[..., None] - ly * s[..., None]
    cy = np.asarray(y)[..., None] + lx * s[..., None] + ly * c[..., None]
    return np.stack([cx, cy], axis=-1)


def _draw_map(ax: Axes, scene: Scene) -> None:
    m = scene.map
    lanes = m.polylines("lane")
    polys = [lane_polygon(c, w) for c, w in zip(lanes, m.lane_width)]
    polys += [p for p in m.polylines("area") if len(p) >= 3]
    ax.add_collection(PolyCollection(polys, facecolors="#e6e6e6", edgecolors="none", zorder=0))
    cws = m.polylines("crosswalk")
    if cws:
        ax.add_collection(PolyCollection(cws, facecolors="none", edgecolors="#9a9a9a", hatch="////",
                                         linewidths=0.6, zorder=1))
    lines = m.polylines("line")
    edges = [ln for ln, t in zip(lines, m.line_type) if t == ROAD_EDGE]
    bounds = [ln for ln, t in zip(lines, m.line_type) if t == LANE_BOUNDARY]
    ax.add_collection(LineCollection(edges, colors="#404040", linewidths=1.2, zorder=2))
    ax.add_collection(LineCollection(bounds, colors="#a0a0a0", linewidths=0.6, linestyles="--", zorder=2))
    ax.add_collection(LineCollection(lanes, colors="#c8c8c8", linewidths=0.5, linestyles=":", zorder=2))
    if len(scene.route):
        route = np.concatenate([m.lane(int(i)) for i in scene.route])
        ax.plot(route[:, 0], route[:, 1], color=EGO_COLOR, alpha=0.25, linewidth=4, zorder=2,
                solid_capstyle="round")
    light = scene.light_state_of_lane()[:, 0]
    for seg, lane in zip(m.stop_line_xy, m.stop_line_lane):
        ax.plot(seg[:, 0], seg[:, 1], color=LIGHT_COLORS.get(int(light[lane]), "#202020"),
                linewidth=2.5, zorder=3, solid_capstyle="butt")


def _draw_agents(ax: Axes, scene: Scene) -> None:
    A = scene.num_agents
    if A:
        now = scene.agents[:, -1]
        valid = scene.agents_valid[:, -1]
        corners = box_corners(now[:, X], now[:, Y], now[:, HEADING], now[:, LENGTH], now[:, WIDTH])
        colors = [AGENT_COLORS[int(t)] for t in scene.agents_type]
        ax.add_collection(PolyCollection(list(corners[valid]), facecolors=np.array(colors)[valid],
                                         edgecolors="black", linewidths=0.5, alpha=0.9, zorder=5))
        trails = [scene.agents[i, scene.agents_valid[i], :2] for i in range(A)]
        ax.add_collection(LineCollection([t for t in trails if len(t) > 1], colors="#555555",
                                         linewidths=0.8, alpha=0.6, zorder=4))
    e = scene.ego
    ax.plot(e[:, X], e[:, Y], color=EGO_COLOR, linewidth=1.2, zorder=6)
    ec = box_corners(e[-1, X], e[-1, Y], e[-1, HEADING], e[-1, LENGTH], e[-1, WIDTH])
    ax.add_patch(plt.Polygon(ec, facecolor=EGO_COLOR, edgecolor="black", linewidth=1.0, zorder=7))


def plot_scene(scene: Scene, plans: np.ndarray | None = None, plan_classes: np.ndarray | None = None,
               failure: np.ndarray | Sequence[float] | None = None, ax: Axes | None = None,
               extent: float | None = 60.0, title: str | None = None,
               candidate: int | None = None) -> Axes:
    """Draw ``scene`` top-down: lanes and road edges, crosswalks, stop lines coloured by their
    light at t0, agents as oriented boxes coloured by type with history trails, the ego in green.

    ``plans``: ``[N, T, >=2]`` trajectories (or a ``Plans`` object) drawn on top, coloured by
    ``plan_classes`` (0 Safe green, 1 Risky orange, 2 Critical red) when given; ``candidate``
    marks one plan as the one the ego would execute. ``failure``: ``[x, y, ...]`` of a
    monitor report, drawn as a red marker (with heading and box when given as a 7-state).
    ``extent``: half-width (m) of the view around the ego (None: whole map).
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 6))
    _draw_map(ax, scene)
    if plans is not None:
        traj, mask = (plans.traj, plans.mask) if hasattr(plans, "traj") else (np.asarray(plans), None)
        idx = np.arange(len(traj)) if mask is None else np.flatnonzero(mask)
        if plan_classes is None:
            cols = ["#1f77b4"] * len(idx)
        else:
            cols = [CLASS_COLORS[int(plan_classes[i])] for i in idx]
        order = np.argsort([-(int(plan_classes[i]) if plan_classes is not None else 0) for i in idx],
                           kind="stable")  # draw Critical first, Safe on top
        segs = [traj[idx[j], :, :2] for j in order]
        ax.add_collection(LineCollection(segs, colors=[cols[j] for j in order], linewidths=0.7,
                                         alpha=0.55, zorder=8))
        if candidate is not None:
            c = traj[candidate, :, :2]
            ax.plot(c[:, 0], c[:, 1], color="#00bcd4", linewidth=2.2, zorder=9, label="candidate")
        if plan_classes is not None:
            for k, name in enumerate(CLASS_TITLES):
                ax.plot([], [], color=CLASS_COLORS[k], label=name)
            ax.legend(loc="upper right", fontsize=7)
    _draw_agents(ax, scene)
    if failure is not None:
        f = np.asarray(failure, dtype=np.float64)
        if f.size >= 7:
            fc = box_corners(f[X], f[Y], f[HEADING], f[LENGTH], f[WIDTH])
            ax.add_patch(plt.Polygon(fc, facecolor="none", edgecolor="#d62728", linewidth=1.5,
                                     linestyle="--", zorder=10))
        ax.plot(f[0], f[1], marker="X", color="#d62728", markersize=11, markeredgecolor="black",
                zorder=11, label="monitor report")
    ex, ey = scene.ego[-1, X], scene.ego[-1, Y]
    if extent is not None:
        ax.set_xlim(ex - extent, ex + extent)
        ax.set_ylim(ey - extent, ey + extent)
    else:
        ax.autoscale_view()
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    return ax

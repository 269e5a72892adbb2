"""Filmstrip of one closed-loop episode: one row per arm, one column per moment (PNG)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sparq.evaluation.closed_loop.episode import Episode  # noqa: E402
from sparq.scene.model import HEADING, LENGTH, WIDTH, X, Y, Scene  # noqa: E402
from sparq.viz.plot import box_corners, plot_scene, save_figure  # noqa: E402


def pick_episode(per_episode: list[dict]) -> int:
    """Index of the episode where the arms differ most (some arm collides and another not first,
    then the spread of progress)."""
    def gap(i: int) -> tuple:
        m = per_episode[i]
        cols = [v["collision"] for v in m.values()]
        spread = max(v["progress"] for v in m.values()) - min(v["progress"] for v in m.values())
        return (max(cols) - min(cols), spread, -i)
    return max(range(len(per_episode)), key=gap)


def render_filmstrip(ep: Episode, out: Path, frames: int = 5, extent: float = 45.0) -> Path:
    """Draw ``frames`` moments of every arm of ``ep`` into ``out`` (written atomically)."""
    H = ep.history
    arms = list(ep.arms)
    T = len(next(iter(ep.arms.values())).accel)
    moments = np.linspace(0, T, frames).round().astype(int)
    fig, axes = plt.subplots(len(arms), frames, figsize=(2.6 * frames, 2.6 * len(arms)), squeeze=False)
    lo, hi = ep.spec.onset_step, ep.spec.onset_step + ep.spec.duration_steps
    missed_row = np.flatnonzero(ep.body_ids == ep.missed_id)
    for r, arm in enumerate(arms):
        rec = ep.arms[arm]
        for c, k0 in enumerate(moments):
            ax = axes[r, c]
            k = min(int(k0), int(rec.steps))  # an arm whose episode ended at a collision: its last moment
            w = slice(k, k + H)
            va = rec.agents_valid[:, w]
            keep = va[:, -1]
            scene = Scene(ego=rec.ego[w], route=ep.route, agents=rec.agents[keep][:, w] * va[keep][..., None],
                          agents_valid=va[keep], agents_type=ep.body_types[keep], agents_id=ep.body_ids[keep],
                          map=ep.map, light_lane=ep.light_lane, light_state=ep.light_state[:, k:k + 2], dt=ep.dt)
            plan = [p for p in rec.plans if p[0] <= k]
            traj = plan[-1][1][None, :, :2] if plan else None
            plot_scene(scene, ax=ax, extent=extent)
            if traj is not None:
                ax.plot(traj[0, :, 0], traj[0, :, 1], color="#1f77b4", linewidth=2.0, zorder=9)
            if len(missed_row) and arm != "perfect" and lo <= k < hi and rec.agents_valid[missed_row[0], k + H - 1]:
                s = rec.agents[missed_row[0], k + H - 1]
                ax.add_patch(plt.Polygon(box_corners(s[X], s[Y], s[HEADING], s[LENGTH], s[WIDTH]), facecolor="none",
                                         edgecolor="#d62728", linewidth=2.0, linestyle="--", zorder=12))
            repaired = bool(plan and plan[-1][2])
            crash = rec.collided and k == rec.collision_step
            ax.set_title(f"{arm}  t={k * ep.dt:.1f}s" + ("  repaired" if repaired else "")
                         + ("  COLLISION (end)" if crash else ""), fontsize=7, color="#d62728" if crash else "black")
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"episode {ep.spec.index} ({ep.provenance.get('source', '')}); red dashed: the agent perception "
                 f"misses ({lo * ep.dt:.1f}-{hi * ep.dt:.1f} s); blue: the executed plan", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return save_figure(fig, out)

"""Figures of the reachability baselines (``docs/images``):

- ``baselines_scene.png``: a synthetic scene with a missed agent, its FRT-3D and FRT-4D tubes at
  1, 3 and 5 s, and the plans coloured by the ground truth (rules on the monitored scene) and by
  each baseline's class (paper Fig. 3c);
- ``baselines_game_slice.png``: slices of the 2P-Game tube, the relative positions of the agent
  (in the ego frame) from which both can steer into a collision within the game's horizon.

    python -m sparq.evaluation.baselines.figures --out docs/images [--seed N] [key=value ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sparq.config import load_conf  # noqa: E402
from sparq.evaluation.baselines.build import config_from_overrides  # noqa: E402
from sparq.evaluation.baselines.config import BaselineConfig  # noqa: E402
from sparq.evaluation.baselines.query import game_step_values_reference  # noqa: E402
from sparq.evaluation.baselines.reachability import DISPLAY_NAMES, Report, make_baselines  # noqa: E402
from sparq.failures.injection import BRANCH_MISSED_AGENT, FailureConfig, sample_failures  # noqa: E402
from sparq.planning.labeller import Labeller, label_plans  # noqa: E402
from sparq.planning.tree import TreeConfig, build_tree  # noqa: E402
from sparq.scene.model import VEHICLE  # noqa: E402
from sparq.scenes.synthetic import SyntheticSource  # noqa: E402
from sparq.viz.plot import plot_scene, save_figure  # noqa: E402

TUBE_TIMES = (1.0, 3.0, 5.0)  # s
TUBE_COLORS = ("#fdd49e", "#fc8d59", "#d7301f")
MIN_SPEED = 5.0  # m/s, the missed vehicle shown moves at least this fast


def _pick_scene(src, tcfg, fcfg, seed: int | None):
    """A scene whose failure is a moving missed vehicle and whose ground truth has both Safe and
    Critical plans."""
    for s in ([seed] if seed is not None else range(200)):
        scene = src.scene(s).to_ego_frame()
        for f in sample_failures(scene, np.random.default_rng(s), fcfg, num=10):
            if (f.branch != BRANCH_MISSED_AGENT or f.agent_type != VEHICLE or np.hypot(*f.state[:2]) > 40
                    or np.hypot(*f.state[3:5]) < MIN_SPEED):
                continue
            perceived = f.perceived(scene)
            plans = build_tree(perceived, tcfg)
            truth = label_plans(scene, plans)
            c = truth.cls[plans.mask]
            if (c == 0).mean() > 0.1 and (c == 2).mean() > 0.1:
                return s, scene, f, perceived, plans, truth
    raise RuntimeError("no scene with a relevant missed agent found")


def _draw_tube(ax, table, pose, scale, dt, inflation):
    xs = table.lo[0] + table.spacing[0] * np.arange(table.sdf.shape[1])
    ys = table.lo[1] + table.spacing[1] * np.arange(table.sdf.shape[2])
    X, Y = np.meshgrid(xs * scale, ys * scale, indexing="ij")
    c, s = np.cos(pose[2]), np.sin(pose[2])
    GX, GY = pose[0] + c * X - s * Y, pose[1] + s * X + c * Y
    for t, col in zip(TUBE_TIMES[::-1], TUBE_COLORS[::-1]):
        k = int(round(t / dt))
        level = np.broadcast_to(inflation, (table.sdf.shape[0],))[k] / scale  # the query's inflation at step k
        ax.contourf(GX, GY, table.sdf[k], levels=[-1e9, level], colors=[col], alpha=0.45, zorder=7)
        ax.plot([], [], color=col, linewidth=6, alpha=0.6, label=f"tube by {t:g} s")


def scene_figure(out: Path, cfg: BaselineConfig, seed: int | None = None) -> Path:
    src = SyntheticSource.from_conf(load_conf("generator/synthetic"))
    tcfg = TreeConfig.from_conf(load_conf("planner/tree"))
    fcfg = FailureConfig.from_conf(load_conf("failure/paper"))
    s, scene, fail, perceived, plans, truth = _pick_scene(src, tcfg, fcfg, seed)
    baselines = make_baselines(cfg)
    lab = Labeller(perceived, plans)
    rep = Report.from_any(fail)
    fig, axes = plt.subplots(1, 4, figsize=(20, 5.6))
    plot_scene(perceived, plans, truth.cls, failure=fail.state, ax=axes[0], extent=45.0,
               title=f"ground truth (rules on the monitored scene), synthetic seed {s}")
    for ax, (name, b) in zip(axes[1:], baselines.items()):
        cls = b.labels(perceived, fail, plans, lab).cls
        plot_scene(perceived, plans, cls, failure=fail.state, ax=ax, extent=45.0,
                   title=f"{DISPLAY_NAMES[name]}: plans by class")
        if name == "frt3d":
            t = b.table(_agent(rep))
            _draw_tube(ax, t, rep.state[:3], max(rep.speed, 1e-6), cfg.plan_dt, b.tube_inflation(t, rep.speed))
        elif name == "frt4d":
            t = b.table(_agent(rep), rep.speed)
            _draw_tube(ax, t, rep.state[:3], 1.0, cfg.plan_dt, b.tube_inflation(t, rep.speed))
        ax.legend(loc="upper right", fontsize=7)
    fig.suptitle(f"Reachability baselines on a missed agent (reported speed {rep.speed:.1f} m/s); "
                 "tubes as queried (inflated by their margin), without the footprints", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out / "baselines_scene.png", dpi=110)


def _agent(rep: Report) -> str:
    from sparq.evaluation.baselines.config import TYPE_NAMES
    return TYPE_NAMES[rep.agent_type] or "vehicle"


def game_figure(out: Path, cfg: BaselineConfig, v_ego: float = 10.0, v_agent: float = 10.0) -> Path:
    b = make_baselines(cfg, names=("game",))["game"]
    table = b.table("vehicle")
    radius = 2 * 0.5 * np.hypot(4.6, 1.9)  # two cars' circumradii
    xs = np.linspace(-60, 60, 241)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    fig, axes = plt.subplots(1, 3, figsize=(16, 5), layout="constrained")
    for ax, psi, label in zip(axes, (np.pi, np.pi / 2, 0.0), ("head-on", "crossing from the right", "same direction")):
        agent = np.stack([X.ravel(), Y.ravel(), np.full(X.size, psi)], -1)
        ego = np.zeros((1, len(agent) + 1, 4))
        ego[..., 3] = v_ego
        V = game_step_values_reference(ego, agent, v_agent, table)[0].reshape(X.shape) - radius
        cf = ax.contourf(X, Y, V, levels=np.linspace(-10, 40, 11), cmap="RdYlGn", extend="both")
        ax.contour(X, Y, V, levels=[0.0], colors="black", linewidths=1.5)
        ax.plot(0, 0, marker=(3, 0, -90), markersize=14, color="#2ca02c")
        ax.set_title(f"{label} (heading difference {np.degrees(psi):.0f} deg)", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("agent x in the ego frame (m)")
        ax.set_ylabel("agent y (m)")
    fig.colorbar(cf, ax=axes, shrink=0.8, label="game value - collision radius (m); black: tube boundary")
    fig.suptitle(f"2P-Game backward reachable tube ({cfg.game.duration:g} s, both steering to collide), "
                 f"ego {v_ego:g} m/s, vehicle {v_agent:g} m/s", fontsize=11)
    return save_figure(fig, out / "baselines_game_slice.png", dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/images"))
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("overrides", nargs="*", help="key=value overrides of conf/baseline/default.yaml")
    args = ap.parse_args()
    cfg = config_from_overrides(args.overrides)
    args.out.mkdir(parents=True, exist_ok=True)
    print(scene_figure(args.out, cfg, args.seed))
    print(game_figure(args.out, cfg))


if __name__ == "__main__":
    main()

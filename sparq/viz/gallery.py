"""Render galleries of scenes, optionally with the planner's tree coloured by label.

    python -m sparq.viz.gallery --out docs/images/synthetic_gallery.png            # 8 synthetic scenes
    python -m sparq.viz.gallery --labelled --out docs/images/labelled_synthetic.png
    python -m sparq.viz.gallery --generator scenarionet --labelled \\
        --set 'paths=[../shared/data/scenarionet/*.pkl]' --seeds 0 40 80 120 \\
        --out docs/images/real_gallery.png

This is a command, not a pipeline stage: it may use every stage (``plot_scene`` itself only
needs a scene).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from hydra.utils import instantiate  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from sparq.config import load_conf  # noqa: E402
from sparq.viz.plot import plot_scene, save_figure  # noqa: E402


def render_gallery(out: Path, seeds: list[int], cols: int = 4, extent: float = 55.0,
                   generator: str = "synthetic", overrides: list[str] | None = None,
                   labelled: bool = False) -> Path:
    """Draw one panel per seed of a scene source and save atomically to ``out``. With
    ``labelled``, each panel shows the trajectory tree coloured Safe/Risky/Critical by the rule
    hierarchy on that scene, and the candidate plan."""
    gen = load_conf(f"generator/{generator}")
    if overrides:
        gen = OmegaConf.merge(gen, OmegaConf.from_dotlist(overrides))
    source = instantiate(gen)
    if labelled:
        from sparq.planning.labeller import Labeller
        from sparq.planning.tree import TreeConfig, build_tree
        tree_cfg = TreeConfig.from_conf(load_conf("planner/tree"))
    rows = -(-len(seeds) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    for ax, seed in zip(axes.flat, seeds):
        scene = source.scene(seed)
        title = f"{scene.log_id[:24]} (seed {seed}, {scene.num_agents} agents, {scene.ego_speed:.1f} m/s)"
        if labelled:
            scene = scene.to_ego_frame()
            plans = build_tree(scene, tree_cfg).as_plans()
            labels = Labeller(scene, plans).labels()
            plot_scene(scene, plans=plans, plan_classes=labels.cls, candidate=labels.candidate, ax=ax,
                       extent=extent, title=title)
        else:
            plot_scene(scene, ax=ax, extent=extent, title=title)
    for ax in list(axes.flat)[len(seeds):]:
        ax.axis("off")
    fig.tight_layout()
    return save_figure(fig, out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("docs/images/synthetic_gallery.png"))
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    p.add_argument("--generator", default="synthetic", help="a config of conf/generator/")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   help="generator config override KEY=VALUE (repeatable)")
    p.add_argument("--labelled", action="store_true", help="draw the tree coloured by label")
    p.add_argument("--cols", type=int, default=4)
    args = p.parse_args()
    out = render_gallery(args.out, args.seeds, cols=args.cols, generator=args.generator,
                         overrides=args.overrides, labelled=args.labelled)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

"""Render a gallery of synthetic scenes: ``python -m sparq.viz.gallery --out FILE``."""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from sparq.config import load_conf  # noqa: E402
from sparq.viz.plot import plot_scene  # noqa: E402


def render_gallery(out: Path, seeds: list[int], cols: int = 4, extent: float = 55.0) -> Path:
    """Draw one panel per seed of the default synthetic source and save atomically to ``out``."""
    source = instantiate(load_conf("generator/synthetic"))
    rows = -(-len(seeds) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    for ax, seed in zip(axes.flat, seeds):
        scene = source.scene(seed)
        plot_scene(scene, ax=ax, extent=extent,
                   title=f"{scene.log_id} (seed {seed}, {scene.num_agents} agents, "
                         f"ego {scene.ego_speed:.1f} m/s)")
    for ax in list(axes.flat)[len(seeds):]:
        ax.axis("off")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(out)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("docs/images/synthetic_gallery.png"))
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    args = p.parse_args()
    print(f"wrote {render_gallery(args.out, args.seeds)}")


if __name__ == "__main__":
    main()

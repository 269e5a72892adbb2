"""Dataset report: reward histogram (paper Fig. 5), class shares, per-branch and per-rule
statistics as JSON and PNG, plus rendered samples.

    python -m sparq.dataset.report DIR [--samples 4]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from sparq.dataset.manifest import iter_shard, load_manifest, shard_entries
from sparq.dataset.shards import atomic_write_text, iter_raw_groups
from sparq.dataset.stats import HIST_EDGES, shares
from sparq.planning.reward import CLASS_TITLES

RULE_NAMES = ("collision", "offroad", "traffic_light", "speed_limit", "progression",
              "route_centerline_distance", "route_alignment")


def report_data(manifest: dict[str, Any]) -> dict[str, Any]:
    st = manifest["stats"]
    plans, samples = st["plans"], st["samples"]
    return {
        "samples": samples, "plans": plans,
        "class_shares": dict(zip(CLASS_TITLES, shares(st["class_counts"]))),
        "candidate_class_shares": dict(zip(CLASS_TITLES, shares(st["candidate_class_counts"]))),
        "branch_samples": st["branch_samples"],
        "branch_class_shares": {b: dict(zip(CLASS_TITLES, shares(v))) for b, v in st["branch_class_counts"].items()},
        "branch_candidate_class_shares": {b: dict(zip(CLASS_TITLES, shares(v)))
                                          for b, v in st["branch_candidate_class_counts"].items()},
        "rule_violation_rates": {r: (v / plans if plans else 0.0) for r, v in zip(RULE_NAMES, st["rule_violations"])},
        "candidate_rule_violation_rates": {r: (v / samples if samples else 0.0)
                                           for r, v in zip(RULE_NAMES, st["candidate_rule_violations"])},
    }


def plot_report(manifest: dict[str, Any], out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sparq.viz import save_figure

    st = manifest["stats"]
    data = report_data(manifest)
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    centres = (HIST_EDGES[:-1] + HIST_EDGES[1:]) / 2
    ax = axes[0]
    ax.bar(centres, st["reward_hist"], width=1.0, color="#4c72b0", label="all plans")
    ax.bar(centres, st["candidate_reward_hist"], width=1.0, color="#dd8452", alpha=0.8, label="candidate plans")
    for thr in (150, 225):
        ax.axvline(thr, color="black", linestyle="--", linewidth=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("rule-hierarchy reward R")
    ax.set_ylabel("plans")
    ax.set_title("Reward distribution (Critical < 150 <= Risky <= 225 < Safe)")
    ax.legend()
    ax = axes[1]
    groups = ["all plans", "candidates"] + [f"cand. {b}" for b in data["branch_candidate_class_shares"]]
    vals = [list(data["class_shares"].values()), list(data["candidate_class_shares"].values())]
    vals += [list(v.values()) for v in data["branch_candidate_class_shares"].values()]
    bottom = np.zeros(len(groups))
    for c, color in zip(range(3), ("#2ca02c", "#ff7f0e", "#d62728")):
        h = np.array([v[c] for v in vals])
        ax.bar(groups, h, bottom=bottom, color=color, label=CLASS_TITLES[c])
        bottom += h
    ax.set_ylabel("share")
    ax.set_title("Class shares")
    ax.tick_params(axis="x", labelrotation=20, labelsize=8)
    ax.legend(fontsize=8)
    ax = axes[2]
    y = np.arange(len(RULE_NAMES))
    ax.barh(y - 0.2, list(data["rule_violation_rates"].values()), height=0.4, label="all plans")
    ax.barh(y + 0.2, list(data["candidate_rule_violation_rates"].values()), height=0.4, label="candidates")
    ax.set_yticks(y, RULE_NAMES, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("violation rate")
    ax.set_title("Per-rule violations")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, out)


def render_samples(out_dir: Path, out: Path, count: int = 4, split: str = "val") -> None:
    """Perceived scene, failure marker and plans coloured by their label, for ``count`` samples
    (one per scene: of ``split``, then of train when it has fewer scenes)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sparq.failures import BRANCH_NAMES
    from sparq.viz import plot_scene, save_figure

    entries = shard_entries(out_dir, split) + shard_entries(out_dir, "train")
    picked = []
    # one failure per scene, shard after shard, each shard checked against its manifest entry
    for group in (g for e in entries for g in iter_shard(e["path"], record=e)):
        if len(picked) >= count:
            break
        # Prefer failures whose candidate plan is not Safe: they are the interesting ones.
        ks = np.argsort(-(group.labels["cls"][np.arange(group.num_failures), group.labels["candidate"]]), kind="stable")
        picked.append((group, int(ks[0])))
    fig, axes = plt.subplots(1, len(picked), figsize=(4.6 * len(picked), 4.6), squeeze=False)
    for ax, (g, k) in zip(axes.flat, picked):
        lab = g.labels
        fail = lab["failure"][k]
        state = [fail[0], fail[1], fail[2], 0, 0, fail[4], fail[5]] if fail[7] >= 0.5 else None  # a false report: none
        plot_scene(g.perceived_scene(k), plans=g.plans, plan_classes=lab["cls"][k], failure=state,
                   candidate=int(lab["candidate"][k]), ax=ax, extent=50,
                   title=f"{g.key} failure {k} ({BRANCH_NAMES[int(lab['branch'][k])]})")
    fig.tight_layout()
    save_figure(fig, out)


def write_report(out_dir: Path, samples: int = 4, images_dir: Path | None = None) -> dict[str, Path]:
    out_dir = Path(out_dir)
    manifest = load_manifest(out_dir)
    for entry in manifest["shards"]:  # the statistics stand for these shards only if they are intact
        for _ in iter_raw_groups(out_dir / entry["path"], entry):  # size, sha256, group count, split
            pass
    dest = Path(images_dir) if images_dir else out_dir / "report"
    dest.mkdir(parents=True, exist_ok=True)
    paths = {"json": dest / "report.json", "png": dest / "report.png", "samples": dest / "samples.png"}
    atomic_write_text(paths["json"], json.dumps(report_data(manifest), indent=1))
    plot_report(manifest, paths["png"])
    if samples > 0:
        render_samples(out_dir, paths["samples"], samples)
    return paths


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", type=Path, help="dataset directory (holds manifest.json)")
    p.add_argument("--samples", type=int, default=4, help="samples to render (0: none)")
    p.add_argument("--images-dir", type=Path, default=None, help="where to write (default DIR/report)")
    a = p.parse_args()
    for k, v in write_report(a.out_dir, a.samples, a.images_dir).items():
        print(f"{k}: {v}")


if __name__ == "__main__":
    main()

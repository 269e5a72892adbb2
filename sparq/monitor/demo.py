"""One scene through the runtime monitor, drawn: plans coloured by predicted class, the candidate,
the monitor report and the repaired plan, beside the true classes on the monitored scene.

    python -m sparq.monitor.demo MODEL [--out docs/images/monitor_demo.png] [--backend onnx]

``MODEL``: a bundle directory (``python export.py``) or a Lightning ``.ckpt``. The scene is the
first synthetic scene (seeds from ``--seed``) with a missed-agent failure within 40 m (paper Algorithm 1,
``conf/failure/paper.yaml``) under which the planner's candidate is predicted not Safe, so that a
repair is shown; the planner is the trajectory tree on the perceived scene
(``conf/planner/tree.yaml``), its ranking the rule-hierarchy reward there.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from sparq.config import load_conf  # noqa: E402
from sparq.failures import BRANCH_MISSED_AGENT, FailureConfig, sample_failures  # noqa: E402
from sparq.monitor.monitor import SparqMonitor  # noqa: E402
from sparq.monitor.repair import choose_repair  # noqa: E402
from sparq.planning.labeller import Labeller  # noqa: E402
from sparq.planning.tree import TreeConfig, build_tree  # noqa: E402
from sparq.scenes.synthetic import SyntheticSource  # noqa: E402
from sparq.planning.reward import CLASS_TITLES  # noqa: E402
from sparq.viz.plot import plot_scene, save_figure  # noqa: E402


def find_case(monitor: SparqMonitor, seed: int, tries: int, view: float = 40.0):
    """The first (seed, scene, failure, plans, ...) with a missed agent within ``view`` m of the ego
    whose candidate is predicted not Safe (else the first with a missed agent in view)."""
    gen = OmegaConf.to_container(load_conf("generator/synthetic"), resolve=True)
    gen.pop("_target_", None)
    source = SyntheticSource(**gen)
    fcfg = FailureConfig.from_conf(load_conf("failure/paper"))
    tree_cfg = TreeConfig.from_conf(load_conf("planner/tree"))
    fallback = None
    for s in range(seed, seed + tries):
        scene = source.scene(s).to_ego_frame()
        for f in sample_failures(scene, np.random.default_rng(s), fcfg, num=10):
            if f.branch != BRANCH_MISSED_AGENT or np.abs(f.state[:2]).max() > view:
                continue  # a missed agent in view
            perceived = f.perceived(scene)
            plans = build_tree(perceived, tree_cfg).as_plans()
            planner = Labeller(perceived, plans).labels()
            report = f.network_vector()
            scores = monitor.score(perceived, report, plans, planner_labels=planner)
            case = (s, scene, f, perceived, plans, planner, report, scores)
            if scores.classes[planner.candidate] != 0:
                return case
            fallback = fallback or case
            break
    if fallback is None:
        raise RuntimeError(f"no missed-agent failure in seeds {seed}..{seed + tries - 1}")
    return fallback


def render(model: Path, out: Path, backend: str, seed: int = 0, tries: int = 60) -> Path:
    monitor = SparqMonitor.load(model, backend=backend)
    s, scene, f, perceived, plans, planner, report, scores = find_case(monitor, seed, tries)
    cand = planner.candidate
    t = time.perf_counter()
    scores = monitor.score(perceived, report, plans, planner_labels=planner)
    fix = choose_repair(scores.classes, scores.p_critical, planner.reward, cand, scores.mask)
    ms = (time.perf_counter() - t) * 1e3
    truth = Labeller(f.monitored(scene), plans).labels()
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.5))
    titles = (f"SPARQ ({backend}, {ms:.0f} ms): candidate {CLASS_TITLES[scores.classes[cand]]}, "
              f"repair -> plan {fix.index} ({CLASS_TITLES[fix.cls]}, {fix.reason})",
              f"true classes on the monitored scene: candidate {CLASS_TITLES[truth.cls[cand]]}, "
              f"repaired plan {CLASS_TITLES[truth.cls[fix.index]]}")
    for ax, shown, cls, title in zip(axes, (perceived, f.monitored(scene)), (scores.classes, truth.cls), titles):
        plot_scene(shown, plans=plans, plan_classes=cls, failure=f.state, ax=ax, extent=45.0,
                   candidate=cand, title=title)
        r = plans.traj[fix.index, :, :2]
        ax.plot(r[:, 0], r[:, 1], color="#1a1aff", linewidth=2.6, linestyle="--", zorder=12, label="repaired plan")
        ax.legend(loc="upper right", fontsize=7)
    src = monitor.info.get("checkpoint")
    src = src.get("name") if isinstance(src, dict) else Path(str(src)).name
    fig.suptitle(f"synthetic seed {s}: {scene.num_agents} agents, the reported (missed) agent dashed red; "
                 f"{plans.num_valid} plans; model {src}", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path, help="a bundle directory or a .ckpt")
    p.add_argument("--out", type=Path, default=Path("docs/images/monitor_demo.png"))
    p.add_argument("--backend", default=None, help="eager, compile, pt2 or onnx (default: conf/monitor)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print(f"wrote {render(args.model, args.out, args.backend, args.seed)}")


if __name__ == "__main__":
    main()

"""Query speed of the reachability baselines (FRT-3D, FRT-4D, 2P-Game) per scene.

For synthetic scenes (ego frame) with the trajectory tree's plans (up to 256 x 50 steps) and one
injected failure each (paper Algorithm 1; scenes whose failure is not a missed or borrowed agent
still get its report), prints the medians over scenes of:

- the baseline's own query: the collision column against the reported agent (table look-up of
  every plan step and covering circle; for the game also the predictor of the reported agent);
- the baseline's labels given a labeller of the perceived scene (query + reward + classes), and
  the labeller itself (the rules on the perceived scene, shared by all baselines and SPARQ's
  ground truth);
- the class shares of each baseline over all valid plans.

Tables come from the cache (built first if missing: see ``python -m sparq.evaluation.baselines.build``).

    OMP_NUM_THREADS=1 python benchmarks/bench_baselines.py [--scenes 50] [--cache-dir DIR]
"""

from __future__ import annotations

import argparse

import numpy as np

from bench_labelling import median_ms  # noqa: E402  (benchmarks/ is the script's folder)
from sparq.config import load_conf
from sparq.evaluation.baselines import BaselineConfig, make_baselines
from sparq.failures.injection import FailureConfig, sample_failures
from sparq.planning.labeller import Labeller
from sparq.planning.tree import TreeConfig, build_tree
from sparq.scenes.synthetic import SyntheticSource


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=50)
    ap.add_argument("--reps", type=int, default=20, help="runs per timing (median)")
    ap.add_argument("--cache-dir", default=None, help="table cache (default: baseline.cache_dir)")
    args = ap.parse_args()
    conf = load_conf("baseline/default")
    if args.cache_dir:
        conf.cache_dir = args.cache_dir
    cfg = BaselineConfig.from_conf(conf)
    baselines = {k: b.prepare() for k, b in make_baselines(cfg).items()}
    src = SyntheticSource.from_conf(load_conf("generator/synthetic"))
    tcfg = TreeConfig.from_conf(load_conf("planner/tree"))
    fcfg = FailureConfig.from_conf(load_conf("failure/paper"))
    query = {k: [] for k in baselines}
    labels = {k: [] for k in baselines}
    shares = {k: np.zeros(3) for k in baselines}
    lab_ms, plan_counts = [], []
    for seed in range(args.scenes):
        scene = src.scene(seed).to_ego_frame()
        fail = sample_failures(scene, np.random.default_rng(seed), fcfg, num=1)[0]
        perceived = fail.perceived(scene)
        plans = build_tree(perceived, tcfg)
        plan_counts.append(plans.num_valid)
        lab = Labeller(perceived, plans)
        lab_ms.append(median_ms(lambda: Labeller(perceived, plans), max(1, args.reps // 2)))
        for k, b in baselines.items():
            b.collision_column(perceived, fail, plans)  # first call compiles / loads the kernels
            query[k].append(median_ms(lambda: b.collision_column(perceived, fail, plans), args.reps))
            labels[k].append(median_ms(lambda: b.labels(perceived, fail, plans, lab), args.reps))
            cls = b.labels(perceived, fail, plans, lab).cls[plans.mask]
            shares[k] += np.bincount(cls, minlength=3)
    print(f"{args.scenes} synthetic scenes, plans per scene median {np.median(plan_counts):.0f} x {cfg.plan_steps} steps")
    print(f"labeller of the perceived scene (shared): median {np.median(lab_ms):.2f} ms")
    for k in baselines:
        q, lb = np.array(query[k]), np.array(labels[k])
        s = shares[k] / shares[k].sum()
        print(f"{k:6s} query median {np.median(q):.3f} ms  p90 {np.quantile(q, 0.9):.3f} ms | labels given the "
              f"labeller median {np.median(lb):.3f} ms | Safe/Risky/Critical {s[0]:.1%} / {s[1]:.1%} / {s[2]:.1%}")


if __name__ == "__main__":
    main()

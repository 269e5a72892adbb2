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

    OMP_NUM_THREADS=1 python benchmarks/bench_baselines.py [--scenes 50] [--vehicles-only] [key=value ...]
"""

from __future__ import annotations

import argparse

import numpy as np

from bench_labelling import median_ms  # noqa: E402  (benchmarks/ is the script's folder)
from sparq.config import load_conf
from sparq.evaluation.baselines import make_baselines
from sparq.evaluation.baselines.build import config_from_overrides
from sparq.failures.injection import FailureConfig, sample_failures
from sparq.planning.labeller import Labeller
from sparq.planning.tree import TreeConfig, build_tree
from sparq.scene.model import VEHICLE
from sparq.scenes.synthetic import SyntheticSource


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=50)
    ap.add_argument("--reps", type=int, default=20, help="runs per timing (median)")
    ap.add_argument("overrides", nargs="*", help="key=value overrides of conf/baseline/default.yaml")
    ap.add_argument("--vehicles-only", action="store_true",
                    help="only scenes whose report is a vehicle (needs only the vehicle tables)")
    args = ap.parse_args()
    cfg = config_from_overrides(args.overrides)
    baselines = make_baselines(cfg)
    if not args.vehicles_only:
        for b in baselines.values():
            b.prepare()
    src = SyntheticSource.from_conf(load_conf("generator/synthetic"))
    tcfg = TreeConfig.from_conf(load_conf("planner/tree"))
    fcfg = FailureConfig.from_conf(load_conf("failure/paper"))
    query = {k: [] for k in baselines}
    labels = {k: [] for k in baselines}
    shares = {k: np.zeros(3) for k in baselines}
    lab_ms, plan_counts = [], []
    seed = -1
    while len(plan_counts) < args.scenes:
        seed += 1
        scene = src.scene(seed).to_ego_frame()
        fail = sample_failures(scene, np.random.default_rng(seed), fcfg, num=1)[0]
        if args.vehicles_only and fail.agent_type != VEHICLE:
            continue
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
    print(f"{args.scenes} synthetic scenes (seeds 0..{seed}){' with a vehicle report' if args.vehicles_only else ''}, plans per scene median {np.median(plan_counts):.0f} x {cfg.plan_steps} steps")
    print(f"labeller of the perceived scene (shared): median {np.median(lab_ms):.2f} ms")
    for k in baselines:
        q, lb = np.array(query[k]), np.array(labels[k])
        s = shares[k] / shares[k].sum()
        print(f"{k:6s} query median {np.median(q):.3f} ms  p90 {np.quantile(q, 0.9):.3f} ms | labels given the "
              f"labeller median {np.median(lb):.3f} ms | Safe/Risky/Critical {s[0]:.1%} / {s[1]:.1%} / {s[2]:.1%}")


if __name__ == "__main__":
    main()

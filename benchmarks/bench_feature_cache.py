"""What the content-keyed feature cache costs on the runtime path (docs/benchmarks.md).

    OMP_NUM_THREADS=1 python benchmarks/bench_feature_cache.py [--scenes 20] [--reps 30]

For synthetic scenes with their trajectory trees (~256 plans): the time of ``build_features``
for the same scene and plans again (a cache hit: the keys compare the plans', route's, lights'
and map's bytes), after an in-place edit of the plan buffer (a miss: plan features recomputed),
and with no cache at all, interleaved in one process so that machine drift hits all alike.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--reps", type=int, default=30)
    a = p.parse_args()
    from sparq.config import load_conf
    from sparq.models.features import FeatureCache, FeatureConfig, build_features
    from sparq.planning.tree import TreeConfig, build_tree
    from sparq.scenes.synthetic import SyntheticSource

    src = SyntheticSource.from_conf(load_conf("generator/synthetic"))
    cfg = FeatureConfig.from_conf(load_conf("model/features/default"))
    tree_cfg = TreeConfig.from_conf(load_conf("planner/tree"))
    report = None
    t = {"hit": [], "edited": [], "none": []}
    plans_n = []
    for seed in range(a.scenes):
        scene = src.scene(seed)
        plans = build_tree(scene, tree_cfg).as_plans()
        plans_n.append(int(plans.mask.sum()))
        cache = FeatureCache()
        build_features(scene, report, plans, cfg, cache)
        traj = plans.traj.copy()
        traj.flags.writeable = True
        from sparq.planning.plans import Plans
        buf = Plans(traj=traj, mask=plans.mask.copy())
        build_features(scene, report, buf, cfg, cache)
        for r in range(a.reps):
            s = time.perf_counter()
            build_features(scene, report, buf, cfg, cache)
            t["hit"].append(time.perf_counter() - s)
            buf.traj[:, :, 0] += 1e-3 if r % 2 == 0 else -1e-3  # the planner reuses its buffer
            s = time.perf_counter()
            build_features(scene, report, buf, cfg, cache)
            t["edited"].append(time.perf_counter() - s)
            s = time.perf_counter()
            build_features(scene, report, buf, cfg, None)
            t["none"].append(time.perf_counter() - s)
    print(f"{a.scenes} synthetic scenes, {np.mean(plans_n):.0f} valid plans on average, {a.reps} calls each")
    for k, v in t.items():
        v = np.asarray(v) * 1e3
        print(f"  {k:<7} median {np.median(v):.3f} ms, p90 {np.quantile(v, 0.9):.3f} ms")


if __name__ == "__main__":
    main()

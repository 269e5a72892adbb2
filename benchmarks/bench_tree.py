"""Trajectory-tree benchmark: milliseconds per scene and plan counts.

Run single-threaded for comparable figures::

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 python benchmarks/bench_tree.py

Scenes: hand-built ones of several kinds (straight roads with 1-4 lanes, lane ends, curves,
stopped / slow / fast ego) and, when ``sparq.scenes.synthetic`` is available, ``--synthetic``
synthetic scenes (default 200). For each scene the map's lane graph (``LaneIndex`` + straightest
successors, shared with the predictors and the rules) is built first and timed separately;
``first`` is the first ``build_tree`` call on the scene (it also builds the lane chains the tree
needs: in a dataset run, where every scene has its own map, this is the cost per scene),
``repeat`` the median of ``--repeats`` further calls. Wall-clock and thread CPU times are both
printed; on a shared machine the CPU time is the steadier figure. Before the timed calls of a
set, one untimed call per scene (each with a lane graph of its own, dropped afterwards) loads
the tree's compiled kernels for every case the set reaches; the time of the very first call is
printed as the once-per-process warm-up (kernels loaded from the cache, or compiled without one).
"""

from __future__ import annotations

import argparse
import importlib.util
import time

import numpy as np

from sparq.config import load_conf
from sparq.planning.lanegraph import LaneGraph
from sparq.planning.tree import TreeConfig, build_tree
from sparq.scenes.handmade import curved_road, make_scene, straight_road


def handmade_scenes():
    for lanes in (1, 2, 3, 4):
        for speed in (0.0, 3.0, 10.0, 20.0, 30.0):
            m = straight_road(lanes, breaks=(40.0,))
            yield f"straight{lanes}-v{speed:g}", make_scene(m, (0.0, 3.5 * (lanes // 2), 0.0, speed))
    for radius in (40.0, 100.0, 300.0):
        for speed in (5.0, 12.0, 20.0):
            m = curved_road(radius, 2)
            yield f"curve{radius:g}-v{speed:g}", make_scene(m, (-15.0, 0.0, 0.0, speed), route=[0, 1])


def synthetic_scenes(n: int):
    if importlib.util.find_spec("sparq.scenes.synthetic") is None:
        print("synthetic source not available: skipped")
        return
    from hydra.utils import instantiate
    src = instantiate(load_conf("generator/synthetic"))
    for seed in range(n):
        yield f"synthetic{seed}", src.scene(seed)


def _timed(fn):
    """(wall ms, CPU ms of this thread) of one call; CPU time is robust to a shared machine."""
    w, c = time.perf_counter(), time.thread_time()
    out = fn()
    return out, (time.perf_counter() - w) * 1e3, (time.thread_time() - c) * 1e3


def run(scenes, cfg: TreeConfig, repeats: int) -> dict:
    r = {k: [] for k in ("graph", "first_wall", "first_cpu", "repeat_wall", "repeat_cpu", "counts", "speed",
                         "warmup")}
    for _, scene in scenes:  # loads (or compiles) the compiled kernels: once per process
        r["warmup"].append(_timed(lambda: build_tree(scene, cfg, LaneGraph(scene.map)))[1])
    for _, scene in scenes:
        graph, wall, _ = _timed(lambda: LaneGraph(scene.map))
        r["graph"].append(wall)
        plans, wall, cpu = _timed(lambda: build_tree(scene, cfg, graph))
        r["first_wall"].append(wall)
        r["first_cpu"].append(cpu)
        rep = [_timed(lambda: build_tree(scene, cfg, graph))[1:] for _ in range(repeats)]
        r["repeat_wall"].append(float(np.median([x[0] for x in rep])))
        r["repeat_cpu"].append(float(np.median([x[1] for x in rep])))
        r["counts"].append(plans.num_valid)
        r["speed"].append(scene.ego_speed)
    return {k: np.asarray(v) for k, v in r.items()}


def report(name: str, r: dict) -> None:
    if len(r["counts"]) == 0:
        return
    q = lambda a: f"median {np.median(a):6.2f}  p90 {np.percentile(a, 90):6.2f}"  # noqa: E731
    print(f"{name}: {len(r['counts'])} scenes")
    print(f"  warm-up (untimed pass), first build_tree of the set, wall ms: {r['warmup'][0]:.1f}")
    print(f"  build_tree, first call (incl. lane chains), wall ms: {q(r['first_wall'])}   CPU ms: {q(r['first_cpu'])}")
    print(f"  build_tree, repeated call,                  wall ms: {q(r['repeat_wall'])}   CPU ms: {q(r['repeat_cpu'])}")
    print(f"  lane graph of the map (once per map),       wall ms: {q(r['graph'])}")
    c, moving = r["counts"], r["speed"] >= 2.0
    print(f"  plans per scene: median {np.median(c):.0f}, min {c.min()}; share with >= 64 plans "
          f"{np.mean(c >= 64):.3f} (ego >= 2 m/s: {np.mean(c[moving] >= 64) if moving.any() else float('nan'):.3f} "
          f"of {moving.sum()}; slower: {np.mean(c[~moving] >= 64) if (~moving).any() else float('nan'):.3f} "
          f"of {(~moving).sum()}); share with 256 plans {np.mean(c == 256):.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--synthetic", type=int, default=200, help="number of synthetic scenes (0: none)")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats per scene")
    args = ap.parse_args()
    cfg = TreeConfig.from_conf(load_conf("planner/tree"))
    report("hand-built", run(list(handmade_scenes()), cfg, args.repeats))
    if args.synthetic > 0:
        report("synthetic", run(list(synthetic_scenes(args.synthetic)), cfg, args.repeats))


if __name__ == "__main__":
    main()

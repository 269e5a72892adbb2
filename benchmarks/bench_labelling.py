"""Labelling speed: fast rules vs the loop-based reference, and incremental relabelling.

Prints, for the tree's plans (up to 256 x 50 steps) per scene, medians over the scenes of:

- the *cold* per-scene labelling, as the dataset generator does it: a fresh copy of the scene
  (new map object, nothing memoised but its lane graph, which the tree already built) labelled
  once -- route frame, drivable-area raster, predict, 7 rules, reward; and the raster alone, with
  and without its pad (``offroad.raster_pad``, interleaved in the same run: their ratio is the pad's
  cost);
- the full labelling with the map's route frame and raster memoised (predict + 7 rules + reward),
  split into its parts;
- the incremental relabelling (remove one agent, add one agent);
- the reference's time on the first few scenes, the fast/reference ratio and the largest
  difference between the two.

Each timing is the median of ``--reps`` runs (the cold ones on fresh copies). Scenes: the synthetic
source in the ego frame (as the dataset generator uses it) with the trajectory tree, or with
``--handmade`` hand-built 3-lane roads with 64 vehicles.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 python benchmarks/bench_labelling.py
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from sparq.config import load_conf
from sparq.planning import reference
from sparq.planning.labeller import Labeller, default_config
from sparq.planning.lanegraph import lane_graph
from sparq.planning.predict import predict_agents, scene_states_at_t0
from sparq.planning.rules import (
    OFFROAD, EgoFootprints, MapRules, agent_sizes, collision_per_agent, drivable_area_for, route_frame,
)
from sparq.planning.tree import TreeConfig, build_tree
from sparq.scene.model import LENGTH, VEHICLE, WIDTH, Scene
from sparq.scenes.handmade import make_scene, straight_road


def handmade_scenes(n: int, agents: int = 64) -> list:
    m = straight_road(3, x_start=-200.0, x_end=400.0, speed_limit=15.0)
    out = []
    for seed in range(n):
        rng = np.random.default_rng(seed)
        placed: list[tuple[float, int]] = []
        ag = []
        while len(ag) < agents:
            lane, x = int(rng.integers(0, 3)), float(rng.uniform(-150.0, 350.0))
            if (lane == 0 and abs(x) < 12.0) or any(abs(x - x2) < 9.0 and lane == l2 for x2, l2 in placed):
                continue
            placed.append((x, lane))
            ag.append(((x, lane * 3.5 + rng.normal(0, 0.2), rng.normal(0, 0.03), rng.uniform(0, 17)), VEHICLE))
        out.append(make_scene(m, (0.0, 0.0, 0.0, 14.0), agents=ag))
    return out


def synthetic_scenes(n: int) -> list | None:
    try:
        from sparq.scenes.synthetic import SyntheticSource
    except ImportError:
        return None
    src = SyntheticSource.from_conf(load_conf("generator/synthetic"))
    return [src.scene(seed).to_ego_frame() for seed in range(n)]


def median_ms(fn, reps: int = 5) -> float:
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def cold_ms(blob: bytes, plans, cfg, reps: int) -> tuple[float, float, float, float]:
    """Median ms of labelling a fresh copy of a scene (new map: no route frame or raster cached),
    of building its drivable-area raster alone (wall clock), and the process CPU ms of that raster
    with and without the pad (interleaved; CPU time is less disturbed by other jobs)."""
    full, raster, cpu, bare = [], [], [], []
    traj = plans.traj[plans.mask]
    no_pad = dataclasses.replace(cfg.rules, raster_pad=0.0)
    for _ in range(reps):
        sc = Scene.from_bytes(blob)
        lane_graph(sc.map)  # built by the tree in the generator
        t0 = time.perf_counter()
        Labeller(sc, plans, cfg).labels()
        full.append(time.perf_counter() - t0)
        sc = Scene.from_bytes(blob)
        t0, c0 = time.perf_counter(), time.process_time()
        drivable_area_for(sc.map, traj, sc.ego[-1, LENGTH], sc.ego[-1, WIDTH], cfg.rules)
        raster.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        sc = Scene.from_bytes(blob)
        c0 = time.process_time()
        drivable_area_for(sc.map, traj, sc.ego[-1, LENGTH], sc.ego[-1, WIDTH], no_pad)
        bare.append(time.process_time() - c0)
    return tuple(1e3 * float(np.median(v)) for v in (full, raster, cpu, bare))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--reference-scenes", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5, help="runs per timing (median)")
    ap.add_argument("--handmade", action="store_true", help="use hand-built scenes even if synthetic exists")
    args = ap.parse_args()
    cfg = default_config()
    tree_cfg = TreeConfig.from_conf(load_conf("planner/tree"))
    scenes = None if args.handmade else synthetic_scenes(args.scenes)
    kind = "synthetic (ego frame)"
    if scenes is None:
        scenes, kind = handmade_scenes(args.scenes), "handmade (3 lanes, 64 vehicles)"
    rows = {k: [] for k in ("cold", "raster", "raster_cpu", "raster_bare", "full", "predict", "map_rules", "ego", "collision", "reward",
                            "remove", "add", "agents", "near")}
    plans_all = []
    reps = args.reps
    for sc in scenes:
        plans = build_tree(sc, tree_cfg)
        plans_all.append(plans)
        traj = plans.traj[plans.mask]
        L, W = sc.ego[-1, LENGTH], sc.ego[-1, WIDTH]
        cold, raster, cpu, bare = cold_ms(sc.to_bytes(), plans, cfg, reps)
        rows["cold"].append(cold)
        rows["raster"].append(raster)
        rows["raster_cpu"].append(cpu)
        rows["raster_bare"].append(bare)
        # From here on the scene's route frame and raster are memoised.
        route_frame(sc, cfg.rules)
        drivable_area_for(sc.map, traj, L, W, cfg.rules)
        rows["full"].append(median_ms(lambda: Labeller(sc, plans, cfg).labels(), reps))
        rows["predict"].append(median_ms(lambda: predict_agents(sc, cfg.predictor), reps))
        rows["map_rules"].append(median_ms(lambda: MapRules.compute(sc, traj, cfg.rules), reps))
        rows["ego"].append(median_ms(lambda: EgoFootprints.from_traj(traj, L, W), reps))
        lab = Labeller(sc, plans, cfg)
        sizes, active = agent_sizes(sc)
        rows["collision"].append(median_ms(lambda: collision_per_agent(lab.ego, lab.futures, sizes, cfg.rules, active), reps))
        rows["reward"].append(median_ms(lab.labels, reps))
        rows["agents"].append(sc.num_agents)
        rows["near"].append(int((lab.columns < cfg.rules.clip).any(axis=0).sum()))
        if sc.num_agents:
            i = sc.num_agents // 2
            rows["remove"].append(median_ms(lambda: lab.without_agent(i), reps))
            st = scene_states_at_t0(sc)[i].copy()
            st[:2] += 3.0
            rows["add"].append(median_ms(lambda: lab.with_agent(st, VEHICLE), reps))
    med = {k: float(np.median(v)) if v else float("nan") for k, v in rows.items()}
    p90 = {k: float(np.percentile(v, 90)) if v else float("nan") for k, v in rows.items()}
    print(f"scenes: {len(scenes)} {kind}; plans per scene: 256 slots x 50 steps "
          f"(valid median {int(np.median([p.num_valid for p in plans_all]))}); agents median {med['agents']:.0f} "
          f"(max {max(rows['agents'])}), agents within clip of some plan median {med['near']:.0f}")
    print(f"cold per-scene labelling (fresh map: route frame + raster + predict + rules + reward) "
          f"median {med['cold']:7.2f} ms (p90 {p90['cold']:.2f})")
    print(f"  drivable-area raster alone                        median {med['raster']:7.2f} ms (p90 {p90['raster']:.2f})")
    pad_ratio = float(np.median(np.array(rows["raster_cpu"]) / np.array(rows["raster_bare"])))
    print(f"  raster CPU time with its {cfg.rules.raster_pad} m pad / without  median {med['raster_cpu']:7.2f} / "
          f"{med['raster_bare']:.2f} ms (padded / bare, median over scenes of the per-scene ratio: {pad_ratio:.3f})")
    print(f"full labelling, map memoised (predict + 7 rules + reward) median {med['full']:7.2f} ms (p90 {p90['full']:.2f})")
    print(f"  predict agents                                   median {med['predict']:7.2f} ms")
    print(f"  map rules (route projection, raster look-ups)     median {med['map_rules']:7.2f} ms")
    print(f"  ego footprints (once per plans)                  median {med['ego']:7.2f} ms")
    print(f"  collision, all agents                            median {med['collision']:7.2f} ms")
    print(f"  labels from cached parts (reward, classes)       median {med['reward']:7.2f} ms")
    print(f"per-failure labelling with map rules cached         median "
          f"{med['predict'] + med['collision'] + med['reward']:7.2f} ms (predict + collision + reward)")
    print(f"incremental: remove one agent median {med['remove']:.3f} ms, add one agent median {med['add']:.3f} ms")
    # Reference on the first few scenes (same plans, same futures, all agents).
    ref_ms, fast_ms = [], []
    for sc, plans in list(zip(scenes, plans_all))[: args.reference_scenes]:
        traj = plans.traj[plans.mask]
        fut = predict_agents(sc, cfg.predictor)
        t0 = time.perf_counter()
        ref = reference.rule_robustness(sc, traj, fut, cfg.rules)
        ref_ms.append(1e3 * (time.perf_counter() - t0))
        lab = Labeller(sc, plans, cfg, futures=fut)
        fast = lab.labels().robustness[plans.mask]
        fast_ms.append(median_ms(lambda: Labeller(sc, plans, cfg, futures=fut).labels(), reps))
        diff = np.abs(ref - fast)
        err, offroad = float(np.delete(diff, OFFROAD, axis=1).max()), float(diff[:, OFFROAD].max())
        print(f"  reference scene: {ref_ms[-1]:9.1f} ms vs fast {fast_ms[-1]:.2f} ms, max |diff| {err:.2e} "
              f"(offroad, raster vs exact polygons: {offroad:.3f} m)")
    if ref_ms:
        print(f"reference (loops) median {np.median(ref_ms):.1f} ms per scene over {len(ref_ms)} scenes; "
              f"fast / reference speed-up x{np.median(ref_ms) / np.median(fast_ms):.0f} (rules only, same futures)")


if __name__ == "__main__":
    main()
